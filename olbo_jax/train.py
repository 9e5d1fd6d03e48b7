"""The host loop: between compiled stages it writes metrics, saves checkpoints and moves a progress bar.

Layout of a run folder ``DIR``::

    DIR/config.json      the resolved config, versions, devices (written before anything compiles)
    DIR/metrics.jsonl    one line per run (seed x hyperparameters) per stage
    DIR/checkpoints/N/   orbax checkpoints of the whole sweep state after N stages (the last K kept)

``train`` validates everything it can before compiling: a folder that already holds a run is refused
without ``resume``; ``resume`` without a run, or with a config that contradicts the saved one, is refused.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from olbo_jax import runlog
from olbo_jax.config import SWEEPABLE, Config
from olbo_jax.runlog import RunDirError

# fields a resume may change: the stage count (to extend a run) and the host loop's bookkeeping
_RESUMABLE_CHANGES = ("stages", "checkpoint_every", "keep_checkpoints")


def versions() -> dict[str, str]:
    import mujoco

    import olbo_jax

    return {
        "olbo_jax": olbo_jax.__version__,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }


def _config_mismatch(saved: Config, wanted: Config) -> list[str]:
    diffs = []
    for f in dataclasses.fields(Config):
        a, b = getattr(saved, f.name), getattr(wanted, f.name)
        if f.name not in _RESUMABLE_CHANGES and a != b:
            diffs.append(f"{f.name.replace('_', '-')} is {a!r} in the checkpoint, {b!r} now")
    return diffs


def prepare_run_dir(config: Config, out: Path, *, resume: bool) -> None:
    """Checks ``out`` for this run; raises :class:`RunDirError` and writes nothing when it cannot hold it."""
    runlog.check_writable(out)
    if resume:
        if not runlog.holds_run(out) or not (out / runlog.CONFIG_FILE).exists():
            raise RunDirError(f"--resume: {out} holds no run to resume")
        try:
            saved = Config.from_json(json.loads((out / runlog.CONFIG_FILE).read_text())["config"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise RunDirError(f"--resume: cannot read {out / runlog.CONFIG_FILE} ({err})") from None
        diffs = _config_mismatch(saved, config)
        if diffs:
            raise RunDirError(f"--resume: the config contradicts the checkpoint's: {'; '.join(diffs)}")
    elif runlog.holds_run(out):
        raise RunDirError(f"--out {out} already holds a run; pass --resume to continue it, or choose another folder")


def _rows(sweep, metrics: dict[str, np.ndarray], times: dict[str, float], stage: int) -> list[dict[str, Any]]:
    rows = []
    for r, run in enumerate(sweep.runs):
        row: dict[str, Any] = {"stage": stage, **run}
        for k, v in metrics.items():
            value = np.asarray(v)[r]
            row[k] = value.item()
        row["env_steps"] = int(row["env_steps"])
        row.update(times)
        rows.append(row)
    return rows


def _non_finite(sweep, metrics: dict[str, np.ndarray]) -> list[str]:
    problems = []
    for r, run in enumerate(sweep.runs):
        for k, v in metrics.items():
            x = np.asarray(v)[r]
            bad = (not bool(x)) if k.startswith("finite_") else (np.issubdtype(x.dtype, np.floating) and not np.isfinite(x))
            if bad:
                problems.append(f"seed {run['seed']} (run {run['run']}): {k.removeprefix('finite_')}")
    return problems


class _Progress:
    """A rich progress bar on stderr when it is a terminal; plain lines otherwise."""

    def __init__(self, total: int, done: int, enabled: bool):
        self._bar = None
        self._total, self._done = total, done
        self._t0 = time.perf_counter()
        self._enabled = enabled
        if enabled and sys.stderr.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(
                TextColumn("stage {task.completed}/{task.total}"), BarColumn(), TextColumn("{task.fields[info]}"),
                TimeRemainingColumn(), transient=False,
            )
            self._task = self._bar.add_task("train", total=total, completed=done, info="compiling")
            self._bar.start()

    def update(self, stage: int, env_steps: int, eval_return: float) -> None:
        info = f"env steps {env_steps:,}  eval return {eval_return:.2f}"
        if self._bar is not None:
            self._bar.update(self._task, completed=stage, info=info)
        elif self._enabled:
            elapsed = time.perf_counter() - self._t0
            rate = elapsed / max(stage - self._done, 1)
            eta = rate * (self._total - stage)
            print(f"olbo: stage {stage}/{self._total}  {info}  eta {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def train(config: Config, out: Path, *, resume: bool = False, progress: bool = True, fused: bool = False) -> int:
    """Runs (or continues) the sweep of ``config`` in ``out``; returns the exit status (0 when done).

    Raises :class:`RunDirError` before compiling anything when ``out`` cannot hold the run.
    """
    from olbo_jax.checkpoint import Checkpointer
    from olbo_jax.sweep import Sweep

    out = Path(out)
    prepare_run_dir(config, out, resume=resume)
    out.mkdir(parents=True, exist_ok=True)
    sweep = Sweep(config)
    print(
        f"olbo: {config.algo} on {config.env}, {sweep.num_runs} run(s) on {len(sweep.devices)} "
        f"{sweep.devices[0].platform} device(s)",
        file=sys.stderr, flush=True,
    )
    if not resume:
        runlog.write_json_atomic(
            out / runlog.CONFIG_FILE,
            {"config": config.to_json(), "versions": versions(), "devices": [str(d) for d in sweep.devices],
             "runs": sweep.runs, "sweepable": list(SWEEPABLE)},
        )
    ckpt = Checkpointer(out / runlog.CHECKPOINT_DIR, keep=config.keep_checkpoints)
    state, done = None, 0
    if resume:
        restored = ckpt.restore_latest(sweep.abstract_state())
        if restored is not None:
            done, state = restored
            print(f"olbo: resuming after stage {done}", file=sys.stderr, flush=True)
    if state is None:
        state = sweep.init()
    runlog.truncate_metrics(out / runlog.METRICS_FILE, keep_stages_below=done)
    writer = runlog.MetricsWriter(out / runlog.METRICS_FILE)
    bar = _Progress(config.stages, done, progress)
    try:
        for stage in range(done, config.stages):
            state, metrics, times = sweep.run_stage(state, fused=fused)
            rows = _rows(sweep, metrics, times, stage)
            bad = _non_finite(sweep, metrics)
            if bad:
                print(f"olbo: non-finite values at stage {stage}: {', '.join(bad[:5])}; "
                      f"the last good checkpoint is kept", file=sys.stderr)
                return 3
            writer.write(rows)
            if (stage + 1) % config.checkpoint_every == 0 or stage + 1 == config.stages:
                ckpt.save(stage + 1, state)
            bar.update(stage + 1, rows[0]["env_steps"], float(np.mean([r["eval_return"] for r in rows])))
    finally:
        bar.close()
        writer.close()
        ckpt.close()
    return 0
