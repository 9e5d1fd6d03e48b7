"""The throughput suite: every figure against a baseline measured in the same process.

    python -m benchmarks.throughput --out DIR            # the GPU run
    python -m benchmarks.throughput --small --out DIR    # a CPU-sized smoke of every section

Sections, in priority order (each is skipped, and says so, when the time budget ``--budget`` would not
let it finish):

1. real-env steps/s of the vectorised rollout vs a raw ``vmap(mjx.step)`` loop (``rollout_throughput``);
2. imagined model-steps/s vs a raw jnp MLP loop, with the FLOP rate, and 3. model-fitting gradient
   steps/s at the paper's sizes (``dynamics_throughput``);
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
import io
import json
import platform
import re
import sys
import time
from pathlib import Path

import jax

from benchmarks import dynamics_throughput, rollout_throughput, stage_profile, trpo_throughput


class _Clock:
    def __init__(self, budget: float):
        self.t0, self.budget = time.perf_counter(), budget

    def left(self) -> float:
        return self.budget - (time.perf_counter() - self.t0)


def _quiet(fn, *args):
    """Runs a sub-benchmark's main, keeping its own table out of the log (its rows come back)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rows = fn(*args)
    return rows, buf.getvalue()


def _raw_episodes_time(env_name: str, batches: list[int], steps: int, repeats: int = 3) -> float:
    """Seconds a raw ``vmap(mjx.step)`` loop takes for each batch of ``steps`` env steps, summed."""
    from olbo_jax import envs

    env = envs.make(env_name, episode_length=steps, physics="jax")
    total = 0.0
    for b in batches:
        run = rollout_throughput._raw_loop(env, b, steps)
        total += rollout_throughput._time(run, jax.random.PRNGKey(0), repeats=repeats)
    return total


