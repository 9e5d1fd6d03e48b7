"""Fitting the ensemble to the replay buffer (E.4.2): training windows, the held-out slots, Adam steps.

Data. A training sample is a window of ``H`` consecutive transitions of one episode (``H = 1``: one
transition; :func:`window_starts`), scored by the H-step loss of section 4.1
(:func:`olbo_jax.dynamics.model_loss`). Some slots are held out, never trained on, and give the held-out
error before and after each fit (:func:`holdout_mask`).

Optimiser (E.4.2). Adam with learning rate 1e-3, minibatches of 512 per member, 40 / min(n, 5) epochs at
stage n. With a buffer of 5 stages' data (E.4.1) that is the same number of gradient steps every stage
(see :func:`fit_steps`), so ``fit`` runs a ``lax.scan`` of a static length. The normaliser is set from the
training slots at the first fit (:mod:`olbo_jax.dynamics.model`).

Early stopping (``DynamicsConfig.eval_every`` > 0; 0, the default, is the fit above to the bit). Every
``eval_every`` steps each member's held-out error is measured (:func:`holdout_error`); each member keeps a
snapshot of its best-held-out params, and a member with more than ``FitHParams.patience`` evaluations in a
row without improvement is frozen for the rest of the fit; the fit returns each member's best snapshot. This is
the held-out early stopping of the MBPO and PETS code (Janner et al. 2019; Chua et al. 2018), per member
(:func:`_train_early_stopping`).

Static vs traced. :class:`DynamicsConfig` holds everything that sets a shape or a loop count (it is hashable,
pass it as a static argument); :class:`FitHParams` holds the numeric hyperparameters (leaves), so a sweep
over the learning rate, or over the losses, is a ``vmap`` of one compiled program.

Example::

    config = DynamicsConfig(obs_size=18, action_size=6)
    state = init(config, key)
    steps = fit_steps(transitions_per_stage=150 * 200, batch_size=config.batch_size)   # 2344
    fit_fn = jax.jit(make_fit(config, steps))
    state, metrics = fit_fn(state, buf, key, FitHParams(learning_rate=1e-3))
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from olbo_jax import buffer as buffer_lib
from olbo_jax.dynamics.loss import NORMS, error_norm, model_loss
from olbo_jax.dynamics.model import (
    Normaliser,
    Params,
    identity_normaliser,
    init_params,
    normaliser_from_data,
    predict,
)
from olbo_jax.rollout import Transition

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
      norm: the loss, a name of :data:`~olbo_jax.dynamics.loss.ERROR_NORMS` (``"mse"``, ``"l2"``, ``"l1"``).
      horizon_h: ``H`` of the H-step loss (1 = the one-step loss).
      batch_size: minibatch per member per gradient step (E.4.2: 512).
      holdout_every: slot ``i`` is held out (never trained on, used for the held-out error) when
        ``(i // holdout_block) % holdout_every == 0``; 0 holds nothing out (metrics are then NaN).
      holdout_block: consecutive slots held out together; the episode length holds out whole episodes.
      update_normaliser_every_stage: recompute the normaliser at every fit, not only the first (E.4.2).
      std_floor: lower bound on every normaliser std (a constant dimension would otherwise divide by 0).
      eval_every: early stopping on the held-out error, evaluated every this many gradient steps
        (:func:`_train_early_stopping`; ``FitHParams.patience``); 0 (the default) trains every step.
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
    eval_every: int = 0

    def __post_init__(self):
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if min(self.obs_size, self.action_size, self.ensemble_size, self.horizon_h, self.batch_size) <= 0:
            raise ValueError("sizes must be positive")
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        if self.holdout_every == 1 or self.holdout_every < 0 or self.holdout_block <= 0:
            raise ValueError("holdout_every must be 0 or >= 2 and holdout_block positive")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


@struct.dataclass
class FitHParams:
    """Traced hyperparameters of :func:`fit` (vmappable leaves).

    Attributes:
      learning_rate: Adam's step size (E.4.2: 1e-3), scalar.
      norm_index: ``None`` (the loss is ``DynamicsConfig.norm``) or an int32 scalar indexing :data:`NORMS`:
        the loss then is a traced choice, so runs with different losses share one program (a sweep over
        ``mse``, ``l2`` and ``l1`` in one vmap; :func:`error_norm`).
      patience: with ``DynamicsConfig.eval_every`` > 0, the evaluations in a row without a lower held-out
        error a member tolerates; it is frozen at the next (0: at its first miss; MBPO's
        ``max_epochs_since_update``, 5). A scalar that sets no shape: a sweep over it is a ``vmap``.
        ``None`` (no leaf, so a fit without early stopping vmaps as before): :data:`DEFAULT_PATIENCE`.
    """

    learning_rate: jax.Array | float = 1e-3
    norm_index: jax.Array | None = None
    patience: jax.Array | float | None = None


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


DEFAULT_PATIENCE = 5.0  # FitHParams.patience's None: MBPO's max_epochs_since_update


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


def init(config: DynamicsConfig, key: jax.Array) -> DynamicsState:
    """A fresh model: random members, Adam state, identity normaliser (set by the first :func:`fit`)."""
    params = init_params(config, key)
    return DynamicsState(
        params=params,
        opt_state=_optimizer().init(params),
        normaliser=identity_normaliser(config.obs_size, config.action_size),
        num_fits=jnp.zeros((), jnp.int32),
    )


# ----------------------------------------------------------------------------------------------------------
# Training windows and the held-out slots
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


# ----------------------------------------------------------------------------------------------------------
# Adam steps and the fit
# ----------------------------------------------------------------------------------------------------------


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


def holdout_error(params: Params, normaliser: Normaliser, buf: buffer_lib.ReplayBuffer, config: DynamicsConfig,
                  norm: str | jax.Array) -> jax.Array:
    """``[E]`` each member's one-step loss (``norm``, a name or a traced index) over the buffer's valid held-out
    slots (:func:`holdout_mask`); NaN when there are none.

    What :func:`fit` reports before and after, what its early stopping compares, and what ranks the elites
    (:func:`elite_members`).
    """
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
    ``config.update_normaliser_every_stage``), before any step (:func:`_fit_normaliser`).
    Sampling: each member draws its own uniformly random order of the eligible start slots
    (:func:`window_starts`) and walks through it ``batch_size`` at a time, wrapping around, so every epoch
    visits each slot once (:func:`_train`). The order is drawn once per fit and reused by its epochs
    ("shuffle once"; a fresh sort per epoch would cost a sort of the whole buffer per step under ``vmap``).
    Held-out error: the one-step loss on the held-out slots (:func:`holdout_mask`), before and after.
    Early stopping (``config.eval_every`` > 0, :func:`_train_early_stopping`): each member stops after
    more than ``hparams.patience`` evaluations in a row without a better held-out error and the fit returns each member's
    best-held-out params; ``holdout_loss`` is then theirs.

    Args:
      buf: a :class:`~olbo_jax.buffer.ReplayBuffer` of :class:`Transition` (leaves ``[capacity, ...]``).
      num_steps: gradient steps (:func:`fit_steps`).
      extra_loss: ``(params, normaliser, batch [E, B, H, ...]) -> scalar`` added to the objective (e.g. the
        discrepancy term of eq. (4.8), :func:`olbo_jax.discrepancy.dg_loss`); ``None`` adds nothing.
    Returns:
      ``(state, metrics)``; metrics: ``train_loss`` ``[E]`` (mean over the last tenth of the steps),
      ``train_loss_mean``, ``holdout_loss`` ``[E]``, ``holdout_loss_mean``, ``holdout_loss_before`` ``[E]``
      (with the params before this fit), ``holdout_loss_before_mean``, ``num_train_starts``; with early
      stopping also ``steps_taken`` ``[E]`` (the fraction of the steps each member trained),
      ``steps_taken_mean`` and ``holdout_evals`` ``[num_steps // eval_every, E]`` (each evaluation's errors).
    """
    if num_steps <= 0:
        raise ValueError(f"num_steps must be positive, got {num_steps}")
    chex.assert_shape(buf.data.obs, (buf.capacity, config.obs_size))
    chex.assert_shape(buf.data.action, (buf.capacity, config.action_size))
    chex.assert_shape(buf.data.next_obs, (buf.capacity, config.obs_size))
    normaliser = _fit_normaliser(state, buf, config)
    eligible = window_starts(buf, config)
    num_eligible = jnp.maximum(eligible.sum(), 1)
    orders = _member_orders(key, eligible, config.ensemble_size)  # [E, capacity]
    norm = config.norm if hparams.norm_index is None else hparams.norm_index
    before = holdout_error(state.params, normaliser, buf, config, norm)
    if config.eval_every == 0:
        params, opt_state, losses = _train(
            state.params, state.opt_state, normaliser, buf.data, orders, num_eligible, hparams.learning_rate,
            config=config, num_steps=num_steps, norm=norm, extra_loss=extra_loss,
        )
        stopping = {}
    else:
        params, opt_state, losses, stopping = _train_early_stopping(
            state.params, state.opt_state, normaliser, buf, orders, num_eligible, hparams, before,
            config=config, num_steps=num_steps, norm=norm, extra_loss=extra_loss,
        )
    after = holdout_error(params, normaliser, buf, config, norm)
    metrics = {**_fit_metrics(losses, before, after, eligible), **stopping}
    return DynamicsState(params, opt_state, normaliser, state.num_fits + 1), metrics


