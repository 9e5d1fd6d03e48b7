"""The GPU stage at its floor, in one process: stages by phase, TRPO steps old and new, sweeps, 200k runs.

    python -m benchmarks.floor --out DIR                                   # one GPU, Warp physics (~8 min)
    python -m benchmarks.floor --small --physics mujoco --out DIR          # a CPU-sized smoke of every row

Rows go to ``DIR/floor.jsonl`` (JSON lines, each with the seconds since the script's start, ``elapsed_s``,
and after the ``run200k`` rows the device and jax's version) as each is made, so a run stopped by a time
limit keeps what it measured. In
order (the cheapest and the most asked first; ``--budget`` seconds skip the rows that no longer fit,
each skipped row saying so):

1. ``run200k``: ``olbo train`` of L1-MB-TRPO HalfCheetah to 200k steps (7 stages) as a user types it, in
   a fresh process, from a cold compilation cache and again with it warm; wall time, the stages' own
   times (``metrics.jsonl``) and start-up and checkpoints (``host_times.jsonl``). These run before this
   process touches the GPU, which then holds most of its memory.
2. ``stage``: a paper-preset stage by phase (first, i.e. compile + run, and steady), L1-MB-TRPO
   HalfCheetah with the options of :data:`FLOOR` and with the defaults, Swimmer, OLBO's joint stage,
   sweeps of 8 and 32 seeds in one program (against the 1-seed row), the JAX engine's stage (baseline).
3. ``trpo_step``: L1's policy phase (100 TRPO steps on fresh imagined batches) per step: ``before`` (the
   step as it was before imagination drew its randomness ahead of its scan, :func:`stepwise_imagine_scan`,
   kept callable here), ``default`` and ``floor`` (:data:`FLOOR`), in turn on the same state.

OLBO's rows are joint stages (``warmup_stages=0``); their ``joint_step_ms`` is the joint phase over its
TRPO steps (which it interleaves with model steps, so an upper bound on the step).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import sys
from pathlib import Path

from benchmarks.common import Recorder, device_fields, time_calls, time_command
from benchmarks.stage_profile import time_stages, timing_sweep

# the options that cut a TRPO step's loop trips; each may change last bits, so none is a default
FLOOR = {"imagine_unroll": 10, "trpo_fused_gae": True, "trpo_line_search": "batched"}
SMALL_FLOOR = {"imagine_unroll": 4, "trpo_fused_gae": True, "trpo_line_search": "batched"}
# rough H100 seconds of each row (compile included), for --budget: a row is skipped when less is left;
# a --small run skips nothing
COST = {"run200k": 90, "stage": 40, "trpo_step": 40, "olbo": 100, "sweep8": 45, "sweep32": 60, "jax": 80}


def run200k(rec: Recorder, physics: str, small: bool) -> None:
    """The 200k-step run from the command line, cold then warm compile cache, each a fresh process."""
    cache, root = Path("/tmp/floor-cc-200k"), Path("/tmp/floor-runs")
    shutil.rmtree(cache, ignore_errors=True)
    size = ["--env", "swimmer", "--preset", "smoke", "--stages", "2"] if small else ["--env", "halfcheetah", "--stages", "7"]
    for cache_state in ("cold", "warm"):
        out = root / f"run200k-{cache_state}"
        shutil.rmtree(out, ignore_errors=True)
        ran = time_command([sys.executable, "-m", "olbo_jax", "train", *size, "--algo", "l1-mb-trpo", "--physics",
                            physics, "--no-progress", "--compile-cache", str(cache), "--out", str(out)], timeout=400)
        rec.write({"kind": "run200k", "cache": cache_state, "rc": ran.returncode, "wall_s": round(ran.wall_s, 2),
                   **run_split(out), **({"stderr": ran.stderr[-1500:]} if ran.returncode else {})})


def run_split(out: Path) -> dict:
    """A run folder's wall time split: stages (``metrics.jsonl``), start-up and checkpoints (``host_times.jsonl``)."""
    from olbo_jax import runlog

    try:
        stages = [r["time_stage"] for r in runlog.read_metrics(out / runlog.METRICS_FILE)]
        events = [json.loads(x) for x in (out / runlog.HOST_TIMES_FILE).read_text().splitlines()]
    except (OSError, KeyError, ValueError) as err:
        return {"split_error": repr(err)[:300]}
    start = next(e for e in events if e["event"] == "start")
    end = next((e for e in events if e["event"] == "end"), {})
    saves = sum(e["blocked_s"] for e in events if e["event"] == "save") + end.get("close_wait_s", 0.0)
    return {"stages": len(stages), "first_stage_s": round(stages[0], 2) if stages else None,
            "steady_stages_s": round(sum(stages[1:]), 2), "startup_s": start["state"],
            "startup_marks": {k: start[k] for k in ("imports", "sweep", "state") if k in start},
            "checkpoint_s": round(saves, 3), "age_s": end.get("age_s"),
            "startup_plus_checkpoints_s": round(start["state"] + saves, 3)}


def stage_rows(rec: Recorder, label: str, env: str, algo: str, preset: str, physics: str, seeds: int = 1, **overrides):
    """First and steady stage by phase; returns the steady state (for the TRPO step rows)."""
    t = time_stages(env, algo, preset, seeds, physics=physics, **overrides)
    row = {"kind": "stage", "label": label, "env": env, "algo": algo, "preset": preset, "physics": physics,
           "seeds": seeds, "overrides": overrides, "first": _rounded(t.first), "steady": _rounded(t.steady),
           "compile_s": round(t.compile_s, 2), "eval_return": t.eval_returns()}
    if algo == "olbo":
        row["joint_step_ms"] = round(1e3 * t.steady["time_policy"] / t.sweep.config.olbo_trpo_iters_per_stage, 3)
    rec.write(row)
    return t.sweep, t.state


