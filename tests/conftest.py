"""Shared fixtures: each env is built and its reset/step compiled once per test session."""

from __future__ import annotations

import jax
import pytest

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