def _fit_normaliser(state: DynamicsState, buf: buffer_lib.ReplayBuffer, config: DynamicsConfig) -> Normaliser:
    """The normaliser of this fit: the training slots' statistics at the first fit (or at every fit with
    ``config.update_normaliser_every_stage``), else the state's (E.4.2)."""
    recompute = (state.num_fits == 0) | config.update_normaliser_every_stage
    train_slots = buffer_lib.valid_mask(buf) & jnp.asarray(~holdout_mask(config, buf.capacity))
    fresh = normaliser_from_data(buf.data, train_slots, config.std_floor)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(recompute, a, b), fresh, state.normaliser)


def _train(
    params: Params,
    opt_state: optax.OptState,
    normaliser: Normaliser,
    data: Transition,
    orders: jax.Array,
    num_eligible: jax.Array,
    learning_rate: jax.Array | float,
    *,
    config: DynamicsConfig,
    num_steps: int,
    norm: str | jax.Array,
    extra_loss: ExtraLoss | None,
) -> tuple[Params, optax.OptState, jax.Array]:
    """:func:`fit`'s ``num_steps`` :func:`adam_step`'s in one ``lax.scan``: step ``k`` takes each member's
    next ``batch_size`` slots of its order ``orders [E, capacity]``, wrapping around after its first
    ``num_eligible`` (the eligible slots). Returns ``(params, opt_state, losses [num_steps, E])``."""

    def step(carry, k):
        params, opt_state = carry
        pos = (k * config.batch_size + jnp.arange(config.batch_size)) % num_eligible
        start = jnp.take_along_axis(orders, jnp.broadcast_to(pos, (config.ensemble_size, pos.shape[0])), 1)
        params, opt_state, losses = adam_step(
            params, opt_state, normaliser, data, start, learning_rate,
            horizon=config.horizon_h, norm=norm, extra_loss=extra_loss,
        )
        return (params, opt_state), losses

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jnp.arange(num_steps, dtype=jnp.int32))
    return params, opt_state, losses


