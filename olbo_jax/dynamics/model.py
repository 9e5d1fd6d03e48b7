"""The ensemble dynamics model: the network, its normaliser and its Gaussian density.

Network (appendix E.3). ``E`` MLPs ``[obs, action] -> 500 -> 500 -> obs`` with ReLU (``E = 1`` is the paper's
single model, ``E = 5`` the default, as in ME-TRPO). The parameters of all members are stacked on a leading
``[E]`` axis and evaluated with one ``vmap``: a single fused forward, never a Python loop over members
(:func:`ensemble_apply`; :func:`member_apply` runs each row's own member alone).

Normalisation (E.4.2). Inputs are normalised with the empirical mean and std of the first stage's data
(:class:`Normaliser`; ``DynamicsConfig.update_normaliser_every_stage`` recomputes them at every fit). The
network predicts the *normalised* state difference ``z``; the next state is
``s' = s + delta_mean + delta_std * z`` (:func:`predict`).

Density. With a state-independent Gaussian noise in normalised-delta space the model is
``s' ~ N(predict, diag((exp(log_std) delta_std)^2))`` (:func:`log_prob`): the stochastic model of imagined
rollouts with noise (:func:`olbo_jax.dynamics.imagine`) and the model part of the augmented policy of
appendix E.1 (:mod:`olbo_jax.augmented`).

Example::

    params = init_params(DynamicsConfig(obs_size=18, action_size=6), key)         # leaves [E, ...]
    normaliser = normaliser_from_data(buf.data, buffer.valid_mask(buf))
    next_obs = predict(params, normaliser, obs, action)                             # [E, B, obs_dim]
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from olbo_jax.rollout import Transition

if TYPE_CHECKING:
    from olbo_jax.dynamics.fitting import DynamicsConfig

PyTree = Any
Params = list  # [{"w": [E, in, out], "b": [E, out]}] per layer


@struct.dataclass
class Normaliser:
    """Empirical statistics of the model's data (E.4.2); every field ``[dim]``.

    ``obs_*`` and ``action_*`` normalise the inputs, ``delta_*`` the target ``s' - s``.
    """

    obs_mean: jax.Array
    obs_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array
    delta_mean: jax.Array
    delta_std: jax.Array


# ----------------------------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------------------------


def _layer_sizes(config: DynamicsConfig) -> list[int]:
    return [config.obs_size + config.action_size, *config.hidden, config.obs_size]


def _init_member(key: jax.Array, sizes: list[int]) -> Params:
    """One member: He-normal hidden layers (ReLU follows them), LeCun-normal output, zero biases."""
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        scale = jnp.sqrt((1.0 if last else 2.0) / n_in)
        layers.append({"w": scale * jax.random.normal(k, (n_in, n_out)), "b": jnp.zeros((n_out,))})
    return layers


def init_params(config: DynamicsConfig, key: jax.Array) -> Params:
    """Stacked parameters, leaves ``[E, ...]``; each member from its own key, so members start different."""
    keys = jax.random.split(key, config.ensemble_size)
    return jax.vmap(functools.partial(_init_member, sizes=_layer_sizes(config)))(keys)


def _mlp(member: Params, x: jax.Array) -> jax.Array:
    """One member: ``x [..., in] -> [..., out]``, ReLU between layers."""
    for layer in member[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ member[-1]["w"] + member[-1]["b"]


def ensemble_apply(params: Params, x: jax.Array) -> jax.Array:
    """Raw network outputs of every member, one fused (vmapped) forward.

    Args:
      params: leaves ``[E, ...]``.
      x: ``[B, in]`` (one batch seen by every member) or ``[E, B, in]`` (one batch per member).
    Returns:
      ``[E, B, out]``.
    """
    in_axis = 0 if x.ndim == 3 else None
    return jax.vmap(_mlp, in_axes=(0, in_axis))(params, x)


MEMBER_TILE = 128  # rows per tile of member_apply's grouped forward


def member_apply(params: Params, x: jax.Array, member: jax.Array, *, tile: int = MEMBER_TILE) -> jax.Array:
    """Each row's own member's output, ``ensemble_apply(params, x)[member[b], b]`` ``[B, out]``, for about
    ``1 / E`` of its arithmetic.

    The rows are sorted by member and cut into tiles of ``tile`` rows. A tile holds one member's rows or a
    few members' (the members are contiguous once sorted), so there are at most ``ceil(B / tile) + E - 1``
    (tile, member) pairs, a static count; each pair runs its member's network on its tile, the other
    members' rows are masked to 0, and a tile's pairs are summed (one non-zero term per row: exact). Each
    row meets the same member's weights as in :func:`ensemble_apply`, so the two agree up to the float
    rounding of the matmuls' shapes. Where the pairs are no fewer rows than ``E x B`` (a small batch, as an
    imagined step's 20 rows), every member runs and each row's is selected.

    Args:
      params: leaves ``[E, ...]``; x: ``[B, in]``; member: ``[B]`` int in ``[0, E)``; tile: static.
    """
    ensemble = jax.tree_util.tree_leaves(params)[0].shape[0]
    rows = x.shape[0]
    n_tiles = -(-rows // tile)
    pairs = n_tiles + ensemble - 1
    if pairs * tile >= ensemble * rows:
        return ensemble_apply(params, x)[member, jnp.arange(rows)]
    order = jnp.argsort(member, stable=True)
    pad = n_tiles * tile - rows  # padding rows join the last member: the order stays sorted
    sorted_member = jnp.concatenate([member[order], jnp.full((pad,), ensemble - 1, member.dtype)])
    sorted_x = jnp.concatenate([x[order], jnp.zeros((pad, x.shape[1]), x.dtype)]).reshape(n_tiles, tile, -1)
    tiles = sorted_member.reshape(n_tiles, tile)
    first, count = tiles[:, 0], tiles[:, -1] - tiles[:, 0] + 1  # a tile's first member, how many it holds
    start = jnp.cumsum(count) - count  # its first pair
    pair = jnp.arange(pairs)
    pair_tile = jnp.searchsorted(start, pair, side="right", method="compare_all") - 1  # one fused op
    used = pair < start[-1] + count[-1]
    pair_member = jnp.where(used, first[pair_tile] + pair - start[pair_tile], 0)
    out = jax.vmap(_mlp)(jax.tree_util.tree_map(lambda p: p[pair_member], params), sorted_x[pair_tile])  # [P, tile, out]
    mine = used[:, None] & (tiles[pair_tile] == pair_member[:, None])
    out = jax.ops.segment_sum(jnp.where(mine[..., None], out, 0.0), pair_tile, n_tiles, indices_are_sorted=True)
    unsort = jnp.zeros_like(order).at[order].set(jnp.arange(rows, dtype=order.dtype))
    return out.reshape(n_tiles * tile, -1)[unsort]


# ----------------------------------------------------------------------------------------------------------
# Normaliser
# ----------------------------------------------------------------------------------------------------------


def identity_normaliser(obs_size: int, action_size: int) -> Normaliser:
    """Zero means and unit stds: normalisation does nothing."""
    zo, za = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
    return Normaliser(zo, zo + 1.0, za, za + 1.0, zo, zo + 1.0)


def _masked_mean_std(x: jax.Array, w: jax.Array, floor: float) -> tuple[jax.Array, jax.Array]:
    n = jnp.maximum(w.sum(), 1.0)
    mean = (w[:, None] * x).sum(0) / n
    var = (w[:, None] * jnp.square(x - mean)).sum(0) / n
    return mean, jnp.maximum(jnp.sqrt(var), floor)


def normaliser_from_data(
    transitions: Transition, valid_mask: jax.Array, std_floor: float = 1e-6
) -> Normaliser:
    """Empirical mean and (population) std of the rows where ``valid_mask`` holds (E.4.2).

    Args:
      transitions: leaves ``[N, ...]`` (e.g. ``buffer.data``).
      valid_mask: ``[N]`` bool, the rows to use.
      std_floor: every std is at least this.
    """
    w = valid_mask.astype(jnp.float32)
    om, os_ = _masked_mean_std(transitions.obs, w, std_floor)
    am, as_ = _masked_mean_std(transitions.action, w, std_floor)
    dm, ds = _masked_mean_std(transitions.next_obs - transitions.obs, w, std_floor)
    return Normaliser(om, os_, am, as_, dm, ds)


def normalise_inputs(normaliser: Normaliser, obs: jax.Array, action: jax.Array) -> jax.Array:
    """``[..., obs_dim], [..., act_dim] -> [..., obs_dim + act_dim]``, the network's input."""
    return jnp.concatenate(
        [
            (obs - normaliser.obs_mean) / normaliser.obs_std,
            (action - normaliser.action_mean) / normaliser.action_std,
        ],
        axis=-1,
    )


