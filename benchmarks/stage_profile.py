"""Where a stage's time goes: a ``jax.profiler`` trace of each phase, summarised from its XSpace.

    python -m benchmarks.stage_profile --env halfcheetah --algo l1-mb-trpo --out DIR     # one GPU
    python -m benchmarks.stage_profile --small --out DIR                                 # a CPU-sized run

The stage compiles and runs once untraced, then each phase runs again under ``jax.profiler.trace``; the
trace (``*.xplane.pb``) is read back with ``jax.profiler.ProfileData`` and reduced, per phase, to the
numbers that tell a latency-bound program from a compute-bound one: the phase's wall time, how many
device ops (kernels) ran and their summed time (``busy``: the rest of the wall time is launch latency and
idle gaps), and the ops that took the most time, by HLO op name. Rows go to ``DIR/profile.jsonl``; the
suite (``benchmarks.throughput --profile``) calls :func:`profile_sweep` on the stages it times.

The stage timings of the suite, ``benchmarks.floor`` and ``benchmarks.physics_engines`` come from
:func:`time_stages`: a fresh sweep's first stage and one steady stage, by phase.
"""

from __future__ import annotations

import argparse
import glob
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from benchmarks.common import Recorder, table as markdown_table, time_calls


_CPU_CONTAINERS = ("while", "call", "conditional")
_DERIVED = ("XLA Modules", "XLA Ops", "Steps", "Framework Ops", "Framework Name Scope", "Source code", "Launch Stats")


def summarize(xspace: str, *, top: int = 8) -> dict:
    """Device ops of one trace: ``{"ops", "busy_s", "top": [{"op", "ms", "count"}]}``.

    On a GPU the ops are the kernels on the ``/device:GPU:*`` planes; on the CPU (no device plane), the
    XLA thunks on the host plane (events that carry an ``hlo_op`` stat), less the loops and calls that
    contain others.
    """
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xspace)
    planes = [p for p in data.planes if p.name.startswith("/device:")]
    on_device = bool(planes)
    planes = planes or [p for p in data.planes if p.name == "/host:CPU"]
    total: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    for plane in planes:
        lines = list(plane.lines)
        if on_device:  # kernels live on the stream lines; derived lines (XLA Ops, XLA Modules) repeat them
            lines = [ln for ln in lines if ln.name.startswith("Stream")] or [ln for ln in lines if ln.name not in _DERIVED]
        for line in lines:
            for event in line.events:
                stats = dict(event.stats)
                # the CPU's control-flow thunks contain the ops they run: count only the leaves
                if not on_device and ("hlo_op" not in stats or str(stats["hlo_op"]).startswith(_CPU_CONTAINERS)):
                    continue
                if on_device and event.duration_ns <= 0:
                    continue
                name = str(stats.get("hlo_op", event.name))
                total[name] += event.duration_ns * 1e-9
                count[name] += 1
    ranked = sorted(total, key=total.get, reverse=True)[:top]
    return {
        "ops": int(sum(count.values())), "busy_s": float(sum(total.values())),
        "top": [{"op": n, "ms": round(total[n] * 1e3, 3), "count": count[n]} for n in ranked],
    }


def profile_sweep(sweep, state, *, phases: tuple[str, ...] | None = None, top: int = 8) -> tuple[object, list[dict]]:
    """Runs each phase of one stage of ``sweep`` (or only ``phases``, in stage order) under the profiler;
    ``(state, one row per phase)``.

    The phases must be compiled already (run a stage first), or the trace times the compiler.
    """
    rows = []
    stage = jax.device_get(state.stage[0])
    for name in sweep.stage.phase_names:
        if phases is not None and name not in phases:
            continue
        with tempfile.TemporaryDirectory() as trace_dir:
            with jax.profiler.trace(trace_dir):
                timing = time_calls(sweep.run_phase, name, state, stage, repeats=0)
            (state, _), wall = timing.out, timing.first_s
            (path,) = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
            summary = summarize(path, top=top)
        rows.append({"phase": name, "wall_s": wall, **summary,
                     "busy_fraction": summary["busy_s"] / wall if wall > 0 else float("nan")})
    return state, rows


