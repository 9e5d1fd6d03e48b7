"""Imagined rollouts through the model: the scan that every imagined batch runs.

Algorithm 1 maximises the imaginary value ``V^{pi, M}`` (less a discrepancy bound) over the policy and the
model; it is estimated on trajectories of the policy in the model, rewarded by the env's closed form
``r(s, a, s')``. :func:`imagine_scan` is the one scan of such trajectories, given how the model takes a step:
:func:`imagine` takes a member's prediction, with an optional fixed Gaussian noise (the policy phase on
imagined batches), and :func:`olbo_jax.augmented.imagine` a sample of ``pi~``'s learned Gaussian model
(appendix E.1, eqs. (E.1), (E.2)).

Members. At every step each trajectory takes the prediction of one ensemble member: a fresh uniform draw
per trajectory per step (``member_mode="random"``, as ME-TRPO) or one draw per trajectory kept for the
whole horizon (``"fixed"``). With ``members`` (``[k]`` indices, e.g. the elites of
:func:`olbo_jax.dynamics.elite_members`: PETS, Chua et al. 2018; MBPO, Janner et al. 2019) the draws are
uniform over those ``k`` members alone; without, over all ``E``, the draws of every run before the option.

Example::

    start = sample_start_obs(buf, key, 4000)
    traj = imagine(state.params, state.normaliser, policy_fn, policy_params, env.reward, start, key,
                   horizon=200)                                        # Transition, leaves [B, T, ...]
"""

from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp

from olbo_jax import buffer as buffer_lib
from olbo_jax.dynamics.model import (
    Normaliser,
    Params,
    PyTree,
    _is_static_zero,
    _mlp,
    bound_obs,
    denormalise_delta,
    ensemble_apply,
    normalise_inputs,
)
from olbo_jax.rollout import Transition

# policy_fn(policy_params, obs [B, obs_dim], key) -> action [B, act_dim]
PolicyFn = Callable[[PyTree, jax.Array, jax.Array], jax.Array]
# reward_fn(obs [..., obs_dim], action [..., act_dim], next_obs [..., obs_dim]) -> reward [...]
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

MEMBER_MODES = ("random", "fixed")


def sample_start_obs(buf: buffer_lib.ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size, obs_dim]`` start states, uniform with replacement over the buffer's valid slots."""
    return buffer_lib.sample(buf, key, batch_size).obs


def imagine(
    params: Params,
    normaliser: Normaliser,
    policy_fn: PolicyFn,
    policy_params: PyTree,
    reward_fn: RewardFn,
    start_obs: jax.Array,
    key: jax.Array,
    *,
    horizon: int,
    member_mode: str = "random",
    noise_std: jax.Array | float = 0.0,
    action_bound: float | None = 1.0,
    obs_bound: jax.Array | float = 0.0,
    unroll: int = 1,
    members: jax.Array | None = None,
    num_members: jax.Array | int | None = None,
) -> Transition:
    """A batch of imagined trajectories through the ensemble, all ``horizon`` steps in one ``lax.scan``.

    At every step all ``E`` members are evaluated on the whole batch (one fused forward) and each
    trajectory takes the prediction of its member: a fresh uniform draw per trajectory per step
    (``member_mode="random"``, as ME-TRPO does) or one draw per trajectory kept for the whole horizon
    (``"fixed"``). With ``noise_std > 0`` the model is stochastic,
    ``s' = s + denormalise(z_hat + noise_std * eps)``, ``eps ~ N(0, I)``: the noise is in normalised-delta
    space, i.e. ``noise_std * delta_std`` per state dimension (the density is :func:`log_prob`).

    Args:
      params: leaves ``[E, ...]``; normaliser: the model's :class:`Normaliser`.
      policy_fn: ``(policy_params, obs [B, obs_dim], key) -> action [B, act_dim]``.
      reward_fn: ``(obs, action, next_obs) -> reward``, batched over leading axes (e.g. ``env.reward``).
      start_obs: ``[B, obs_dim]``, e.g. from :func:`sample_start_obs`.
      horizon, member_mode, action_bound: static. ``noise_std``: traced scalar.
      action_bound: the model sees ``clip(action, -bound, bound)`` (the project's envs act in [-1, 1]);
        ``None`` feeds the action unclipped. The returned ``action`` is the policy's, unclipped.
      obs_bound: each next state is :func:`bound_obs`'d (before the reward and the next step); traced
        scalar, 0 (the default, the paper's) for none.
      unroll: static, the scan's unroll factor (:func:`imagine_scan`).
      members: ``[k]`` int, the members a trajectory may draw (the elites; :func:`imagine_scan`); ``None``:
        all ``E``.
      num_members: traced int, draw from the first ``num_members`` of ``members`` alone (:func:`imagine_scan`).
    Returns:
      :class:`Transition` with leaves ``[B, T, ...]``; ``done`` is 1 at the last step (a time limit).
    """
    ensemble_size = jax.tree_util.tree_leaves(params)[0].shape[0]

    def next_state(obs, action, members, k_noise):
        model_action = action if action_bound is None else jnp.clip(action, -action_bound, action_bound)
        z = ensemble_apply(params, normalise_inputs(normaliser, obs, model_action))  # [E, B, obs]
        z = z[members, jnp.arange(obs.shape[0])]  # [B, obs], each trajectory's member
        if not _is_static_zero(noise_std):  # a deterministic model skips the draw
            z = z + noise_std * jax.random.normal(k_noise, z.shape, z.dtype)
        return obs + denormalise_delta(normaliser, z)

    traj, _ = imagine_scan(
        next_state, policy_fn, policy_params, reward_fn, normaliser, start_obs, key, horizon=horizon,
        ensemble_size=ensemble_size, member_mode=member_mode, obs_bound=obs_bound, keep_sample=False, unroll=unroll,
        members=members, num_members=num_members,
    )
    return traj


