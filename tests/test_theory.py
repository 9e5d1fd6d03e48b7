"""Exact checks of sections 3-4 and appendices A-D of the paper on small finite MDPs.

All arithmetic is float64 inside ``jax.enable_x64(True)`` (set per test, never globally). Random
instances are seeded; each check runs over a batch of instances with ``jax.vmap``. References are
independent of olbo_jax.theory where they can be: truncated power series, hand-worked numbers.

Findings documented here (tests that pin a counterexample to the paper as printed):
  * Corollary D.7 without sqrt(2): ``test_corollary_d7_as_printed_fails``.
  * Proposition 4.2 without L on the 2 kappa^2 delta B term: ``test_prop_4_2_as_printed_fails``.
  * Lemma C.4, eq. (C.7), as printed: ``test_lemma_c4_as_printed_fails``.
  * Proposition 4.1 for stochastic models with the mean next embedding as "M(s, a)":
    ``test_prop_4_1_mean_embedding_stochastic_counterexample``.
Proposition 4.4 held on every instance tried, with either reading of the measure in d_KL.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import theory as T


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


SHAPES = [(3, 2), (4, 3), (6, 2)]
BATCH = 48
TOL = 1e-10


def _dirichlet(rng, shape, n, alpha=0.5):
    return rng.dirichlet(np.full(n, alpha), size=shape)


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _batch(seed, s, a, b=BATCH):
    """A batch of b random MDPs: real model, estimated model, rewards, mu, gamma, pi_ref, pi."""
    rng = np.random.default_rng(seed)
    m_star = _dirichlet(rng, (b, s, a), s)
    mix = rng.uniform(0.0, 1.0, size=(b, 1, 1, 1))
    m_hat = mix * m_star + (1 - mix) * _dirichlet(rng, (b, s, a), s)
    reward = rng.normal(size=(b, s, a))
    mu = _dirichlet(rng, (b,), s, alpha=1.0)
    gamma = rng.choice([0.5, 0.9, 0.99], size=b)
    pi_ref = _softmax(2.0 * rng.normal(size=(b, s, a)))
    scale = rng.choice([0.03, 0.3, 1.0, 3.0], size=(b, 1, 1))
    pi = _softmax(np.log(pi_ref) + scale * rng.normal(size=(b, s, a)))
    return {k: jnp.asarray(v) for k, v in dict(
        m_star=m_star, m_hat=m_hat, reward=reward, mu=mu, gamma=gamma, pi_ref=pi_ref, pi=pi).items()}


def _deterministic_batch(seed, s, a, d, b=BATCH):
    """Random deterministic models (one-hot tables) with a state embedding phi [s, d]."""
    rng = np.random.default_rng(seed)
    base = _batch(seed + 1000, s, a, b)
    nxt_star = rng.integers(0, s, size=(b, s, a))
    # M^ agrees with M* on a random subset of (s, a), so errors vary in size.
    agree = rng.uniform(size=(b, s, a)) < 0.5
    nxt_hat = np.where(agree, nxt_star, rng.integers(0, s, size=(b, s, a)))
    base["m_star"] = jax.vmap(lambda n: T.deterministic_model(n, s))(jnp.asarray(nxt_star))
    base["m_hat"] = jax.vmap(lambda n: T.deterministic_model(n, s))(jnp.asarray(nxt_hat))
    base["phi"] = jnp.asarray(rng.normal(size=(b, s, d)))
    return base


def _series_values(policy, model, reward, gamma, steps=4000):
    """sum_t gamma^t P^t r by iteration, a reference that does not use a linear solve."""
    p = np.einsum("sa,sat->st", policy, model)
    r = (policy * reward).sum(-1)
    v, term = np.zeros_like(r), r.copy()
    for t in range(steps):
        v += gamma**t * term
        term = p @ term
    return v


def _series_rho(policy, model, mu, gamma, steps=4000):
    p = np.einsum("sa,sat->st", policy, model)
    rho, dist = np.zeros_like(mu), mu.copy()
    for t in range(steps):
        rho += (1 - gamma) * gamma**t * dist
        dist = dist @ p
    return rho


# ----------------------------------------------------------------------------------------------
# Section 2.


def test_values_float64_and_match_power_series():
    b = _batch(0, 4, 3, b=3)
    for i in range(3):
        pol, m, r, mu, g = (np.asarray(b[k][i]) for k in ("pi", "m_star", "reward", "mu", "gamma"))
        g = min(float(g), 0.9)  # keep the series short
        v = T.state_values(b["pi"][i], b["m_star"][i], b["reward"][i], g)
        rho = T.discounted_state_distribution(b["pi"][i], b["m_star"][i], b["mu"][i], g)
        assert v.dtype == jnp.float64 and rho.dtype == jnp.float64
        np.testing.assert_allclose(v, _series_values(pol, m, r, g), rtol=0, atol=1e-12)
        np.testing.assert_allclose(rho, _series_rho(pol, m, mu, g), rtol=0, atol=1e-12)
        np.testing.assert_allclose(jnp.sum(rho), 1.0, atol=1e-14)
        np.testing.assert_allclose(T.value(b["pi"][i], b["m_star"][i], b["reward"][i], b["mu"][i], g),
                                   mu @ _series_values(pol, m, r, g), atol=1e-12)


def test_value_hand_worked():
    # Two states, one action: s0 -> s1 (reward 1), s1 -> s1 (reward 0); gamma = 0.5, mu = s0.
    # V(s1) = 0, V(s0) = 1; rho = (1 - g) [1, g + g^2 + ...] = [0.5, 0.5].
    model = jnp.array([[[0.0, 1.0]], [[0.0, 1.0]]])
    pol = jnp.ones((2, 1))
    reward = jnp.array([[1.0], [0.0]])
    np.testing.assert_allclose(T.state_values(pol, model, reward, 0.5), [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(T.discounted_state_distribution(pol, model, jnp.array([1.0, 0.0]), 0.5),
                               [0.5, 0.5], atol=1e-15)
    assert T.kappa(0.5) == 1.0


def test_kl_and_chi2_hand_worked():
    p, q = jnp.array([0.5, 0.5]), jnp.array([0.6, 0.4])
    # KL = 0.5 ln(5/6) + 0.5 ln(5/4) = 0.5 ln(25/24); chi2(p, q) = 0.01/0.6 + 0.01/0.4.
    np.testing.assert_allclose(T.kl_divergence(p, q), 0.5 * np.log(25 / 24), rtol=1e-14)
    np.testing.assert_allclose(T.chi2_divergence(p, q), 0.01 / 0.6 + 0.01 / 0.4, rtol=1e-14)
    assert T.kl_divergence(p, p) == 0.0


def _rounded_copies(seed, n=50, s=4, a=3):
    """n pairs (pi, pi_ref) equal up to rounding: pi_ref is pi renormalised through exp and log."""
    rng = np.random.default_rng(seed)
    pi = _softmax(2.0 * rng.normal(size=(n, s, a)))
    pi_ref = np.exp(np.log(pi))
    pi_ref /= pi_ref.sum(-1, keepdims=True)
    rho = rng.dirichlet(np.ones(s), size=n)
    return jnp.asarray(pi), jnp.asarray(pi_ref), jnp.asarray(rho)


def test_d_kl_of_policies_equal_up_to_rounding_is_zero():
    """d_KL(pi, pi_ref) is 0 in math; it was NaN on 32 of these 50 pairs (16 the other way
    round), the KL rounding to -2.7e-16, and 1e-8 (the root of the rounding error) on the others."""
    pi, pi_ref, rho = _rounded_copies(80)
    assert 0 < np.max(np.abs(pi - pi_ref)) <= 1e-15  # they differ, by rounding only
    for p, q in ((pi, pi_ref), (pi_ref, pi)):
        d = jax.vmap(T.d_kl)(p, q, rho)
        assert np.all(np.isfinite(d)) and np.all(d <= 1e-12)
        for form in ("pinsker", "paper"):
            bound = jax.vmap(lambda x, y, r: T.rho_l1_bound(x, y, r, 0.9, form))(p, q, rho)
            assert np.all(np.isfinite(bound)) and np.all(bound <= 1e-12)
        assert np.all(T.kl_divergence(p, q) >= 0)


def test_kl_divergence_matches_scipy_with_zero_probabilities():
    """KL against scipy's rel_entr (an independent reference), with zeros (deterministic rows), a
    denormal probability against a large one, and q = 0 < p (an infinite KL)."""
    from scipy.special import rel_entr

    rng, p, q = _random_distributions(80, 4, 500, alpha=0.3)
    p, q = np.array(p), np.array(q)
    p[:100, 1:] = 0.0  # deterministic p: probabilities 1 and 0
    p[:100, 0] = 1.0
    q[50:150, 2] = 0.0  # q = 0 where p = 0 (finite) and where p > 0 (infinite)
    q[50:150] /= q[50:150].sum(-1, keepdims=True)
    p[150:200] = np.array([1e-320, 0.3, 0.3, 0.4 - 1e-320])
    p[200:250], q[200:250] = [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]
    ref = rel_entr(p, q).sum(-1)
    got = np.asarray(T.kl_divergence(jnp.asarray(p), jnp.asarray(q)))
    assert np.isinf(ref).sum() > 50
    np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
    finite = np.isfinite(ref)
    np.testing.assert_allclose(got[finite], ref[finite], rtol=1e-12, atol=1e-15)


def test_d_kl_and_chi2_skip_states_of_probability_zero():
    """0 * inf = 0 in an expectation: deterministic policies that differ only at unvisited states.

    s0 -a0-> s0, -a1-> s1; s1 -a0-> s2, -a1-> s1; s2 absorbing; mu = s0. pi and pi' take a0 at s0, so
    rho^pi = rho^{pi'} = (1, 0, 0); at s1 pi takes a0 and pi' a1: KL(pi(.|s1), pi'(.|s1)) = inf and
    chi^2 of the kernels' rows at s1 is inf, with weight 0. d_KL = 0, chi^2_rho = 0, the bounds of
    Corollary D.7 are 0 (and tight: ||rho^pi - rho^{pi'}||_1 = 0). These were NaN.
    """
    m = T.deterministic_model(jnp.array([[0, 1], [2, 1], [2, 2]]), 3)
    mu, g = jnp.array([1.0, 0.0, 0.0]), 0.9
    pi = jnp.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    pi2 = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    rho, rho2 = (T.discounted_state_distribution(p, m, mu, g) for p in (pi, pi2))
    np.testing.assert_array_equal(rho, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(rho2, [1.0, 0.0, 0.0])
    assert np.isinf(T.kl_divergence(pi, pi2)[1])
    assert T.d_kl(pi, pi2, rho) == 0.0 and T.d_kl(pi2, pi, rho2) == 0.0
    for form in ("tv", "pinsker", "paper"):
        assert T.rho_l1_bound(pi, pi2, rho, g, form) == 0.0
    p, p2 = T.state_kernel(pi, m), T.state_kernel(pi2, m)
    assert np.isinf(T.chi2_divergence(p2, p)[1])
    assert T.chi2_transition(p2, p, rho) == 0.0
    # Where the state is visited the infinities stay: mu = s1.
    assert np.isinf(T.d_kl(pi, pi2, jnp.array([0.0, 1.0, 0.0])))


# ----------------------------------------------------------------------------------------------
# Lemma 4.3 (telescoping), with the measure and sign that make it an identity.


@pytest.mark.parametrize("s,a", SHAPES)
def test_lemma_4_3_identity(s, a):
    b = _batch(1, s, a)
    args = (b["pi"], b["m_hat"], b["m_star"], b["reward"], b["mu"], b["gamma"])
    lhs = jax.vmap(T.value)(b["pi"], b["m_hat"], b["reward"], b["mu"], b["gamma"]) - jax.vmap(T.value)(
        b["pi"], b["m_star"], b["reward"], b["mu"], b["gamma"])
    rhs = jax.vmap(T.telescoping_rhs)(*args)
    np.testing.assert_allclose(rhs, lhs, rtol=0, atol=TOL)
    assert np.max(np.abs(lhs)) > 1e-2  # the instances are not trivial

    # The measure matters: rho^{pi, M^} in place of rho^{pi, M*} breaks the identity.
    def wrong_measure(pi, mh, ms, r, mu, g):
        rho = T.discounted_state_distribution(pi, mh, mu, g)
        return T.kappa(g) * rho @ T.g_state(pi, T.g_function(pi, mh, ms, r, g))

    assert np.max(np.abs(jax.vmap(wrong_measure)(*args) - lhs)) > 1e-3


# ----------------------------------------------------------------------------------------------
# Propositions 4.1 and 4.2 (norm-based bounds).


@pytest.mark.parametrize("s,a,ord_", [(3, 2, 1), (4, 3, 2), (6, 2, np.inf), (3, 2, 2)])
def test_prop_4_1_deterministic(s, a, ord_):
    b = _deterministic_batch(2, s, a, d=2)

    def check(pi, mh, ms, r, mu, g, phi):
        v_hat = T.state_values(pi, mh, r, g)
        lip = T.lipschitz_constant(v_hat, phi, ord=ord_)
        lhs = jnp.abs(T.value(pi, mh, r, mu, g) - T.value(pi, ms, r, mu, g))
        rho = T.discounted_state_distribution(pi, ms, mu, g)
        err = T.prediction_error(phi, mh, ms, ord=ord_)
        return lhs, T.norm_bound(pi, err, rho, g, lip)

    lhs, rhs = jax.vmap(check)(b["pi"], b["m_hat"], b["m_star"], b["reward"], b["mu"], b["gamma"], b["phi"])
    assert np.all(lhs <= rhs + TOL)
    # With half the true Lipschitz constant the bound fails on some instance: L matters.
    assert np.any(lhs > 0.5 * rhs + TOL)


def test_lipschitz_constant_hand_worked():
    # V = [0, 1, 3] at phi = 0, 1, 2: slopes 1, 2, 1.5 -> L = 2.
    np.testing.assert_allclose(
        T.lipschitz_constant(jnp.array([0.0, 1.0, 3.0]), jnp.array([[0.0], [1.0], [2.0]])), 2.0)


def test_lipschitz_constant_with_a_zero_norm_difference():
    """Two states at one embedding: with equal values they constrain no L (was 0 / 0 = NaN), with
    unequal ones no L holds (inf). Reference: the definition (4.1) by brute force over the pairs."""
    # V = [2, 2, 0, 5] at phi = 0, 0, 1, 3: slopes 2, 2, 1, 1, 2.5 -> L = 2.5.
    phi = jnp.array([[0.0], [0.0], [1.0], [3.0]])
    np.testing.assert_allclose(T.lipschitz_constant(jnp.array([2.0, 2.0, 0.0, 5.0]), phi), 2.5, rtol=1e-15)
    assert np.isinf(T.lipschitz_constant(jnp.array([2.0, 1.0, 0.0, 5.0]), phi))
    rng = np.random.default_rng(80)
    for _ in range(20):
        base = rng.normal(size=(4, 2))
        phi = base[rng.integers(0, 4, size=7)]  # 7 states on 4 points: repeated rows
        v = np.sin(phi @ np.array([1.0, -2.0]))  # a function of phi: equal on repeated rows
        pairs = [(i, j) for i in range(7) for j in range(7) if np.any(phi[i] != phi[j])]
        ref = max(abs(v[i] - v[j]) / np.linalg.norm(phi[i] - phi[j]) for i, j in pairs)
        np.testing.assert_allclose(T.lipschitz_constant(jnp.asarray(v), jnp.asarray(phi)), ref, rtol=1e-13)


@pytest.mark.parametrize("s,a", SHAPES)
def test_prop_4_1_stochastic_with_coupling_error(s, a):
    b = _batch(3, s, a)
    phi = jnp.asarray(np.random.default_rng(3).normal(size=(BATCH, s, 2)))

    def check(pi, mh, ms, r, mu, g, phi):
        lip = T.lipschitz_constant(T.state_values(pi, mh, r, g), phi)
        lhs = jnp.abs(T.value(pi, mh, r, mu, g) - T.value(pi, ms, r, mu, g))
        rho = T.discounted_state_distribution(pi, ms, mu, g)
        return lhs, T.norm_bound(pi, T.coupling_prediction_error(phi, mh, ms), rho, g, lip)

    lhs, rhs = jax.vmap(check)(b["pi"], b["m_hat"], b["m_star"], b["reward"], b["mu"], b["gamma"], phi)
    assert np.all(lhs <= rhs + TOL)


def test_prop_4_1_mean_embedding_stochastic_counterexample():
    """Finding: Prop. 4.1 is for deterministic models; the mean next embedding is not enough.

    phi = -1, 0, 1. M^ moves to s0 or s2 with probability 1/2 each, M* moves to s1. The expected
    next embeddings agree (error 0, right side 0) but the values differ: V^{pi,M^} visits the
    rewarding states s0 and s2, V^{pi,M*} sits in s1 forever (reward 0), so the left side is 1.
    """
    model_hat = jnp.tile(jnp.array([0.5, 0.0, 0.5]), (3, 1, 1))
    model_star = jnp.tile(jnp.array([0.0, 1.0, 0.0]), (3, 1, 1))
    reward = jnp.array([[1.0], [0.0], [1.0]])
    pol, mu, g = jnp.ones((3, 1)), jnp.array([0.0, 1.0, 0.0]), 0.5
    phi = jnp.array([[-1.0], [0.0], [1.0]])
    lip = T.lipschitz_constant(T.state_values(pol, model_hat, reward, g), phi)
    rho = T.discounted_state_distribution(pol, model_star, mu, g)
    # V^{M^}(s1) = 0 + g * (V(s0) + V(s2)) / 2 with V(s0) = V(s2) = 1 / (1 - g) = 2 -> 1; V^{M*} = 0.
    lhs = T.value(pol, model_hat, reward, mu, g) - T.value(pol, model_star, reward, mu, g)
    np.testing.assert_allclose(lhs, 1.0, atol=1e-14)
    assert T.norm_bound(pol, T.prediction_error(phi, model_hat, model_star), rho, g, lip) == 0.0
    assert T.norm_bound(pol, T.coupling_prediction_error(phi, model_hat, model_star), rho, g, lip) >= lhs


@pytest.mark.parametrize("s,a", SHAPES)
def test_prop_4_2_with_lipschitz_factor(s, a):
    b = _deterministic_batch(4, s, a, d=3)

    def check(pi, pref, mh, ms, r, mu, g, phi):
        lip = T.lipschitz_constant(T.state_values(pi, mh, r, g), phi)
        lhs = T.value(pi, mh, r, mu, g) - T.value(pi, ms, r, mu, g)
        rho_ref = T.discounted_state_distribution(pref, ms, mu, g)
        rho_pi = T.discounted_state_distribution(pi, ms, mu, g)
        radius = jnp.max(jnp.linalg.norm(phi, axis=-1))
        err = T.prediction_error(phi, mh, ms)
        # delta = d_KL under rho^pi (eq. (4.3)) and under rho^{pi_ref} (the proofs' reading).
        return lhs, jnp.stack([T.norm_bound_kl(pi, err, rho_ref, g, lip, T.d_kl(pi, pref, rho), radius)
                               for rho in (rho_pi, rho_ref)])

    lhs, rhs = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_hat"], b["m_star"], b["reward"], b["mu"],
                               b["gamma"], b["phi"])
    assert np.all(lhs[:, None] <= rhs + TOL)


def _prop_4_2_instance(c):
    """s0 -a0-> s1, -a1-> s2; M* keeps s1, M^ sends s1 to s3 (reward c); s2, s3 absorbing."""
    g, s = 0.9, 4
    m_star = T.deterministic_model(jnp.array([[1, 2], [1, 1], [2, 2], [3, 3]]), s)
    m_hat = T.deterministic_model(jnp.array([[1, 2], [3, 3], [2, 2], [3, 3]]), s)
    reward = jnp.zeros((s, 2)).at[3].set(c)
    mu = jnp.array([1.0, 0.0, 0.0, 0.0])
    phi = jnp.array([[3.645], [8.1], [0.0], [10.0]])
    pi = jnp.array([[0.5, 0.5], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    pi_ref = jnp.array([[0.1, 0.9], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    return g, m_star, m_hat, reward, mu, phi, pi, pi_ref


def test_prop_4_2_as_printed_fails():
    """Finding: eq. (4.4) as printed, kappa L E||.|| + 2 kappa^2 delta B, fails at large reward scale.

    Its second term does not scale with the rewards while the left side does; the proof in
    appendix B gives 2 kappa^2 delta B L, which holds (checked here and above).
    """
    for c, printed_holds in [(1.0, True), (1000.0, False)]:
        g, m_star, m_hat, reward, mu, phi, pi, pi_ref = _prop_4_2_instance(c)
        lip = T.lipschitz_constant(T.state_values(pi, m_hat, reward, g), phi)
        lhs = T.value(pi, m_hat, reward, mu, g) - T.value(pi, m_star, reward, mu, g)
        rho_pi = T.discounted_state_distribution(pi, m_star, mu, g)
        rho_ref = T.discounted_state_distribution(pi_ref, m_star, mu, g)
        delta = T.d_kl(pi, pi_ref, rho_pi)
        radius = jnp.max(jnp.abs(phi))
        err = T.prediction_error(phi, m_hat, m_star)
        printed = T.norm_bound(pi, err, rho_ref, g, lip) + 2 * T.kappa(g) ** 2 * delta * radius
        # lhs = kappa rho^pi(s1) G(s1) = 9 * 0.45 * (V^(s3) - V^(s1)) = 4.05 c.
        np.testing.assert_allclose(lhs, 4.05 * c, rtol=1e-12)
        assert bool(lhs <= printed) == printed_holds
        assert lhs <= T.norm_bound_kl(pi, err, rho_ref, g, lip, delta, radius)
        assert lhs <= T.norm_bound(pi, err, rho_pi, g, lip)  # Prop. 4.1 holds


# ----------------------------------------------------------------------------------------------
# Proposition 4.4 and (R2).


def _prop_4_4_margins(b, measure):
    def check(pi, pref, mh, ms, r, mu, g):
        rho = T.discounted_state_distribution(pi if measure == "pi" else pref, ms, mu, g)
        delta = T.d_kl(pi, pref, rho)
        gap = T.value(pi, ms, r, mu, g) - T.value(pi, mh, r, mu, g)  # V* - V^
        rho_ref = T.discounted_state_distribution(pref, ms, mu, g)
        eps_1, eps_max = T.epsilons(T.g_state(pi, T.g_function(pi, mh, ms, r, g)), rho_ref)
        d_g = T.discrepancy_g_bound(pi, pref, mh, ms, r, mu, g, delta)
        k = T.kappa(g)
        return gap, d_g, k * eps_1, k**2 * delta * eps_max

    return jax.vmap(check)(b["pi"], b["pi_ref"], b["m_hat"], b["m_star"], b["reward"], b["mu"], b["gamma"])


@pytest.mark.parametrize("s,a,measure", [(3, 2, "pi"), (4, 3, "pi"), (6, 2, "pi"), (4, 3, "ref"),
                                          (6, 2, "ref")])
def test_prop_4_4(s, a, measure):
    gap, d_g, first, second = _prop_4_4_margins(_batch(5, s, a), measure)
    np.testing.assert_allclose(d_g, first + second, rtol=1e-12, atol=1e-14)
    # (R1): V^{pi,M*} >= V^{pi,M^} - D^G with delta = d_KL(pi, pi_ref).
    assert np.all(gap + d_g >= -TOL)
    # Holds even with the second term divided by sqrt(2): the factor lost in Corollary D.7 is
    # recovered because |G| >= 0 needs only the total variation, half of the l1 distance.
    assert np.all(gap + first + second / np.sqrt(2) >= -TOL)
    # The second term is needed: kappa * eps_1 alone fails on some instances.
    assert np.any(gap + first < -1e-6)


def test_prop_4_4_tight_family():
    """Two-armed start state, absorbing arms, M^ wrong only in arm s1: a near-tight family."""
    g, s = 0.9, 3
    m_star = T.deterministic_model(jnp.array([[1, 2], [1, 1], [2, 2]]), s)
    m_hat = T.deterministic_model(jnp.array([[1, 2], [2, 2], [2, 2]]), s)
    reward = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    mu = jnp.array([1.0, 0.0, 0.0])
    ratios = []
    for p in np.linspace(0.05, 0.95, 7):
        for q in np.linspace(0.05, 0.95, 7):
            pi = jnp.array([[p, 1 - p], [1.0, 0.0], [1.0, 0.0]])
            pref = jnp.array([[q, 1 - q], [1.0, 0.0], [1.0, 0.0]])
            rho = T.discounted_state_distribution(pi, m_star, mu, g)
            delta = T.d_kl(pi, pref, rho)
            d_g = T.discrepancy_g_bound(pi, pref, m_hat, m_star, reward, mu, g, delta)
            excess = T.value(pi, m_hat, reward, mu, g) - T.value(pi, m_star, reward, mu, g)
            assert excess <= d_g + TOL
            ratios.append(float(excess / d_g) if d_g > 0 else 0.0)
    assert max(ratios) > 0.5  # the family does come close to the bound


@pytest.mark.parametrize("s,a", SHAPES)
def test_r2_discrepancies_vanish_for_true_model(s, a):
    b = _batch(6, s, a)
    d_g = jax.vmap(T.discrepancy_g_bound, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
        b["pi"], b["pi_ref"], b["m_star"], b["m_star"], b["reward"], b["mu"], b["gamma"], 0.3)
    assert np.all(d_g == 0.0)
    phi = jnp.asarray(np.random.default_rng(6).normal(size=(s, 2)))
    assert np.all(jax.vmap(T.prediction_error, in_axes=(None, 0, 0))(phi, b["m_star"], b["m_star"]) == 0.0)
    # ... and they do not vanish for M^ != M*.
    d_hat = jax.vmap(T.discrepancy_g_bound, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
        b["pi"], b["pi_ref"], b["m_hat"], b["m_star"], b["reward"], b["mu"], b["gamma"], 0.3)
    assert np.all(d_hat >= 0.0) and np.mean(d_hat > 0.0) > 0.9


# ----------------------------------------------------------------------------------------------
# Theorem 3.1: Algorithm 1, exactly.


def _policy_grid(s, probs):
    """All [S, 2] policies with pi(a0 | s) in probs for every s: [len(probs)**S, S, 2]."""
    mesh = np.stack(np.meshgrid(*([np.asarray(probs)] * s), indexing="ij"), -1).reshape(-1, s)
    return jnp.asarray(np.stack([mesh, 1 - mesh], -1))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_theorem_3_1_monotone(seed):
    rng = np.random.default_rng(100 + seed)
    s, a, gamma, delta = 3, 2, 0.9, 0.15
    m_star = _dirichlet(rng, (s, a), s)
    family = [m_star] + [w * m_star + (1 - w) * _dirichlet(rng, (s, a), s) for w in (0.3, 0.6, 0.9)]
    models = jnp.asarray(np.stack(family)[rng.permutation(4)])
    policies = _policy_grid(s, [0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95])
    reward = jnp.asarray(rng.normal(size=(s, a)))
    mu = jnp.asarray(_dirichlet(rng, (), s, alpha=1.0))
    true_all = jax.vmap(lambda p: T.value(p, jnp.asarray(m_star), reward, mu, gamma))(policies)
    init = int(jnp.argmin(true_all))
    trace = T.algorithm1(policies, models, jnp.asarray(m_star), reward, mu, gamma, delta, init, 6)
    assert trace.true_value.dtype == jnp.float64
    chosen = policies[trace.policy_index]
    for prev, nxt in zip(chosen[:-1], chosen[1:]):  # (3.4), with d_KL under rho^{pi} (eq. (4.3))
        rho = T.discounted_state_distribution(nxt, jnp.asarray(m_star), mu, gamma)
        assert T.d_kl(nxt, prev, rho) <= delta + 1e-12
    assert np.all(np.diff(np.asarray(trace.true_value)) >= -TOL)
    # Each objective is a lower bound on the true value of the chosen policy (R1) and at least
    # the previous true value (via (pi_k, M*) and (R2)): the two inequalities of the proof.
    assert np.all(np.asarray(trace.objective) <= np.asarray(trace.true_value[1:]) + TOL)
    assert np.all(np.asarray(trace.objective) >= np.asarray(trace.true_value[:-1]) - TOL)
    assert trace.true_value[-1] > trace.true_value[0] + 1e-3  # it does improve from the worst policy


def test_algorithm1_without_discrepancy_can_decrease():
    """Control: pure optimism (D = 0) picks a lying model and the true value drops.

    s0: a0 stays (reward 1), a1 goes to the dead end s1 (reward 0). The family also holds a model in
    which a1 leads to s2 (reward 2 forever), a state M* never reaches.
    """
    s, gamma = 3, 0.9
    m_star = T.deterministic_model(jnp.array([[0, 1], [1, 1], [2, 2]]), s)
    m_lie = T.deterministic_model(jnp.array([[0, 2], [1, 1], [2, 2]]), s)
    models = jnp.stack([m_star, m_lie])
    reward = jnp.array([[1.0, 0.0], [0.0, 0.0], [2.0, 2.0]])
    mu = jnp.array([1.0, 0.0, 0.0])
    probs = jnp.array([0.1, 0.3, 0.5, 0.7, 0.9])
    policies = jnp.stack([jnp.array([[p, 1 - p], [0.5, 0.5], [0.5, 0.5]]) for p in probs])
    init = 4  # pi(a0 | s0) = 0.9, the best policy under M*
    opt = T.algorithm1(policies, models, m_star, reward, mu, gamma, 10.0, init, 3, use_discrepancy=False)
    assert np.any(np.diff(np.asarray(opt.true_value)) < -1e-3)
    olbo = T.algorithm1(policies, models, m_star, reward, mu, gamma, 10.0, init, 3)
    assert np.all(np.diff(np.asarray(olbo.true_value)) >= -TOL)


# ----------------------------------------------------------------------------------------------
# Appendix D: Corollary D.7, Claim D.6, Theorems D.2, D.4, D.5.


@pytest.mark.parametrize("s,a", SHAPES)
def test_corollary_d7(s, a):
    b = _batch(7, s, a)

    def check(pi, pref, ms, mu, g):
        rho_pi = T.discounted_state_distribution(pi, ms, mu, g)
        rho_ref = T.discounted_state_distribution(pref, ms, mu, g)
        lhs = jnp.sum(jnp.abs(rho_pi - rho_ref))
        return (lhs, T.rho_l1_bound(pi, pref, rho_pi, g, "tv"), T.rho_l1_bound(pi, pref, rho_pi, g, "pinsker"),
                T.rho_l1_bound(pi, pref, rho_ref, g, "tv"), T.rho_l1_bound(pref, pi, rho_ref, g, "pinsker"))

    lhs, *bounds = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_star"], b["mu"], b["gamma"])
    for bound in bounds:
        assert np.all(lhs <= bound + TOL)


def test_corollary_d7_as_printed_fails():
    """Finding: (D.13) without sqrt(2) is false; the last step of (D.14) needs Pinsker.

    s0 -a0-> s1, -a1-> s2, both absorbing; pi(a0|s0) = 0.5, pi'(a0|s0) = 0.6, gamma = 0.9, mu = s0.
    rho(s0) = 0.1 for both, rho(s1) = 0.9 * 0.5 vs 0.9 * 0.6: ||rho - rho'||_1 = 2 * 0.09 = 0.18.
    Printed bound: kappa * 0.1 * sqrt(KL) = 0.9 * sqrt(0.5 ln(25/24)) = 0.12858 < 0.18.
    """
    m = T.deterministic_model(jnp.array([[1, 2], [1, 1], [2, 2]]), 3)
    mu, g = jnp.array([1.0, 0.0, 0.0]), 0.9
    pi = jnp.array([[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]])
    pi2 = jnp.array([[0.6, 0.4], [1.0, 0.0], [1.0, 0.0]])
    rho, rho2 = (T.discounted_state_distribution(p, m, mu, g) for p in (pi, pi2))
    lhs = jnp.sum(jnp.abs(rho - rho2))
    np.testing.assert_allclose(lhs, 0.18, atol=1e-14)
    np.testing.assert_allclose(T.rho_l1_bound(pi, pi2, rho, g, "paper"), 0.9 * np.sqrt(0.5 * np.log(25 / 24)),
                               rtol=1e-13)
    assert lhs > T.rho_l1_bound(pi, pi2, rho, g, "paper")
    assert lhs > T.rho_l1_bound(pi2, pi, rho2, g, "paper")  # either direction, either measure
    np.testing.assert_allclose(T.rho_l1_bound(pi, pi2, rho, g, "tv"), lhs, atol=1e-14)  # tight
    assert lhs <= T.rho_l1_bound(pi, pi2, rho, g, "pinsker")


@pytest.mark.parametrize("s,a", SHAPES)
def test_claim_d6(s, a):
    b = _batch(8, s, a)

    def check(pi, pref, ms, mu, g):
        p, p2 = T.state_kernel(pref, ms), T.state_kernel(pi, ms)
        d, d2 = T.discounted_occupancy(p, mu, g), T.discounted_occupancy(p2, mu, g)
        return jnp.sum(jnp.abs(d - d2)), T.claim_d6_bound(p, p2, mu, g)

    lhs, rhs = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_star"], b["mu"], b["gamma"])
    assert np.all(lhs <= rhs + TOL)


def _random_distributions(seed, n, k, alpha=0.7):
    rng = np.random.default_rng(seed)
    return rng, jnp.asarray(rng.dirichlet(np.full(n, alpha), size=k)), jnp.asarray(
        rng.dirichlet(np.full(n, alpha), size=k))


def test_theorem_d2_kl_below_chi2():
    _, p, q = _random_distributions(9, 5, 200)
    assert np.all(T.kl_divergence(p, q) <= T.chi2_divergence(p, q) + TOL)


@pytest.mark.parametrize("s,a", SHAPES)
def test_data_processing_d4_d5_and_lemma_c1(s, a):
    b = _batch(10, s, a)
    rng = np.random.default_rng(10)
    mu2 = jnp.asarray(rng.dirichlet(np.ones(s), size=BATCH))

    def check(pi, pref, ms, mu, mu_other):
        p, p2 = T.state_kernel(pref, ms), T.state_kernel(pi, ms)
        return (T.chi2_divergence(mu @ p, mu_other @ p), T.chi2_divergence(mu, mu_other),  # (D.5)
                T.chi2_divergence(mu @ p2, mu @ p), T.chi2_transition(p2, p, mu),  # (D.7)
                jnp.sum(mu * T.chi2_divergence(pi, pref)))  # (C.1)

    push, prior, mixed, trans, actions = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_star"], b["mu"], mu2)
    assert np.all(push <= prior + TOL)
    assert np.all(mixed <= trans + TOL)
    assert np.all(trans <= actions + TOL)


# ----------------------------------------------------------------------------------------------
# Appendix C: Lemmas C.2, C.3, C.4.


def test_lemma_c2():
    rng, p, q = _random_distributions(11, 6, 300)
    f = jnp.asarray(rng.normal(size=(300, 6)))
    lhs = jnp.sum((q - p) * f, -1) ** 2
    rhs = jax.vmap(T.chi2_cauchy_schwarz_bound)(p, q, f)
    assert np.all(lhs <= rhs + TOL)
    # Equality in Cauchy-Schwarz at f = (q - p) / p, which pins the formula (no slack constant).
    f_eq = (q - p) / p
    np.testing.assert_allclose(jnp.sum((q - p) * f_eq, -1) ** 2,
                               jax.vmap(T.chi2_cauchy_schwarz_bound)(p, q, f_eq), rtol=1e-12)


@pytest.mark.parametrize("s,a", SHAPES)
def test_lemma_c3(s, a):
    b = _batch(12, s, a)
    w_model = jnp.asarray(_dirichlet(np.random.default_rng(12), (BATCH, s, a), s))
    f = jnp.asarray(np.random.default_rng(13).normal(size=(BATCH, s)))

    def check(pi, pref, ms, mw, mu, f):
        p, p2, w = T.state_kernel(pref, ms), T.state_kernel(pi, ms), T.state_kernel(pref, mw)
        lhs = ((mu @ (p2 - p)) @ w @ f) ** 2
        return lhs, T.chi2_transition(p2, p, mu) * ((mu @ p @ w) @ f**2)

    lhs, rhs = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_star"], w_model, b["mu"], f)
    assert np.all(lhs <= rhs + TOL)


@pytest.mark.parametrize("s,a", SHAPES)
def test_lemma_c4_corrected(s, a):
    b = _batch(14, s, a)
    f = jnp.asarray(np.random.default_rng(14).normal(size=(BATCH, s)))

    def check(pi, pref, ms, mu, g, f):
        p, p2 = T.state_kernel(pref, ms), T.state_kernel(pi, ms)
        lhs = jnp.abs((T.discounted_occupancy(p2, mu, g) - T.discounted_occupancy(p, mu, g)) @ f)
        return lhs, T.occupancy_chi2_bound(p2, p, mu, f, g)

    lhs, rhs = jax.vmap(check)(b["pi"], b["pi_ref"], b["m_star"], b["mu"], b["gamma"], f)
    assert np.all(lhs <= rhs + TOL)


def test_lemma_c4_as_printed_fails():
    """Finding: (C.7), (1 - gamma)|<G'mu, f> - <G mu, f>| <= delta_1 ||f||_inf, is false.

    Same two-armed MDP as the D.7 counterexample, f = 1{s1}: the left side is 0.1 * 0.09 = 0.009,
    delta_1 = (1 - g) sqrt(0.1 * chi^2(0.6, 0.5 Bernoulli)) = 0.1 * sqrt(0.1 * 0.04) = 0.00632.
    """
    m = T.deterministic_model(jnp.array([[1, 2], [1, 1], [2, 2]]), 3)
    mu, g, f = jnp.array([1.0, 0.0, 0.0]), 0.9, jnp.array([0.0, 1.0, 0.0])
    p = T.state_kernel(jnp.array([[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]]), m)
    p2 = T.state_kernel(jnp.array([[0.6, 0.4], [1.0, 0.0], [1.0, 0.0]]), m)
    d = T.discounted_occupancy(p, mu, g)
    lhs = (1 - g) * jnp.abs((T.discounted_occupancy(p2, mu, g) - d) @ f)
    delta_1 = (1 - g) * jnp.sqrt(T.chi2_transition(p2, p, d))
    np.testing.assert_allclose(lhs, 0.009, atol=1e-15)
    np.testing.assert_allclose(delta_1, 0.1 * np.sqrt(0.004), rtol=1e-12)
    assert lhs > delta_1 * jnp.max(jnp.abs(f))
    assert lhs / (1 - g) <= T.occupancy_chi2_bound(p2, p, mu, f, g)