def normalise_delta(normaliser: Normaliser, delta: jax.Array) -> jax.Array:
    """``s' - s`` ``[..., obs_dim]`` -> the network's target ``z``."""
    return (delta - normaliser.delta_mean) / normaliser.delta_std


def denormalise_delta(normaliser: Normaliser, z: jax.Array) -> jax.Array:
    """The network's output ``z`` ``[..., obs_dim]`` -> ``s' - s`` (inverse of :func:`normalise_delta`)."""
    return normaliser.delta_mean + normaliser.delta_std * z


def bound_obs(normaliser: Normaliser, obs: jax.Array, bound: jax.Array | float) -> jax.Array:
    """``obs [..., obs_dim]`` clipped to ``obs_mean +- bound * obs_std`` (the model's input normalisation);
    ``bound`` 0 (static or traced) leaves it as is.

    An imagined trajectory that leaves the data can blow up: a ReLU network grows with its input, so each
    step feeds the next a larger state (docs/experiments/obs-bound.md). The
    bound keeps such a trajectory at the edge of the data instead. The paper does not bound its states.
    """
    if _is_static_zero(bound):
        return obs
    lo, hi = normaliser.obs_mean - bound * normaliser.obs_std, normaliser.obs_mean + bound * normaliser.obs_std
    return jnp.where(bound > 0, jnp.clip(obs, lo, hi), obs)


