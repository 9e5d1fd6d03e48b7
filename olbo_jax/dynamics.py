"""The ensemble dynamics model: losses of section 4.1, fitting (E.4.2), imagined rollouts.

Model. ``E`` MLPs ``[obs, action] -> 500 -> 500 -> obs`` with ReLU (appendix E.3; ``E = 1`` is the paper's
single model, ``E = 5`` the default, as in ME-TRPO). The parameters of all members are stacked on a leading
``[E]`` axis and evaluated with one ``vmap``: a single fused forward, never a Python loop over members.

Normalisation (E.4.2). Inputs are normalised with the empirical mean and std of the first stage's data
(:class:`Normaliser`; ``DynamicsConfig.update_normaliser_every_stage`` recomputes them at every fit). The
network predicts the *normalised* state difference ``z``; the next state is
``s' = s + delta_mean + delta_std * z``.

Losses (section 4.1, section 5). The error of a prediction is measured in normalised-delta space,
``e = (s'_hat - s') / delta_std`` (for one step this is ``z_hat - z``), and reduced over the ``obs_dim``
axis by one of three norms (``DynamicsConfig.norm``)::

    "mse": ||e||_2^2 = sum_i e_i^2     (the squared l2 norm, the usual choice: a *sum* over dims)
    "l2":  ||e||_2   = sqrt(sum_i e_i^2)  (the norm itself, which section 4.1 argues for)
    "l1":  ||e||_1   = sum_i |e_i|

then averaged over the batch (and over the ``H`` steps of the H-step loss). Members are independent: the
training objective is the *sum* of the members' losses, so each member gets exactly the gradient of its
own loss (and Adam, being element-wise, treats each member as if trained alone).

Fitting (E.4.2). Adam with learning rate 1e-3, minibatches of 512 per member, 40 / min(n, 5) epochs at
stage n. With a buffer of 5 stages' data (E.4.1) that is the same number of gradient steps every stage
(see :func:`fit_steps`), so ``fit`` runs a ``lax.scan`` of a static length.

Static vs traced. :class:`DynamicsConfig` holds everything that sets a shape or a loop count (it is hashable,
pass it as a static argument); :class:`FitHParams` holds the numeric hyperparameters (leaves), so a sweep
over the learning rate is a ``vmap`` of one compiled program. ``imagine``'s ``noise_std`` is traced too.

Example::

    config = DynamicsConfig(obs_size=18, action_size=6)
    state = init(config, key)
    steps = fit_steps(transitions_per_stage=150 * 200, batch_size=config.batch_size)   # 2344
    fit_fn = jax.jit(make_fit(config, steps))
    state, metrics = fit_fn(state, buf, key, FitHParams(learning_rate=1e-3))
    start = sample_start_obs(buf, key, 4000)
    traj = imagine(state.params, state.normaliser, policy_fn, policy_params, env.reward, start, key,
                   horizon=200)                                        # Transition, leaves [B, T, ...]
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from olbo_jax import buffer as buffer_lib
from olbo_jax.norms import NORMS
from olbo_jax.rollout import Transition

PyTree = Any
Params = list  # [{"w": [E, in, out], "b": [E, out]}] per layer
# policy_fn(policy_params, obs [B, obs_dim], key) -> action [B, act_dim]
PolicyFn = Callable[[PyTree, jax.Array, jax.Array], jax.Array]
# reward_fn(obs [..., obs_dim], action [..., act_dim], next_obs [..., obs_dim]) -> reward [...]
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

MEMBER_MODES = ("random", "fixed")


# ----------------------------------------------------------------------------------------------------------
# Configuration and state
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Static settings of the model and its fitting (hashable: a ``jit`` static argument).

    Attributes:
      obs_size, action_size: state and action dimensions.
      ensemble_size: ``E``, the number of members (1 = the paper's single model).
      hidden: hidden layer widths (E.3: two layers of 500).
      norm: the loss, one of ``"mse"``, ``"l2"``, ``"l1"`` (module docstring).
      horizon_h: ``H`` of the H-step loss (1 = the one-step loss).
      batch_size: minibatch per member per gradient step (E.4.2: 512).
      holdout_every: slot ``i`` is held out (never trained on, used for the held-out error) when
        ``(i // holdout_block) % holdout_every == 0``; 0 holds nothing out (metrics are then NaN).
      holdout_block: consecutive slots held out together; the episode length holds out whole episodes.
      update_normaliser_every_stage: recompute the normaliser at every fit, not only the first (E.4.2).
      std_floor: lower bound on every normaliser std (a constant dimension would otherwise divide by 0).
    """

    obs_size: int
    action_size: int
    ensemble_size: int = 5
    hidden: tuple[int, ...] = (500, 500)
    norm: str = "mse"
    horizon_h: int = 1
    batch_size: int = 512
    holdout_every: int = 10
    holdout_block: int = 1
    update_normaliser_every_stage: bool = False
    std_floor: float = 1e-6

    def __post_init__(self):
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if min(self.obs_size, self.action_size, self.ensemble_size, self.horizon_h, self.batch_size) <= 0:
            raise ValueError("sizes must be positive")
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        if self.holdout_every == 1 or self.holdout_every < 0 or self.holdout_block <= 0:
            raise ValueError("holdout_every must be 0 or >= 2 and holdout_block positive")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


