"""Shared fixtures: each env is built and its reset/step compiled once per test session.

Every compiled program also goes to a persistent compilation cache shared with the subprocesses the CLI
tests start, so a stage compiled once is reused by every test of it.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile

# XLA's CPU compiler at its cheapest settings for the tests' programs, which are small and run briefly:
# compiling, not running, is most of the suite's time (on a 2-core CPU, 1,340 of 1,890 worker-seconds were
# XLA's backend compile at its defaults; these settings cut the suite from 994 s to 412 s). The arithmetic
# stays IEEE float32 (no fast math); only the instruction selection and fusion change, which move results by
# rounding, as another CPU does. They are set before JAX starts its backend, so subprocesses the tests start
# inherit them; helpers.cpu_fingerprint names them, so bits pinned under them are compared only under them.
# OLBO_TEST_XLA_DEFAULTS=1 runs the tests at XLA's own defaults (what `olbo` itself runs with).
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                  "--xla_cpu_use_fusion_emitters=false")
if os.environ.get("OLBO_TEST_XLA_DEFAULTS") != "1":
    _given = os.environ.get("XLA_FLAGS", "").split()
    _names = {flag.split("=", 1)[0] for flag in _given}
    os.environ["XLA_FLAGS"] = " ".join([*_given, *(f for f in TEST_XLA_FLAGS if f.split("=", 1)[0] not in _names)])

import jax
import pytest

# one folder for every xdist worker and subprocess (entries are keyed by the program's hash: never stale)
_CACHE_DIR = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "olbo-jax-test-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
# every program, not only those that took over a second to compile (JAX's default): the smoke phases
# compile in well under a second each, and the other worker and the subprocesses need them too
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

from olbo_jax import envs

# The files that take longest go first. With --no-loadscope-reorder (pyproject) xdist's
# --dist loadfile hands whole files to the workers in this order, so the small files fill in at the end and
# the two workers finish together (longest first). Its default order, most tests first, put the
# one-test files test_distributed and test_brax_sac last, and one worker ran them while the other idled.
_LONGEST_FIRST = ("test_train_cli.py", "test_physics.py", "test_olbo.py", "test_reliability.py", "test_sweep.py",
                  "test_distributed.py", "test_brax_sac.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept


class CompiledEnv:
    """An env with jitted single-env ``reset`` and ``step``, compiled once per process (tests/test_envs.py
    checks the tasks on MJX's JAX engine; tests/test_physics.py every engine).

    Off the CPU the JAX engine is traced at float32 matmul precision: at a GPU's default (TF32 on an H100)
    it misses ``mj_step`` by more than 1e-4 (benchmarks/RESULTS.md).
    """

    def __init__(self, name: str, physics: str = "jax"):
        self.name = name
        self.env = envs.make(name, physics=physics)
        exact = physics == "jax" and jax.default_backend() != "cpu"

        def compiled(fn):
            if not exact:
                return jax.jit(fn)

            def run(*args):
                with jax.default_matmul_precision("float32"):
                    return fn(*args)

            return jax.jit(run)

        self.reset = compiled(self.env.reset)
        self.step = compiled(self.env.step)


_CACHE: dict[tuple[str, str], CompiledEnv] = {}


def compiled_env(name: str, physics: str = "jax") -> CompiledEnv:
    if (name, physics) not in _CACHE:
        _CACHE[name, physics] = CompiledEnv(name, physics)
    return _CACHE[name, physics]


@pytest.fixture(scope="session", params=envs.names())
def env_case(request) -> CompiledEnv:
    return compiled_env(request.param)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """``algo -> run folder`` of a 2-stage smoke run of seed 0 on swimmer, through the command line.

    Each is trained once per test session, not once per xdist worker: the first worker to ask trains it
    under a file lock in the session's shared temporary folder (the parent of the workers' own), and
    the others wait for it and read it. Tests only read these folders.
    """
    from helpers import olbo, smoke_args

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    root = root / "smoke-runs"
    root.mkdir(exist_ok=True)

    def get(algo: str):
        folder = root / algo
        with open(root / f"{algo}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (folder / "done").exists():
                shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way
                folder.mkdir()
                proc = olbo("train", *smoke_args(algo), "--out", str(folder / "run"))
                assert proc.returncode == 0, proc.stderr
                (folder / "done").touch()
        return folder / "run"

    return get
