"""TRPO against references nobody here wrote: GAE worked by hand and by scipy's ``lfilter`` (rllab's
``discount_cumsum``), the natural gradient against a dense Fisher matrix (``jax.hessian`` of the KL and the
closed-form Fisher of a Gaussian) solved by numpy, the line search on problems solved by hand."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from scipy import signal

from olbo_jax import policy as pol
from olbo_jax import trpo as T


# --- GAE ------------------------------------------------------------------------------------------
def test_gae_hand_worked():
    # gamma = 0.9, lambda = 0.5, one episode of 3 steps, no bootstrap after it (rllab):
    # delta_2 = 3 + 0.9 * 0   - 1.5 = 1.5
    # delta_1 = 2 + 0.9 * 1.5 - 1.0 = 2.35
    # delta_0 = 1 + 0.9 * 1.0 - 0.5 = 1.4
    # A_2 = 1.5, A_1 = 2.35 + 0.45 * 1.5 = 3.025, A_0 = 1.4 + 0.45 * 3.025 = 2.76125
    # R_2 = 3, R_1 = 2 + 0.9 * 3 = 4.7, R_0 = 1 + 0.9 * 4.7 = 5.23
    r = jnp.array([[1.0, 2.0, 3.0]])
    v = jnp.array([[0.5, 1.0, 1.5]])
    d = jnp.array([[0.0, 0.0, 1.0]])
    adv = T.gae_advantages(r, v, d, discount=0.9, gae_lambda=0.5)
    np.testing.assert_allclose(adv, [[2.76125, 3.025, 1.5]], rtol=1e-6)
    np.testing.assert_allclose(T.discounted_returns(r, d, discount=0.9), [[5.23, 4.7, 3.0]], rtol=1e-6)


def test_gae_cuts_at_done_and_bootstraps_when_asked():
    # two episodes of 2 steps in one row; gamma = 0.5, lambda = 1, all values 1:
    # episode 1: delta_1 = 4 + 0 - 1 = 3, delta_0 = 2 + 0.5 - 1 = 1.5, A_0 = 1.5 + 0.5 * 3 = 3
    # episode 2: delta_3 = 8 - 1 = 7,     delta_2 = 6 + 0.5 - 1 = 5.5, A_2 = 5.5 + 3.5 = 9
    r = jnp.array([2.0, 4.0, 6.0, 8.0])
    v = jnp.ones(4)
    d = jnp.array([0.0, 1.0, 0.0, 1.0])
    np.testing.assert_allclose(T.gae_advantages(r, v, d, discount=0.5, gae_lambda=1.0), [3.0, 3.0, 9.0, 7.0])
    # bootstrapping a truncation with V(s_T) = 10 adds gamma * 10 = 5 to each last delta,
    # and gamma * 5 = 2.5 to the step before it
    tv = jnp.full(4, 10.0)
    np.testing.assert_allclose(
        T.gae_advantages(r, v, d, discount=0.5, gae_lambda=1.0, terminal_value=tv), [5.5, 8.0, 11.5, 12.0]
    )


def _discount_cumsum(x, rate):
    """rllab's ``special.discount_cumsum``."""
    return signal.lfilter([1], [1, -rate], x[::-1], axis=0)[::-1]