def stage_timing(env: str, algo: str, seeds: int, preset: str, profile: bool = False, **overrides) -> dict:
    """First (compile + run) and steady stage times of ``seeds`` vmapped runs, per phase; with ``profile``
    a third stage runs phase by phase under ``jax.profiler`` (:mod:`benchmarks.stage_profile`)."""
    from olbo_jax import config as cfg
    from olbo_jax.sweep import Sweep

    # the JAX engine, whose raw vmap(mjx.step) is this suite's floor (benchmarks.physics_engines: every engine)
    overrides.setdefault("physics", "jax")
    config = cfg.make_config(env, algo, preset, seeds=tuple(range(seeds)), stages=2, **overrides)
    sweep = Sweep(config)
    state = sweep.init()
    jax.block_until_ready(state)
    state, _, first = sweep.run_stage(state)
    # one steady stage: every stage does the same work (fixed fit and TRPO step counts), so the first
    # stage's excess over it is the compile time (section 7)
    state, metrics, phases = sweep.run_stage(state)
    row = {
        "env": env, "algo": algo, "seeds": seeds, "preset": preset, "overrides": overrides,
        "first_stage_s": first["time_stage"], "compile_s": first["time_stage"] - phases["time_stage"],
        **phases, "eval_return": float(metrics["eval_return"].mean()),
    }
    if profile:
        # OLBO's joint phase is profiled on fewer rounds (stage_profile.profile_overrides): its own
        # program, compiled by one untraced stage first
        shorter = stage_profile.profile_overrides(algo) if preset == "paper" else {}
        if shorter:
            row["profile_overrides"] = shorter
            sweep = Sweep(cfg.make_config(env, algo, preset, seeds=tuple(range(seeds)), stages=2, **overrides, **shorter))
            state, _, _ = sweep.run_stage(sweep.init())
        phases = stage_profile.profile_phases(algo) if preset == "paper" else None
        row["profile"] = stage_profile.profile_sweep(sweep, state, phases=phases)[1]
    return row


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
    args.out.mkdir(parents=True, exist_ok=True)
    done = set()
    if args.resume and (args.out / "throughput.jsonl").exists():
        done = {r["section"] for r in map(json.loads, (args.out / "throughput.jsonl").read_text().splitlines())
                if "skipped" not in r and "error" not in r}
    log = open(args.out / "throughput.jsonl", "a")
    clock = _Clock(args.budget)
    dev = jax.devices()[0]
    header = {
        "section": "device", "device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__,
        "python": platform.python_version(), "date": time.strftime("%Y-%m-%d"), "argv": sys.argv,
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
    }
    rows: list[dict] = [header]
    log.write(json.dumps(header) + "\n")
    print(json.dumps(header), flush=True)

    def record(section: str, items: list[dict]) -> None:
        for item in items:
            item = {"section": section, **item}
            rows.append(item)
            log.write(json.dumps(item) + "\n")
            log.flush()
            print(json.dumps(item), flush=True)

    small = ["--small"] if args.small else []
    preset = "smoke" if args.small else "paper"
    plan = []
    if 1 in args.sections:
        plan.append(("1 rollout", 120, lambda: _quiet(rollout_throughput.main, small or ["--env", "halfcheetah", "--batch", "1024", "8192", "65536", "--steps", "50"])[0]))
    if 5 in args.sections and not args.small:
        # the stage's floor as it runs (exploration, then evaluation of the improved policy: two scans),
        # and the floor of the same 160 episodes in one scan (what evaluating stage k's policy in stage
        # k+1's collection scan would run against)
        plan.append(("5 raw MJX of the stage's episodes", 75, lambda: [{
            "env": "halfcheetah", "raw_mjx_s": _raw_episodes_time("halfcheetah", [150, 10], 200),
            "raw_mjx_one_scan_s": _raw_episodes_time("halfcheetah", [160], 200),
            "what": "150 + 10 episodes of 200 steps, raw vmap(mjx.step); one_scan: the 160 as one batch"}]))

    def stage_section(env: str, algo: str, seeds: int, need: float, variant: dict | None = None):
        if 5 in args.sections or (seeds > 1 and 6 in args.sections):
            name = f"{'6 sweep' if seeds > 1 else '5 stage'} {algo} {env} x{seeds}"
            name += "".join(f" {k.replace('_', '-')}" for k in variant or {})
            extra = {**stage_profile.timing_overrides(algo), **(variant or {})}  # OLBO: both timed stages joint
            # a profile is one more stage and a trace to read back: of the one-seed rows without a variant
            # only (the eval-with-collect stage runs the same programs, with 160 episodes in one scan)
            prof = args.profile and seeds == 1 and not variant
            need += (60 + (100 if stage_profile.profile_overrides(algo) else 0)) if prof else 0
            plan.append((name, need, lambda: [stage_timing(env, algo, seeds, preset, prof, **extra)]))

    # stage timings first (what a time limit should keep when it cuts the suite short); the sweep
    # rows right after the one-seed row they are compared with
    stage_section("halfcheetah", "l1-mb-trpo", 1, 80)
    # the evaluation in the collection scan (Config.eval_with_collect), against the 160-episode floor
    stage_section("halfcheetah", "l1-mb-trpo", 1, 80, {"eval_with_collect": True})
    if 6 in args.sections:
        stage_section("halfcheetah", "l1-mb-trpo", 8, 80)
        stage_section("halfcheetah", "l1-mb-trpo", 32, 120)
        stage_section("halfcheetah", "l1-mb-trpo", 128, 180)
    stage_section("halfcheetah", "olbo", 1, 140)
    stage_section("halfcheetah", "mf-trpo", 1, 120)
    if 2 in args.sections:
        plan.append(("2-3 dynamics", 90, lambda: _quiet(dynamics_throughput.main, small)[0]))
    if 4 in args.sections:
        plan.append(("4 trpo", 60, lambda: _quiet(trpo_throughput.main, small or ["--parallel", "1", "32"])[0]))
    stage_section("swimmer", "l1-mb-trpo", 1, 80)
    for name, need, fn in plan:
        if name in done or (args.only and not args.only.search(name)):
            continue
        if clock.left() < need:
            record(name, [{"skipped": f"{clock.left():.0f} s left, about {need} s needed"}])
            continue
        t0 = time.perf_counter()
        try:
            items = fn()
        except Exception as err:  # a benchmark section failing must not lose the others
            items = [{"error": f"{type(err).__name__}: {str(err)[:300]}"}]
        record(name, [dict(i, section_s=round(time.perf_counter() - t0, 1)) for i in items])
    log.close()
    # the summary covers every row of the file, those of a run this one resumed too
    print("\n" + summary([json.loads(line) for line in (args.out / "throughput.jsonl").read_text().splitlines()]))
    return rows


def _algo(row: dict) -> str:
    """A stage row's algorithm, with the variant it was timed in."""
    return row["algo"] + (" eval-with-collect" if row.get("overrides", {}).get("eval_with_collect") else "")


def summary(rows: list[dict]) -> str:
    """Markdown tables of the suite's rows."""
    lines = []
    head = rows[0]
    lines.append(f"device: {head['device']} ({head['platform']}), jax {head['jax']}, {head['date']}")
    r1 = [r for r in rows if r["section"] == "1 rollout" and "ratio" in r]
    if r1:
        lines += ["", "| env | batch | raw vmap(mjx.step) steps/s | olbo_jax rollout steps/s | ratio |", "|---|---|---|---|---|"]
        lines += [f"| {r['env']} | {r['batch']} | {r['raw_sps']:,.0f} | {r['ours_sps']:,.0f} | {r['ratio']:.2f} |" for r in r1]
    stages = [r for r in rows if r["section"].startswith(("5 stage", "6 sweep")) and "time_stage" in r]
    if stages:
        lines += ["", "| env | algo | seeds | stage s | collect | model | policy | eval | compile s | eval return |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in stages:
            lines.append(
                f"| {r['env']} | {_algo(r)} | {r['seeds']} | {r['time_stage']:.2f} | {r.get('time_collect', 0):.2f} | "
                f"{r.get('time_model', 0):.2f} | {r.get('time_policy', 0):.2f} | {r.get('time_eval', 0):.2f} | "
                f"{r['compile_s']:.0f} | {r['eval_return']:.1f} |"
            )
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
