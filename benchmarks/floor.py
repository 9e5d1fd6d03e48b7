"""The GPU stage at its floor, in one process: stages by phase, TRPO steps old and new, sweeps, 200k runs.

    python -m benchmarks.floor --out DIR                                   # one GPU, Warp physics (~8 min)
    python -m benchmarks.floor --small --physics mujoco --out DIR          # a CPU-sized smoke of every row

Rows go to ``DIR/floor.jsonl`` (JSON lines, each with the device, jax's version and the row's wall time
since the script's start) as each is made, so a run stopped by a time limit keeps what it measured. In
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
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

# the options that cut a TRPO step's loop trips; each may change last bits, so none is a default
FLOOR = {"imagine_unroll": 10, "trpo_fused_gae": True, "trpo_line_search": "batched"}
SMALL_FLOOR = {"imagine_unroll": 4, "trpo_fused_gae": True, "trpo_line_search": "batched"}
# rough H100 seconds of each row (compile included), for --budget; a --small run skips nothing
COST = {"run200k": 90, "stage": 40, "trpo_step": 40, "olbo": 100, "sweep8": 45, "sweep32": 60, "jax": 80}


class Recorder:
    """Appends each row to ``out/floor.jsonl`` at once and prints it; skips rows past ``budget``."""

    def __init__(self, out: Path, budget: float, small: bool):
        self.path, self.budget, self.small, self.t0 = out / "floor.jsonl", budget, small, time.time()
        out.mkdir(parents=True, exist_ok=True)
        self.head: dict = {}

    def fits(self, cost_key: str) -> bool:
        return self.small or time.time() - self.t0 + COST[cost_key] <= self.budget

    def write(self, row: dict) -> dict:
        row = {**self.head, "elapsed_s": round(time.time() - self.t0, 1), **row}
        print(json.dumps(row), flush=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        return row

    def attempt(self, cost_key: str, kind: str, fn, *args, **kwargs):
        """``fn``'s row (recorded), or an ``error`` / ``skipped`` row: one failing row loses no other."""
        if not self.fits(cost_key):
            self.write({"kind": kind, "skipped": f"budget: {self.budget:.0f} s", **kwargs.get("tag", {})})
            return None
        try:
            return fn(*args, **{k: v for k, v in kwargs.items() if k != "tag"})
        except Exception as err:  # noqa: BLE001
            self.write({"kind": kind, "error": repr(err)[:800], **kwargs.get("tag", {})})
            return None


def run200k(rec: Recorder, physics: str, small: bool) -> None:
    """The 200k-step run from the command line, cold then warm compile cache, each a fresh process."""
    cache, root = Path("/tmp/floor-cc-200k"), Path("/tmp/floor-runs")
    shutil.rmtree(cache, ignore_errors=True)
    size = ["--env", "swimmer", "--preset", "smoke", "--stages", "2"] if small else ["--env", "halfcheetah", "--stages", "7"]
    for cache_state in ("cold", "warm"):
        out = root / f"run200k-{cache_state}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [sys.executable, "-m", "olbo_jax", "train", *size, "--algo", "l1-mb-trpo", "--physics", physics,
               "--no-progress", "--compile-cache", str(cache), "--out", str(out)]
        t0 = time.time()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
        wall = time.time() - t0
        rec.write({"kind": "run200k", "cache": cache_state, "rc": proc.returncode, "wall_s": round(wall, 2),
                   **run_split(out), **({"stderr": proc.stderr[-1500:]} if proc.returncode else {})})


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


def make_sweep(env: str, algo: str, preset: str, physics: str, seeds: int = 1, **overrides):
    from benchmarks.stage_profile import timing_overrides
    from olbo_jax import config as cfg
    from olbo_jax.sweep import Sweep

    config = cfg.make_config(env, algo, preset, seeds=tuple(range(seeds)), stages=2, physics=physics,
                             **{**timing_overrides(algo), **overrides})
    return Sweep(config)


