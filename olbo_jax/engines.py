"""The physics engines' registry: each engine declared once, as an :class:`EngineSpec`.

An engine steps the MuJoCo model of a task (:mod:`olbo_jax.envs.physics` holds the three built in). What
one declares:

* ``name``: what ``--physics`` and ``envs.make(physics=...)`` call it;
* ``summary``: what it is, for ``--help``;
* ``unavailable()``: why it cannot run in this process, or ``None`` where it can;
* ``implementation``: ``"module:Class"``, its :class:`Engine` (``reset`` and ``step``), imported only when
  an env is built on it;
* ``compiler_options``: the XLA options of every program that steps it (``None``: XLA's defaults).

The registry's order is ``auto``'s: ``auto`` is the first engine that can run here (Warp on a CUDA GPU with
warp-lang, else C MuJoCo, which outruns MJX's JAX implementation on every machine measured:
benchmarks/RESULTS.md). :data:`ENGINES`, :func:`resolve` and the config's help (:func:`describe`) are read
off the registry, so a new engine is one entry here and its class. This module imports nothing of the
package and no JAX until an availability check runs, so the config reads it without loading MJX.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from typing import TYPE_CHECKING, Any, Callable, Mapping, Protocol, Sequence

if TYPE_CHECKING:
    import mujoco

    from olbo_jax.envs.physics import Kinematics


class PhysicsUnavailable(ValueError):
    """The engine asked for cannot run here (no warp-lang, no CUDA device); the message says why."""


class Engine(Protocol):
    """One task's physics on one engine, built as ``Class(mj_model, n_frames=..., bodies=...)``.

    ``reset(qpos [nq], qvel [nv]) -> (state, kin)`` and ``step(state, ctrl [nu]) -> (state, kin)``: one
    world's state (a pytree, the env's ``pipeline_state``) and what the task observes of it
    (:class:`~olbo_jax.envs.physics.Kinematics`); ``step`` is ``n_frames`` physics steps. Both run under
    ``jit`` and ``vmap``.
    """

    def reset(self, qpos: Any, qvel: Any) -> tuple[Any, "Kinematics"]: ...

    def step(self, state: Any, ctrl: Any) -> tuple[Any, "Kinematics"]: ...


def _runs_everywhere() -> str | None:
    return None


def warp_unavailable() -> str | None:
    """Why MJX's Warp implementation cannot run in this process, or ``None`` if it can."""
    if importlib.util.find_spec("warp") is None:
        return 'warp-lang is not installed (pip install "olbo_jax[gpu]")'
    import jax

    try:
        cuda = jax.devices("cuda")
    except RuntimeError:
        cuda = []
    if not cuda:
        return "no CUDA device (MJX's Warp implementation runs on NVIDIA GPUs)"
    return None


@dataclasses.dataclass(frozen=True)
class EngineSpec:
    """One physics engine (the module docstring says what each field declares)."""

    name: str
    summary: str
    implementation: str
    unavailable: Callable[[], str | None] = _runs_everywhere
    compiler_options: Mapping[str, Any] | None = None

    def build(self, mj_model: "mujoco.MjModel", *, n_frames: int, bodies: Sequence[int]) -> Engine:
        """This engine for ``mj_model``, ``n_frames`` physics steps per env step, tracking ``bodies``' COM
        velocities."""
        module, cls = self.implementation.split(":")
        return getattr(importlib.import_module(module), cls)(mj_model, n_frames=n_frames, bodies=bodies)


_REGISTRY: dict[str, EngineSpec] = {
    spec.name: spec
    for spec in (
        EngineSpec(
            "warp",
            "MJX's Warp implementation: CUDA GPUs, needs warp-lang, pip install \".[gpu]\"",
            "olbo_jax.envs.physics:WarpEngine",
            warp_unavailable,
            # Warp's kernels run as CUDA graphs of any size, as MJX's own Warp benchmark compiles them
            {"xla_gpu_graph_min_graph_size": 1},
        ),
        EngineSpec("mujoco", "C MuJoCo on host threads: the fast one on a CPU", "olbo_jax.envs.physics:MujocoEngine"),
        EngineSpec("jax", "MJX's JAX implementation", "olbo_jax.envs.physics:JaxEngine"),
    )
}

AUTO = "auto"
ENGINES = (AUTO, *_REGISTRY)  # what ``--physics`` accepts


def names() -> tuple[str, ...]:
    """The engines, in ``auto``'s order of preference."""
    return tuple(_REGISTRY)


def get(name: str) -> EngineSpec:
    """The spec of the engine ``name`` (not ``auto``: :func:`resolve` it first)."""
    if name == AUTO:
        raise PhysicsUnavailable("physics: auto is a choice of engine, not one: resolve it first")
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise PhysicsUnavailable(f"physics: unknown engine {name!r}; known engines: {', '.join(ENGINES)}") from None


def resolve(name: str) -> str:
    """The engine that ``name`` runs on here (``auto``: the first of :func:`names` that can run).

    Raises :class:`PhysicsUnavailable` (one line) for an unknown name or an engine that cannot run here.
    """
    if name == AUTO:
        runs = next((n for n, spec in _REGISTRY.items() if spec.unavailable() is None), None)
        if runs is None:
            raise PhysicsUnavailable(f"physics: no engine can run here; known engines: {', '.join(ENGINES)}")
        return runs
    spec = get(name)
    if why := spec.unavailable():
        raise PhysicsUnavailable(f"physics: {name} cannot run here: {why}")
    return name


def compiler_options(name: str | None) -> dict[str, Any] | None:
    """The XLA options of programs that step the engine ``name``; ``None`` for XLA's defaults or a name
    that is no engine (an env without one)."""
    spec = _REGISTRY.get(name) if isinstance(name, str) else None
    return dict(spec.compiler_options) if spec is not None and spec.compiler_options is not None else None


def describe() -> str:
    """Every engine and what it is, then ``auto``: the physics option's ``--help``."""
    listed = ", ".join(f"{spec.name} ({spec.summary})" for spec in _REGISTRY.values())
    return f"{listed}, {AUTO} (the first of them that runs here)"
