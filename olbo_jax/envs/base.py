"""A brax ``Env`` of a MuJoCo model, with the reward as a pure function of the observed transition.

Appendix E.2 of the paper: rllab's MuJoCo tasks, observations with redundant dimensions removed, actions
normalised to [-1, 1], episodes of 200 steps. Appendix E.4.1: start states are the model's initial state
plus small Gaussian noise.

Why not brax's own ``PipelineEnv``: its ``mjx`` pipeline rebuilds brax's maximal-coordinate view of the
state every substep, which this project never reads, and brax's ``Swimmer`` refuses the MJX backend. We
subclass brax's abstract :class:`brax.envs.base.Env` instead, so everything that speaks brax's Env API
(``reset``, ``step``, ``observation_size``, ``action_size``, wrappers) works unchanged.

The physics engine (MJX's JAX or Warp implementation, or C MuJoCo: :mod:`olbo_jax.envs.physics`) is a
constructor argument; a task's observation reads a :class:`~olbo_jax.envs.physics.Kinematics`, the same
for every engine.
"""

from __future__ import annotations

import abc
import contextlib
import io
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco

# brax imports mjx, which prints "Failed to import warp" to stdout when its optional Warp backend is absent
with contextlib.redirect_stdout(io.StringIO()):
    from brax.envs import base as brax_base

from olbo_jax import engines
from olbo_jax.envs import physics as physics_lib

State = brax_base.State


class MjxEnv(brax_base.Env):
    """A MuJoCo task with a closed-form reward, on the physics engine ``physics``.

    Subclasses define :meth:`_observe` (``Kinematics -> [obs_dim]``) and :meth:`reward`, and name the
    bodies whose COM velocities the observation reads (``tracked_bodies``).

    Args:
      mj_model: the ``mujoco.MjModel`` simulated (kept as ``self.mj_model`` for CPU cross-checks).
      n_frames: physics steps per env step; ``dt = n_frames * mj_model.opt.timestep``.
      episode_length: steps per episode; ``done`` is 1 at the last step (a time limit, not a failure).
      reset_noise_scale: standard deviation of the Gaussian noise added to ``qpos0`` and to zero ``qvel``.
      physics: ``auto`` or an engine of :data:`olbo_jax.engines.ENGINES`, resolved here once
        (:func:`olbo_jax.engines.resolve`); the resolved name is ``self.physics``.
    """

    tracked_bodies: Sequence[str] = ()

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        *,
        n_frames: int,
        episode_length: int = 200,
        reset_noise_scale: float = 1e-3,
        physics: str = "auto",
    ):
        if n_frames <= 0:
            raise ValueError(f"n_frames must be positive, got {n_frames}")
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        if reset_noise_scale < 0:
            raise ValueError(f"reset_noise_scale must be >= 0, got {reset_noise_scale}")
        self.mj_model = mj_model
        self.physics = engines.resolve(physics)
        bodies = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, b) for b in self.tracked_bodies]
        self.engine = physics_lib.make_engine(self.physics, mj_model, n_frames=int(n_frames), bodies=bodies)
        self.n_frames = int(n_frames)
        self.episode_length = int(episode_length)
        self.reset_noise_scale = float(reset_noise_scale)
        ctrlrange = jnp.asarray(mj_model.actuator_ctrlrange, jnp.float32)
        self._ctrl_lo, self._ctrl_hi = ctrlrange[:, 0], ctrlrange[:, 1]
        kin = physics_lib.Kinematics(
            jnp.zeros((mj_model.nq,)), jnp.zeros((mj_model.nv,)), jnp.zeros((len(bodies), 3)), jnp.zeros(())
        )
        self._obs_size = int(jax.eval_shape(self._observe, kin, jax.random.PRNGKey(0)).shape[-1])

    # --- brax Env API -------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self._obs_size

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        """The physics engine, one of :func:`olbo_jax.engines.names`."""
        return self.physics

    @property
    def dt(self) -> float:
        return float(self.n_frames * self.mj_model.opt.timestep)

    def reset(self, rng: jax.Array) -> State:
        """Start state ``qpos0 + N(0, scale^2)``, ``qvel = N(0, scale^2)`` (E.4.1)."""
        rng, kq, kv, ko = jax.random.split(rng, 4)
        m = self.mj_model
        qpos = jnp.asarray(m.qpos0, jnp.float32) + self.reset_noise_scale * jax.random.normal(kq, (m.nq,))
        qvel = self.reset_noise_scale * jax.random.normal(kv, (m.nv,))
        physics_state, kin = self.engine.reset(qpos, qvel)
        zero = jnp.zeros(())
        info = {"steps": jnp.zeros((), jnp.int32), "rng": rng}
        metrics = {"physics_unstable": kin.unstable}
        return State(pipeline_state=physics_state, obs=self._observe(kin, ko), reward=zero, done=zero, metrics=metrics,
                     info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One env step: ``n_frames`` physics steps under ``ctrl = lo + (a + 1) / 2 (hi - lo)``.

        ``action`` is ``[action_size]`` in [-1, 1] (clipped). The reward is ``self.reward`` of the observed
        transition, so model-based training scores imagined transitions exactly as the env does.
        ``metrics["physics_unstable"]`` is 1.0 where the step met unstable physics, which restarted the
        world from the model's initial state (:mod:`olbo_jax.envs.physics`).
        """
        a = jnp.clip(action, -1.0, 1.0)
        physics_state, kin = self.engine.step(state.pipeline_state, self.ctrl(a))
        return self.after_physics(state, a, physics_state, kin)

    def ctrl(self, action: jax.Array) -> jax.Array:
        """The actuators' controls ``lo + (a + 1) / 2 (hi - lo)`` of an action ``[..., action_size]`` in [-1, 1]."""
        return self._ctrl_lo + 0.5 * (action + 1.0) * (self._ctrl_hi - self._ctrl_lo)

    def after_physics(self, state: State, action: jax.Array, physics_state, kin: physics_lib.Kinematics) -> State:
        """The rest of :meth:`step` once the engine has stepped ``state`` under ``action`` (clipped) to
        ``physics_state`` observed as ``kin``: the observation, the reward, the counters.

        Apart so that a loop that steps C MuJoCo itself (:class:`olbo_jax.envs.host.HostEnv`) observes and
        rewards exactly as the task does.
        """
        rng, ko = jax.random.split(state.info["rng"])
        obs = self._observe(kin, ko)
        steps = state.info["steps"] + 1
        done = (steps >= self.episode_length).astype(jnp.float32)
        info = {**state.info, "steps": steps, "rng": rng}
        return state.replace(
            pipeline_state=physics_state, obs=obs, reward=self.reward(state.obs, action, obs), done=done,
            metrics={**state.metrics, "physics_unstable": kin.unstable}, info=info,
        )

    # --- task definition ----------------------------------------------------------------------------
    @abc.abstractmethod
    def _observe(self, kin: physics_lib.Kinematics, key: jax.Array) -> jax.Array:
        """``[obs_dim]`` observation of the state after a step or reset; ``key`` feeds noise."""

    @abc.abstractmethod
    def reward(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Reward of a transition ``[..., obs] x [..., act] x [..., obs] -> [...]``; pure jnp, batched."""


EnvConstructor = Callable[..., brax_base.Env]
