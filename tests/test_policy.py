"""Policy and baseline against references nobody here wrote: scipy's normal distribution and quadrature,
numpy's float64 least squares, and rllab's feature layout worked out by hand."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from olbo_jax import policy as pol
from olbo_jax import rollout

from point_mass import PointMass


_init = jax.jit(pol.policy_init, static_argnums=(1, 2, 3))  # eager init is ~20 small compiles


@functools.partial(jax.jit, static_argnames=("obs_dim", "act_dim", "hidden"))
def _random_policy(key, obs_dim=3, act_dim=2, hidden=(8,)):
    params = pol.policy_init(key, obs_dim, act_dim, pol.GaussianMLPPolicy(hidden=hidden))
    # a non-trivial log-std so tests see std != 1
    return params._replace(log_std=jnp.linspace(-0.5, 0.3, act_dim))


def test_default_architecture_is_two_tanh_layers_of_32():
    params = _init(jax.random.PRNGKey(0), 9, 2, pol.GaussianMLPPolicy())
    shapes = [(w.shape, b.shape) for w, b in params.layers]
    assert shapes == [((9, 32), (32,)), ((32, 32), (32,)), ((32, 2), (2,))]
    np.testing.assert_array_equal(params.log_std, 0.0)  # initial std 1
    for _, b in params.layers:
        np.testing.assert_array_equal(b, 0.0)
    # Glorot uniform: |w| <= sqrt(6 / (fan_in + fan_out))
    assert float(jnp.abs(params.layers[0][0]).max()) <= np.sqrt(6 / (9 + 32))


def test_out_scale_shrinks_only_the_output_layer_and_starts_near_the_zero_action():
    """``out_scale`` multiplies the output layer's Glorot weights, nothing else; at 0.01 the initial mean
    action of every seed is within a hundredth of rllab's, so near 0."""
    key, obs = jax.random.PRNGKey(3), jax.random.normal(jax.random.PRNGKey(4), (256, 17))
    rllab = pol.policy_init(key, 17, 6)
    small = pol.policy_init(key, 17, 6, pol.GaussianMLPPolicy(out_scale=0.01))
    for (w, b), (w0, b0) in zip(small.layers[:-1], rllab.layers[:-1]):
        np.testing.assert_array_equal(w, w0)
        np.testing.assert_array_equal(b, b0)
    np.testing.assert_allclose(small.layers[-1][0], 0.01 * rllab.layers[-1][0], rtol=1e-6)
    np.testing.assert_array_equal(small.log_std, rllab.log_std)
    norm = pol.normaliser_init(17)
    mean0 = pol.policy_dist(rllab, norm, obs)[0]
    mean = pol.policy_dist(small, norm, obs)[0]
    np.testing.assert_allclose(mean, 0.01 * mean0, rtol=1e-5, atol=1e-7)  # the output layer is linear, its bias 0
    assert float(jnp.abs(mean).max()) < 0.05 < float(jnp.abs(mean0).mean())  # near 0, where rllab's is not


def test_policy_dist_is_a_tanh_mlp_with_normalised_inputs():
    params = _random_policy(jax.random.PRNGKey(1))
    norm = pol.ObsNormaliser(jnp.array([1.0, -2.0, 0.5]), jnp.array([2.0, 0.5, 1.0]), jnp.array(10.0))
    obs = jax.random.normal(jax.random.PRNGKey(2), (5, 3))
    (w0, b0), (w1, b1) = [(np.asarray(w), np.asarray(b)) for w, b in params.layers]
    h = np.tanh(((np.asarray(obs) - [1.0, -2.0, 0.5]) / [2.0, 0.5, 1.0]) @ w0 + b0)
    mean, log_std = pol.policy_dist(params, norm, obs)
    np.testing.assert_allclose(mean, h @ w1 + b1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, np.broadcast_to(params.log_std, (5, 2)))