def _masked(active: jax.Array, new, old):
    """``new`` where a member is ``active`` (``[E]`` bool), else ``old``, leaf by leaf: the params' and Adam's
    moments' leaves are ``[E, ...]``; a scalar leaf (Adam's step count, one for all members) is ``new``'s."""

    def pick(n, o):
        if n.ndim == 0:
            return n
        return jnp.where(active.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)

    return jax.tree_util.tree_map(pick, new, old)


def _train_early_stopping(
    params: Params,
    opt_state: optax.OptState,
    normaliser: Normaliser,
    buf: buffer_lib.ReplayBuffer,
    orders: jax.Array,
    num_eligible: jax.Array,
    hparams: FitHParams,
    before: jax.Array,
    *,
    config: DynamicsConfig,
    num_steps: int,
    norm: str | jax.Array,
    extra_loss: ExtraLoss | None,
) -> tuple[Params, optax.OptState, jax.Array, dict[str, jax.Array]]:
    """:func:`_train`'s steps with early stopping on the held-out error, per member (``config.eval_every`` > 0).

    The held-out early stopping of the MBPO code (Janner et al. 2019, whose ensemble keeps each member's
    best-validating snapshot and stops after a few epochs without improvement) and of PETS' (Chua et al.
    2018), per member. After every ``eval_every``-th step each member's held-out error
    ``e_k = holdout_error(theta_k)`` (:func:`holdout_error`) is compared with its best so far ``b``
    (``b_0`` the error of the params the fit starts from, the first snapshot); ``e_k < b`` snapshots the
    member's params and resets its count of evaluations without improvement, else the count grows, and once it
    exceeds ``hparams.patience`` (traced; 0 freezes at the first miss) the member is frozen: its params and Adam
    moments stay as they are for the rest of the fit (Adam's step count, a scalar shared by the members,
    runs on). After the last step the final params are scored once more, and each member returns the better
    of them and its best snapshot, so its ``holdout_loss`` is ``min(b_0, e_1, ..., e_final)``.

    The scan keeps its static length ``num_steps``: a frozen member's steps are computed and masked out
    (``jnp.where``), which under ``vmap`` is what a per-run, per-member stop costs; each evaluation is a
    ``lax.cond`` on the scan's index, a real branch under ``vmap``, and costs one forward pass of the
    ensemble over the held-out slots. Without held-out data (no valid held-out slot) every evaluation counts
    as an improvement: nothing stops and the last params are returned.

    Returns:
      ``(params, opt_state, losses [num_steps, E], metrics)``: ``steps_taken`` ``[E]`` (the fraction of the
      steps each member trained), ``steps_taken_mean``, ``holdout_evals`` ``[num_steps // eval_every, E]``.
    """
    every, e = config.eval_every, config.ensemble_size
    patience = DEFAULT_PATIENCE if hparams.patience is None else hparams.patience
    held = buffer_lib.valid_mask(buf) & jnp.asarray(holdout_mask(config, buf.capacity))
    blind = ~held.any()  # no held-out data: nothing to stop on

    def score(p):
        return holdout_error(p, normaliser, buf, config, norm)

    def evaluate(carry):
        params, best_params, best, misses, active = carry
        err = score(params)
        improved = (err < best) | blind
        best_params = _masked(improved, params, best_params)
        best = jnp.where(improved, err, best)
        misses = jnp.where(improved, 0, misses + 1)
        active = active & ~(misses.astype(jnp.float32) > patience)
        return (best_params, best, misses, active), err

    def skip(carry):
        _, best_params, best, misses, active = carry
        return (best_params, best, misses, active), jnp.full((e,), jnp.nan)

    def step(carry, k):
        params, opt_state, best_params, best, misses, active = carry
        pos = (k * config.batch_size + jnp.arange(config.batch_size)) % num_eligible
        start = jnp.take_along_axis(orders, jnp.broadcast_to(pos, (e, pos.shape[0])), 1)
        new_params, new_opt, losses = adam_step(
            params, opt_state, normaliser, buf.data, start, hparams.learning_rate,
            horizon=config.horizon_h, norm=norm, extra_loss=extra_loss,
        )
        trained = active
        params, opt_state = _masked(active, new_params, params), _masked(active, new_opt, opt_state)
        # the scan's index is the same in every run: a real branch under vmap
        (best_params, best, misses, active), err = jax.lax.cond(
            (k + 1) % every == 0, evaluate, skip, (params, best_params, best, misses, active))
        return (params, opt_state, best_params, best, misses, active), (losses, trained, err)

    init = (params, opt_state, params, jnp.where(jnp.isfinite(before), before, jnp.inf),
            jnp.zeros((e,), jnp.int32), jnp.ones((e,), bool))
    (params, opt_state, best_params, best, _, _), (losses, trained, errs) = jax.lax.scan(
        step, init, jnp.arange(num_steps, dtype=jnp.int32))
    final = (score(params) < best) | blind
    params = _masked(final, params, best_params)
    steps_taken = trained.astype(jnp.float32).mean(0)
    metrics = {"steps_taken": steps_taken, "steps_taken_mean": steps_taken.mean(),
               "holdout_evals": errs[every - 1::every]}
    return params, opt_state, losses, metrics