def member_returns(
    params: Params, normaliser: Normaliser, policy_fn: PolicyFn, policy_params: PyTree, reward_fn: RewardFn,
    start_obs: jax.Array, key: jax.Array, *, horizon: int, obs_bound: jax.Array | float = 0.0,
    members: jax.Array | None = None,
) -> jax.Array:
    """``[E]``: the mean imagined return from ``start_obs`` ``[B, obs_dim]`` under each ensemble member alone
    (``[k]``, under each of ``members``, the elites imagination uses, where given).

    ME-TRPO's validation (Kurutach et al. 2018, section 4.2) asks whether a policy update improves the
    return under most of the members: a return that rises under one member and falls under the others is
    the policy exploiting that member's errors. Every trajectory of member ``e``'s rollout steps by ``e``'s
    prediction (the action clipped to [-1, 1], as :func:`imagine`), with the same ``key`` for every member,
    so that the members differ by their predictions alone.
    """
    ensemble_size = jax.tree_util.tree_leaves(params)[0].shape[0]

    def one(e):
        member = jax.tree_util.tree_map(lambda p: p[e], params)

        def next_state(obs, action, members, k_noise):
            z = _mlp(member, normalise_inputs(normaliser, obs, jnp.clip(action, -1.0, 1.0)))
            return obs + denormalise_delta(normaliser, z)

        traj, _ = imagine_scan(
            next_state, policy_fn, policy_params, reward_fn, normaliser, start_obs, key, horizon=horizon,
            ensemble_size=ensemble_size, member_mode="fixed", obs_bound=obs_bound, keep_sample=False,
        )
        return traj.reward.sum(axis=-1).mean()

    return jax.vmap(one)(jnp.arange(ensemble_size) if members is None else members)


# next_state(obs [B, obs_dim], action [B, act_dim], member [B] int, key) -> the model's next state [B, obs_dim]
NextStateFn = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