def stage_rows(rec: Recorder, label: str, env: str, algo: str, preset: str, physics: str, seeds: int = 1, **overrides):
    """First and steady stage by phase; returns the steady state (for the TRPO step rows)."""
    import jax
    import numpy as np

    sweep = make_sweep(env, algo, preset, physics, seeds, **overrides)
    state = sweep.init()
    jax.block_until_ready(state)
    state, _, first = sweep.run_stage(state)
    state, metrics, steady = sweep.run_stage(state)
    row = {"kind": "stage", "label": label, "env": env, "algo": algo, "preset": preset, "physics": physics,
           "seeds": seeds, "overrides": overrides, "first": _rounded(first), "steady": _rounded(steady),
           "compile_s": round(first["time_stage"] - steady["time_stage"], 2),
           "eval_return": [round(float(x), 2) for x in np.atleast_1d(metrics["eval_return"])]}
    if algo == "olbo":
        c = sweep.config
        row["joint_step_ms"] = round(1e3 * steady["time_policy"] / c.olbo_trpo_iters_per_stage, 3)
    rec.write(row)
    return sweep, state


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
                          ensemble_size, member_mode, obs_bound, keep_sample, unroll=1):
    """:func:`olbo_jax.dynamics.imagine_scan` before it drew its randomness ahead of the scan (its code)."""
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
        sweep = make_sweep(env, "l1-mb-trpo", preset, physics, **overrides)
        stage = jax.device_get(state.stage[0])
        with ctx():  # the program is traced at its first call
            t0 = time.perf_counter()
            state, _ = sweep.run_phase("policy", state, stage)
            first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            state, _ = sweep.run_phase("policy", state, stage)
            times.append(time.perf_counter() - t0)
        steps = sweep.config.trpo_iters_per_stage
        rec.write({"kind": "trpo_step", "label": label, "env": env, "overrides": overrides, "steps": steps,
                   "first_s": round(first, 3), "phase_s": round(statistics.median(times), 4),
                   "step_ms": round(1e3 * statistics.median(times) / steps, 3), "repeats": repeats})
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
    rec = Recorder(args.out, args.budget, args.small)
    preset, floor = ("smoke", SMALL_FLOOR) if args.small else ("paper", FLOOR)
    if "run200k" not in args.skip and rec.fits("run200k"):
        rec.attempt("run200k", "run200k", run200k, rec, args.physics, args.small)
    import jax  # the GPU is this process's from here

    dev = jax.devices()[0]
    rec.head = {"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__}
    rows(rec, args, preset, floor)


def rows(rec: Recorder, args, preset: str, floor: dict) -> None:
    phys, skip, seeds = args.physics, set(args.skip), (2, 3) if args.small else (8, 32)
    done = None
    if "stage" not in skip:
        done = rec.attempt("stage", "stage", stage_rows, rec, "l1-floor", "halfcheetah", "l1-mb-trpo", preset, phys,
                           tag={"label": "l1-floor"}, **floor)
    if "trpo" not in skip and done is not None:
        rec.attempt("trpo_step", "trpo_step", trpo_step_rows, rec, done[1], "halfcheetah", preset, phys, floor,
                    1 if args.small else 3)
    if "stage" not in skip:
        rec.attempt("stage", "stage", stage_rows, rec, "l1-default", "halfcheetah", "l1-mb-trpo", preset, phys,
                    tag={"label": "l1-default"})
        rec.attempt("stage", "stage", stage_rows, rec, "swimmer-floor", "swimmer", "l1-mb-trpo", preset, phys,
                    tag={"label": "swimmer-floor"}, **floor)
    if "olbo" not in skip:
        rec.attempt("olbo", "stage", stage_rows, rec, "olbo-floor", "halfcheetah", "olbo", preset, phys,
                    tag={"label": "olbo-floor"}, **floor)
    if "sweep" not in skip:
        for n, key in zip(seeds, ("sweep8", "sweep32")):
            rec.attempt(key, "stage", stage_rows, rec, f"sweep-{n}", "halfcheetah", "l1-mb-trpo", preset, phys, n,
                        tag={"label": f"sweep-{n}"}, **floor)
    if "jax" not in skip:
        rec.attempt("jax", "stage", stage_rows, rec, "l1-jax-engine", "halfcheetah", "l1-mb-trpo", preset, "jax",
                    tag={"label": "l1-jax-engine"})
    if "stage" not in skip:
        rec.attempt("stage", "stage", stage_rows, rec, "swimmer-default", "swimmer", "l1-mb-trpo", preset, phys,
                    tag={"label": "swimmer-default"})


if __name__ == "__main__":
    main()
