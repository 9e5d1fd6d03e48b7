"""Envs against CPU MuJoCo: the reference nobody here wrote."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from olbo_jax import envs

from conftest import compiled_env


def _rel_err(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(x - ref)) / max(np.max(np.abs(ref)), 1e-6))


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
    assert env.backend == "mjx"


def test_reset_is_model_initial_state_plus_small_noise(env_case):
    env = env_case.env
    qpos = np.stack([np.asarray(env_case.reset(k).pipeline_state.qpos) for k in jax.random.split(jax.random.PRNGKey(1), 64)])
    dev = qpos - env.mj_model.qpos0[None]
    # std of N(0, 1e-3^2) noise, estimated from 64 * nq draws: well within 20 %
    assert abs(dev.std() - env.reset_noise_scale) < 0.2 * env.reset_noise_scale
    assert abs(dev.mean()) < 3 * env.reset_noise_scale / np.sqrt(dev.size)


def test_step_matches_cpu_mujoco_along_random_trajectory(env_case):
    """From MJX's state, n_frames of ``mujoco.mj_step`` land where one MJX env step lands (1e-4 relative)."""
    env = env_case.env
    m = env.mj_model
    d = mujoco.MjData(m)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    rng = np.random.default_rng(0)
    state = env_case.reset(jax.random.PRNGKey(2))
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    for _ in range(25):
        a = rng.uniform(-1, 1, env.action_size).astype(np.float32)
        d.qpos[:] = np.asarray(state.pipeline_state.qpos)
        d.qvel[:] = np.asarray(state.pipeline_state.qvel)
        d.ctrl[:] = lo + (a + 1) / 2 * (hi - lo)
        for _ in range(env.n_frames):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, torso, vel, 0)
        nxt = env_case.step(state, jnp.asarray(a))
        assert _rel_err(nxt.pipeline_state.qpos, d.qpos) < 1e-4
        assert _rel_err(nxt.pipeline_state.qvel, d.qvel) < 1e-4
        # the observation's forward COM velocity is rllab's get_body_comvel("torso")[0]
        assert abs(float(nxt.obs[env.velocity_index]) - vel[3]) < 1e-4 * max(1.0, abs(vel[3]))
        ctrl_cost = env.ctrl_cost * float(np.sum(a**2))
        assert float(nxt.reward) == pytest.approx(vel[3] - ctrl_cost, rel=1e-4, abs=1e-4)
        state = nxt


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
    with pytest.raises(ValueError, match=r"unknown env 'ant'.*halfcheetah.*swimmer"):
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