def imagine_scan(
    next_state: NextStateFn,
    policy_fn: PolicyFn,
    policy_params: PyTree,
    reward_fn: RewardFn,
    normaliser: Normaliser,
    start_obs: jax.Array,
    key: jax.Array,
    *,
    horizon: int,
    ensemble_size: int,
    member_mode: str,
    obs_bound: jax.Array | float,
    keep_sample: bool,
    unroll: int = 1,
    members: jax.Array | None = None,
    num_members: jax.Array | int | None = None,
) -> tuple[Transition, jax.Array]:
    """The imagined-rollout scan of every caller: :func:`imagine` (the ensemble's mean, or a fixed noise)
    and :func:`olbo_jax.augmented.imagine` (``pi~``'s own samples, appendix E.1).

    Each of the ``horizon`` steps of one ``lax.scan`` splits its key into (policy, member, noise), draws
    ``a = policy_fn(policy_params, s, k_pi)``, a member per trajectory (a fresh uniform draw per step,
    ``"random"``, or one per trajectory for the whole horizon, ``"fixed"``), the model's next state
    ``next_state(s, a, member, k_noise)``, then bounds it (:func:`bound_obs`, ``obs_bound`` 0: none): the
    reward ``reward_fn(s, a, s')`` and the next step see the bounded state. The transition's ``next_obs``
    is the bounded state, or with ``keep_sample`` the model's sample itself (the action part of ``pi~``,
    whose density the joint TRPO step takes).

    The keys of every step and its members are drawn before the scan, all ``horizon`` steps at once
    (:func:`_step_draws`): the same numbers as drawing them step by step, with no random-number kernels
    in the loop body but the policy's and the model noise's own draws. ``unroll`` (static) is the scan's
    unroll factor: fewer loop trips (on a GPU each returns its predicate to the host), a larger body.

    ``members`` ``[k]`` int (``k`` static, e.g. the elites, :func:`olbo_jax.dynamics.elite_members`): each
    draw is ``members[j]``, ``j`` uniform in ``[0, k)`` from the same key, so the members a batch uses are
    exactly those ``k``; ``None`` draws uniformly over ``[0, ensemble_size)``, the numbers of every run
    before the option, to the bit. ``num_members`` (a traced int in ``[1, k]``, with ``members``) draws
    ``j`` in ``[0, num_members)`` instead: the first ``num_members`` of ``members``, e.g. of all ``E`` ranked
    by held-out error, so that runs with different numbers of elites share one program; the bits are those
    of ``members[:num_members]`` with a static count.

    Returns:
      ``(Transition [B, T, ...], member [B, T] int32)``; ``done`` is 1 at the last step (a time limit).
    """
    if member_mode not in MEMBER_MODES:
        raise ValueError(f"member_mode must be one of {MEMBER_MODES}, got {member_mode!r}")
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon}")
    chex.assert_rank(start_obs, 2)
    batch = start_obs.shape[0]
    key_member, key_scan = jax.random.split(key)
    choices = ensemble_size if members is None else members.shape[0] if num_members is None else num_members
    fixed_members = jax.random.randint(key_member, (batch,), 0, choices)

    def step(obs, xs):
        k_pi, k_noise, members, t = xs
        action = policy_fn(policy_params, obs, k_pi)
        sample = next_state(obs, action, members, k_noise)
        bounded = bound_obs(normaliser, sample, obs_bound)
        reward = reward_fn(obs, action, bounded)
        done = jnp.full((batch,), t == horizon - 1, jnp.float32)
        return bounded, (Transition(obs, action, reward, sample if keep_sample else bounded, done), members)

    k_pi, k_noise, drawn = _step_draws(key_scan, horizon, batch, choices, member_mode, fixed_members)
    xs = (k_pi, k_noise, drawn if members is None else members[drawn], jnp.arange(horizon))
    _, (traj, members) = jax.lax.scan(step, start_obs, xs, unroll=unroll)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [T, B] -> [B, T]
    return jax.tree_util.tree_map(swap, traj), swap(members).astype(jnp.int32)


def _step_draws(key, horizon: int, batch: int, ensemble_size: int, member_mode: str, fixed_members):
    """``(k_pi [T], k_noise [T], members [T, B])`` of :func:`imagine_scan`'s steps: step ``t`` splits the
    ``t``-th of ``horizon`` keys into (policy, member, noise) and, ``"random"``, draws its members from the
    second. Threefry is integer arithmetic, so a ``vmap`` over the steps draws the same bits as each step
    drawing its own."""

    def draws(k):
        k_pi, k_member, k_noise = jax.random.split(k, 3)
        members = jax.random.randint(k_member, (batch,), 0, ensemble_size) if member_mode == "random" else fixed_members
        return k_pi, k_noise, members

    return jax.vmap(draws)(jax.random.split(key, horizon))