def test_gae_matches_rllab_process_samples():
    key_r, key_v = jax.random.split(jax.random.PRNGKey(0))
    r = jax.random.normal(key_r, (3, 17))
    v = jax.random.normal(key_v, (3, 17))
    d = jnp.zeros((3, 17)).at[:, -1].set(1.0)
    gamma, lam = 0.99, 0.95
    adv = T.gae_advantages(r, v, d, discount=gamma, gae_lambda=lam)
    for i in range(3):
        vb = np.append(np.asarray(v[i], np.float64), 0.0)
        deltas = np.asarray(r[i], np.float64) + gamma * vb[1:] - vb[:-1]
        np.testing.assert_allclose(adv[i], _discount_cumsum(deltas, gamma * lam), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(
            T.discounted_returns(r, d, discount=gamma)[i], _discount_cumsum(np.asarray(r[i]), gamma), rtol=1e-4, atol=1e-5
        )
    # lambda = 1 (rllab's default): advantages are returns minus values
    adv1 = T.gae_advantages(r, v, d, discount=gamma, gae_lambda=1.0)
    np.testing.assert_allclose(adv1, T.discounted_returns(r, d, discount=gamma) - v, rtol=1e-4, atol=1e-4)
    z = T.normalise_advantages(adv)
    np.testing.assert_allclose([z.mean(), z.std()], [0.0, 1.0], atol=1e-5)


# --- a small Gaussian-policy problem --------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("obs_dim", "act_dim", "hidden", "n"))
def _problem(key, obs_dim=3, act_dim=2, hidden=(8,), n=256):
    k_init, k_obs, k_act, k_adv = jax.random.split(key, 4)
    params = pol.policy_init(k_init, obs_dim, act_dim, pol.GaussianMLPPolicy(hidden=hidden))
    params = params._replace(log_std=jnp.linspace(-0.3, 0.2, act_dim).astype(params.log_std.dtype))
    norm = pol.normaliser_init(obs_dim)
    obs = jax.random.normal(k_obs, (n, obs_dim))
    action = pol.sample(params, norm, obs, k_act)
    # advantages that favour the first action coordinate: a direction TRPO can find
    adv = T.normalise_advantages(action[:, 0] + 0.3 * jax.random.normal(k_adv, (n,)))
    return params, norm, obs, action, adv


def _to64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


def test_natural_gradient_equals_dense_fisher_solve():
    with jax.enable_x64(True):
        params, norm, obs, action, adv = _to64(_problem(jax.random.PRNGKey(1)))
        surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv, clipped_actions=False)
        flat, unravel = ravel_pytree(params)
        # cond(F + damping I) ~ 3e3 here; in floating point CG loses conjugacy and needs more than P
        # iterations for 1e-4 (P gives 1e-3, 2P gives 1e-9)
        damping, cg_iters = 1e-3, 2 * flat.size
        x, g = jax.jit(
            lambda p: T.natural_gradient(surr, kl_fn, p, damping=damping, cg_iters=cg_iters, residual_tol=0.0)
        )(params)
        fisher = np.asarray(jax.jit(jax.hessian(lambda f: kl_fn(unravel(f))))(flat))
        g_flat = np.asarray(ravel_pytree(g)[0])
        ref = np.linalg.solve(fisher + damping * np.eye(flat.size), g_flat)
        got = np.asarray(ravel_pytree(x)[0])
        assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 1e-4

        # the Hessian of the KL at the old params is the Fisher matrix of a Gaussian:
        # E_s[J_s^T diag(1/sigma^2, 2) J_s] with J_s the Jacobian of (mean(s), log_std)
        def dist_flat(f):
            mean, log_std = pol.policy_dist(unravel(f), norm, obs)
            return jnp.concatenate([mean, log_std], axis=-1)  # [n, 2 act_dim]

        jac = np.asarray(jax.jit(jax.jacfwd(dist_flat))(flat))  # [n, 2 act_dim, P]
        _, log_std = pol.policy_dist(params, norm, obs[:1])
        metric = np.concatenate([np.exp(-2 * np.asarray(log_std[0])), np.full(log_std.shape[-1], 2.0)])
        analytic = np.einsum("nip,i,niq->pq", jac, metric, jac) / obs.shape[0]
        np.testing.assert_allclose(fisher, analytic, rtol=1e-6, atol=1e-9)

        damped = fisher + damping * np.eye(flat.size)
        fvp = jax.jit(lambda v: T.fisher_vector_product(kl_fn, params, v, damping))(x)
        np.testing.assert_allclose(np.asarray(ravel_pytree(fvp)[0]), damped @ got, rtol=1e-6)


