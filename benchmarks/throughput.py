"""The throughput suite: every figure against a baseline measured in the same process.

    python -m benchmarks.throughput --out DIR            # the GPU run
    python -m benchmarks.throughput --small --out DIR    # a CPU-sized smoke (all but section 5's raw MJX)

Sections (each is skipped, and says so, when the time budget ``--budget`` would not let it finish; they
run in the order of :func:`plan`, the one-seed stage timings early, so that a run cut short keeps them):

1. real-env steps/s of the vectorised rollout vs a raw ``vmap(mjx.step)`` loop (``rollout_throughput``);
2. imagined model-steps/s vs a raw jnp MLP loop, and 3. model-fitting gradient steps/s at the paper's
   sizes (``dynamics_throughput``);
4. TRPO iterations/s at batch 4000 (``trpo_throughput``);
5. the wall time of a paper-preset stage, per algorithm and env, each phase, against the raw-MJX time of
   the same real episodes (150 exploration + 10 evaluation episodes of 200 steps for HalfCheetah);
6. sweep scaling: the stage time of 8, 32 and 128 vmapped seeds against one;
7. the compile time of the stage (first stage minus a steady one);
8. with ``--profile``, one more stage of each single-seed timing under ``jax.profiler``, by phase: device
   ops, their summed time against the wall time, the costliest ops (:mod:`benchmarks.stage_profile`).

Each section's rows go to ``DIR/throughput.jsonl`` as they finish; the summary table prints last.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import platform
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax

from benchmarks import dynamics_throughput, rollout_throughput, stage_profile, trpo_throughput
from benchmarks.common import Recorder, device_fields, table, time_calls

# The seconds a section is given: about its time on an H100 in the runs benchmarks/RESULTS.md cites, compile
# included, with a margin. A section starts only with that much of --budget left (else its row says it was
# skipped), so a suite cut short by its time limit keeps whole rows and says what it left out.
NEED_S = {
    "rollout": 120,  # three batches up to 65,536 envs, the raw loop and ours, each compiled
    "raw": 75,  # raw MJX of a stage's episodes, two batch shapes compiled
    "dynamics": 90,  # imagination at 200 and 4,000 trajectories and the fit, raw and ours
    "trpo": 60,  # two programs at 1 and 32 parallel runs
}
# a stage row (a fresh sweep's first and one steady stage), by algorithm and seeds: the first stage's
# compile is most of it, and the 32 and 128 seed sweeps' stages run longer
STAGE_NEED_S = {("l1-mb-trpo", 1): 80, ("l1-mb-trpo", 8): 80, ("l1-mb-trpo", 32): 120, ("l1-mb-trpo", 128): 180,
                ("olbo", 1): 140, ("mf-trpo", 1): 120}
# --profile: one more stage and its trace read back; OLBO's profiled joint phase (fewer rounds,
# stage_profile.profile_overrides) is a program of its own, compiled by one untraced stage first
PROFILE_NEED_S, PROFILE_OWN_PROGRAM_S = 60, 100

# the sub-benchmarks' sizes in the suite's GPU run (alone, each runs more): HalfCheetah at three batches;
# 1 and 32 parallel TRPO runs; the dynamics at its own (the paper's) sizes
ROLLOUT_ARGS = ["--env", "halfcheetah", "--batch", "1024", "8192", "65536", "--steps", "50"]
TRPO_ARGS = ["--parallel", "1", "32"]
# a HalfCheetah stage's real episodes: 150 exploration and 10 evaluation episodes of 200 steps
STAGE_EPISODES, EPISODE_STEPS = (150, 10), 200

# the HalfCheetah stage rows (env, algo, seeds, variant overrides) in the order they run: the one-seed
# timings first, what a time limit should keep when it cuts the suite short; the sweeps right after the
# one-seed row they are compared with. eval_with_collect: the evaluation in the collection scan, against
# the floor of the 160 episodes in one scan
HALFCHEETAH_STAGES = (
    ("halfcheetah", "l1-mb-trpo", 1, {}),
    ("halfcheetah", "l1-mb-trpo", 1, {"eval_with_collect": True}),
    *(("halfcheetah", "l1-mb-trpo", n, {}) for n in (8, 32, 128)),
    ("halfcheetah", "olbo", 1, {}),
    ("halfcheetah", "mf-trpo", 1, {}),
)


class Section(NamedTuple):
    """A row (or rows) of the suite: ``number`` the section ``--sections`` picks it by, ``name`` its rows'
    ``section`` in ``throughput.jsonl``, ``need_s`` the seconds it is given, ``run`` what makes its rows."""

    number: int
    name: str
    need_s: float
    run: Callable[[], dict | list[dict]]


def _quiet(fn, *args) -> list[dict]:
    """Runs a sub-benchmark's main, keeping its own table out of the log (its rows come back)."""
    with contextlib.redirect_stdout(io.StringIO()):
        return fn(*args)


