"""The envs' tasks on MJX's JAX engine: shapes, resets, rewards, registry (tests/test_physics.py checks
every engine against CPU MuJoCo's ``mj_step``)."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import envs

from conftest import compiled_env


def test_reset_step_shapes_and_finite(env_case):
    env = env_case.env
    s = env_case.reset(jax.random.PRNGKey(0))
    assert s.obs.shape == (env.observation_size,)
    s2 = env_case.step(s, jnp.zeros(env.action_size))
    assert s2.obs.shape == (env.observation_size,)
    assert s2.reward.shape == () and s2.done.shape == ()
    for x in (s.obs, s2.obs, s2.reward):
        assert np.all(np.isfinite(np.asarray(x)))
    assert env.dt == pytest.approx(env.n_frames * env.mj_model.opt.timestep)
    assert env.backend == env.physics == "jax"


def test_reset_is_model_initial_state_plus_small_noise(env_case):
    env = env_case.env
    qpos = np.stack([np.asarray(env_case.reset(k).pipeline_state.qpos) for k in jax.random.split(jax.random.PRNGKey(1), 64)])
    dev = qpos - env.mj_model.qpos0[None]
    # std of N(0, 1e-3^2) noise, estimated from 64 * nq draws: well within 20 %
    assert abs(dev.std() - env.reset_noise_scale) < 0.2 * env.reset_noise_scale
    assert abs(dev.mean()) < 3 * env.reset_noise_scale / np.sqrt(dev.size)


def test_reward_function_equals_step_reward(env_case):
    env = env_case.env
    state = env_case.reset(jax.random.PRNGKey(3))
    keys = jax.random.split(jax.random.PRNGKey(4), 10)
    for k in keys:
        a = jax.random.uniform(k, (env.action_size,), minval=-1.5, maxval=1.5)  # out of range: clipped
        nxt = env_case.step(state, a)
        assert float(env.reward(state.obs, a, nxt.obs)) == pytest.approx(float(nxt.reward), abs=1e-6)
        state = nxt
    # batched over leading axes
    obs = jnp.stack([state.obs] * 3)
    acts = jnp.zeros((3, env.action_size))
    assert env.reward(obs, acts, obs).shape == (3,)


def test_episode_ends_at_its_length():
    case = compiled_env("swimmer")
    s = case.reset(jax.random.PRNGKey(0))
    dones = []
    for _ in range(case.env.episode_length):
        s = case.step(s, jnp.zeros(case.env.action_size))
        dones.append(float(s.done))
    assert dones == [0.0] * (case.env.episode_length - 1) + [1.0]
    assert envs.make("swimmer", episode_length=1000).episode_length == 1000  # gym-style horizon


def test_noisy_entries_are_unit_gaussian_and_fresh():
    case = compiled_env("noisy-halfcheetah")
    env = case.env
    s = case.reset(jax.random.PRNGKey(5))
    base = env.observation_size - env.noise_dims
    noise = []
    for _ in range(40):
        s = case.step(s, jnp.zeros(env.action_size))
        noise.append(np.asarray(s.obs[base:]))
    noise = np.stack(noise)  # [40, 10]: 400 draws
    assert noise.shape[1] == 10
    assert abs(noise.mean()) < 4 / np.sqrt(noise.size)
    assert abs(noise.std() - 1.0) < 0.15
    assert not np.allclose(noise[0], noise[1])  # fresh every step
    # the reward ignores them
    o = s.obs
    o2 = o.at[base:].set(100.0)
    a = jnp.zeros(env.action_size)
    assert float(env.reward(o, a, o)) == pytest.approx(float(env.reward(o2, a, o2)))


def test_unknown_env_names_the_known_ones():
    with pytest.raises(ValueError, match=re.escape(f"unknown env 'ant'; known envs: {', '.join(envs.names())}")):
        envs.make("ant")


def test_register_adds_a_task():
    name = "swimmer-short"
    envs.register(name, lambda **kw: envs.Swimmer(episode_length=7, **kw), overwrite=True)
    assert name in envs.names()
    assert envs.make(name).episode_length == 7
    with pytest.raises(ValueError, match="already registered"):
        envs.register(name, envs.Swimmer)


def test_env_rejects_bad_sizes():
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("swimmer", episode_length=0)
    with pytest.raises(ValueError, match="n_frames"):
        envs.make("swimmer", n_frames=-1)


def test_cheetah_total_mass_is_the_files():
    """``load_brax_model`` applies half_cheetah.xml's settotalmass="14" itself (to avoid MuJoCo's warning)."""
    m = envs.load_brax_model("half_cheetah.xml")
    assert float(m.body_mass.sum()) == pytest.approx(14.0, rel=1e-6)
