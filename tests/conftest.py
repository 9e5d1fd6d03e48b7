"""Shared fixtures: each env is built and its reset/step compiled once per test session.

Every compiled program also goes to a persistent compilation cache shared with the subprocesses the CLI
tests start, so a stage compiled once (about a minute on a 2-core CPU) is reused by every test of it.
"""

from __future__ import annotations

import os
import tempfile

import jax
import pytest

# one folder for every xdist worker and subprocess (entries are keyed by the program's hash: never stale)
_CACHE_DIR = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "olbo-jax-test-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)

from olbo_jax import envs


class CompiledEnv:
    """An env with jitted single-env ``reset`` and ``step`` (MJX compiles cost ~10 s each on a CPU)."""

    def __init__(self, name: str, **overrides):
        self.name = name
        self.env = envs.make(name, **overrides)
        self.reset = jax.jit(self.env.reset)
        self.step = jax.jit(self.env.step)


_CACHE: dict[str, CompiledEnv] = {}


def compiled_env(name: str) -> CompiledEnv:
    if name not in _CACHE:
        _CACHE[name] = CompiledEnv(name)
    return _CACHE[name]


@pytest.fixture(scope="session", params=["swimmer", "halfcheetah", "noisy-halfcheetah"])
def env_case(request) -> CompiledEnv:
    return compiled_env(request.param)