@struct.dataclass
class FitHParams:
    """Traced hyperparameters of :func:`fit` (vmappable leaves).

    Attributes:
      learning_rate: Adam's step size (E.4.2: 1e-3), scalar.
      norm_index: ``None`` (the loss is ``DynamicsConfig.norm``) or an int32 scalar indexing :data:`NORMS`:
        the loss then is a traced choice, so runs with different losses share one program (a sweep over
        ``mse``, ``l2`` and ``l1`` in one vmap; :func:`error_norm`).
    """

    learning_rate: jax.Array | float = 1e-3
    norm_index: jax.Array | None = None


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


@struct.dataclass
class DynamicsState:
    """The model, its optimiser state and normaliser.

    Attributes:
      params: list of layers ``{"w": [E, in, out], "b": [E, out]}``.
      opt_state: Adam's state (``optax.scale_by_adam``), kept across fits.
      normaliser: the :class:`Normaliser` in use.
      num_fits: int32 scalar, how many times :func:`fit` has run (0: the normaliser is not set yet).
    """

    params: Params
    opt_state: optax.OptState
    normaliser: Normaliser
    num_fits: jax.Array


def _optimizer() -> optax.GradientTransformation:
    # Adam without its learning rate: fit scales the update by a traced lr (E.4.2: Adam, 1e-3).
    return optax.scale_by_adam()


def fit_steps(transitions_per_stage: int, batch_size: int, epochs_first_stage: float = 40.0) -> int:
    """Gradient steps of one :func:`fit`, ``ceil(epochs_first_stage * D / batch_size)``.

    E.4.2 trains ``40 / min(n, 5)`` epochs at stage ``n``, an epoch being one pass over the whole dataset.
    With ``D`` transitions per stage and a buffer of 5 stages (E.4.1), the dataset at stage ``n`` holds
    ``min(n, 5) D`` transitions, so every stage takes ``40 / min(n, 5) * min(n, 5) D / batch = 40 D / batch``
    steps: a static count. (Steps are counted over the whole dataset as the paper does; the held-out slots
    make each epoch over the training slots slightly shorter.)
    """
    if min(transitions_per_stage, batch_size) <= 0 or epochs_first_stage <= 0:
        raise ValueError("fit_steps needs positive sizes")
    return int(math.ceil(epochs_first_stage * transitions_per_stage / batch_size))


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


def identity_normaliser(obs_size: int, action_size: int) -> Normaliser:
    """Zero means and unit stds: normalisation does nothing."""
    zo, za = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
    return Normaliser(zo, zo + 1.0, za, za + 1.0, zo, zo + 1.0)


def init(config: DynamicsConfig, key: jax.Array) -> DynamicsState:
    """A fresh model: random members, Adam state, identity normaliser (set by the first :func:`fit`)."""
    params = init_params(config, key)
    return DynamicsState(
        params=params,
        opt_state=_optimizer().init(params),
        normaliser=identity_normaliser(config.obs_size, config.action_size),
        num_fits=jnp.zeros((), jnp.int32),
    )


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


# ----------------------------------------------------------------------------------------------------------
# Losses (section 4.1, section 5)
# ----------------------------------------------------------------------------------------------------------


def _safe_norm(sq_sum: jax.Array) -> jax.Array:
    """``sqrt`` whose gradient at 0 is 0 rather than NaN (the double-where trick), exact elsewhere."""
    pos = sq_sum > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq_sum, 1.0)), 0.0)