@functools.partial(jax.jit, static_argnames=("cg_iters",))
def _policy_update(params, norm, obs, action, adv, hparams, cg_iters=10):
    surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv, clipped_actions=False)
    opt = T.trpo(cg_iters=cg_iters)
    new, state, info = opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=hparams)
    return new, state, info


@jax.jit
def _from_scratch(params, new, norm, obs, action, adv):
    """KL, surrogate of ``new`` and the dense Fisher at ``params``, with the policy module's own functions."""
    m0, s0 = pol.policy_dist(params, norm, obs)
    m1, s1 = pol.policy_dist(new, norm, obs)
    ratio = jnp.exp(pol.log_prob(m1, s1, action) - pol.log_prob(m0, s0, action))
    flat, unravel = ravel_pytree(params)

    def kl_flat(f):
        mean, log_std = pol.policy_dist(unravel(f), norm, obs)
        return pol.kl(m0, s0, mean, log_std).mean()

    return pol.kl(m0, s0, m1, s1).mean(), jnp.mean(ratio * adv), jax.hessian(kl_flat)(flat)


def _two_block_case():
    """A block-diagonal quadratic KL whose blocks' curvatures differ by 1e6 (the policy's and the model's
    in OLBO's joint step), and a linear surrogate; the dense solve per block is the reference."""
    rng = np.random.default_rng(0)

    def spd(n, scale):
        q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        return (q * (scale * np.logspace(0, 1, n))) @ q.T

    a_mat, b_mat = spd(4, 1e-3), spd(6, 1e3)
    g_a, g_b = rng.normal(size=4), rng.normal(size=6)
    p0 = (jnp.zeros(4), {"w": jnp.zeros(6)})
    kl = lambda p: 0.5 * (p[0] @ jnp.asarray(a_mat) @ p[0] + p[1]["w"] @ jnp.asarray(b_mat) @ p[1]["w"])  # noqa: E731
    surr = lambda p: p[0] @ jnp.asarray(g_a) + p[1]["w"] @ jnp.asarray(g_b)  # noqa: E731
    return p0, surr, kl, (np.linalg.solve(a_mat, g_a), np.linalg.solve(b_mat, g_b))


def test_block_cg_solves_each_block_where_one_shared_cg_does_not():
    p0, surr, kl, (x_a, x_b) = _two_block_case()
    # 6 iterations: enough for each block alone (4 and 6 dimensions), not for the 10 together
    shared, _ = T.natural_gradient(surr, kl, p0, damping=0.0, cg_iters=6)
    blocked, _ = T.natural_gradient(surr, kl, p0, damping=0.0, cg_iters=6, block_cg=True)
    np.testing.assert_allclose(blocked[0], x_a, rtol=1e-3)
    np.testing.assert_allclose(blocked[1]["w"], x_b, rtol=1e-3)
    # the shared CG's small-curvature block is far from its solve (the failure block_cg mends)
    assert np.linalg.norm(np.asarray(shared[0]) - x_a) > 0.5 * np.linalg.norm(x_a)
    # the whole step: the joint KL held to max_kl, by the line search on the joint kl_fn
    opt = T.trpo(cg_iters=6, block_cg=True)
    new, _, info = jax.jit(lambda p: opt.update(opt.init(p), p, surrogate_fn=surr, kl_fn=kl))(p0)
    assert bool(info.accepted) and float(info.kl_after) <= 0.01 * (1 + 1e-5)
    with pytest.raises(TypeError, match="tuple or NamedTuple"):
        T.natural_gradient(lambda p: jnp.sum(p["w"]), lambda p: 0.5 * jnp.sum(p["w"] ** 2), {"w": jnp.zeros(2)}, block_cg=True)