def timing_overrides(algo: str) -> dict:
    """Config overrides of a timed stage: OLBO joint from the start (``warmup_stages`` 0), so a steady
    stage is a joint one."""
    return {"warmup_stages": 0} if algo == "olbo" else {}


def timing_sweep(env: str, algo: str, preset: str, seeds: int = 1, **overrides):
    """A fresh ``Sweep`` of seeds ``0 .. seeds - 1`` for two stages, with :func:`timing_overrides` under ``overrides``."""
    from olbo_jax import config as cfg
    from olbo_jax.sweep import Sweep

    return Sweep(cfg.make_config(env, algo, preset, seeds=tuple(range(seeds)), stages=2,
                                 **{**timing_overrides(algo), **overrides}))


class StageTimes(NamedTuple):
    """Two stages of a fresh sweep: ``first`` (compile + run) and ``steady``, each phase's wall seconds (``time_*``)."""

    sweep: Any
    state: Any  # after the steady stage
    first: dict[str, float]
    steady: dict[str, float]
    metrics: dict  # the steady stage's, one value per run

    @property
    def compile_s(self) -> float:
        """The first stage's excess over the steady one: every stage does the same work (fixed fit and TRPO
        step counts), so this is the compile time."""
        return self.first["time_stage"] - self.steady["time_stage"]

    def eval_returns(self) -> list[float]:
        """The steady stage's evaluation return of each run, to 2 decimals."""
        return [round(float(x), 2) for x in np.atleast_1d(self.metrics["eval_return"])]


def time_stages(env: str, algo: str, preset: str, seeds: int = 1, **overrides) -> StageTimes:
    """The first and one steady stage of :func:`timing_sweep`, by phase."""
    sweep = timing_sweep(env, algo, preset, seeds, **overrides)
    state = sweep.init()
    jax.block_until_ready(state)
    state, _, first = sweep.run_stage(state)
    state, metrics, steady = sweep.run_stage(state)
    return StageTimes(sweep, state, first, steady, metrics)


def profile_overrides(algo: str) -> dict:
    """Config overrides of a profiled stage, on top of :func:`timing_overrides`: OLBO's joint phase with 4
    of its 80 rounds (40 of its 800 TRPO steps). A whole joint phase is some tens of millions of kernels,
    more than CUPTI's activity buffers hold (it drops events) and more than a time-limited run can trace and
    read back; its rounds are all alike, so 4 of them show where a round's time goes."""
    return {"olbo_trpo_iters_per_stage": 40} if algo == "olbo" else {}


def profile_phases(algo: str) -> tuple[str, ...] | None:
    """The phases of a profiled stage, or ``None``: all. OLBO's collection and evaluation are L1-MB-TRPO's
    programs (the same MJX rollout of the same sizes) and its row profiles them already; their trace is
    four million kernels that take minutes to read back, so OLBO profiles only its own two phases."""
    return ("model", "policy") if algo == "olbo" else None


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--algo", default="l1-mb-trpo")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--small", action="store_true", help="the smoke preset (CPU sizes)")
    args = p.parse_args(argv)
    overrides = {} if args.small else profile_overrides(args.algo)
    sweep = timing_sweep(args.env, args.algo, "smoke" if args.small else "paper", args.seeds, **overrides)
    state, _, _ = sweep.run_stage(sweep.init())  # compiles every phase
    _, rows = profile_sweep(sweep, state, phases=None if args.small else profile_phases(args.algo))
    rec = Recorder(args.out / "profile.jsonl", echo=None,
                   head={"env": args.env, "algo": args.algo, "seeds": args.seeds, "device": jax.devices()[0].device_kind})
    for r in rows:
        rec.write(r)
    print(table(rows))
    return rows


def table(rows: list[dict]) -> str:
    """:func:`profile_sweep`'s rows as markdown."""
    return markdown_table(rows, (
        ("phase", "{phase}"), ("wall s", "{wall_s:.3f}"), ("device ops", "{ops:,}"), ("busy s", "{busy_s:.3f}"),
        ("busy / wall", "{busy_fraction:.2f}"),
        ("top ops (ms)", lambda r: ", ".join(f"{t['op']} {t['ms']:.1f}" for t in r["top"][:4]))))


if __name__ == "__main__":
    main()