def error_norm(err: jax.Array, norm: str | jax.Array) -> jax.Array:
    """``[..., obs_dim] -> [...]``: ``||e||_2^2`` ("mse"), ``||e||_2`` ("l2") or ``||e||_1`` ("l1").

    ``norm`` may also be a traced int32 index into :data:`NORMS`: all three are computed (elementwise, cheap
    beside the network) and the indexed one is selected, with the value and gradient of that norm alone.
    """
    if not isinstance(norm, str):
        return jnp.select([norm == i for i in range(len(NORMS))], [error_norm(err, n) for n in NORMS])
    if norm == "mse":
        return jnp.sum(jnp.square(err), axis=-1)
    if norm == "l2":
        return _safe_norm(jnp.sum(jnp.square(err), axis=-1))
    if norm == "l1":
        return jnp.sum(jnp.abs(err), axis=-1)
    raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")


def model_loss(params: Params, normaliser: Normaliser, batch: Transition, norm: str | jax.Array) -> jax.Array:
    """Per-member prediction loss, the H-step loss of section 4.1 (``H = 1``: the one-step loss).

    Starting from ``s_hat_0 = obs[..., 0, :]``, the model's own predictions are fed back in,
    ``s_hat_{h+1} = predict(s_hat_h, action_h)``, and step ``h`` costs
    ``norm((s_hat_{h+1} - next_obs_h) / delta_std)``. For one step this is the normalised-delta error
    ``z_hat - z``. The loss averages over steps and batch.

    Args:
      batch: leaves ``[E, B, ...]`` (one transition per sample: ``H = 1``) or ``[E, B, H, ...]`` (``H``
        consecutive transitions of one episode per sample). A shared ``[B, ...]`` / ``[B, H, ...]`` batch
        is not accepted: give every member its own (broadcast it if need be).
      norm: ``"mse"``, ``"l2"`` or ``"l1"``, or a traced index into :data:`NORMS` (:func:`error_norm`).
    Returns:
      ``[E]``.
    """
    if batch.obs.ndim == 3:
        batch = jax.tree_util.tree_map(lambda x: x[:, :, None], batch)
    horizon = batch.obs.shape[2]
    s = batch.obs[:, :, 0]
    total = 0.0
    for h in range(horizon):  # H is small and static
        s = predict(params, normaliser, s, batch.action[:, :, h])
        err = (s - batch.next_obs[:, :, h]) / normaliser.delta_std
        total = total + error_norm(err, norm).mean(axis=-1)
    return total / horizon


# ----------------------------------------------------------------------------------------------------------
# Fitting (E.4.2)
# ----------------------------------------------------------------------------------------------------------