def test_update_stays_in_the_trust_region_and_improves():
    params, norm, obs, action, adv = _problem(jax.random.PRNGKey(2))
    hp = T.TRPOHParams()
    new, state, info = _policy_update(params, norm, obs, action, adv, hp)
    assert bool(info.accepted) and int(state.count) == 1
    kl, surrogate, fisher = _from_scratch(params, new, norm, obs, action, adv)
    assert 1e-4 < float(kl) <= 0.01
    assert float(surrogate) > float(jnp.mean(adv))
    np.testing.assert_allclose(info.kl_after, kl, rtol=1e-4)
    np.testing.assert_allclose(info.surrogate_after, surrogate, rtol=1e-4, atol=1e-7)
    # the full step s (the accepted step over 0.8^k) sits on the quadratic model's boundary:
    # s^T (F + damping I) s / 2 = max_kl
    step = np.asarray(ravel_pytree(new)[0] - ravel_pytree(params)[0], np.float64) / 0.8 ** int(info.num_backtracks)
    damped = np.asarray(fisher, np.float64) + 1e-5 * np.eye(step.size)
    np.testing.assert_allclose(0.5 * step @ damped @ step, 0.01, rtol=1e-3)


def test_update_vmaps_over_the_kl_radius_and_compiles_once():
    params, norm, obs, action, adv = _problem(jax.random.PRNGKey(3))
    traces = []

    def run(max_kl):
        traces.append(1)  # runs only while tracing
        surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv, clipped_actions=False)
        opt = T.trpo()
        return opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=T.TRPOHParams(max_kl=max_kl))[2]

    sweep = jax.jit(jax.vmap(run))
    radii = jnp.array([0.001, 0.01, 0.05])
    info = sweep(radii)
    info2 = sweep(radii * 0.5)
    assert len(traces) == 1
    assert bool(info.accepted.all()) and bool(info2.accepted.all())
    assert bool((info.kl_after <= radii).all()) and bool((info2.kl_after <= radii * 0.5).all())
    assert float(info.kl_after[0]) < float(info.kl_after[1]) < float(info.kl_after[2])


# --- the line search on hand-solved problems -------------------------------------------------------
# Quadratic KL 0.5 |p - p0|^2: the Fisher is I, so with damping 0 the natural gradient is g itself and
# the full step is s = sqrt(2 max_kl) g / |g|, of length sqrt(0.02) = 0.1414 for max_kl = 0.01.
P0 = {"w": jnp.array([0.3, -0.2]), "b": jnp.array(0.5)}
G = {"w": jnp.array([1.0, 0.0]), "b": jnp.array(0.0)}


def _delta2(p):
    return sum(jnp.sum((a - b) ** 2) for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(P0)))


def _linear(p):
    return jnp.vdot(p["w"] - P0["w"], G["w"])


def _update(surrogate_fn, kl_fn, max_backtracks=15, line_search="sequential"):
    opt = T.trpo(max_backtracks=max_backtracks, line_search=line_search)
    hp = T.TRPOHParams(damping=0.0)
    return jax.jit(lambda p: opt.update(opt.init(p), p, surrogate_fn=surrogate_fn, kl_fn=kl_fn, hparams=hp))(P0)


@pytest.mark.parametrize("line_search", sorted(T.LINE_SEARCHES))
def test_line_search_takes_the_first_candidate_inside_the_region(line_search):
    # KL(d) = 0.5 |d|^2 + 50 |d|^4 has Hessian I at d = 0. Along ratio r of the full step, |d|^2 = 0.02 r^2:
    # r = 1:     0.01     + 50 * 4.0e-4         = 0.03     > 0.01, rejected
    # r = 0.8:   0.0064   + 50 * 4.0e-4 * 0.4096 = 0.01459 > 0.01, rejected
    # r = 0.64:  0.004096 + 50 * 4.0e-4 * 0.1678 = 0.00745 <= 0.01, taken: 2 backtracks
    kl_fn = lambda p: 0.5 * _delta2(p) + 50.0 * _delta2(p) ** 2  # noqa: E731
    new, _, info = _update(_linear, kl_fn, line_search=line_search)
    assert bool(info.accepted) and int(info.num_backtracks) == 2
    np.testing.assert_allclose(new["w"], P0["w"] + jnp.array([0.64 * np.sqrt(0.02), 0.0]), rtol=1e-5)
    np.testing.assert_allclose(new["b"], P0["b"])
    np.testing.assert_allclose(info.kl_after, 0.00745, rtol=1e-3)


