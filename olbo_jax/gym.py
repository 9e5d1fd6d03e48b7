"""The paper's tasks as Gymnasium envs, on C MuJoCo: ``olbo_jax/Swimmer-v0``, ``olbo_jax/HalfCheetah-v0``,
``olbo_jax/NoisyHalfCheetah-v0``.

Importing this module registers them (Gymnasium has no plugin discovery: ``import olbo_jax.gym`` first,
or name the module in the id, ``gymnasium.make("olbo_jax.gym:olbo_jax/HalfCheetah-v0")``)::

    import gymnasium, olbo_jax.gym
    env = gymnasium.make("olbo_jax/HalfCheetah-v0", max_episode_steps=1000)

Each steps :class:`olbo_jax.envs.host.HostEnv`, so its observations, rewards and start states are those of
``olbo_jax.envs.make(name, physics="mujoco")`` to the bit (``tests/test_policy_io.py`` steps both with the
same actions). ``reset(seed=s)`` starts from ``env.reset(PRNGKey(s))``, the start state of episode ``s`` of
``olbo eval`` (:func:`olbo_jax.policy_io.evaluate`); ``reset()`` without a seed takes the next integer of
the env's ``np_random``. An episode never terminates; ``TimeLimit`` truncates it after
``max_episode_steps`` (the paper's 200 unless given). ``render_mode="rgb_array"`` renders frames with
MuJoCo's renderer, headless (:mod:`olbo_jax.render`).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from olbo_jax.envs.host import HostEnv

# Gymnasium id -> the task's name in olbo_jax.envs.make
IDS = {
    "olbo_jax/Swimmer-v0": "swimmer",
    "olbo_jax/HalfCheetah-v0": "halfcheetah",
    "olbo_jax/NoisyHalfCheetah-v0": "noisy-halfcheetah",
}
EPISODE_STEPS = 200  # the paper's episodes (appendix E.2); max_episode_steps=N in gymnasium.make changes it


class OlboEnv(gymnasium.Env):
    """The task ``task`` of :func:`olbo_jax.envs.make` as a Gymnasium env.

    Args:
      task: ``swimmer``, ``halfcheetah`` or ``noisy-halfcheetah``.
      render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns ``[height, width, 3]`` uint8).
      width, height: the frames' size in pixels.
      overrides: the task constructor's keywords (``reset_noise_scale``...).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, render_mode: str | None = None, width: int = 480, height: int = 360,
                 **overrides: Any):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = HostEnv(task, **overrides)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.task.dt)}
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.task.observation_size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (self.task.action_size,), np.float32)
        self._size = (int(width), int(height))
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        episode = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        return self.task.reset(episode), {}

    def step(self, action):
        obs, reward = self.task.step(action)
        # MuJoCo restarts a world whose physics diverged: the info says so (olbo_jax.envs.physics)
        return obs, reward, False, False, {"physics_unstable": self.task.unstable}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: make the env with render_mode='rgb_array'")
            return None
        if self._renderer is None:
            from olbo_jax import render

            self._renderer = render.FrameRenderer(self.task.env.mj_model, *self._size)
        return self._renderer.render(self.task.mj_data())

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _register() -> None:
    for env_id, task in IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=OlboEnv, kwargs={"task": task},
                               max_episode_steps=EPISODE_STEPS)


_register()
