"""The reduction of appendix E.1: the augmented policy ``pi~ = (pi, M)`` that TRPO optimises as one policy.

Algorithm 1 maximises ``V^{pi, M}`` over the policy *and* the model. Appendix E.1 turns that into a
standard RL problem: enlarge the action space to ``A~ = A x S`` and let

    pi~(s) = (pi(s), M(s, pi(s)))        M~(s, a~) = a~_S                                  (E.1), (E.2)

so the environment ``M~`` only reads the next state off the action. ``(M~, pi~)`` visits the same states
as ``(M, pi)``; optimising ``pi~`` in the fixed ``M~`` optimises ``(pi, M)``.

Here the model is made stochastic by a Gaussian output head with a state-independent, learned log-std in
the model's normalised-delta space (:func:`olbo_jax.dynamics.log_prob`):

    s' = s + delta_mean + delta_std * (z_k(s, clip(a)) + exp(log_std) * eps),   eps ~ N(0, I)

with ``z_k`` the network output of ensemble member ``k`` (on a batch, each transition's own member alone:
:func:`olbo_jax.dynamics.member_apply`). The member is part of the augmented action:
``a~ = (a, k, s')`` with ``k`` drawn uniformly (a fresh draw per step, or one per trajectory, as
``imagine_member``) independently of the parameters, so

    log pi~(a, k, s' | s) = log pi(a | s) - log E + log M_k(s' | s, a)

and ``-log E`` cancels in every likelihood ratio and KL; we drop it (:func:`log_prob`). Keeping ``k`` in the
batch makes the density that of the member that was actually sampled, not of the mixture.

KL. By the chain rule of the KL divergence,

    KL(pi~_old(.|s) || pi~_new(.|s)) = KL(pi_old(.|s) || pi_new(.|s))
                                       + E_{a ~ pi_old, k} KL(M_k,old(.|s, a) || M_k,new(.|s, a)),

and the model KL of two diagonal Gaussians is closed form, invariant under the affine map from ``z`` to
``s'`` (so it is computed in normalised-delta units). TRPO's ``kl_fn`` averages it over the batch's states
and the batch's ``(a, k)`` (drawn from ``pi~_old``: an unbiased estimate of the expectation).

Parameters (:class:`AugmentedParams`): the policy's :class:`~olbo_jax.policy.PolicyParams`, the ensemble's
parameters ``[E, ...]`` and the model's ``log_std [obs_dim]``. The TRPO step of :mod:`olbo_jax.trpo` takes
any pytree, so it optimises this one unchanged: no second TRPO.

Initial model std (``Config.model_std_init``, 0.1). The normalised deltas have unit variance over the data and
an L1-fitted member's residuals are a fraction of that; 0.1 keeps the imagined transitions close to the
fitted model's while the density stays well conditioned (the model part of the KL is
``(dz)^2 / (2 std^2)`` per dimension: a std near 0 would freeze the model inside the trust region).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from olbo_jax import dynamics
from olbo_jax import policy as pol
from olbo_jax.dynamics import imagination
from olbo_jax.rollout import Transition

ACTION_BOUND = 1.0  # the model sees clip(a, -1, 1), as dynamics.imagine


class AugmentedParams(NamedTuple):
    """The parameters of ``pi~`` that TRPO optimises jointly.

    ``policy``: the Gaussian policy's parameters; ``model``: the ensemble's layers ``{"w": [E, in, out],
    "b": [E, out]}``; ``model_log_std``: ``[obs_dim]``, log-std of the model's noise in normalised-delta units.
    """

    policy: pol.PolicyParams
    model: dynamics.Params
    model_log_std: jax.Array


def blocks(params: AugmentedParams) -> tuple:
    """``(policy, (model, model_log_std))``: the two blocks of ``pi~``'s Fisher matrix for
    ``trpo(block_cg=True)``. It is block-diagonal over them, as :func:`kl_parts`' model term does not
    depend on the policy's parameters (the batch's actions are data)."""
    return (params.policy, (params.model, params.model_log_std))


def from_blocks(b: tuple) -> AugmentedParams:
    """The inverse of :func:`blocks`."""
    policy, (model, log_std) = b
    return AugmentedParams(policy, model, log_std)


def model_log_std_init(obs_dim: int, std: float = 0.1) -> jax.Array:
    """``[obs_dim]`` filled with ``log(std)``."""
    return jnp.full((obs_dim,), math.log(std), jnp.float32)


def _flatten(x: jax.Array, lead: int) -> jax.Array:
    return x.reshape((-1,) + x.shape[lead:])


def model_dist(
    model: dynamics.Params,
    normaliser: dynamics.Normaliser,
    log_std: jax.Array,
    obs: jax.Array,
    action: jax.Array,
    member: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """The sampled member's Gaussian over ``z = normalise_delta(s' - s)``: ``(mean [..., obs], log_std [..., obs])``.

    Args:
      obs ``[..., obs_dim]``, action ``[..., act_dim]`` (the policy's sample; the model sees it clipped),
      member ``[...]`` int, the ensemble member of each transition.
    """
    lead = member.shape
    o, a, k = _flatten(obs, len(lead)), _flatten(action, len(lead)), member.reshape(-1)
    x = dynamics.normalise_inputs(normaliser, o, jnp.clip(a, -ACTION_BOUND, ACTION_BOUND))
    mean = dynamics.member_apply(model, x, k).reshape(obs.shape)  # the sampled member's alone
    return mean, jnp.broadcast_to(log_std, mean.shape)


def model_log_prob(
    model: dynamics.Params,
    normaliser: dynamics.Normaliser,
    log_std: jax.Array,
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    member: jax.Array,
) -> jax.Array:
    """``log M_k(s' | s, a)`` ``[...]``, the density of ``s'`` itself (:func:`olbo_jax.dynamics.log_prob`).

    Shapes as :func:`model_dist`, ``next_obs [..., obs_dim]``.
    """
    z, _ = model_dist(model, normaliser, log_std, obs, action, member)
    return dynamics.gaussian_log_prob(normaliser, obs + dynamics.denormalise_delta(normaliser, z), next_obs, log_std)


def log_prob(
    params: AugmentedParams,
    obs_norm: pol.ObsNormaliser,
    model_normaliser: dynamics.Normaliser,
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    member: jax.Array,
) -> jax.Array:
    """``log pi~(a, s' | s) = log pi(a | s) + log M_k(s' | s, a)``, ``[...]`` (the constant ``-log E`` dropped).

    ``action`` is the Gaussian sample itself (unclipped), as imagined batches store it.
    """
    mean, log_std = pol.policy_dist(params.policy, obs_norm, obs)
    return pol.log_prob(mean, log_std, action) + model_log_prob(
        params.model, model_normaliser, params.model_log_std, obs, action, next_obs, member
    )


def kl_parts(
    params_old: AugmentedParams,
    params: AugmentedParams,
    obs_norm: pol.ObsNormaliser,
    model_normaliser: dynamics.Normaliser,
    obs: jax.Array,
    action: jax.Array,
    member: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """``(mean_s KL(pi_old || pi), mean_{s,a,k} KL(M_k,old(.|s,a) || M_k(.|s,a)))``, two scalars.

    The sum is ``KL(pi~_old || pi~)`` averaged over the batch (module docstring, the chain rule).
    """
    old = _dists(params_old, obs_norm, model_normaliser, obs, action, member)
    return _kl_from(old, params, obs_norm, model_normaliser, obs, action, member)


def _dists(params, obs_norm, model_normaliser, obs, action, member):
    """``((policy mean, log_std), (model mean, log_std))`` of ``pi~`` on a batch."""
    return (pol.policy_dist(params.policy, obs_norm, obs),
            model_dist(params.model, model_normaliser, params.model_log_std, obs, action, member))


def _kl_from(old, params, obs_norm, model_normaliser, obs, action, member):
    """:func:`kl_parts` from ``old = _dists(params_old, ...)``: a TRPO step computes them once, not in every
    Fisher product and line-search candidate."""
    (m0, s0), (z0, l0) = old
    (m1, s1), (z1, l1) = _dists(params, obs_norm, model_normaliser, obs, action, member)
    return jnp.mean(pol.kl(m0, s0, m1, s1)), jnp.mean(pol.kl(z0, l0, z1, l1))


def policy_neighbourhood_kl(
    policy: pol.PolicyParams, policy_ref: pol.PolicyParams, obs_norm: pol.ObsNormaliser, obs: jax.Array
) -> jax.Array:
    """``d_KL(pi, pi_ref)^2 = mean_s KL(pi(.|s) || pi_ref(.|s))`` on the batch's states, eq. (4.3) squared."""
    m, s = pol.policy_dist(policy, obs_norm, obs)
    m_ref, s_ref = pol.policy_dist(policy_ref, obs_norm, obs)
    return jnp.mean(pol.kl(m, s, m_ref, s_ref))


def trpo_objectives(
    params_old: AugmentedParams,
    obs_norm: pol.ObsNormaliser,
    model_normaliser: dynamics.Normaliser,
    batch: Transition,
    member: jax.Array,
    advantages: jax.Array,
    *,
    policy_ref: pol.PolicyParams | None = None,
    delta: jax.Array | float = 0.1,
    model_kl_weight: jax.Array | float = 1.0,
):
    """``(surrogate_fn, kl_fn)`` of ``pi~`` on an imagined batch, for :func:`olbo_jax.trpo.trpo`'s update.

    ``surrogate_fn(p) = mean(exp(log pi~_p - log pi~_old) A)`` (rllab's surrogate, maximised) and
    ``kl_fn(p) = mean KL(pi~_old || pi~_p)`` (:func:`kl_parts`, summed), or with ``model_kl_weight`` w
    (``Config.olbo_model_kl_weight``) ``KL(pi_old || pi_p) + w KL(M_old || M_p)``: TRPO's Fisher matrix is
    the Hessian of ``kl_fn``, so its model block is scaled by w and its line search holds the weighted sum
    to ``max_kl``. w = 1 is the KL of ``pi~`` (the reduction as written); a large w shrinks the model's share
    of each step, and w -> inf leaves the model to the model-learning steps alone.

    With ``policy_ref`` (the stage's starting policy ``pi_k``) the neighbourhood of eq. (4.3),
    ``d_KL(pi, pi_k) <= delta``, is enforced too: ``kl_fn`` is ``+inf`` where it is violated, so the line
    search rejects those candidates; the indicator has zero derivative, so the Fisher matrix is untouched.

    Args:
      batch: leaves ``[..., dim]`` (e.g. ``[N, T, ...]`` from :func:`imagine`); ``member [...]``;
      advantages: ``[...]``, normalised.
    """
    chex.assert_equal_shape([batch.reward, member, advantages])
    params_old = jax.lax.stop_gradient(params_old)
    args = (obs_norm, model_normaliser, batch.obs, batch.action, batch.next_obs, member)
    logp_old = log_prob(params_old, *args)
    kl_args = (obs_norm, model_normaliser, batch.obs, batch.action, member)
    old = _dists(params_old, *kl_args)

    def surrogate_fn(p):
        return jnp.mean(jnp.exp(log_prob(p, *args) - logp_old) * advantages)

    def kl_fn(p):
        policy_kl, model_kl = _kl_from(old, p, *kl_args)
        total = policy_kl + model_kl_weight * model_kl
        if policy_ref is None:
            return total
        inside = policy_neighbourhood_kl(p.policy, policy_ref, obs_norm, batch.obs) <= jnp.square(delta)
        return total + jnp.where(inside, 0.0, jnp.inf)

    return surrogate_fn, kl_fn


def trpo_step(
    optimizer,
    trpo_state,
    params: AugmentedParams,
    obs_norm: pol.ObsNormaliser,
    model_normaliser: dynamics.Normaliser,
    batch: Transition,
    member: jax.Array,
    advantages: jax.Array,
    *,
    hparams,
    **objectives,
):
    """One step of ``optimizer`` (an :func:`olbo_jax.trpo.trpo`) on ``pi~``, :func:`trpo_objectives`' surrogate
    and KL (``objectives``: its keyword arguments), ``-> (new params, trpo_state, TRPOInfo)``.

    The step is taken on :func:`blocks` ``(policy, (model, std))``, which flatten to ``pi~``'s leaves in the
    same order: with one shared CG it is the step on ``pi~`` itself, with ``block_cg`` each block gets its own.
    """
    surrogate_fn, kl_fn = trpo_objectives(params, obs_norm, model_normaliser, batch, member, advantages, **objectives)
    new, trpo_state, info = optimizer.update(
        trpo_state, blocks(params), hparams=hparams,
        surrogate_fn=lambda b: surrogate_fn(from_blocks(b)), kl_fn=lambda b: kl_fn(from_blocks(b)),
    )
    return from_blocks(new), trpo_state, info


def imagine(
    params: AugmentedParams,
    obs_norm: pol.ObsNormaliser,
    model_normaliser: dynamics.Normaliser,
    reward_fn: dynamics.RewardFn,
    start_obs: jax.Array,
    key: jax.Array,
    *,
    horizon: int,
    member_mode: str = "random",
    obs_bound: jax.Array | float = 0.0,
    unroll: int = 1,
    members: jax.Array | None = None,
    num_members: jax.Array | int | None = None,
) -> tuple[Transition, jax.Array]:
    """Rollouts of ``pi~`` in ``M~``: the next state *is* the model's sample, all steps in one ``lax.scan``.

    Each step draws ``a ~ pi(s)``, a member ``k`` (per step for ``"random"``, per trajectory for
    ``"fixed"``) and ``s' = s + denormalise(z_k(s, clip(a)) + exp(log_std) eps)``; the reward is
    ``reward_fn(s, a, s')`` (the env's closed form).

    Args:
      start_obs: ``[B, obs_dim]``; horizon, member_mode: static.
      obs_bound: traced; > 0 clips the state ``M~`` reads off the action, ``dynamics.bound_obs(s')``, as an
        env clips an action: the reward and the next step see the bounded state, the transition's
        ``next_obs`` stays the sample (the action part of ``pi~``, whose density the TRPO step takes).
        0 (the default, the paper's) for none.
      unroll: static, the scan's unroll factor (:func:`olbo_jax.dynamics.imagination.imagine_scan`).
      members: ``[k]`` int, the members ``k`` is drawn from (the elites); ``None``: all. The member is drawn
        independently of ``pi~``'s parameters, so restricting the draw leaves the density the step takes
        as it is: the sampled member's Gaussian.
      num_members: traced int, the draw takes the first ``num_members`` of ``members`` alone
        (:func:`olbo_jax.dynamics.imagination.imagine_scan`).
    Returns:
      ``(Transition [B, T, ...], member [B, T] int32)``; ``done`` is 1 at the last step (a time limit).
    """
    ensemble_size = jax.tree_util.tree_leaves(params.model)[0].shape[0]

    def next_state(obs, action, member, k_noise):
        z, log_std = model_dist(params.model, model_normaliser, params.model_log_std, obs, action, member)
        z = z + jnp.exp(log_std) * jax.random.normal(k_noise, z.shape, z.dtype)
        return obs + dynamics.denormalise_delta(model_normaliser, z)

    return imagination.imagine_scan(
        next_state, pol.policy_fn, (params.policy, obs_norm), reward_fn, model_normaliser, start_obs, key,
        horizon=horizon, ensemble_size=ensemble_size, member_mode=member_mode, obs_bound=obs_bound,
        keep_sample=True, unroll=unroll, members=members, num_members=num_members,
    )