def _raw_episodes_time(env_name: str, batches: tuple[int, ...], steps: int, repeats: int = 3) -> float:
    """Seconds a raw ``vmap(mjx.step)`` loop takes for each batch of ``steps`` env steps, summed."""
    from olbo_jax import envs

    env = envs.make(env_name, episode_length=steps, physics="jax")
    return sum(time_calls(rollout_throughput.raw_loop(env, b, steps), jax.random.PRNGKey(0), repeats=repeats).median_s
               for b in batches)


def raw_stage_floor() -> dict:
    """The HalfCheetah stage's floor as it runs (exploration, then evaluation of the improved policy: two
    scans), and the floor of the same 160 episodes in one scan (what evaluating stage k's policy in stage
    k+1's collection scan would run against)."""
    return {"env": "halfcheetah", "raw_mjx_s": _raw_episodes_time("halfcheetah", STAGE_EPISODES, EPISODE_STEPS),
            "raw_mjx_one_scan_s": _raw_episodes_time("halfcheetah", (sum(STAGE_EPISODES),), EPISODE_STEPS),
            "what": "150 + 10 episodes of 200 steps, raw vmap(mjx.step); one_scan: the 160 as one batch"}


def stage_timing(env: str, algo: str, seeds: int, preset: str, profile: bool = False, **overrides) -> dict:
    """First (compile + run) and steady stage times of ``seeds`` vmapped runs, per phase; with ``profile``
    a third stage runs phase by phase under ``jax.profiler`` (:mod:`benchmarks.stage_profile`)."""
    # the JAX engine, whose raw vmap(mjx.step) is this suite's floor (benchmarks.physics_engines: every engine)
    overrides.setdefault("physics", "jax")
    t = stage_profile.time_stages(env, algo, preset, seeds, **overrides)
    row = {
        "env": env, "algo": algo, "seeds": seeds, "preset": preset, "overrides": overrides,
        "first_stage_s": t.first["time_stage"], "compile_s": t.compile_s,  # section 7
        **t.steady, "eval_return": float(t.metrics["eval_return"].mean()),
    }
    if profile:
        sweep, state = t.sweep, t.state
        shorter = stage_profile.profile_overrides(algo) if preset == "paper" else {}
        if shorter:
            row["profile_overrides"] = shorter
            sweep = stage_profile.timing_sweep(env, algo, preset, seeds, **overrides, **shorter)
            state, _, _ = sweep.run_stage(sweep.init())
        phases = stage_profile.profile_phases(algo) if preset == "paper" else None
        row["profile"] = stage_profile.profile_sweep(sweep, state, phases=phases)[1]
    return row


def stage_section(env: str, algo: str, seeds: int, variant: dict, preset: str, profile: bool) -> Section:
    """A stage row: section 5 for one seed, 6 (sweep scaling) for more."""
    name = f"{'6 sweep' if seeds > 1 else '5 stage'} {algo} {env} x{seeds}"
    name += "".join(f" {k.replace('_', '-')}" for k in variant)
    # a profile is one more stage and a trace to read back: of the one-seed rows without a variant only (the
    # eval-with-collect stage runs the same programs, with 160 episodes in one scan)
    profiled = profile and seeds == 1 and not variant
    need = STAGE_NEED_S[algo, seeds]
    if profiled:
        need += PROFILE_NEED_S + (PROFILE_OWN_PROGRAM_S if stage_profile.profile_overrides(algo) else 0)
    overrides = {**stage_profile.timing_overrides(algo), **variant}  # OLBO: both timed stages joint
    return Section(6 if seeds > 1 else 5, name, need,
                   functools.partial(stage_timing, env, algo, seeds, preset, profiled, **overrides))


def plan(small: bool, profile: bool) -> list[Section]:
    """Every section's rows in the order they run (``--sections`` then picks by number)."""
    preset, sub = ("smoke", ["--small"]) if small else ("paper", None)
    return [
        Section(1, "1 rollout", NEED_S["rollout"], functools.partial(_quiet, rollout_throughput.main, sub or ROLLOUT_ARGS)),
        *([] if small else [Section(5, "5 raw MJX of the stage's episodes", NEED_S["raw"], raw_stage_floor)]),
        *(stage_section(*row, preset, profile) for row in HALFCHEETAH_STAGES),
        Section(2, "2-3 dynamics", NEED_S["dynamics"], functools.partial(_quiet, dynamics_throughput.main, sub or [])),
        Section(4, "4 trpo", NEED_S["trpo"], functools.partial(_quiet, trpo_throughput.main, sub or TRPO_ARGS)),
        stage_section("swimmer", "l1-mb-trpo", 1, {}, preset, profile),
    ]


