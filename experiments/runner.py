"""Trains the experiments' jobs, resumably, within a time budget.

A call works through the jobs in order, resuming each from its checkpoint, and stops at a stage boundary
once its budget has passed, so a figure can be built from calls of bounded length (a GPU machine's).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from experiments.jobs import job_configs


def run(figure: str, root: Path, budget: float, fraction: float = 1.0, jobs: tuple[str, ...] = ()) -> int:
    """Trains ``figure``'s jobs (those named in ``jobs``, or all) in order, each to
    ``ceil(fraction * stages)`` stages, until ``budget`` s.

    A ``fraction`` below 1 takes every job part of the way first (breadth first over calls: 0.25, then
    0.5, ... then 1), so that a figure cut short by the device budget still has every method on it.
    """
    return train_jobs(job_configs(figure, fraction, jobs), root, budget)


def train_jobs(jobs: list[tuple[str, object]], root: Path, budget: float) -> int:
    """Trains each ``(name, config)`` into ``root/name`` in order, resuming a folder's run from its checkpoint
    and skipping one that has all its stages, until ``budget`` seconds have passed (then at a stage boundary:
    exit status 130, as an interrupted ``olbo train``); the first failing job's status otherwise."""
    from olbo_jax import runlog, train

    deadline = time.monotonic() + budget
    for name, config in jobs:
        out = root / name
        done = len(runlog.read_metrics(out / runlog.METRICS_FILE)) // config.sweep_size if out.exists() else 0
        if done >= config.stages:
            continue
        if time.monotonic() > deadline:
            print(f"experiments: budget spent before {name}", file=sys.stderr)
            return 130
        status = train.train(config, out, resume=runlog.holds_run(out), progress=sys.stderr.isatty(), deadline=deadline)
        if status != 0:
            return status
    return 0
