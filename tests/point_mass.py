"""A tiny pure-jnp env with brax's Env interface, for fast RL tests.

``PointMass``: position ``x [2]``, action ``a [2]`` in [-1, 1], ``x' = x + 0.1 a``, reward
``-|x' - goal|_2``. Start ``x ~ N(0, 0.1^2)``; ``goal = (1, -0.5)`` is ``|goal| = 1.12`` away, reachable in
about 12 steps. Over 20 steps a zero-mean policy scores about ``-20 * 1.1 = -22``; the optimal one
(head straight for the goal, then stay) about ``-7``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

GOAL = jnp.array([1.0, -0.5])


class PointMass:
    observation_size = 2
    action_size = 2

    def __init__(self, episode_length: int = 20):
        self.episode_length = episode_length

    def reward(self, obs, action, next_obs):
        return -jnp.linalg.norm(next_obs - GOAL, axis=-1)

    def reset(self, rng: jax.Array) -> State:
        x = 0.1 * jax.random.normal(rng, (2,))
        zero = jnp.zeros(())
        return State(None, x, zero, zero, metrics={}, info={"steps": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        x = state.obs + 0.1 * jnp.clip(action, -1.0, 1.0)
        steps = state.info["steps"] + 1
        done = (steps >= self.episode_length).astype(jnp.float32)
        return state.replace(
            obs=x, reward=self.reward(state.obs, action, x), done=done, info={**state.info, "steps": steps}
        )
