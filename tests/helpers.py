"""Helpers for the tests that drive the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SMOKE = ("--env", "swimmer", "--preset", "smoke", "--no-progress")


def smoke_args(algo: str) -> tuple[str, ...]:
    """The options of conftest's shared ``smoke_run(algo)``: SMOKE, ``algo``, seed 0 alone."""
    return (*SMOKE, "--algo", algo, "--seeds", "0")


def olbo(*args: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m olbo_jax ARGS`` in a subprocess (sharing the test session's compilation cache)."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "olbo_jax", *args], capture_output=True, text=True, env=full_env, timeout=timeout
    )


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines() if line.strip()]


def without_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]


_SWEEPS: dict = {}


def shared_sweep(config):
    """The :class:`olbo_jax.sweep.Sweep` of ``config``, built once per test process.

    A Sweep's programs are pure functions of their arguments, so tests of one config can share them and
    pay its tracing (most of a smoke stage's first call on a CPU) once. Only equal configs share.
    """
    from olbo_jax.sweep import Sweep

    if config not in _SWEEPS:
        _SWEEPS[config] = Sweep(config)
    return _SWEEPS[config]
