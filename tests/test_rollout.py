import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import rollout

from conftest import compiled_env

N, T = 4, 12


def _linear_policy(params, obs, key):
    return jnp.tanh(obs @ params)


@pytest.fixture(scope="session")
def swimmer_collect():
    env = compiled_env("swimmer").env
    fn = jax.jit(
        rollout.collect, static_argnames=("env", "policy_fn", "num_episodes", "episode_length")
    )
    params = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (env.observation_size, env.action_size))

    def run(key, **kw):
        return fn(env, _linear_policy, params, key, num_episodes=N, episode_length=T, **kw)

    return env, run


def test_rollout_shapes_and_done(swimmer_collect):
    env, run = swimmer_collect
    tr = run(jax.random.PRNGKey(1))
    assert tr.obs.shape == (N, T, env.observation_size)
    assert tr.next_obs.shape == (N, T, env.observation_size)
    assert tr.action.shape == (N, T, env.action_size)
    assert tr.reward.shape == (N, T) and tr.done.shape == (N, T)
    np.testing.assert_array_equal(tr.done[:, -1], 1.0)
    np.testing.assert_array_equal(tr.done[:, :-1], 0.0)
    np.testing.assert_allclose(tr.obs[:, 1:], tr.next_obs[:, :-1])  # consecutive within an episode
    assert np.all(np.abs(np.asarray(tr.action)) <= 1.0)
    np.testing.assert_allclose(tr.reward, env.reward(tr.obs, tr.action, tr.next_obs), atol=1e-6)
    assert rollout.episode_returns(tr).shape == (N,)
    flat = rollout.flatten(tr)
    assert flat.obs.shape == (N * T, env.observation_size)
    np.testing.assert_array_equal(flat.obs[T], tr.obs[1, 0])


def test_same_key_same_transitions_other_key_other(swimmer_collect):
    _, run = swimmer_collect
    a, b = run(jax.random.PRNGKey(7)), run(jax.random.PRNGKey(7))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = run(jax.random.PRNGKey(8))
    assert not np.allclose(a.action, c.action)


def test_no_noise_executes_the_policy_action(swimmer_collect):
    _, run = swimmer_collect
    tr = run(jax.random.PRNGKey(3), ou_sigma=0.0)
    np.testing.assert_allclose(tr.action, _linear_policy(0.1 * jax.random.normal(jax.random.PRNGKey(0), (9, 2)), tr.obs, None), atol=1e-6)


def test_ou_stationary_std_is_sigma_over_sqrt_2theta():
    theta, sigma = 0.15, 0.3
    step = jax.jit(rollout.ou_step)

    def run(key):
        def body(x, k):
            x = step(x, k, theta, sigma)
            return x, x

        _, xs = jax.lax.scan(body, rollout.ou_init(2000, 2), jax.random.split(key, 300))
        return xs

    xs = np.asarray(jax.jit(run)(jax.random.PRNGKey(0)))  # [300, 2000, 2]
    tail = xs[100:]  # e^{-0.15 * 100} ~ 3e-7: stationary by then
    expected = sigma / np.sqrt(2 * theta)
    # 4000 chains: the std estimate's standard error is ~ expected / sqrt(2 * 4000) ~ 1 %
    assert abs(tail[-1].std() - expected) < 0.04 * expected
    assert abs(tail.std() - expected) < 0.03 * expected
    # the AR(1) lag-1 correlation of the exact discretisation is e^{-theta}
    corr = np.mean(tail[1:] * tail[:-1]) / np.mean(tail**2)
    assert corr == pytest.approx(np.exp(-theta), abs=0.01)
    # rllab's Euler step would give sigma / sqrt(2 theta - theta^2), 4 % more: the test tells them apart
    assert abs(tail.std() - sigma / np.sqrt(2 * theta - theta**2)) > 0.02 * expected


def test_ou_noise_restarts_each_episode(swimmer_collect):
    """Two collections are two sets of episodes: the noise starts at 0 in each (first step ~ one increment)."""
    env, run = swimmer_collect
    a = run(jax.random.PRNGKey(4), ou_sigma=0.3)
    b = run(jax.random.PRNGKey(4), ou_sigma=0.0)
    noise = np.asarray(a.action - b.action)  # same keys: policy actions agree at t=0, so noise = OU state
    first = noise[:, 0]
    one_step_std = 0.3 * np.sqrt((1 - np.exp(-0.3)) / 0.3)
    assert np.all(np.abs(first) < 5 * one_step_std)
    # by the end the OU state has grown well past one increment
    assert np.abs(noise[:, -1]).mean() > np.abs(first).mean()


def test_groups_are_the_collections_each_would_be_alone(swimmer_collect):
    """One scan of two groups (exploration with noise, evaluation without) = the two collections apart."""
    env, run = swimmer_collect
    params = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (env.observation_size, env.action_size))
    groups = jax.jit(rollout.collect_groups, static_argnames=("env", "policy_fn", "num_episodes", "episode_length"))
    k_explore, k_eval = jax.random.PRNGKey(5), jax.random.PRNGKey(6)
    together = groups(env, _linear_policy, params, (k_explore, k_eval), num_episodes=(N, N), episode_length=T,
                      ou_sigma=(0.3, 0.0))
    for got, alone in zip(together, (run(k_explore, ou_sigma=0.3), run(k_eval, ou_sigma=0.0))):
        for x, y in zip(got, alone):
            assert x.shape == y.shape
            # a batch of 2N episodes rounds the physics a little differently from a batch of N (~1e-6)
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    # the groups are different episodes, and only the first has noise
    assert not np.allclose(together[0].obs[:, 0], together[1].obs[:, 0])
    np.testing.assert_allclose(together[1].action, jnp.clip(_linear_policy(params, together[1].obs, None), -1, 1), atol=1e-6)
    assert np.abs(np.asarray(together[0].action - jnp.clip(_linear_policy(params, together[0].obs, None), -1, 1))).mean() > 1e-2