def holdout_mask(config: DynamicsConfig, capacity: int) -> np.ndarray:
    """``[capacity]`` bool (static, numpy): the slots kept out of training, for the held-out error."""
    if config.holdout_every == 0:
        return np.zeros((capacity,), bool)
    return (np.arange(capacity) // config.holdout_block) % config.holdout_every == 0


def window_starts(buf: buffer_lib.ReplayBuffer, config: DynamicsConfig) -> jax.Array:
    """``[capacity]`` bool: slots that may start a training sample of ``H = config.horizon_h`` transitions.

    Assumes episodes are stored contiguously in time order (``rollout.flatten`` then ``buffer.add``), each
    ending with ``done = 1``. A window ``i, i+1, ..., i+H-1`` (slots modulo capacity) qualifies when all its
    slots are valid training slots and none but the last ends an episode; the newest slot (``insert - 1``)
    counts as an episode end too, since the slot after it is the oldest data.
    """
    capacity = buf.capacity
    ok = buffer_lib.valid_mask(buf) & jnp.asarray(~holdout_mask(config, capacity))
    slots = jnp.arange(capacity)
    ends = (buf.data.done > 0) | (slots == (buf.insert - 1) % capacity)
    starts = ok
    for h in range(1, config.horizon_h):
        starts = starts & jnp.roll(ok, -h) & ~jnp.roll(ends, -(h - 1))
    return starts


def _member_orders(key: jax.Array, eligible: jax.Array, ensemble_size: int) -> jax.Array:
    """``[E, capacity]``: per member, a uniformly random order of the eligible slots, the rest after them.

    Sorting i.i.d. uniform keys gives a uniform permutation; ineligible slots get key 2 and sort last.
    """
    u = jax.random.uniform(key, (ensemble_size, eligible.shape[0]))
    return jnp.argsort(jnp.where(eligible[None], u, 2.0), axis=-1).astype(jnp.int32)


def _gather_windows(data: Transition, start: jax.Array, horizon: int) -> Transition:
    """``start [E, B]`` -> leaves ``[E, B, H, ...]`` of slots ``start + h`` (modulo capacity)."""
    capacity = data.obs.shape[0]
    idx = (start[..., None] + jnp.arange(horizon)) % capacity
    return jax.tree_util.tree_map(lambda d: d[idx], data)


ExtraLoss = Callable[[Params, Normaliser, Transition], jax.Array]


def adam_step(
    params: Params,
    opt_state: optax.OptState,
    normaliser: Normaliser,
    data: Transition,
    start: jax.Array,
    learning_rate: jax.Array | float,
    *,
    horizon: int,
    norm: str | jax.Array,
    extra_loss: ExtraLoss | None = None,
) -> tuple[Params, optax.OptState, jax.Array]:
    """One Adam step of the ensemble's loss on the windows of ``data`` that start at ``start`` (E.4.2).

    The one model step of every caller: :func:`fit`'s steps and OLBO's model-learning steps
    (:mod:`olbo_jax.olbo`). The callers draw their windows differently, so the draw is theirs: ``fit`` walks
    each member's shuffled order of the eligible slots (an epoch visits each once), OLBO draws uniformly with
    replacement; both give ``start [E, B]`` of slots of :func:`window_starts`.

    Args:
      data: the buffer's transitions, leaves ``[capacity, ...]``; start: ``[E, B]`` int, slot of each
        member's sample; learning_rate: traced scalar.
      horizon: ``H`` (static); norm: ``"mse"``, ``"l2"``, ``"l1"`` or a traced index (:func:`error_norm`).
      extra_loss: ``(params, normaliser, batch [E, B, H, ...]) -> scalar`` added to the summed member
        losses (the D^G term of eq. (4.8)); ``None`` adds nothing.
    Returns:
      ``(params, opt_state, losses [E])``, the losses before the step.
    """
    batch = _gather_windows(data, start, horizon)

    def objective(p):
        losses = model_loss(p, normaliser, batch, norm)
        total = losses.sum() if extra_loss is None else losses.sum() + extra_loss(p, normaliser, batch)
        return total, losses

    grads, losses = jax.grad(objective, has_aux=True)(params)
    updates, opt_state = _optimizer().update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, u: p - learning_rate * u, params, updates)
    return params, opt_state, losses


def _holdout_error(params: Params, normaliser: Normaliser, buf, config: DynamicsConfig, norm) -> jax.Array:
    """``[E]`` one-step loss (``norm``) over the valid held-out slots; NaN when there are none."""
    idx = np.nonzero(holdout_mask(config, buf.capacity))[0]
    if idx.size == 0:
        return jnp.full((config.ensemble_size,), jnp.nan)
    data = jax.tree_util.tree_map(lambda d: d[idx], buf.data)
    w = (jnp.asarray(idx) < buf.count).astype(jnp.float32)
    pred = predict(params, normaliser, data.obs, data.action)  # [E, n, obs]
    per = error_norm((pred - data.next_obs) / normaliser.delta_std, norm)  # [E, n]
    n = w.sum()
    return jnp.where(n > 0, (per * w).sum(-1) / jnp.maximum(n, 1.0), jnp.nan)