def elite_members(errors: jax.Array, k: int) -> jax.Array:
    """``[k]`` int32: the ``k`` members of lowest held-out error ``errors`` ``[E]`` (:func:`holdout_error`), in
    order of error, ties broken by index (a stable sort; NaN errors rank last).

    The "elites" of PETS' and MBPO's code (Chua et al. 2018; Janner et al. 2019): train ``E`` members, imagine
    with the ``k`` that validate best (:func:`olbo_jax.dynamics.imagine`'s ``members``).
    """
    if not 0 < k <= errors.shape[-1]:
        raise ValueError(f"k must be in [1, {errors.shape[-1]}], got {k}")
    return jnp.argsort(errors, stable=True)[:k].astype(jnp.int32)


def _fit_metrics(
    losses: jax.Array, before: jax.Array, after: jax.Array, eligible: jax.Array
) -> dict[str, jax.Array]:
    """:func:`fit`'s metrics from its step losses ``[num_steps, E]``, held-out errors ``[E]`` and eligible start
    slots ``[capacity]`` bool."""
    train_loss = losses[-max(1, losses.shape[0] // 10) :].mean(0)
    return {
        "train_loss": train_loss,
        "train_loss_mean": train_loss.mean(),
        "holdout_loss": after,
        "holdout_loss_mean": after.mean(),
        "holdout_loss_before": before,
        "holdout_loss_before_mean": before.mean(),
        "num_train_starts": eligible.sum(),
    }


def make_fit(config: DynamicsConfig, num_steps: int):
    """``fit(state, buffer, key, hparams) -> (state, metrics)`` with the static sizes bound (jit it)."""
    return functools.partial(fit, config=config, num_steps=int(num_steps))
