"""olbo_jax: Optimistic Lower Bound Optimization (OLBO) and its baselines in JAX, on MuJoCo physics.

Modules (one per concept of the paper): ``envs`` (the tasks), ``engines`` (the registry of their physics
engines: MJX's Warp or JAX implementation, or C MuJoCo), ``rollout`` (real episodes, on any engine, with
OU noise), ``buffer`` (FIFO replay), ``dynamics`` (the ensemble, the losses of section 4.1, ``fit``,
``imagine``), ``policy`` (Gaussian MLP, linear baseline, rllab's TRPO batch update), ``trpo`` (the
natural-gradient step), ``augmented`` (the augmented policy of appendix E.1), ``algorithms`` (the
registry of algorithm specs), ``train_state`` (the run's state and the static setup its phases read),
``phases`` (the phases every stage shares: collect, fit the model, evaluate), ``policy_phases`` (MB-TRPO's
and MF-TRPO's policy phases), ``olbo`` (OLBO's joint phase, section 5), ``stage`` (the stage of section 5,
composed from an algorithm's spec), ``sweep`` (vmap and sharding), ``config`` (each field declared once:
its help, range and presets' values), ``train`` (the host loop), ``policy_io`` (a trained policy: load, evaluate,
export), ``render`` (videos), ``gym`` (the tasks as Gymnasium envs), ``theory`` (sections 3-4 exactly on
finite MDPs).

The names below (and every module, by ``from olbo_jax import trpo`` etc.) are re-exported lazily, so ``import olbo_jax`` stays cheap (MJX loads on first use).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "make_env": ("olbo_jax.envs", "make"),
    "register_env": ("olbo_jax.envs", "register"),
    "collect": ("olbo_jax.rollout", "collect"),
    "Transition": ("olbo_jax.rollout", "Transition"),
    "ReplayBuffer": ("olbo_jax.buffer", "ReplayBuffer"),
    "DynamicsConfig": ("olbo_jax.dynamics", "DynamicsConfig"),
    "fit": ("olbo_jax.dynamics", "fit"),
    "imagine": ("olbo_jax.dynamics", "imagine"),
    "TRPOHParams": ("olbo_jax.trpo", "TRPOHParams"),
    "Config": ("olbo_jax.config", "Config"),
    "make_config": ("olbo_jax.config", "make_config"),
    "make_stage": ("olbo_jax.stage", "make_stage"),
    "AlgorithmSpec": ("olbo_jax.algorithms", "AlgorithmSpec"),
    "register_algorithm": ("olbo_jax.algorithms", "register"),
    "TrainState": ("olbo_jax.stage", "TrainState"),
    "Sweep": ("olbo_jax.sweep", "Sweep"),
    "load_policy": ("olbo_jax.policy_io", "load_policy"),
    "Policy": ("olbo_jax.policy_io", "Policy"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'olbo_jax' has no attribute {name!r}")
