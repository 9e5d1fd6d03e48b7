"""Task registry: ``make(name, physics="auto", **overrides)`` returns a brax ``Env`` of a MuJoCo task.

``physics`` picks the engine, one of :data:`ENGINES` (the registry :mod:`olbo_jax.engines`; the engines
themselves are :mod:`olbo_jax.envs.physics`): ``jax`` (MJX's JAX implementation), ``warp`` (MJX's Warp
implementation, CUDA GPUs), ``mujoco`` (C MuJoCo on host threads) or ``auto`` (Warp on a CUDA GPU with
warp-lang, else C MuJoCo).

Every env also has ``reward(obs, action, next_obs)``, ``dt``, ``episode_length`` and ``mj_model``.
Research code adds tasks with :func:`register`; a constructor takes keyword overrides and returns an env
with those attributes (a closed-form reward is what model-based training needs).
"""

from __future__ import annotations

from olbo_jax.envs.base import EnvConstructor, MjxEnv, State
from olbo_jax.envs.physics import ENGINES, Kinematics, PhysicsUnavailable, com_velocities
from olbo_jax.envs.locomotion import HalfCheetah, NoisyHalfCheetah, Swimmer, load_brax_model

_REGISTRY: dict[str, EnvConstructor] = {
    "swimmer": Swimmer,
    "halfcheetah": HalfCheetah,
    "noisy-halfcheetah": NoisyHalfCheetah,
}


def register(name: str, constructor: EnvConstructor, *, overwrite: bool = False) -> None:
    """Adds ``name`` to the registry; ``constructor(**overrides)`` must return an env with ``reward``."""
    if not isinstance(name, str) or not name:
        raise ValueError("an env name must be a non-empty string")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"env {name!r} is already registered (pass overwrite=True to replace it)")
    _REGISTRY[name] = constructor


def names() -> list[str]:
    """The registered env names, sorted."""
    return sorted(_REGISTRY)


def make(name: str, **overrides):
    """Builds the env ``name`` (``episode_length=1000`` gives the gym-style horizon, ``physics="jax"`` MJX's
    JAX engine, for example); raises :class:`PhysicsUnavailable` for an engine that cannot run here."""
    try:
        constructor = _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(names())}") from None
    return constructor(**overrides)


__all__ = [
    "ENGINES",
    "HalfCheetah",
    "Kinematics",
    "MjxEnv",
    "NoisyHalfCheetah",
    "PhysicsUnavailable",
    "State",
    "Swimmer",
    "com_velocities",
    "load_brax_model",
    "make",
    "names",
    "register",
]
