"""Helpers for the tests that drive the command line."""

from __future__ import annotations

import json
import math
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


# --- metrics pinned to the bit ---------------------------------------------------------------------------------------
PINNED = Path(__file__).parent / "data" / "pinned"


def cpu_fingerprint() -> dict:
    """What decides XLA's CPU arithmetic to the bit: jax and jaxlib versions, the machine, its vector units."""
    import platform

    import jax
    import jaxlib

    flags = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "machine": platform.machine(),
            "vector": sorted(flags & {"avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_bf16", "amx_bf16"})}


def assert_pinned(name: str, rows: list[dict]) -> None:
    """``rows`` (time fields dropped) equal ``tests/data/pinned/<name>.json`` to the bit.

    The file was written by this code's predecessor on the CPU (``OLBO_PIN=write`` rewrites it): a refactoring
    that keeps behaviour keeps every metric's bits. On a CPU whose fingerprint (:func:`cpu_fingerprint`)
    differs from the file's, XLA may fuse and vectorise differently, so the values are compared at a relative
    1e-5 there instead of exactly.
    """
    path = PINNED / f"{name}.json"
    rows = without_times(rows)
    if os.environ.get("OLBO_PIN") == "write":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"fingerprint": cpu_fingerprint(), "rows": rows}, indent=1) + "\n")
    pinned = json.loads(path.read_text())
    assert len(rows) == len(pinned["rows"]), name
    exact = pinned["fingerprint"] == cpu_fingerprint()
    for got, want in zip(rows, pinned["rows"]):
        assert set(got) == set(want), (name, sorted(set(got) ^ set(want)))
        for key, value in want.items():
            if isinstance(value, float) and math.isnan(value):
                assert isinstance(got[key], float) and math.isnan(got[key]), (name, got.get("stage"), key, got[key])
            elif exact or not isinstance(value, float):
                assert got[key] == value, (name, got.get("stage"), key, got[key], value)
            else:
                assert math.isclose(got[key], value, rel_tol=1e-5, abs_tol=1e-7), (name, got.get("stage"), key, got[key], value)
