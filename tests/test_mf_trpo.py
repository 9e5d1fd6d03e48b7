"""MF-TRPO learns on a tiny point-mass task and plugs into the MJX swimmer."""

import jax
import jax.numpy as jnp
import numpy as np

from olbo_jax import mf_trpo as mf
from olbo_jax import policy as pol

from conftest import compiled_env
from point_mass import PointMass

_iteration = jax.jit(mf.mf_trpo_iteration, static_argnames=("env", "config"))


def test_mf_trpo_improves_the_point_mass_return():
    # A zero-mean policy with std 1 scores about -22 over 20 steps; the optimum is about -7. With 400
    # samples per iteration and the paper's radius 0.01, rllab's TRPO gets to about -13 in 10 iterations.
    env = PointMass(episode_length=20)
    config = mf.MFTRPOConfig(num_episodes=20)
    assert mf.batch_size(env, config) == 400
    state = mf.mf_trpo_init(jax.random.PRNGKey(0), env=env, config=config)
    hp = mf.MFTRPOHParams()
    returns, accepted = [], []
    compiled_before = _iteration._cache_size()
    for i in range(10):
        state, metrics = _iteration(state, jax.random.PRNGKey(100 + i), hp, env=env, config=config)
        returns.append(float(metrics["return"]))
        accepted.append(bool(metrics["accepted"]))
        assert float(metrics["kl_after"]) <= 0.01
    assert _iteration._cache_size() == compiled_before + 1  # ten calls, one compile
    assert int(state.env_steps) == 4000 and int(state.trpo_state.count) == 10
    assert sum(accepted) >= 8
    assert np.mean(returns[-2:]) > returns[0] + 4.0, returns


def test_default_batch_is_4000_samples_of_swimmer():
    env = compiled_env("swimmer").env
    assert mf.batch_size(env, mf.MFTRPOConfig()) == 4000  # 20 episodes of 200 steps (E.4.3)


def test_mf_trpo_runs_on_the_mjx_swimmer():
    env = compiled_env("swimmer").env  # shared with the other tests; the horizon is overridden here
    config = mf.MFTRPOConfig(num_episodes=4, episode_length=20)
    state0 = mf.mf_trpo_init(jax.random.PRNGKey(0), env=env, config=config)
    state, metrics = _iteration(state0, jax.random.PRNGKey(1), mf.MFTRPOHParams(), env=env, config=config)
    state, metrics = _iteration(state, jax.random.PRNGKey(2), mf.MFTRPOHParams(), env=env, config=config)
    for k, v in metrics.items():
        assert np.isfinite(np.asarray(v)).all(), k
    assert bool(metrics["accepted"]) and float(metrics["kl_after"]) <= 0.01
    assert state.policy.layers[0][0].shape == (env.observation_size, 32)
    assert int(state.obs_norm.count) == 2 * 4 * 20
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.abs(a - b).max()), state.policy, state0.policy)
    assert max(jax.tree_util.tree_leaves(moved)) > 0
    # the baseline was fitted: it predicts something other than rllab's initial zero
    assert float(jnp.abs(state.baseline).max()) > 0
    assert state.baseline.shape == (pol.num_baseline_features(env.observation_size),)