def test_log_prob_and_entropy_match_scipy():
    mean = jnp.array([[0.3, -1.2], [0.0, 2.0]])
    log_std = jnp.array([[-0.5, 0.2], [0.1, -1.0]])
    a = jnp.array([[0.1, -0.4], [0.9, 1.7]])
    ref = stats.norm.logpdf(a, mean, np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(pol.log_prob(mean, log_std, a), ref, rtol=1e-5)
    np.testing.assert_allclose(pol.entropy(log_std), stats.norm.entropy(0, np.exp(log_std)).sum(-1), rtol=1e-5)


def test_clipped_log_prob_is_the_censored_gaussian():
    mean = jnp.array([[0.3, -1.2, 0.5]])
    log_std = jnp.array([[-0.5, 0.2, 0.0]])
    a = jnp.array([[1.0, -1.0, 0.2]])  # upper bound, lower bound, inside
    std = np.exp(log_std[0])
    ref = (
        stats.norm.logsf(1.0, mean[0, 0], std[0])
        + stats.norm.logcdf(-1.0, mean[0, 1], std[1])
        + stats.norm.logpdf(0.2, mean[0, 2], std[2])
    )
    np.testing.assert_allclose(pol.log_prob_clipped(mean, log_std, a), [ref], rtol=1e-5)
    # the censored likelihood is a distribution: its mass inside plus its two atoms is 1
    inside, _ = integrate.quad(lambda x: stats.norm.pdf(x, 0.3, std[0]), -1, 1)
    atoms = np.exp(pol.log_prob_clipped(mean[:, :1], log_std[:, :1], jnp.array([[-1.0], [1.0]]))).sum()
    np.testing.assert_allclose(inside + atoms, 1.0, rtol=1e-5)


def test_kl_matches_quadrature_and_vanishes_at_equality():
    m0, s0, m1, s1 = [0.3, -0.5], [0.7, 1.4], [-0.2, 0.4], [1.1, 0.6]
    ref = 0.0
    for i in range(2):
        p, q = stats.norm(m0[i], s0[i]), stats.norm(m1[i], s1[i])
        ref += integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -30, 30)[0]
    got = pol.kl(jnp.array(m0), jnp.log(jnp.array(s0)), jnp.array(m1), jnp.log(jnp.array(s1)))
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    np.testing.assert_allclose(pol.kl(jnp.array(m0), jnp.log(jnp.array(s0)), jnp.array(m0), jnp.log(jnp.array(s0))), 0.0, atol=1e-7)


def test_sample_moments_and_policy_fn_in_collect():
    params = _random_policy(jax.random.PRNGKey(3), obs_dim=2)
    norm = pol.normaliser_init(2)
    obs = jnp.tile(jnp.array([[0.5, -0.2]]), (20000, 1))
    a = jax.jit(pol.sample)(params, norm, obs, jax.random.PRNGKey(4))
    mean, log_std = jax.jit(pol.policy_dist)(params, norm, obs[:1])
    np.testing.assert_allclose(a.mean(0), mean[0], atol=0.03)
    np.testing.assert_allclose(a.std(0), np.exp(log_std[0]), rtol=0.03)
    np.testing.assert_allclose(pol.mean_action(params, norm, obs[:1]), mean)

    env = PointMass(episode_length=5)
    tr = jax.jit(rollout.collect, static_argnames=("env", "policy_fn", "num_episodes", "episode_length"))(
        env, pol.policy_fn, (params, norm), jax.random.PRNGKey(5), num_episodes=3, ou_sigma=0.0
    )
    assert tr.action.shape == (3, 5, 2) and tr.obs.shape == (3, 5, 2)


def test_normaliser_running_stats_equal_the_pooled_stats():
    x1 = jax.random.normal(jax.random.PRNGKey(6), (4, 50, 3)) * jnp.array([1.0, 3.0, 0.01]) + 2.0
    x2 = jax.random.normal(jax.random.PRNGKey(7), (30, 3)) - 1.0
    floor = 1e-4
    update = jax.jit(functools.partial(pol.normaliser_update, var_floor=floor))
    norm = update(update(pol.normaliser_init(3), x1), x2)
    pooled = np.concatenate([np.asarray(x1).reshape(-1, 3), np.asarray(x2)]).astype(np.float64)
    np.testing.assert_allclose(norm.mean, pooled.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.std, np.sqrt(pooled.var(0) + floor), rtol=1e-4)
    assert float(norm.count) == 230


