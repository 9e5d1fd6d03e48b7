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


def olbo(*args: str, env: dict | None = None, timeout: float = 600, process: bool = False) -> subprocess.CompletedProcess:
    """``olbo ARGS``: its exit status, stdout and stderr.

    In this process (:func:`olbo_jax.cli.main`, which reuses the compiled programs of an equal config,
    ``olbo_jax.train.sweep_for``) unless ``env`` is given or ``process`` asks for a real process: what a
    user's shell sees (signals, environment variables such as ``XLA_FLAGS``, exit status from the shell).
    An exception that escapes ``main`` is status 1 with its traceback on stderr, as in a process.
    ``XLA_FLAGS`` in ``env`` are added to this process's (the tests' compile settings, conftest), not put
    in their place.
    """
    if env is None and not process:
        return _in_process(args)
    full_env = {**os.environ, **(env or {})}
    if env and "XLA_FLAGS" in env:
        full_env["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {env['XLA_FLAGS']}".strip()
    return subprocess.run(
        [sys.executable, "-m", "olbo_jax", *args], capture_output=True, text=True, env=full_env, timeout=timeout
    )


def _in_process(args) -> subprocess.CompletedProcess:
    import contextlib
    import io
    import traceback

    from olbo_jax import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = cli.main(list(args))
        except SystemExit as exc:  # argparse: --help, usage errors
            status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except Exception:
            traceback.print_exc()
            status = 1
    return subprocess.CompletedProcess(["olbo", *args], status, out.getvalue(), err.getvalue())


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


# --- metrics pinned to the bit where the machine matches, checked by what must hold everywhere -----------------
PINNED = Path(__file__).parent / "data" / "pinned"

# What a stage-0 row computes before training amplifies rounding: the data of the initial policy
# (``train_return``) and the model fitted on it (its losses). Across CPUs and compile settings they agree to
# a relative PRE_TRAINING_RTOL. Measured on the seven pinned runs, pins written at the tests' XLA settings
# (conftest's TEST_XLA_FLAGS) on an AVX-512 CPU (x86-64, jax 0.10.2): against XLA's defaults on an AVX2 CPU
# at most 2.6e-4 (noisy-halfcheetah's train_return: its contacts amplify the first actions' last bits over
# an episode), against XLA's defaults on the same CPU 5.9e-5, with XLA limited to AVX
# (``--xla_cpu_max_isa=AVX``) 0; between XLA's defaults on the AVX2 and the AVX-512 CPU 2.0e-4, with XLA
# limited to AVX 1.0e-4. 2e-3 leaves a margin of 7 over the largest.
PRE_TRAINING = ("train_return", "model_holdout_loss_before", "model_train_loss", "model_holdout_loss")
PRE_TRAINING_RTOL = 2e-3


def xla_max_isa() -> str | None:
    """The instruction set XLA's CPU backend is limited to in this process (``--xla_cpu_max_isa``), if any."""
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_cpu_max_isa="):
            return flag.split("=", 1)[1].upper()
    return None


def xla_compile_flags() -> list[str]:
    """The ``XLA_FLAGS`` that change how XLA's CPU backend compiles (optimisation level, fusion, passes; the
    tests' own are conftest's ``TEST_XLA_FLAGS``), sorted; the instruction-set limit and the host device
    count, which change no single device's program, are left to :func:`xla_max_isa` and out."""
    return sorted(flag for flag in os.environ.get("XLA_FLAGS", "").split()
                  if flag.startswith(("--xla_backend", "--xla_llvm", "--xla_cpu"))
                  and not flag.startswith("--xla_cpu_max_isa="))


def cpu_fingerprint() -> dict:
    """What decides XLA's CPU arithmetic to the bit: jax and jaxlib versions, the machine, its vector units
    (and the instruction set XLA is limited to, where ``XLA_FLAGS`` limits it, and the compile flags of
    :func:`xla_compile_flags`)."""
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
    fingerprint = {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "machine": platform.machine(),
                   "vector": sorted(flags & {"avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_bf16", "amx_bf16"})}
    if xla_max_isa():
        fingerprint["xla_cpu_max_isa"] = xla_max_isa()
    if xla_compile_flags():
        fingerprint["xla_flags"] = xla_compile_flags()
    return fingerprint


def _must_hold(name: str, got: dict, want: dict) -> None:
    """What a row satisfies on any machine: the same keys; integers, flags, names and hyperparameters
    exact; every float finite where the pin's is (NaN where it is NaN); stage 0's pre-training quantities
    within PRE_TRAINING_RTOL; TRPO's KL within its trust region, its acceptance a fraction, losses and
    standard deviations positive, no unstable physics."""
    from olbo_jax.config import SWEEPABLE

    where = (name, got.get("stage"), got.get("run"))
    assert set(got) == set(want), (*where, sorted(set(got) ^ set(want)))
    for key, value in want.items():
        g = got[key]
        if not isinstance(value, float) or key in SWEEPABLE:
            assert g == value, (*where, key, g, value)
        elif math.isnan(value):
            assert isinstance(g, float) and math.isnan(g), (*where, key, g)
        else:
            assert isinstance(g, float) and math.isfinite(g), (*where, key, g)
            if key in PRE_TRAINING and want["stage"] == 0:
                assert math.isclose(g, value, rel_tol=PRE_TRAINING_RTOL, abs_tol=1e-6), (*where, key, g, value)
    if "trpo_kl" in got:
        assert 0 <= got["trpo_kl"] <= got["max_kl"] * (1 + 1e-4), (*where, got["trpo_kl"])
        assert 0 <= got["trpo_accepted"] <= 1, where
    for key, g in got.items():
        if isinstance(g, float) and (key.endswith(("_loss", "_std")) or key.startswith("model_holdout_loss")):
            assert g >= 0, (*where, key, g)
    assert got.get("physics_unstable", 0.0) == 0.0, where


def assert_pinned(name: str, rows: list[dict]) -> None:
    """``rows`` (time fields dropped) against ``tests/data/pinned/<name>.json``.

    The file was written by this code's predecessor, at the tests' XLA settings (``OLBO_PIN=write``
    rewrites it). Where the CPU
    fingerprint (:func:`cpu_fingerprint`) is the file's, every metric must equal it to the bit: a
    refactoring that keeps behaviour keeps every number. Elsewhere XLA vectorises and fuses differently, and
    training amplifies the rounding (an AVX2 pin against AVX arithmetic: stage 1's eval_return moves by up to
    4x on noisy-halfcheetah, its trpo_kl by 60 %), so each row is checked by :func:`_must_hold`: what a
    correct run satisfies everywhere, stage 0's pre-training quantities to a measured tolerance.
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
        _must_hold(name, got, want)
        if exact:
            for key, value in want.items():
                if not (isinstance(value, float) and math.isnan(value)):
                    assert got[key] == value, (name, got.get("stage"), key, got[key], value)
