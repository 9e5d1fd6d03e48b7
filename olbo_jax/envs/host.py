"""One episode at a time from Python, on C MuJoCo: the task of :func:`olbo_jax.envs.make` behind numpy.

:class:`HostEnv` is what a Python loop steps (the Gymnasium envs of :mod:`olbo_jax.gym`, the videos of
:mod:`olbo_jax.render`). It steps a ``mujoco.MjData`` with ``mj_step`` and hands the result to the task's
own code (:meth:`olbo_jax.envs.base.MjxEnv.after_physics`, jitted once per task), so observations, rewards
and start states are the task's, not a second implementation of them; and it keeps the state in float32
between env steps, as the engines of :mod:`olbo_jax.envs.physics` do, so an episode here is the episode of
``envs.make(name, physics="mujoco")`` (``tests/test_policy_io.py`` steps both). Why not that env's jitted
``step`` itself: its ``jax.pure_callback`` into ``mujoco.batch`` costs about 1.5 ms a step from Python,
``mj_step`` on one ``MjData`` a tenth of it.

``reset(seed)`` starts from ``env.reset(PRNGKey(seed))``, the start state of episode ``seed`` of
:func:`olbo_jax.policy_io.evaluate`. The task's episode length does not apply here: whoever steps decides
when an episode ends (Gymnasium's ``TimeLimit``, a video's length).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from olbo_jax.envs.physics import UNSTABLE_WARNINGS, Kinematics, com_velocities


@functools.lru_cache(maxsize=None)
def _compiled(name: str, overrides: tuple[tuple[str, Any], ...]):
    """``(env, jitted reset, jitted ctrl, jitted after_physics)`` of a task on C MuJoCo, once per process."""
    from olbo_jax import envs

    env = envs.make(name, physics="mujoco", **dict(overrides))
    after = jax.jit(lambda state, action, kin: env.after_physics(state, action, None, kin))
    return env, jax.jit(env.reset), jax.jit(lambda a: env.ctrl(jnp.clip(a, -1.0, 1.0))), after


class HostEnv:
    """The task ``name`` (with the constructor's ``overrides``) on C MuJoCo, stepped from Python.

    ``reset(seed) -> obs``, ``step(action) -> (obs, reward)``: ``obs`` ``[obs_dim]`` float32 numpy,
    ``action`` ``[act_dim]`` in [-1, 1] (clipped, as the task clips), ``reward`` a float.
    """

    def __init__(self, name: str, **overrides: Any):
        self.env, self._reset, self._ctrl, self._after = _compiled(name, tuple(sorted(overrides.items())))
        self.name = name
        m = self.env.mj_model
        self._data, self._view = mujoco.MjData(m), mujoco.MjData(m)
        self._bodies = list(self.env.engine.bodies)
        self._roots = [int(m.body_rootid[b]) for b in self._bodies]
        self._state = None  # the task's State, less its physics (which is self._data)

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def dt(self) -> float:
        """Seconds of simulated time an env step takes."""
        return self.env.dt

    def reset(self, seed: int) -> np.ndarray:
        """The start state of ``env.reset(PRNGKey(seed))``; its observation."""
        state = self._reset(jax.random.PRNGKey(seed))
        d, p = self._data, state.pipeline_state
        mujoco.mj_resetData(self.env.mj_model, d)
        d.qpos[:], d.qvel[:], d.act[:] = np.asarray(p.qpos), np.asarray(p.qvel), np.asarray(p.act)
        d.qacc_warmstart[:], d.time = np.asarray(p.qacc_warmstart), float(p.time)
        self._state = state.replace(pipeline_state=None)
        return np.array(state.obs, np.float32)

    def step(self, action) -> tuple[np.ndarray, float]:
        """One env step from the current state; ``(observation, reward)``."""
        if self._state is None:
            raise RuntimeError("reset before the first step")
        m, d = self.env.mj_model, self._data
        action = np.asarray(action, np.float32).reshape(self.action_size)
        d.ctrl[:] = np.asarray(self._ctrl(action))
        for w in UNSTABLE_WARNINGS:  # as the engine's step: a world MuJoCo resets is flagged (envs.physics)
            d.warning[w].number = 0
        for _ in range(self.env.n_frames):
            mujoco.mj_step(m, d)
        unstable = np.float32(any(d.warning[w].number > 0 for w in UNSTABLE_WARNINGS))
        # the engine's end of a step (MujocoEngine._host): the tracked bodies' COM velocities of the new
        # state, then the state rounded to the float32 it is kept in
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        com_vel = com_velocities(d.cvel, d.xipos, d.subtree_com, self._bodies, self._roots).astype(np.float32)
        for field in ("qpos", "qvel", "act", "qacc_warmstart"):
            getattr(d, field)[:] = getattr(d, field).astype(np.float32)
        d.time = float(np.float32(d.time))
        kin = Kinematics(d.qpos.astype(np.float32), d.qvel.astype(np.float32), com_vel, unstable)
        self._state = self._after(self._state, np.clip(action, -1.0, 1.0), kin)
        return np.array(self._state.obs, np.float32), float(self._state.reward)

    @property
    def unstable(self) -> bool:
        """Whether the last step met unstable physics: MuJoCo found a NaN or diverging state and restarted
        the world from the model's initial pose, as every engine of :mod:`olbo_jax.envs.physics` does."""
        return bool(self._state is not None and float(self._state.metrics["physics_unstable"]) > 0)

    def mj_data(self) -> mujoco.MjData:
        """A copy of the current state in a ``mujoco.MjData``, forwarded (what a renderer reads: body poses,
        the tracking camera's centre of mass); stepping never reads it."""
        if self._state is None:
            raise RuntimeError("reset before reading the state")
        m, d, view = self.env.mj_model, self._data, self._view
        view.qpos[:], view.qvel[:], view.act[:], view.time = d.qpos, d.qvel, d.act, d.time
        mujoco.mj_forward(m, view)
        return view