def test_rebase_normaliser_preserves_the_policy():
    params = _random_policy(jax.random.PRNGKey(8))
    old = pol.ObsNormaliser(jnp.array([0.1, 0.2, -0.3]), jnp.array([1.5, 0.7, 2.0]), jnp.array(5.0))
    new = pol.ObsNormaliser(jnp.array([1.0, -2.0, 0.5]), jnp.array([0.3, 4.0, 1.1]), jnp.array(9.0))
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(9), (10, 3))
    before = jax.jit(pol.policy_dist)(params, old, obs)
    after = jax.jit(lambda p: pol.policy_dist(pol.rebase_normaliser(p, old, new), new, obs))(params)
    np.testing.assert_allclose(after[0], before[0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(after[1], before[1])


def test_baseline_features_follow_rllab():
    obs = jnp.array([[[2.0], [-20.0], [0.5]]])  # [N=1, T=3, 1]; -20 is clipped to -10
    # rows: [o, o^2, t/100, (t/100)^2, (t/100)^3, 1] for t = 0, 1, 2
    expected = [
        [2.0, 4.0, 0.0, 0.0, 0.0, 1.0],
        [-10.0, 100.0, 0.01, 1e-4, 1e-6, 1.0],
        [0.5, 0.25, 0.02, 4e-4, 8e-6, 1.0],
    ]
    np.testing.assert_allclose(pol.baseline_features(obs)[0], expected, rtol=1e-6)
    assert pol.num_baseline_features(1) == 6


def test_baseline_fit_is_rllab_ridge_regression():
    obs = jax.random.normal(jax.random.PRNGKey(10), (8, 50, 4))
    feats = pol.baseline_features(obs)
    returns = jax.random.normal(jax.random.PRNGKey(11), (8, 50)) + obs[..., 0] * 3.0 + 2.0
    x = np.asarray(feats, np.float64).reshape(-1, feats.shape[-1])
    y = np.asarray(returns, np.float64).reshape(-1)
    reg = 1e-5
    ref = np.linalg.lstsq(x.T @ x + reg * np.eye(x.shape[1]), x.T @ y, rcond=None)[0]  # rllab's fit
    coeffs = jax.jit(pol.baseline_fit)(feats, returns, reg)
    np.testing.assert_allclose(pol.baseline_predict(coeffs, feats), (x @ ref).reshape(8, 50), rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(pol.baseline_predict(pol.baseline_init(4), feats), 0.0)


def test_baseline_fit_of_non_finite_data_falls_back_to_zero():
    feats = pol.baseline_features(jnp.full((1, 4, 2), jnp.nan))
    coeffs = pol.baseline_fit(feats, jnp.ones((1, 4)))
    np.testing.assert_array_equal(coeffs, 0.0)


@pytest.mark.parametrize("clipped", [False, True])
def test_trpo_objectives_at_the_old_params(clipped):
    params = _random_policy(jax.random.PRNGKey(12))
    norm = pol.normaliser_init(3)
    obs = jax.random.normal(jax.random.PRNGKey(13), (64, 3))
    action = jnp.clip(pol.sample(params, norm, obs, jax.random.PRNGKey(14)), -1, 1)
    adv = jax.random.normal(jax.random.PRNGKey(15), (64,))
    surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv, clipped_actions=clipped)
    s, k, g = jax.jit(lambda p: (surr(p), kl_fn(p), jax.grad(kl_fn)(p)))(params)
    np.testing.assert_allclose(s, adv.mean(), rtol=1e-5)  # ratio 1 everywhere
    np.testing.assert_allclose(k, 0.0, atol=1e-7)
    assert max(float(jnp.abs(l).max()) for l in jax.tree_util.tree_leaves(g)) < 1e-6