def _rounded(times: dict) -> dict:
    return {k: round(v, 4) for k, v in times.items()}


@contextlib.contextmanager
def before_step():
    """The TRPO step as it was: imagination's keys and members drawn inside each step of its scan."""
    from olbo_jax.dynamics import imagination

    kept = imagination.imagine_scan
    imagination.imagine_scan = stepwise_imagine_scan
    try:
        yield
    finally:
        imagination.imagine_scan = kept


def stepwise_imagine_scan(next_state, policy_fn, policy_params, reward_fn, normaliser, start_obs, key, *, horizon,
                          ensemble_size, member_mode, obs_bound, keep_sample, unroll=1, members=None,
                          num_members=None):
    """:func:`olbo_jax.dynamics.imagine_scan` before it drew its randomness ahead of the scan (its code), which
    drew from every member (``members`` is the elites' option, which it predates: ``None`` only)."""
    if members is not None or num_members is not None:
        raise ValueError("the stepwise scan draws from every member")
    import jax
    import jax.numpy as jnp

    from olbo_jax.dynamics import Transition, bound_obs

    batch = start_obs.shape[0]
    key_member, key_scan = jax.random.split(key)
    fixed_members = jax.random.randint(key_member, (batch,), 0, ensemble_size)

    def step(obs, xs):
        k, t = xs
        k_pi, k_member, k_noise = jax.random.split(k, 3)
        action = policy_fn(policy_params, obs, k_pi)
        members = jax.random.randint(k_member, (batch,), 0, ensemble_size) if member_mode == "random" else fixed_members
        sample = next_state(obs, action, members, k_noise)
        bounded = bound_obs(normaliser, sample, obs_bound)
        reward = reward_fn(obs, action, bounded)
        done = jnp.full((batch,), t == horizon - 1, jnp.float32)
        return bounded, (Transition(obs, action, reward, sample if keep_sample else bounded, done), members)

    _, (traj, members) = jax.lax.scan(step, start_obs, (jax.random.split(key_scan, horizon), jnp.arange(horizon)))
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    return jax.tree_util.tree_map(swap, traj), swap(members).astype(jnp.int32)


def trpo_step_rows(rec: Recorder, state, env: str, preset: str, physics: str, floor: dict, repeats: int):
    """The policy phase per TRPO step, before / default / floor, each on the state the previous left."""
    import jax

    for label, overrides, ctx in (("before", {}, before_step), ("default", {}, contextlib.nullcontext),
                                  ("floor", floor, contextlib.nullcontext)):
        sweep = timing_sweep(env, "l1-mb-trpo", preset, physics=physics, **overrides)
        stage = jax.device_get(state.stage[0])
        with ctx():  # the program is traced at its first call
            t = time_calls(lambda s: sweep.run_phase("policy", s, stage)[0], state, repeats=repeats, chain=True)
        state, steps = t.out, sweep.config.trpo_iters_per_stage
        rec.write({"kind": "trpo_step", "label": label, "env": env, "overrides": overrides, "steps": steps,
                   "first_s": round(t.first_s, 3), "phase_s": round(t.median_s, 4),
                   "step_ms": round(1e3 * t.median_s / steps, 3), "repeats": repeats})
    return state


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", "/tmp/out")))
    p.add_argument("--small", action="store_true", help="CPU sizes: the smoke preset, every row")
    p.add_argument("--physics", default="warp", help="the engine of every row but the baseline's (jax)")
    p.add_argument("--budget", type=float, default=float(os.environ.get("FLOOR_BUDGET", 480)),
                   help="seconds: a row that would end past this is skipped (GPU estimates; not with --small)")
    p.add_argument("--skip", nargs="*", default=[], help="rows to leave out: run200k stage trpo olbo sweep jax")
    args = p.parse_args(argv)
    rec = Recorder(args.out / "floor.jsonl", elapsed=True, budget=math.inf if args.small else args.budget)
    preset, floor = ("smoke", SMALL_FLOOR) if args.small else ("paper", FLOOR)
    if "run200k" not in args.skip:
        rec.attempt(run200k, rec, args.physics, args.small, need=COST["run200k"], tag={"kind": "run200k"})
    rec.head = device_fields()  # the GPU is this process's from here
    rows(rec, args, preset, floor)


def rows(rec: Recorder, args, preset: str, floor: dict) -> None:
    """The ``stage`` and ``trpo_step`` rows in order, less those ``--skip`` names."""
    skip = set(args.skip)

    def stage(group: str, cost: str, label: str, env: str = "halfcheetah", algo: str = "l1-mb-trpo",
              physics: str = args.physics, seeds: int = 1, **overrides):
        if group in skip:
            return None
        return rec.attempt(stage_rows, rec, label, env, algo, preset, physics, seeds, **overrides,
                           need=COST[cost], tag={"kind": "stage", "label": label})

    done = stage("stage", "stage", "l1-floor", **floor)
    if "trpo" not in skip and done is not None:
        rec.attempt(trpo_step_rows, rec, done[1], "halfcheetah", preset, args.physics, floor, 1 if args.small else 3,
                    need=COST["trpo_step"], tag={"kind": "trpo_step"})
    stage("stage", "stage", "l1-default")
    stage("stage", "stage", "swimmer-floor", "swimmer", **floor)
    stage("olbo", "olbo", "olbo-floor", algo="olbo", **floor)
    for n, cost in zip((2, 3) if args.small else (8, 32), ("sweep8", "sweep32")):
        stage("sweep", cost, f"sweep-{n}", seeds=n, **floor)
    stage("jax", "jax", "l1-jax-engine", physics="jax")
    stage("stage", "stage", "swimmer-default", "swimmer")


if __name__ == "__main__":
    main()