def _header() -> dict:
    return {"section": "device", **device_fields(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d"), "argv": sys.argv,
            "matmul_precision": str(jax.config.jax_default_matmul_precision)}


def _finished(path: Path) -> set[str]:
    """The sections ``path`` holds rows of, other than skipped or failed ones."""
    if not path.exists():
        return set()
    return {r["section"] for r in map(json.loads, path.read_text().splitlines()) if "skipped" not in r and "error" not in r}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--budget", type=float, default=540.0, help="seconds for the whole suite")
    p.add_argument("--small", action="store_true", help="CPU sizes everywhere (smoke preset stages)")
    p.add_argument("--sections", nargs="+", type=int, default=[1, 2, 4, 5, 6])
    p.add_argument("--profile", action="store_true",
                   help="one more stage of each single-seed stage timing under jax.profiler, summarised by phase")
    p.add_argument("--only", type=re.compile, metavar="REGEX",
                   help="of the chosen sections, only the rows whose name matches (re.search), e.g. 'raw|x128|olbo'")
    p.add_argument("--resume", action="store_true",
                   help="skip the sections that DIR/throughput.jsonl already holds (a run cut off by its time limit)")
    args = p.parse_args(argv)
    path = args.out / "throughput.jsonl"
    done = _finished(path) if args.resume else set()
    rec = Recorder(path, budget=args.budget)
    rec.write(_header())
    for section in plan(args.small, args.profile):
        if section.number not in args.sections or section.name in done or (args.only and not args.only.search(section.name)):
            continue
        t0 = rec.seconds()
        items = rec.attempt(section.run, need=section.need_s, tag={"section": section.name})
        took = round(rec.seconds() - t0, 1)
        for item in [items] if isinstance(items, dict) else items or []:
            rec.write({"section": section.name, **item, "section_s": took})
    # the summary covers every row of the file, those of a run this one resumed too
    print("\n" + summary([json.loads(line) for line in path.read_text().splitlines()]))
    return rec.rows


def _algo(row: dict) -> str:
    """A stage row's algorithm, with the variant it was timed in."""
    return row["algo"] + (" eval-with-collect" if row.get("overrides", {}).get("eval_with_collect") else "")


PHASES = ("collect", "model", "policy", "eval")  # a phase an algorithm lacks is 0 s in the table
STAGE_COLUMNS = (("env", "{env}"), ("algo", _algo), ("seeds", "{seeds}"), ("stage s", "{time_stage:.2f}"),
                 *((phase, f"{{time_{phase}:.2f}}") for phase in PHASES),
                 ("compile s", "{compile_s:.0f}"), ("eval return", "{eval_return:.1f}"))


def summary(rows: list[dict]) -> str:
    """Markdown tables of the suite's rows."""
    head = rows[0]
    lines = [f"device: {head['device']} ({head['platform']}), jax {head['jax']}, {head['date']}"]
    r1 = [r for r in rows if r["section"] == "1 rollout" and "ratio" in r]
    if r1:
        lines += ["", table(r1, rollout_throughput.COLUMNS)]
    stages = [{**{f"time_{k}": 0.0 for k in PHASES}, **r} for r in rows
              if r["section"].startswith(("5 stage", "6 sweep")) and "time_stage" in r]
    if stages:
        lines += ["", table(stages, STAGE_COLUMNS)]
    for r in stages:
        if r.get("profile"):
            lines += ["", f"profile of one {_algo(r)} {r['env']} stage (jax.profiler, {head['device']}):",
                      stage_profile.table(r["profile"])]
    raw = [r for r in rows if "raw_mjx_s" in r]
    if raw:
        lines.append(f"\nraw MJX time of the HalfCheetah stage's real episodes: {raw[0]['raw_mjx_s']:.2f} s"
                     + (f" (as one batch of 160: {raw[0]['raw_mjx_one_scan_s']:.2f} s)" if "raw_mjx_one_scan_s" in raw[0] else ""))
    other = [r for r in rows if r["section"] in ("2-3 dynamics", "4 trpo") or "skipped" in r or "error" in r]
    if other:
        lines += ["", "other rows:"] + [json.dumps(r) for r in other]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
