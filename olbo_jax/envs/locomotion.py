"""The paper's tasks (appendix E.2, Table 1): Swimmer, HalfCheetah and the noisy HalfCheetah of Figure 2.

Models are brax's MJCF files (``brax/envs/assets``), simulated by the engine of ``physics``
(:mod:`olbo_jax.envs.physics`). Observations follow rllab with the
redundant dimensions removed:

* the root's absolute horizontal position(s) are dropped (the task is translation invariant);
* rllab's torso COM position is dropped (its x is the dropped position, its other coordinates are
  functions of ``qpos``, or constant in a planar model);
* of the torso COM velocity only the forward component is kept, the one the reward reads.

=====================  ==================================================  ======  ===========================
task                   observation                                         size    reward (Table 1)
=====================  ==================================================  ======  ===========================
swimmer                qpos[2:], qvel, torso COM x-velocity                 9      v_x - 0.5 * 1e-2 * ||a||^2
halfcheetah            qpos[1:], qvel, torso COM x-velocity                 18      v_x - 0.05 * ||a||^2
noisy-halfcheetah      halfcheetah's, then 10 fresh N(0, 1) entries         28      as halfcheetah
=====================  ==================================================  ======  ===========================

``a`` is the normalised action in [-1, 1] (brax's models have ctrlrange [-1, 1], so this is also rllab's
``a / scaling``). ``v_x`` is the forward velocity of the torso's centre of mass at the new state.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import mujoco
from etils import epath

from olbo_jax.envs.base import MjxEnv
from olbo_jax.envs.physics import Kinematics


def load_brax_model(filename: str) -> mujoco.MjModel:
    """A ``mujoco.MjModel`` of one of brax's bundled MJCF files (``half_cheetah.xml``, ``swimmer.xml``).

    ``half_cheetah.xml`` sets ``settotalmass``, which MuJoCo 3.3+ still applies but warns about on stderr
    at every load. We strip it and apply it the way the warning says (``mj_setTotalmass`` then
    ``mj_setConst``): masses, inertias and derived constants come out bit-identical (checked by hand
    against ``from_xml_path`` with MuJoCo 4.0.1; ``tests/test_envs.py`` checks the masses).
    """
    text = (epath.resource_path("brax") / "envs" / "assets" / filename).read_text()
    match = re.search(r'\ssettotalmass="([^"]+)"', text)
    if match is None:
        return mujoco.MjModel.from_xml_string(text)
    model = mujoco.MjModel.from_xml_string(text.replace(match.group(0), ""))
    mujoco.mj_setTotalmass(model, float(match.group(1)))
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


class _ForwardLocomotion(MjxEnv):
    """Observation ``[qpos[skip:], qvel, torso v_x]``, reward ``v_x - ctrl_cost * ||a||^2``."""

    skip_qpos: int
    ctrl_cost: float
    tracked_bodies = ("torso",)

    @property
    def velocity_index(self) -> int:
        """Position of the forward COM velocity in the observation."""
        return int(self.mj_model.nq - self.skip_qpos + self.mj_model.nv)

    def _observe(self, kin: Kinematics, key: jax.Array) -> jax.Array:
        return jnp.concatenate([kin.qpos[self.skip_qpos :], kin.qvel, kin.com_vel[0, :1]])

    def reward(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        a = jnp.clip(action, -1.0, 1.0)
        return next_obs[..., self.velocity_index] - self.ctrl_cost * jnp.sum(jnp.square(a), axis=-1)


class Swimmer(_ForwardLocomotion):
    """rllab's Swimmer on brax's ``swimmer.xml`` (viscous fluid), 4 physics steps of 0.01 s per env step."""

    skip_qpos = 2
    ctrl_cost = 0.5 * 1e-2

    def __init__(self, *, n_frames: int = 4, **kwargs):
        super().__init__(load_brax_model("swimmer.xml"), n_frames=n_frames, **kwargs)


class HalfCheetah(_ForwardLocomotion):
    """rllab's HalfCheetah on brax's ``half_cheetah.xml``, 5 physics steps of 0.01 s per env step."""

    skip_qpos = 1
    ctrl_cost = 0.05

    def __init__(self, *, n_frames: int = 5, **kwargs):
        super().__init__(load_brax_model("half_cheetah.xml"), n_frames=n_frames, **kwargs)


class NoisyHalfCheetah(HalfCheetah):
    """HalfCheetah whose observation carries ``noise_dims`` fresh unit Gaussians each step (Figure 2).

    The reward reads only the HalfCheetah part, so the noise is pure distraction for the model.
    """

    def __init__(self, *, noise_dims: int = 10, **kwargs):
        if noise_dims < 0:
            raise ValueError(f"noise_dims must be >= 0, got {noise_dims}")
        self.noise_dims = int(noise_dims)
        super().__init__(**kwargs)

    def _observe(self, kin: Kinematics, key: jax.Array) -> jax.Array:
        noise = jax.random.normal(key, (self.noise_dims,))
        return jnp.concatenate([super()._observe(kin, key), noise])