def fit(
    state: DynamicsState,
    buf: buffer_lib.ReplayBuffer,
    key: jax.Array,
    hparams: FitHParams,
    *,
    config: DynamicsConfig,
    num_steps: int,
    extra_loss: ExtraLoss | None = None,
) -> tuple[DynamicsState, dict[str, jax.Array]]:
    """``num_steps`` Adam steps on the ensemble over the buffer's training slots (E.4.2).

    Pure and jittable (``config``, ``num_steps`` static; or use :func:`make_fit`); ``hparams`` is traced.

    Normaliser: set from the training slots at the first fit (or every fit with
    ``config.update_normaliser_every_stage``), before any step.
    Sampling: each member draws its own uniformly random order of the eligible start slots
    (:func:`window_starts`) and walks through it ``batch_size`` at a time, wrapping around, so every epoch
    visits each slot once. The order is drawn once per fit and reused by its epochs ("shuffle once";
    a fresh sort per epoch would cost a sort of the whole buffer per step under ``vmap``).
    Held-out error: the one-step loss on the held-out slots (:func:`holdout_mask`), before and after.

    Args:
      buf: a :class:`~olbo_jax.buffer.ReplayBuffer` of :class:`Transition` (leaves ``[capacity, ...]``).
      num_steps: gradient steps (:func:`fit_steps`).
      extra_loss: ``(params, normaliser, batch [E, B, H, ...]) -> scalar`` added to the objective (e.g. the
        discrepancy term of eq. (4.8), :func:`olbo_jax.discrepancy.dg_loss`); ``None`` adds nothing.
    Returns:
      ``(state, metrics)``; metrics: ``train_loss`` ``[E]`` (mean over the last tenth of the steps),
      ``train_loss_mean``, ``holdout_loss`` ``[E]``, ``holdout_loss_mean``, ``holdout_loss_before`` ``[E]``
      (with the params before this fit), ``holdout_loss_before_mean``, ``num_train_starts``.
    """
    if num_steps <= 0:
        raise ValueError(f"num_steps must be positive, got {num_steps}")
    chex.assert_shape(buf.data.obs, (buf.capacity, config.obs_size))
    chex.assert_shape(buf.data.action, (buf.capacity, config.action_size))
    chex.assert_shape(buf.data.next_obs, (buf.capacity, config.obs_size))
    recompute = (state.num_fits == 0) | config.update_normaliser_every_stage
    train_slots = buffer_lib.valid_mask(buf) & jnp.asarray(~holdout_mask(config, buf.capacity))
    fresh = normaliser_from_data(buf.data, train_slots, config.std_floor)
    normaliser = jax.tree_util.tree_map(lambda a, b: jnp.where(recompute, a, b), fresh, state.normaliser)

    eligible = window_starts(buf, config)
    num_eligible = jnp.maximum(eligible.sum(), 1)
    orders = _member_orders(key, eligible, config.ensemble_size)  # [E, capacity]
    norm = config.norm if hparams.norm_index is None else hparams.norm_index
    before = _holdout_error(state.params, normaliser, buf, config, norm)

    def step(carry, k):
        params, opt_state = carry
        pos = (k * config.batch_size + jnp.arange(config.batch_size)) % num_eligible
        start = jnp.take_along_axis(orders, jnp.broadcast_to(pos, (config.ensemble_size, pos.shape[0])), 1)
        params, opt_state, losses = adam_step(
            params, opt_state, normaliser, buf.data, start, hparams.learning_rate,
            horizon=config.horizon_h, norm=norm, extra_loss=extra_loss,
        )
        return (params, opt_state), losses

    (params, opt_state), losses = jax.lax.scan(
        step, (state.params, state.opt_state), jnp.arange(num_steps, dtype=jnp.int32)
    )
    after = _holdout_error(params, normaliser, buf, config, norm)
    train_loss = losses[-max(1, num_steps // 10) :].mean(0)
    metrics = {
        "train_loss": train_loss,
        "train_loss_mean": train_loss.mean(),
        "holdout_loss": after,
        "holdout_loss_mean": after.mean(),
        "holdout_loss_before": before,
        "holdout_loss_before_mean": before.mean(),
        "num_train_starts": eligible.sum(),
    }
    new_state = DynamicsState(params, opt_state, normaliser, state.num_fits + 1)
    return new_state, metrics


def make_fit(config: DynamicsConfig, num_steps: int):
    """``fit(state, buffer, key, hparams) -> (state, metrics)`` with the static sizes bound (jit it)."""
    return functools.partial(fit, config=config, num_steps=int(num_steps))


# ----------------------------------------------------------------------------------------------------------
# Imagined rollouts
# ----------------------------------------------------------------------------------------------------------


def sample_start_obs(buf: buffer_lib.ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size, obs_dim]`` start states, uniform with replacement over the buffer's valid slots."""
    return buffer_lib.sample(buf, key, batch_size).obs


def _is_static_zero(x) -> bool:
    return isinstance(x, (int, float)) and x == 0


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
    )
    return traj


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
    fixed_members = jax.random.randint(key_member, (batch,), 0, ensemble_size)

    def step(obs, xs):
        k_pi, k_noise, members, t = xs
        action = policy_fn(policy_params, obs, k_pi)
        sample = next_state(obs, action, members, k_noise)
        bounded = bound_obs(normaliser, sample, obs_bound)
        reward = reward_fn(obs, action, bounded)
        done = jnp.full((batch,), t == horizon - 1, jnp.float32)
        return bounded, (Transition(obs, action, reward, sample if keep_sample else bounded, done), members)

    xs = (*_step_draws(key_scan, horizon, batch, ensemble_size, member_mode, fixed_members), jnp.arange(horizon))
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
