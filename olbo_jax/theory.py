"""Exact finite-MDP versions of the theory of sections 2-4 and appendices A-D.

Everything here is a pure ``jnp`` function of tables, so the lemmas of the paper can be checked
exactly (by linear solves) on small MDPs, and research code can reuse the pieces.

Conventions (S states, A actions):

* ``policy``  ``[S, A]``, row-stochastic: ``policy[s, a] = pi(a | s)``.
* ``model``   ``[S, A, S]``, ``model[s, a, s'] = M(s' | s, a)``. A deterministic model is a one-hot
  table (see :func:`deterministic_model`); then "M(s, a)" as a point of R^d is ``phi[next_state]``.
* ``reward``  ``[S, A]``; ``mu`` ``[S]`` the initial state distribution; ``gamma`` a scalar.
* ``phi``     ``[S, d]``, the embedding of the states in R^d used by the norm-based bounds (4.1)-(4.4).
* Distributions over states are vectors ``[S]``; a state-to-state kernel ``P[s, s']`` pushes a
  distribution forward as ``mu @ P`` (the paper's ``P mu``).

Precision: the functions keep the dtype of their inputs. For exact checks call them on float64
arrays inside ``with jax.enable_x64(True):`` (never set x64 globally: other code shares the process).

Notes on reading the paper (its extracted text is garbled; the checks in tests/test_theory.py decide):

* Lemma 4.3 holds as an identity with the *real* state distribution rho^{pi, M*} and the sign
  V^{pi,M^} - V^{pi,M*} = +kappa E[G^{pi,M^}]  (appendix A, eq. (A.4), read with G of eq. (4.5)).
* Corollary D.7 as printed (no sqrt(2)) is false: the last step of (D.14) needs Pinsker,
  ``|p - q|_1 <= sqrt(2 KL(p, q))``. :func:`rho_l1_bound` gives the printed and the corrected forms.
* Proposition 4.2 as printed has ``2 kappa^2 delta B`` without the factor L; the proof in appendix B
  gives ``2 kappa^2 delta B L`` (the printed form is not invariant to scaling the reward and fails).
* Lemma C.4 as printed, ``(1-gamma)|<G'mu - G mu, f>| <= delta_1 ||f||_inf``, is off by a factor
  kappa / (1 - gamma); :func:`occupancy_chi2_bound` is the form that follows from (C.3) and Lemma C.3.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


# ----------------------------------------------------------------------------------------------
# Section 2: values and discounted state distributions.


def kappa(gamma) -> Array:
    """kappa = gamma / (1 - gamma) (section 2)."""
    return gamma / (1.0 - gamma)


def deterministic_model(next_state: Array, num_states: int) -> Array:
    """One-hot model table of a deterministic model M(s, a) = next_state[s, a].

    Args:
      next_state: ``[S, A]`` integer next-state indices.
      num_states: S.
    Returns:
      ``[S, A, S]`` model table.
    """
    return jax.nn.one_hot(next_state, num_states, dtype=jnp.result_type(float))


def state_kernel(policy: Array, model: Array) -> Array:
    """State-to-state kernel P^{pi,M}[s, s'] = sum_a pi(a|s) M(s'|s, a).

    Args:
      policy: ``[S, A]``.  model: ``[S, A, S]``.
    Returns:
      ``[S, S]`` row-stochastic kernel.
    """
    return jnp.einsum("sa,sat->st", policy, model)


def state_values(policy: Array, model: Array, reward: Array, gamma) -> Array:
    """V^{pi,M}(s) of eq. (2.1) by the linear solve (I - gamma P^{pi,M}) V = r^pi.

    Args:
      policy: ``[S, A]``.  model: ``[S, A, S]``.  reward: ``[S, A]``.  gamma: scalar in [0, 1).
    Returns:
      ``[S]`` values.
    """
    p = state_kernel(policy, model)
    r = jnp.sum(policy * reward, axis=-1)
    eye = jnp.eye(p.shape[0], dtype=p.dtype)
    return jnp.linalg.solve(eye - gamma * p, r)


def value(policy: Array, model: Array, reward: Array, mu: Array, gamma) -> Array:
    """V^{pi,M} = E_{S0 ~ mu}[V^{pi,M}(S0)] (section 2, after eq. (2.1)).

    Args:
      policy: ``[S, A]``.  model: ``[S, A, S]``.  reward: ``[S, A]``.  mu: ``[S]``.
    Returns:
      scalar.
    """
    return mu @ state_values(policy, model, reward, gamma)


def discounted_occupancy(kernel: Array, mu: Array, gamma) -> Array:
    """G-bar mu = (1 - gamma) sum_k gamma^k P^k mu (appendix C.1), by a linear solve.

    Args:
      kernel: ``[S, S]`` row-stochastic state kernel P.  mu: ``[S]`` start distribution.
    Returns:
      ``[S]`` discounted distribution of the states visited.
    """
    eye = jnp.eye(kernel.shape[0], dtype=kernel.dtype)
    return (1.0 - gamma) * jnp.linalg.solve((eye - gamma * kernel).T, mu)


def discounted_state_distribution(policy: Array, model: Array, mu: Array, gamma) -> Array:
    """rho^{pi,M} = (1 - gamma) sum_t gamma^t p_{S_t} (Definition 2.1); rho^pi is rho^{pi,M*}.

    Args:
      policy: ``[S, A]``.  model: ``[S, A, S]``.  mu: ``[S]``.
    Returns:
      ``[S]`` distribution (sums to one).
    """
    return discounted_occupancy(state_kernel(policy, model), mu, gamma)


# ----------------------------------------------------------------------------------------------
# Section 4.1: telescoping lemma and norm-based bounds.


def g_function(policy: Array, model_hat: Array, model_star: Array, reward: Array, gamma) -> Array:
    """G^{pi,M^}(s, a) = V^{pi,M^}(M^(s, a)) - V^{pi,M^}(M*(s, a)) (eq. (4.5)).

    For stochastic models the point evaluations are expectations over the next state:
    ``E_{s'~M^(s,a)} V^{pi,M^}(s') - E_{s'~M*(s,a)} V^{pi,M^}(s')``.

    Args:
      policy: ``[S, A]``.  model_hat, model_star: ``[S, A, S]``.  reward: ``[S, A]``.
    Returns:
      ``[S, A]``.
    """
    v_hat = state_values(policy, model_hat, reward, gamma)
    return (model_hat - model_star) @ v_hat


def g_state(policy: Array, g: Array) -> Array:
    """G^{pi,M^}(s) = E_{A ~ pi(.|s)} G^{pi,M^}(s, A), the state function of eqs. (4.7) and (B.1).

    Args:
      policy: ``[S, A]``.  g: ``[S, A]`` from :func:`g_function`.
    Returns:
      ``[S]``.
    """
    return jnp.sum(policy * g, axis=-1)


def telescoping_rhs(policy: Array, model_hat: Array, model_star: Array, reward: Array, mu: Array,
                    gamma) -> Array:
    """kappa E_{S ~ rho^{pi,M*}, A ~ pi(.|S)} [G^{pi,M^}(S, A)], the right side of Lemma 4.3 (4.6).

    Lemma 4.3 (appendix A): this equals ``V^{pi,M^} - V^{pi,M*}`` exactly. The expectation is over
    the discounted distribution of the *real* model M*.

    Args:
      policy: ``[S, A]``.  model_hat, model_star: ``[S, A, S]``.  reward: ``[S, A]``.  mu: ``[S]``.
    Returns:
      scalar.
    """
    rho = discounted_state_distribution(policy, model_star, mu, gamma)
    g = g_function(policy, model_hat, model_star, reward, gamma)
    return kappa(gamma) * (rho @ g_state(policy, g))


def prediction_error(phi: Array, model_hat: Array, model_star: Array, ord=2) -> Array:
    """||M^(s, a) - M*(s, a)|| with a model's point prediction its expected next embedding (4.2).

    For deterministic (one-hot) models this is ``||phi(M^(s,a)) - phi(M*(s,a))||``, the quantity of
    Propositions 4.1 and 4.2. For stochastic models it does NOT bound |G| / L (see
    :func:`coupling_prediction_error`).

    Args:
      phi: ``[S, d]`` state embedding.  model_hat, model_star: ``[S, A, S]``.  ord: norm order.
    Returns:
      ``[S, A]``.
    """
    diff = (model_hat - model_star) @ phi
    return jnp.linalg.norm(diff, ord=ord, axis=-1)


def coupling_prediction_error(phi: Array, model_hat: Array, model_star: Array, ord=2) -> Array:
    """E_{s' ~ M^(s,a), s'' ~ M*(s,a) independent} ||phi(s') - phi(s'')||.

    An upper bound on the Wasserstein-1 distance between the two next-state distributions, hence
    ``|G(s, a)| <= L * this`` for stochastic models too; equals :func:`prediction_error` for
    deterministic models.

    Args:
      phi: ``[S, d]``.  model_hat, model_star: ``[S, A, S]``.
    Returns:
      ``[S, A]``.
    """
    dist = jnp.linalg.norm(phi[:, None, :] - phi[None, :, :], ord=ord, axis=-1)
    return jnp.einsum("sai,ij,saj->sa", model_hat, dist, model_star)


def lipschitz_constant(values: Array, phi: Array, ord=2) -> Array:
    """Smallest L with |V(s) - V(s')| <= L ||phi(s) - phi(s')|| over the finite state set (4.1).

    Only pairs with ``V(s) != V(s')`` constrain L: two states at the same embedding (a zero-norm
    difference) with equal values hold for every L (they used to give 0 / 0 = NaN), with unequal values
    for none (``inf``).

    Args:
      values: ``[S]``.  phi: ``[S, d]``.
    Returns:
      scalar.
    """
    dist = jnp.linalg.norm(phi[:, None, :] - phi[None, :, :], ord=ord, axis=-1)
    dv = jnp.abs(values[:, None] - values[None, :])
    binds = dv > 0
    return jnp.max(jnp.where(binds, dv / jnp.where(binds, dist, 1.0), 0.0))


def norm_bound(policy: Array, error: Array, rho: Array, gamma, lipschitz) -> Array:
    """kappa L E_{S ~ rho, A ~ pi(.|S)} [error(S, A)], the right side of Proposition 4.1 (eq. (4.2)).

    Proposition 4.1 uses ``rho = rho^pi`` (the policy's own real distribution).

    Args:
      policy: ``[S, A]``.  error: ``[S, A]`` e.g. :func:`prediction_error`.  rho: ``[S]``.
      lipschitz: L of eq. (4.1).
    Returns:
      scalar.
    """
    return kappa(gamma) * lipschitz * (rho @ jnp.sum(policy * error, axis=-1))


def norm_bound_kl(policy: Array, error: Array, rho_ref: Array, gamma, lipschitz, delta,
                  radius) -> Array:
    """Right side of Proposition 4.2 (eq. (4.4)), with the factor L the proof in appendix B gives.

    ``kappa L E_{S ~ rho^{pi_ref}, A ~ pi} ||M^ - M*|| + 2 kappa^2 delta B L`` for
    ``d_KL(pi, pi_ref) <= delta`` and ``||phi(s)|| <= B`` (the printed (4.4) drops the second L).

    Args:
      policy: ``[S, A]``.  error: ``[S, A]``.  rho_ref: ``[S]`` = rho^{pi_ref}.
      lipschitz: L.  delta: KL radius.  radius: B.
    Returns:
      scalar.
    """
    k = kappa(gamma)
    return norm_bound(policy, error, rho_ref, gamma, lipschitz) + 2.0 * k**2 * delta * radius * lipschitz


# ----------------------------------------------------------------------------------------------
# Section 4.2: KL neighbourhood and the discrepancy bound D^G.


def _expectation(weights: Array, values: Array) -> Array:
    """E_{X ~ w}[f(X)] = sum_x w(x) f(x), with 0 * f(x) = 0 also where f(x) is infinite.

    A state that the distribution never visits does not count (measure-theoretic 0 * inf = 0):
    e.g. a KL or chi^2 that is infinite at a state of rho-probability 0, as for two deterministic
    policies that differ only there, would otherwise make the whole expectation NaN.

    Args:
      weights: ``[n]`` distribution.  values: ``[n]``.
    Returns:
      scalar.
    """
    return weights @ jnp.where(weights > 0, values, 0.0)


def kl_divergence(p: Array, q: Array) -> Array:
    """KL(p, q) = sum_x p(x) log(p(x) / q(x)) over the last axis (0 log 0 = 0); >= 0 after rounding too.

    Summed as ``sum_x [p log(p/q) - p + q]`` (the same for distributions, which sum to one), whose terms
    are each >= 0: ``p (u - 1 + e^{-u})`` with ``u = log(p/q)`` where ``p > 0``, ``q`` where ``p = 0``.
    The plain sum's terms cancel across x and leave a rounding error of +-1e-16 (down to -2.7e-16 for
    policies equal up to rounding, NaN under the square root of eq. (4.3)); here the cancellation is
    inside each term, ~u^2 / 2 at the computed u, and such policies give ~1e-32. Where ``u <= -1``
    nothing cancels and the term is ``p u + q - p`` (``e^{-u}`` would overflow for a denormal ``p``).

    Args:
      p, q: ``[..., n]`` distributions.
    Returns:
      ``[...]``, ``inf`` where ``q = 0 < p``.
    """
    pos = p > 0
    u = jnp.log(jnp.where(pos, p, 1.0)) - jnp.log(q)
    terms = jnp.where(u > -1.0, p * (u + jnp.expm1(-u)), p * u + (q - p))
    return jnp.maximum(jnp.sum(jnp.where(pos, terms, q), axis=-1), 0.0)


def d_kl(policy: Array, policy_ref: Array, rho: Array) -> Array:
    """d_KL(pi, pi_ref) = E_{S ~ rho}[KL(pi(.|S), pi_ref(.|S))^{1/2}] (eq. (4.3)).

    Eq. (4.3) takes ``rho = rho^pi`` (the new policy's real distribution); the proofs of
    Propositions 4.2 and 4.4 plug in ``rho^{pi_ref}``. Both are accepted here: pass the one you mean.

    A state of probability 0 under ``rho`` adds 0 even where the KL is infinite (:func:`_expectation`).

    Args:
      policy, policy_ref: ``[S, A]``.  rho: ``[S]``.
    Returns:
      scalar.
    """
    return _expectation(rho, jnp.sqrt(kl_divergence(policy, policy_ref)))


def epsilons(g_of_state: Array, rho_ref: Array) -> tuple[Array, Array]:
    """eps_1 = E_{S ~ rho^{pi_ref}} |G^{pi,M^}(S)| and eps_max = max_S |G^{pi,M^}(S)| (eq. (4.7)).

    Args:
      g_of_state: ``[S]`` from :func:`g_state` (the action is drawn from pi, not pi_ref).
      rho_ref: ``[S]`` = rho^{pi_ref}.
    Returns:
      (eps_1, eps_max), scalars.
    """
    a = jnp.abs(g_of_state)
    return rho_ref @ a, jnp.max(a)


def discrepancy_g(eps_1, eps_max, gamma, delta) -> Array:
    """D^G_{pi_ref}(M^, pi) = kappa eps_1 + kappa^2 delta eps_max (eq. (4.8)).

    Returns:
      scalar.
    """
    k = kappa(gamma)
    return k * eps_1 + k**2 * delta * eps_max


def discrepancy_g_bound(policy: Array, policy_ref: Array, model_hat: Array, model_star: Array,
                        reward: Array, mu: Array, gamma, delta) -> Array:
    """D^G_{pi_ref}(M^, pi) of eq. (4.8) computed exactly from the tables (population version).

    Proposition 4.4: ``V^{pi,M*} >= V^{pi,M^} - D^G`` whenever ``d_KL(pi, pi_ref) <= delta``.

    Args:
      policy, policy_ref: ``[S, A]``.  model_hat, model_star: ``[S, A, S]``.  reward: ``[S, A]``.
      mu: ``[S]``.  delta: KL radius.
    Returns:
      scalar.
    """
    rho_ref = discounted_state_distribution(policy_ref, model_star, mu, gamma)
    g = g_function(policy, model_hat, model_star, reward, gamma)
    eps_1, eps_max = epsilons(g_state(policy, g), rho_ref)
    return discrepancy_g(eps_1, eps_max, gamma, delta)


# ----------------------------------------------------------------------------------------------
# Appendices C and D: chi^2 divergences.


def chi2_divergence(p: Array, q: Array) -> Array:
    """Neyman chi^2(p, q) = sum_x (p(x) - q(x))^2 / q(x) over the last axis (Definition D.1).

    Args:
      p, q: ``[..., n]`` (q > 0 where p > 0).
    Returns:
      ``[...]``.
    """
    sq = (p - q) ** 2
    return jnp.sum(jnp.where(sq > 0, sq / q, 0.0), axis=-1)


def chi2_transition(kernel_new: Array, kernel: Array, mu: Array) -> Array:
    """chi^2_mu(P', P) = E_{X ~ mu} chi^2(P'(.|X), P(.|X)) (Definition D.3).

    Args:
      kernel_new: ``[S, S]`` P'.  kernel: ``[S, S]`` P.  mu: ``[S]``.
    Returns:
      scalar.
    """
    return _expectation(mu, chi2_divergence(kernel_new, kernel))


def chi2_cauchy_schwarz_bound(p: Array, q: Array, f: Array) -> Array:
    """chi^2(q, p) <p, f^2>, the right side of Lemma C.2: <q - p, f>^2 <= chi^2(q, p) <p, f^2>.

    Args:
      p, q: ``[n]`` distributions (p > 0).  f: ``[n]``.
    Returns:
      scalar.
    """
    return chi2_divergence(q, p) * (p @ f**2)


def occupancy_chi2_bound(kernel_new: Array, kernel: Array, mu: Array, f: Array, gamma) -> Array:
    """Bound on |<G-bar' mu, f> - <G-bar mu, f>| from (C.3) and Lemma C.3 (first step of Lemma C.4).

    ``kappa * sqrt(chi^2_{G-bar mu}(P', P) * <G-bar' P G-bar mu, f^2>)``, with G-bar, G-bar' the
    discounted occupancies of P, P' (appendix C.1). Lemma C.4 as printed (C.7) omits the factor
    kappa / (1 - gamma) and is false (see tests).

    Args:
      kernel_new: ``[S, S]`` P'.  kernel: ``[S, S]`` P.  mu: ``[S]``.  f: ``[S]``.
    Returns:
      scalar.
    """
    d = discounted_occupancy(kernel, mu, gamma)
    d_shift = discounted_occupancy(kernel_new, d @ kernel, gamma)
    return kappa(gamma) * jnp.sqrt(chi2_transition(kernel_new, kernel, d) * (d_shift @ f**2))


def claim_d6_bound(kernel: Array, kernel_new: Array, mu: Array, gamma) -> Array:
    """|Delta d|_1 / (1 - gamma), the right side of Claim D.6 (eq. (D.10)), Delta = gamma (P' - P).

    Bounds ``|d - d'|_1`` for ``d = G-bar mu``, ``d' = G-bar' mu``.

    Args:
      kernel: ``[S, S]`` P.  kernel_new: ``[S, S]`` P'.  mu: ``[S]``.
    Returns:
      scalar.
    """
    d = discounted_occupancy(kernel, mu, gamma)
    return jnp.sum(jnp.abs(gamma * (d @ (kernel_new - kernel)))) / (1.0 - gamma)


def rho_l1_bound(policy: Array, policy_other: Array, rho: Array, gamma, form: str = "pinsker") -> Array:
    """Bound on ||rho^pi - rho^{pi'}||_1 of Corollary D.7 (eq. (D.13)), with rho = rho^pi.

    ``form`` picks the step of (D.14):
      * ``"tv"``:      kappa E_{S ~ rho} ||pi(.|S) - pi'(.|S)||_1 (third line of (D.14));
      * ``"pinsker"``: kappa E_{S ~ rho} sqrt(2 KL(pi(.|S), pi'(.|S))) (the correct last step);
      * ``"paper"``:   kappa E_{S ~ rho} sqrt(KL(pi(.|S), pi'(.|S))) (as printed; false in general).
    The TV and Pinsker forms also hold with ``rho = rho^{pi'}`` (Claim D.6 is symmetric).

    Args:
      policy, policy_other: ``[S, A]``.  rho: ``[S]``.
    Returns:
      scalar.
    """
    k = kappa(gamma)
    if form == "tv":
        per_state = jnp.sum(jnp.abs(policy - policy_other), axis=-1)
    elif form == "pinsker":
        per_state = jnp.sqrt(2.0 * kl_divergence(policy, policy_other))
    elif form == "paper":
        per_state = jnp.sqrt(kl_divergence(policy, policy_other))
    else:
        raise ValueError(f"unknown form {form!r}")
    return k * _expectation(rho, per_state)


# ----------------------------------------------------------------------------------------------
# Section 3: Algorithm 1, exactly, over a finite family.


class Algorithm1Trace(NamedTuple):
    """What Algorithm 1 did. T iterations, K policies, N models.

    policy_index: ``[T + 1]`` index of pi_0, ..., pi_T in the policy set.
    model_index: ``[T]`` index of M_1, ..., M_T in the model family.
    true_value: ``[T + 1]`` V^{pi_k, M*}.
    objective: ``[T]`` V^{pi_{k+1}, M_{k+1}} - D_{pi_k}(M_{k+1}, pi_{k+1}) (eq. (3.3)).
    """

    policy_index: Array
    model_index: Array
    true_value: Array
    objective: Array


@jax.jit
def _objective_table(policies, models, policy_ref, model_star, reward, mu, gamma, delta,
                     use_discrepancy):
    """[K, N] V^{pi,M} - D^G_{pi_ref}(M, pi) and [K] d_KL(pi, pi_ref) (under rho^pi, eq. (4.3))."""
    def one(policy, model):
        v = value(policy, model, reward, mu, gamma)
        d = discrepancy_g_bound(policy, policy_ref, model, model_star, reward, mu, gamma, delta)
        return v - use_discrepancy * d

    table = jax.vmap(lambda p: jax.vmap(lambda m: one(p, m))(models))(policies)
    rho = jax.vmap(lambda p: discounted_state_distribution(p, model_star, mu, gamma))(policies)
    dist = jax.vmap(d_kl, in_axes=(0, None, 0))(policies, policy_ref, rho)
    return table, dist


def algorithm1(policies: Array, models: Array, model_star: Array, reward: Array, mu: Array, gamma,
               delta, init_index: int, iterations: int, use_discrepancy: bool = True) -> Algorithm1Trace:
    """Algorithm 1 (section 3) with D = D^G (eq. (4.8)) and d = d_KL (eq. (4.3)), by enumeration.

    Each iteration solves eqs. (3.3)-(3.4) exactly over the finite sets:
    ``argmax_{pi, M} V^{pi,M} - D^G_{pi_k}(M, pi)  s.t.  d_KL(pi, pi_k) <= delta``.
    Theorem 3.1: if ``model_star`` is among ``models``, the true values are non-decreasing.
    ``use_discrepancy=False`` drops D (pure optimism), a control for which Theorem 3.1 does not hold.

    Args:
      policies: ``[K, S, A]`` candidate policies (pi_0 = policies[init_index]).
      models: ``[N, S, A, S]`` the model family.
      model_star: ``[S, A, S]`` the real model.  reward: ``[S, A]``.  mu: ``[S]``.
      delta: KL radius.  iterations: T.
    Returns:
      :class:`Algorithm1Trace`.
    """
    k = init_index
    idx, midx, objective = [k], [], []
    for _ in range(iterations):
        table, dist = _objective_table(policies, models, policies[k], model_star, reward, mu, gamma,
                                       delta, float(use_discrepancy))
        # The constraint pi = pi_k always holds (d = 0); tiny slack only for rounding.
        feasible = dist <= delta + 1e-12
        masked = jnp.where(feasible[:, None], table, -jnp.inf)
        flat = int(jnp.argmax(masked))
        k, m = divmod(flat, models.shape[0])
        idx.append(k)
        midx.append(m)
        objective.append(masked[k, m])
    idx_arr = jnp.asarray(idx)
    true = jax.vmap(lambda p: value(p, model_star, reward, mu, gamma))(policies[idx_arr])
    return Algorithm1Trace(idx_arr, jnp.asarray(midx), true, jnp.stack(objective))
