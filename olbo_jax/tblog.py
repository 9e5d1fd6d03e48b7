"""Live TensorBoard scalars of a sweep (``olbo train --tensorboard``): one event folder per run.

``DIR/tensorboard/seed=1,model_lr=0.001/`` holds every numeric value of that run's ``metrics.jsonl`` rows
as a scalar, at ``env_steps``, flushed after each stage, so ``tensorboard --logdir DIR/tensorboard`` shows a
sweep while it trains. ``metrics.jsonl`` stays the record; these files only mirror it. Needs the optional
``tensorboardX`` (``pip install "olbo-jax[tensorboard]"``), imported only when the flag is given.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

TENSORBOARD_DIR = "tensorboard"
# keys of a row that are not curves, beside the run's own (seed, hyperparameters): they name its folder
_KEYS = ("run", "seed", "stage", "failed")


class MissingExtra(ImportError):
    """``--tensorboard`` without tensorboardX installed."""


def require() -> None:
    """Raises :class:`MissingExtra` with the install line when tensorboardX cannot be imported."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        raise MissingExtra('--tensorboard needs tensorboardX: pip install "olbo-jax[tensorboard]"') from None


def run_name(run: dict[str, Any], swept: tuple[str, ...]) -> str:
    """The folder of one run of :func:`olbo_jax.config.sweep_runs`: its seed and the values of the
    hyperparameters the sweep varies, ``"seed=1,model_lr=0.001"``."""
    return ",".join(f"{k}={run[k]:g}" if isinstance(run[k], float) else f"{k}={run[k]}" for k in ("seed", *swept))


def swept_keys(runs: list[dict[str, Any]]) -> tuple[str, ...]:
    """The keys other than the run index and seed whose value differs between ``runs``, in their order."""
    keys = [k for k in runs[0] if k not in _KEYS]
    return tuple(k for k in keys if len({r[k] for r in runs}) > 1)


class Writer:
    """One ``tensorboardX.SummaryWriter`` per run under ``out/tensorboard``.

    ``resume_after``: the largest ``env_steps`` already written for the stages a resume keeps; events at
    later steps from the interrupted run are purged (TensorBoard's ``purge_step``), so repeated stages do
    not show twice.
    """

    def __init__(self, out: Path, runs: list[dict[str, Any]], resume_after: int | None = None):
        require()
        from tensorboardX import SummaryWriter

        swept = swept_keys(runs)
        self._skip = {*_KEYS, *runs[0]}
        purge = None if resume_after is None else resume_after + 1
        suffix = f".{time.time_ns()}"  # a resume within the same second must not overwrite the earlier file
        self._writers = {r["run"]: SummaryWriter(str(Path(out) / TENSORBOARD_DIR / run_name(r, swept)),
                                                 purge_step=purge, filename_suffix=suffix) for r in runs}

    def write(self, rows: list[dict[str, Any]]) -> None:
        """Each row's numeric metrics (booleans as 0 / 1) as scalars at its ``env_steps``."""
        for row in rows:
            w = self._writers[row["run"]]
            for k, v in row.items():
                if k not in self._skip and isinstance(v, (int, float)):
                    w.add_scalar(k, float(v), global_step=int(row["env_steps"]))
            w.flush()

    def close(self) -> None:
        for w in self._writers.values():
            w.close()