def _is_static_zero(x) -> bool:
    return isinstance(x, (int, float)) and x == 0


# ----------------------------------------------------------------------------------------------------------
# Prediction and density
# ----------------------------------------------------------------------------------------------------------


def predict(params: Params, normaliser: Normaliser, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Every member's next-state mean ``s + denormalise(z)``.

    Args:
      params: leaves ``[E, ...]``.
      obs, action: ``[B, obs_dim], [B, act_dim]`` (shared by the members) or ``[E, B, ...]`` (per member).
    Returns:
      ``[E, B, obs_dim]``.
    """
    z = ensemble_apply(params, normalise_inputs(normaliser, obs, action))
    return obs + denormalise_delta(normaliser, z)


def log_prob(
    params: Params,
    normaliser: Normaliser,
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    log_std: jax.Array,
) -> jax.Array:
    """``log M(s' | s, a)`` of the Gaussian model ``s' ~ N(predict, diag((exp(log_std) delta_std)^2))``.

    The noise is state-independent and lives in normalised-delta space (as in :func:`imagine`); the density
    is of ``s'`` itself, so it includes the Jacobian ``-sum log delta_std``.

    Args:
      obs, action, next_obs: ``[B, ...]`` or ``[E, B, ...]`` as in :func:`predict`.
      log_std: scalar or ``[obs_dim]`` (or ``[E, 1, obs_dim]``), log of the std in normalised units.
    Returns:
      ``[E, B]``.
    """
    return gaussian_log_prob(normaliser, predict(params, normaliser, obs, action), next_obs, log_std)


def gaussian_log_prob(normaliser: Normaliser, mean: jax.Array, next_obs: jax.Array, log_std: jax.Array) -> jax.Array:
    """:func:`log_prob` of ``next_obs`` about the next-state means ``mean`` ``[..., obs_dim]`` -> ``[...]``."""
    eps = (next_obs - mean) / (normaliser.delta_std * jnp.exp(log_std))
    log_std = jnp.broadcast_to(log_std, mean.shape)
    per_dim = -0.5 * jnp.square(eps) - log_std - jnp.log(normaliser.delta_std) - 0.5 * jnp.log(2.0 * jnp.pi)
    return per_dim.sum(-1)
