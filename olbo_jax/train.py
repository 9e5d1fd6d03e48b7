"""The host loop: between compiled stages it writes metrics, saves checkpoints and moves a progress bar.

Layout of a run folder ``DIR``::

    DIR/config.json      the resolved config, versions, host CPU, devices (written before anything compiles)
    DIR/metrics.jsonl    one line per run (seed x hyperparameters) per stage
    DIR/final_eval.jsonl eval_with_collect only: one line per run, the final policy's eval_return
    DIR/checkpoints/N/   orbax checkpoints of the whole sweep state after N stages (the last K kept)
    DIR/host_times.jsonl the host's side of each process: start-up, each save's hold on the loop, the end

``train`` validates everything it can before compiling: a folder that already holds a run is refused
without ``resume``; ``resume`` without a run, or with a config that contradicts the saved one, is refused.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform
import signal
import sys
import threading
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


def host() -> dict[str, Any]:
    """The machine a run's process ran on: XLA compiles for the host CPU's instruction set, so a CPU run
    repeats bit for bit only on the same kind of CPU, and a CPU time compares only on the same model."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    # aarch64's /proc/cpuinfo has no model name and platform.processor() is often empty on Linux
    return {"machine": platform.machine(), "cpu": cpu or platform.machine() or "unknown", "cpu_count": os.cpu_count()}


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
            saved = Config.from_json(runlog.read_config(out)["config"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise RunDirError(f"--resume: cannot read {out / runlog.CONFIG_FILE} ({err})") from None
        diffs = _config_mismatch(saved, config)
        if diffs:
            raise RunDirError(f"--resume: the config contradicts the checkpoint's: {'; '.join(diffs)}")
    elif runlog.holds_run(out):
        raise RunDirError(f"--out {out} already holds a run; pass --resume to continue it, or choose another folder")


EXIT_OK, EXIT_USAGE, EXIT_NONFINITE, EXIT_WRITE, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


def _rows(sweep, metrics: dict[str, np.ndarray], times: dict[str, float], stage: int) -> list[dict[str, Any]]:
    rows = []
    for r, run in enumerate(sweep.runs):
        row: dict[str, Any] = {"stage": stage, **run}
        for k, v in metrics.items():
            row[k] = np.asarray(v)[r].item()
        row["env_steps"] = int(row["env_steps"])
        row.update(times)
        rows.append(row)
    return rows


def failures(row: dict[str, Any]) -> list[str]:
    """What failed in one metrics row, each as a phrase: a quantity that is not finite (a ``finite_*`` flag
    that is false names the parameters it covers), and unstable physics (``physics_unstable``, a count of
    real env steps whose physics went NaN or diverged: C MuJoCo resets such a world and its numbers stay
    finite, so the count is what shows it)."""
    bad = []
    for k, v in row.items():
        if k.startswith("finite_"):
            if not v:
                bad.append(f"non-finite {k.removeprefix('finite_')} parameters")
        elif isinstance(v, float) and not np.isfinite(v):
            bad.append(f"non-finite {k}")
    if row.get("physics_unstable", 0) > 0:
        bad.append(f"unstable physics in {row['physics_unstable']:.0f} real env steps")
    return bad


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


@functools.lru_cache(maxsize=8)
def sweep_for(config: Config, process_index: int = 0, process_count: int = 1):
    """The :class:`olbo_jax.sweep.Sweep` of ``config`` for this process, built once per process.

    A Sweep's programs are pure functions of their arguments, so a process that trains an equal config
    again (a notebook's second run, a resume, a test session) reuses its traced and compiled programs
    instead of paying the first stage's tracing again (seconds on a CPU; the persistent compilation cache
    keeps only XLA's part). The last 8 configs are kept.
    """
    from olbo_jax.sweep import Sweep

    return Sweep(config, process_index=process_index, process_count=process_count)


class _StopSignals:
    """SIGINT / SIGTERM: the first asks the loop to stop at the next stage boundary (after saving), the
    second exits at once (status 130). Whole metrics lines and orbax's atomic saves make that safe."""

    def __init__(self):
        self.requested: str | None = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.requested is not None:
            print("olbo: second signal, exiting now", file=sys.stderr, flush=True)
            os._exit(EXIT_INTERRUPTED)
        self.requested = signal.Signals(signum).name
        print(f"olbo: {self.requested}: stopping after this stage (send it again to exit now)", file=sys.stderr, flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _failed_runs(rows: list[dict[str, Any]]) -> set[int]:
    return {r["run"] for r in rows if r.get("failed")}


@dataclasses.dataclass(frozen=True)
class _Options:
    """How :func:`train` runs a sweep (its keyword arguments); none changes what the sweep computes."""

    resume: bool = False
    progress: bool = True
    fused: bool = False
    on_nonfinite: str = "stop"
    deadline: float | None = None
    tensorboard: bool = False

    def __post_init__(self):
        if self.on_nonfinite not in ("stop", "mask"):
            raise ValueError(f"on_nonfinite must be 'stop' or 'mask', got {self.on_nonfinite!r}")


def train(
    config: Config,
    out: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    fused: bool = False,
    on_nonfinite: str = "stop",
    deadline: float | None = None,
    tensorboard: bool = False,
) -> int:
    """Runs (or continues) the sweep of ``config`` in ``out``; returns the exit status.

    0: done. 3: a non-finite loss, metric or parameter, or unstable physics in a real episode
    (:func:`failures`; ``on_nonfinite="stop"``; the message names the
    seed, stage and quantity; the checkpoint of the last good stage is kept and nothing of the bad stage
    is written). With ``on_nonfinite="mask"`` a failed run is marked ``"failed": true`` from that stage
    on and the others carry on. 4: a write error (full disk...), reported in one line; the files keep
    their last whole state. 130: stopped by SIGINT / SIGTERM at a stage boundary, after a checkpoint.
    Raises :class:`RunDirError` before compiling anything when ``out`` cannot hold the run.

    With ``config.eval_with_collect`` a run that reaches its last stage with no stop requested (a signal
    or the ``deadline``) evaluates the final policy and rewrites ``final_eval.jsonl``; a ``resume`` of a
    finished run does only that.

    ``tensorboard``: also write every row as TensorBoard scalars under ``out/tensorboard/`` as it trains
    (:mod:`olbo_jax.tblog`; raises :class:`olbo_jax.tblog.MissingExtra` before anything is written when
    tensorboardX is not installed).
    """
    clock = _HostTimes()
    from olbo_jax.checkpoint import Checkpointer

    clock.mark("imports")
    options = _Options(resume, progress, fused, on_nonfinite, deadline, tensorboard)
    if tensorboard:
        from olbo_jax import tblog

        tblog.require()
    out, sweep = _open_run(config, Path(out), resume, clock)
    print(
        f"olbo: {config.algo} on {config.env}, {sweep.num_runs} run(s) on {len(sweep.devices)} "
        f"{sweep.devices[0].platform} device(s)",
        file=sys.stderr, flush=True,
    )
    with _StopSignals() as stop:
        try:
            ckpt = Checkpointer(out / runlog.CHECKPOINT_DIR, keep=config.keep_checkpoints)
            return _loop(_Run(sweep, out, ckpt, clock, stop, options))
        except OSError as err:
            print(f"olbo: write error in {out}: {err.strerror or err}; the files keep their last whole state",
                  file=sys.stderr)
            return EXIT_WRITE


def _open_run(config: Config, out: Path, resume: bool, clock: _HostTimes):
    """``(this process's run folder, its sweep)``: the folder checked (:func:`prepare_run_dir`) and, for a
    new run, ``config.json`` written; raises :class:`RunDirError` when the folder cannot hold the run."""
    process_index, process_count = jax.process_index(), jax.process_count()
    if process_count > 1:  # jax.distributed: each process trains and writes its own share of the runs
        if config.sweep_size < process_count:
            raise RunDirError(f"{process_count} processes but only {config.sweep_size} run(s) to share")
        out = out / f"process-{process_index}"
    prepare_run_dir(config, out, resume=resume)
    try:
        out.mkdir(parents=True, exist_ok=True)
        sweep = sweep_for(config, process_index, process_count)
        clock.mark("sweep")
        if not resume:
            runlog.write_json_atomic(
                out / runlog.CONFIG_FILE,
                {"config": config.to_json(), "versions": versions(), "host": host(),
                 "devices": [str(d) for d in sweep.devices], "device_kind": sweep.devices[0].device_kind,
                 "runs": sweep.runs, "sweepable": list(SWEEPABLE),
                 "process": {"index": process_index, "count": process_count}},
            )
    except OSError as err:
        raise RunDirError(f"--out {out}: cannot write ({err.strerror or err})") from None
    return out, sweep


class _HostTimes:
    """``host_times.jsonl`` (:mod:`olbo_jax.runlog`): seconds from the process's start to each named mark,
    and the host loop's own costs, so that a run's wall time splits into start-up, stages and saves."""

    def __init__(self):
        self.start = runlog.process_start()
        self.marks: dict[str, float] = {}
        self._writer = None

    def mark(self, name: str) -> None:
        self.marks[name] = round(time.time() - self.start, 4)

    def open(self, out: Path) -> None:
        self._writer = runlog.MetricsWriter(out / runlog.HOST_TIMES_FILE)

    def write(self, event: str, **fields) -> None:
        self._writer.write([{"event": event, **fields}])

    def close(self, **fields) -> None:
        if self._writer is not None:
            self.write("end", age_s=round(time.time() - self.start, 4), **fields)
            self._writer.close()


@dataclasses.dataclass(frozen=True)
class _Run:
    """What the host loop drives: one process's sweep (whose ``config`` is the run's), its run folder,
    checkpointer, clock and stop signals, and :func:`train`'s options."""

    sweep: Any  # olbo_jax.sweep.Sweep
    out: Path
    ckpt: Any  # olbo_jax.checkpoint.Checkpointer
    clock: _HostTimes
    stop: _StopSignals
    options: _Options


def _first_state(run: _Run):
    """``(state, stages done)``: the newest complete checkpoint's with ``resume`` (if any), else a fresh
    one; then ``host_times.jsonl``'s start line, start-up being over."""
    state, done, clock = None, 0, run.clock
    clock.open(run.out)
    if run.options.resume:
        restored = run.ckpt.restore_latest(run.sweep.abstract_state())
        if restored is not None:
            done, state = restored
            print(f"olbo: resuming after stage {done}", file=sys.stderr, flush=True)
    if state is None:
        state = run.sweep.init()
    jax.block_until_ready(state)
    clock.mark("state")
    clock.write("start", process_start=round(clock.start, 3), stages_done=done, **clock.marks)
    return state, done


def _check_rows(run: _Run, rows: list[dict[str, Any]], failed: set[int], stage: int, saved: int) -> bool:
    """Marks the rows of failed runs (:func:`failures`), adding newly failed ones to ``failed``; ``True``
    when one fails and ``on_nonfinite`` is ``"stop"`` (the message says so)."""
    for row in rows:
        bad = failures(row)
        if bad and row["run"] not in failed and run.options.on_nonfinite == "stop":
            print(f"olbo: {', '.join(bad)} in seed {row['seed']} (run {row['run']}) at stage "
                  f"{stage}; stopped, the checkpoint after stage {saved} is kept", file=sys.stderr)
            return True
        if bad and row["run"] not in failed:
            print(f"olbo: {', '.join(bad)} in seed {row['seed']} (run {row['run']}) at stage "
                  f"{stage}; masking that run, the others carry on", file=sys.stderr)
            failed.add(row["run"])
        if row["run"] in failed:
            row["failed"] = True
    return False


def _loop(run: _Run) -> int:
    sweep, options, stop = run.sweep, run.options, run.stop
    config = sweep.config
    state, done = _first_state(run)
    metrics_path = run.out / runlog.METRICS_FILE
    runlog.truncate_metrics(metrics_path, keep_stages_below=done)
    kept = runlog.read_metrics(metrics_path)
    failed = _failed_runs(kept)
    writer = runlog.MetricsWriter(metrics_path)
    live = _live_writer(run.out, sweep, kept) if options.tensorboard else None
    bar = _Progress(config.stages, done, options.progress)
    saved = done
    try:
        for stage in range(done, config.stages):
            state, metrics, times = sweep.run_stage(state, fused=options.fused)
            if options.deadline is not None and time.monotonic() > options.deadline and stop.requested is None:
                stop.requested = "deadline"
            rows = _rows(sweep, metrics, times, stage)
            if _check_rows(run, rows, failed, stage, saved):
                return EXIT_NONFINITE
            writer.write(rows)
            if live is not None:
                live.write(rows)
            last = stage + 1 == config.stages
            if (stage + 1) % config.checkpoint_every == 0 or last or stop.requested:
                # the stage's metrics are on disk before its checkpoint can be: a resume from it never
                # lacks them. The save goes on in the background while the next stage runs.
                blocked = run.ckpt.save(stage + 1, state)
                run.clock.write("save", stage=stage + 1, blocked_s=round(blocked, 4))
                saved = stage + 1
            good = [r["eval_return"] for r in rows if not r.get("failed")]
            bar.update(stage + 1, rows[0]["env_steps"], float(np.mean(good)) if good else float("nan"))
            if stop.requested and not last:
                print(f"olbo: stopped after stage {stage + 1} ({stop.requested}); --resume continues",
                      file=sys.stderr, flush=True)
                return EXIT_INTERRUPTED
        _finish(run, state, failed)
    finally:
        bar.close()
        writer.close()
        if live is not None:
            live.close()
        waited = run.ckpt.close()  # the last save completes before the process exits, whatever ends the loop
        run.clock.close(close_wait_s=round(waited, 4))
    return EXIT_OK


def _finish(run: _Run, state, failed: set[int]) -> None:
    """After the last stage: with ``eval_with_collect`` the final policy's evaluation (unless a stop was
    requested), then the summary line."""
    config, stop = run.sweep.config, run.stop
    if config.eval_with_collect and stop.requested:
        print(f"olbo: {stop.requested}: the final policy is not evaluated; --resume evaluates it",
              file=sys.stderr, flush=True)
    elif config.eval_with_collect:
        _write_final_eval(run.out / runlog.FINAL_EVAL_FILE, run.sweep, state, config.stages, failed,
                          fused=run.options.fused)
    if run.options.progress:
        print(summary(run.out, runlog.read_metrics(run.out / runlog.METRICS_FILE)), file=sys.stderr, flush=True)


def summary(out: Path, rows: list[dict[str, Any]]) -> str:
    """The line a finished run ends with: the eval return of its first and last stage (mean and std over
    the runs that did not fail), the real steps, and the command that plots it."""
    rows = [r for r in rows if not r.get("failed")]
    if not rows:
        return f"olbo: done; every run failed (metrics in {out / runlog.METRICS_FILE})"
    first, last = min(r["stage"] for r in rows), max(r["stage"] for r in rows)

    def at(stage):
        values = np.array([r["eval_return"] for r in rows if r["stage"] == stage])
        return f"{values.mean():.1f} +- {values.std():.1f}", next(r["env_steps"] for r in rows if r["stage"] == stage)

    (start, s0), (end, s1) = at(first), at(last)
    n = len({r["run"] for r in rows})
    return (f"olbo: done: eval return {end} at {s1:,} real env steps, from {start} at {s0:,} ({n} run"
            f"{'s' if n > 1 else ''}); metrics in {out / runlog.METRICS_FILE}; plot: olbo plot {out}")


def _live_writer(out: Path, sweep, kept: list[dict[str, Any]]):
    """The TensorBoard mirror of ``metrics.jsonl``; on a resume it purges events after the ``kept`` rows."""
    from olbo_jax import tblog

    return tblog.Writer(out, sweep.runs, resume_after=max((r["env_steps"] for r in kept), default=None))


def _write_final_eval(path: Path, sweep, state, stages: int, failed: set[int], *, fused: bool) -> None:
    """``final_eval.jsonl``: each run's identifying keys, ``stage``, ``env_steps`` and the final policy's
    ``eval_return`` (:meth:`olbo_jax.sweep.Sweep.final_eval`; ``state`` is consumed, saved already)."""
    m = sweep.final_eval(state, fused=fused)
    rows = _rows(sweep, {"eval_return": m["eval_return"], "env_steps": m["eval_env_steps"]}, {}, stages)
    runlog.write_jsonl_atomic(path, [dict(r, failed=True) if r["run"] in failed else r for r in rows])