@pytest.mark.parametrize(
    "surrogate_fn, kl_fn",
    [
        # every candidate worse: f(r) = |s| r - 1e4 |s|^2 r^2 < 0 for r >= 0.8^14 = 0.044 (needs r < 7e-4)
        (lambda p: _linear(p) - 1e4 * _delta2(p), lambda p: 0.5 * _delta2(p)),
        # every candidate outside the region: 0.5 |d|^2 + 1e9 |d|^4 > 0.01 down to r = 0.044
        (_linear, lambda p: 0.5 * _delta2(p) + 1e9 * _delta2(p) ** 2),
        # a surrogate that is not finite away from P0
        (lambda p: _linear(p) + jnp.where(_delta2(p) > 0, jnp.nan, 0.0), lambda p: 0.5 * _delta2(p)),
    ],
    ids=["worse", "outside", "nan"],
)
@pytest.mark.parametrize("line_search", sorted(T.LINE_SEARCHES))
def test_no_acceptable_candidate_keeps_the_params(surrogate_fn, kl_fn, line_search):
    new, state, info = _update(surrogate_fn, kl_fn, line_search=line_search)
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(P0)):
        np.testing.assert_array_equal(a, b)
    assert not bool(info.accepted) and int(info.num_backtracks) == 15 and int(state.count) == 1
    assert float(info.kl_after) == 0.0 and float(info.surrogate_after) == float(info.surrogate_before)


def test_the_line_search_stops_where_trying_every_candidate_would_choose():
    """Against the search that evaluates all candidates then takes the first acceptable (the one before the
    early stop, kept in benchmarks/joint_step.py), under vmap over runs that stop at different candidates:
    KL(r) = 0.01 c r^2 along the step, so run c is accepted at the least k with c 0.8^(2k) <= 1."""
    from benchmarks.joint_step import _reference_line_search

    scales = jnp.array([0.5, 3.0, 40.0, 1e12])  # accepted at k = 0, 3, 9; never (k = 15)

    def search(fn, c):
        kl_fn = lambda p: 0.01 * c * jnp.sum(p["w"] ** 2)  # noqa: E731
        surrogate_fn = lambda p: jnp.sum(p["w"])  # noqa: E731
        params, step = {"w": jnp.zeros(2)}, {"w": jnp.array([1.0, 0.0])}
        return fn(surrogate_fn, kl_fn, params, step, jnp.float32(0.0), max_kl=0.01, backtrack_ratio=0.8, max_backtracks=15)

    old = jax.jit(jax.vmap(functools.partial(search, _reference_line_search)))(scales)
    for fn in T.LINE_SEARCHES.values():
        new = jax.jit(jax.vmap(functools.partial(search, fn)))(scales)
        assert [int(k) for k in new[2]] == [0, 3, 9, 15] == [int(k) for k in old[2]]
        for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(old)):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("discount, gae_lambda", [(0.99, 1.0), (0.97, 0.95)])
def test_gae_and_returns_in_one_scan_are_the_two_apart_to_the_bit(discount, gae_lambda):
    reward = jax.random.normal(jax.random.PRNGKey(0), (6, 30))
    value = jax.random.normal(jax.random.PRNGKey(1), (6, 30))
    done = jnp.zeros((6, 30)).at[:, -1].set(1.0).at[2, 11].set(1.0)  # an episode ending mid-row too
    hp = dict(discount=jnp.float32(discount), gae_lambda=jnp.float32(gae_lambda))
    apart = jax.jit(lambda r, v, d, hp: (T.gae_advantages(r, v, d, **hp), T.discounted_returns(r, d, discount=hp["discount"])))
    fused = jax.jit(lambda r, v, d, hp: T.gae_and_returns(r, v, d, **hp))
    for a, b in zip(apart(reward, value, done, hp), fused(reward, value, done, hp)):
        np.testing.assert_array_equal(a, b)
