"""A brax ``Env`` whose physics is MJX, with the reward as a pure function of the observed transition.

Appendix E.2 of the paper: rllab's MuJoCo tasks, observations with redundant dimensions removed, actions
normalised to [-1, 1], episodes of 200 steps. Appendix E.4.1: start states are the model's initial state
plus small Gaussian noise.

Why not brax's own ``PipelineEnv``: its ``mjx`` pipeline rebuilds brax's maximal-coordinate view of the
state every substep, which this project never reads, and brax's ``Swimmer`` refuses the MJX backend. We
subclass brax's abstract :class:`brax.envs.base.Env` instead, so everything that speaks brax's Env API
(``reset``, ``step``, ``observation_size``, ``action_size``, wrappers) works unchanged.
"""

from __future__ import annotations

import abc
import contextlib
import io
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco

# mjx prints "Failed to import warp" to stdout when its optional Warp backend is absent (always here);
# brax imports mjx too, so both imports sit inside the redirect.
with contextlib.redirect_stdout(io.StringIO()):
    from brax.envs import base as brax_base
    from mujoco import mjx

State = brax_base.State


def body_com_velocity(m: mjx.Model, d: mjx.Data, body_id: int) -> jax.Array:
    """``[3]`` world-frame linear velocity of a body's centre of mass.

    The MJX counterpart of ``mujoco.mj_objectVelocity(m, d, mjOBJ_BODY, id, res, 0)[3:]`` (rllab's
    ``get_body_comvel``). ``d.cvel`` is the spatial velocity [rot; lin] at the subtree COM of the body's
    tree root; moving the reference point to the body's COM adds ``omega x (xipos - subtree_com)``.
    Needs ``d`` after ``kinematics``, ``com_pos`` and ``com_vel``.
    """
    root = int(m.body_rootid[body_id])
    omega, lin = d.cvel[body_id, :3], d.cvel[body_id, 3:]
    return lin + jnp.cross(omega, d.xipos[body_id] - d.subtree_com[root])


def _refresh_velocities(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Positions and COM velocities of the current qpos, qvel.

    After ``mjx.step`` the kinematic quantities still belong to the start of the last substep (as after
    ``mj_step`` on the CPU); rllab called ``forward`` after stepping, so observations read the new state.
    Only the three cheap smooth stages run here, not collision or the constraint solver.
    """
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    return mjx.com_vel(m, d)


class MjxEnv(brax_base.Env):
    """A MuJoCo task stepped by MJX, with a closed-form reward.

    Subclasses define :meth:`_observe` (``mjx.Data -> [obs_dim]``) and :meth:`reward`.

    Args:
      mj_model: the ``mujoco.MjModel`` simulated (kept as ``self.mj_model`` for CPU cross-checks).
      n_frames: physics steps per env step; ``dt = n_frames * mj_model.opt.timestep``.
      episode_length: steps per episode; ``done`` is 1 at the last step (a time limit, not a failure).
      reset_noise_scale: standard deviation of the Gaussian noise added to ``qpos0`` and to zero ``qvel``.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        *,
        n_frames: int,
        episode_length: int = 200,
        reset_noise_scale: float = 1e-3,
    ):
        if n_frames <= 0:
            raise ValueError(f"n_frames must be positive, got {n_frames}")
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        if reset_noise_scale < 0:
            raise ValueError(f"reset_noise_scale must be >= 0, got {reset_noise_scale}")
        self.mj_model = mj_model
        # this process's first device: under jax.distributed, MJX's default (global device 0) may belong
        # to another host
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(mj_model, device=device)
        self.n_frames = int(n_frames)
        self.episode_length = int(episode_length)
        self.reset_noise_scale = float(reset_noise_scale)
        ctrlrange = jnp.asarray(mj_model.actuator_ctrlrange, jnp.float32)
        self._ctrl_lo, self._ctrl_hi = ctrlrange[:, 0], ctrlrange[:, 1]
        self._data0 = mjx.make_data(self.mjx_model, device=device)
        self._obs_size = int(jax.eval_shape(self._observe, self._data0, jax.random.PRNGKey(0)).shape[-1])

    # --- brax Env API -------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self._obs_size

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return float(self.n_frames * self.mj_model.opt.timestep)

    def reset(self, rng: jax.Array) -> State:
        """Start state ``qpos0 + N(0, scale^2)``, ``qvel = N(0, scale^2)`` (E.4.1)."""
        rng, kq, kv, ko = jax.random.split(rng, 4)
        m = self.mjx_model
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32) + self.reset_noise_scale * jax.random.normal(
            kq, (m.nq,)
        )
        qvel = self.reset_noise_scale * jax.random.normal(kv, (m.nv,))
        d = _refresh_velocities(m, self._data0.replace(qpos=qpos, qvel=qvel))
        zero = jnp.zeros(())
        info = {"steps": jnp.zeros((), jnp.int32), "rng": rng}
        return State(pipeline_state=d, obs=self._observe(d, ko), reward=zero, done=zero, metrics={}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One env step: ``n_frames`` MJX steps under ``ctrl = lo + (a + 1) / 2 (hi - lo)``.

        ``action`` is ``[action_size]`` in [-1, 1] (clipped). The reward is ``self.reward`` of the observed
        transition, so model-based training scores imagined transitions exactly as the env does.
        """
        a = jnp.clip(action, -1.0, 1.0)
        ctrl = self._ctrl_lo + 0.5 * (a + 1.0) * (self._ctrl_hi - self._ctrl_lo)
        m = self.mjx_model
        d = state.pipeline_state.replace(ctrl=ctrl)
        d = jax.lax.fori_loop(0, self.n_frames, lambda _, x: mjx.step(m, x), d)
        d = _refresh_velocities(m, d)
        rng, ko = jax.random.split(state.info["rng"])
        obs = self._observe(d, ko)
        steps = state.info["steps"] + 1
        done = (steps >= self.episode_length).astype(jnp.float32)
        info = {**state.info, "steps": steps, "rng": rng}
        return state.replace(
            pipeline_state=d, obs=obs, reward=self.reward(state.obs, a, obs), done=done, info=info
        )

    # --- task definition ----------------------------------------------------------------------------
    @abc.abstractmethod
    def _observe(self, d: mjx.Data, key: jax.Array) -> jax.Array:
        """``[obs_dim]`` observation of ``d`` (after :func:`_refresh_velocities`); ``key`` feeds noise."""

    @abc.abstractmethod
    def reward(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Reward of a transition ``[..., obs] x [..., act] x [..., obs] -> [...]``; pure jnp, batched."""


EnvConstructor = Callable[..., brax_base.Env]
