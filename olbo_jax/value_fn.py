"""A learned state-value function ``V(s)``: the ``value_fn = "mlp"`` alternative to rllab's linear baseline.

Issue #85's lever. rllab's ``LinearFeatureBaseline`` (:mod:`olbo_jax.policy`) fits discounted returns that
stop at the end of a path, and GAE treats that end as terminal: an imagined trajectory of 200 steps of an
env whose episodes last 1000 then optimises the return of 200 steps alone. Here, as in SLBO's own code
(facebookresearch/slbo: an MLP ``V`` on the normalised state, GAE with lambda 0.95, the next state's value
bootstrapped at a timeout), ``V`` is an MLP and the truncation is bootstrapped.

* **The network**: ``h -> tanh(.) x len(hidden) -> 1`` on ``h = (obs - mean) / std``, the policy's
  normalised observation (the linear baseline's features are built on the same). tanh, the policy's
  activation (E.3), where SLBO's ``MLPVFunction`` has ReLU on a normaliser of its own. Hidden layers
  Glorot-uniform with zero biases (the policy's initialisation); the output layer is zero, so an
  unfitted ``V`` predicts 0, as rllab's unfitted baseline does, and a run's first batch gets the same
  advantages under both.
* **Advantages** (:func:`advantages`): GAE (Schulman et al. 2016, eq. (16)) with ``V`` as fitted on the
  previous batches (rllab's order) and ``V(next_obs)`` as the value after a trajectory's last step
  (``terminal_value`` of :func:`olbo_jax.trpo.gae_advantages`): every ``done`` of this code is a time limit
  (real episodes' ``episode_length``, imagined trajectories' ``imagine_horizon``), never a terminal state.
* **Targets**: the TD(lambda) returns ``R^lambda_t = A^GAE_t + V(s_t)`` (the same lambda as the
  advantages), bootstrapped alike. Not normalised: they are at the scale of the discounted returns, and
  Adam's step is scale-free, so the output layer moves by about ``lr`` per weight and step whatever that
  scale (SLBO's PPO, to our reading of it, fits ``A + V`` unnormalised too).
* **The fit** (:func:`fit`): after the TRPO step, ``steps`` full-batch Adam steps (optax's
  ``scale_by_adam``, the traced learning rate applied outside it, as :mod:`olbo_jax.discrepancy`'s critic)
  on ``mean (V(h) - R^lambda)^2`` over the whole batch. Full batch: no minibatch draws, so the run's PRNG
  stream is the linear baseline's, and a batch of 4000 samples through a 64 x 64 network is one small
  matmul per step. Adam's moments carry over from batch to batch and stage to stage (the state lives in
  :class:`olbo_jax.train_state.TrainState` and its checkpoints).
* **A new normaliser** (:func:`rebase`): when the policy's observation normaliser changes (each model-based
  stage's collection, each MF-TRPO batch) ``V``'s first layer is rebased, as the policy's is
  (:func:`olbo_jax.policy.rebase_normaliser`), so that ``V`` as a function of the raw state is unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from olbo_jax import trpo as trpo_lib

Layers = tuple  # ((w [in, out], b [out]), ...); the last layer has out = 1


@struct.dataclass
class ValueState:
    """``V``'s layers and Adam's state (moments and step count) for them."""

    params: Layers
    opt_state: optax.OptState


def value_init(key: jax.Array, obs_dim: int, hidden: tuple[int, ...] = (64, 64)) -> ValueState:
    """Glorot-uniform hidden layers, zero biases, a zero output layer: ``V = 0`` until its first fit."""
    sizes = (obs_dim, *hidden)
    keys = jax.random.split(key, len(hidden))
    glorot = jax.nn.initializers.glorot_uniform()
    layers = tuple(
        (glorot(k, (n_in, n_out), jnp.float32), jnp.zeros((n_out,), jnp.float32))
        for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:])
    )
    params = (*layers, (jnp.zeros((sizes[-1], 1), jnp.float32), jnp.zeros((1,), jnp.float32)))
    return ValueState(params=params, opt_state=optax.scale_by_adam().init(params))


def predict(params: Layers, inputs: jax.Array) -> jax.Array:
    """``V(h)``: normalised observations ``[..., obs_dim] -> [...]``, tanh between layers."""
    h = inputs
    for w, b in params[:-1]:
        h = jnp.tanh(h @ w + b)
    w, b = params[-1]
    return (h @ w + b)[..., 0]


def advantages(
    value: ValueState, inputs: jax.Array, next_inputs: jax.Array, reward: jax.Array, done: jax.Array, *,
    discount: jax.Array | float, gae_lambda: jax.Array | float,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(values, GAE advantages, TD(lambda) targets)`` of a batch ``[N, T]``, bootstrapped at every ``done``.

    ``inputs``, ``next_inputs``: the normalised ``obs`` and ``next_obs`` ``[N, T, obs_dim]``. The advantages
    are not normalised here (the caller centres them, rllab's ``center_adv``); the targets are
    ``advantages + values``.
    """
    values = predict(value.params, inputs)
    after = predict(value.params, next_inputs)  # read only where done: V(s_T) after a time limit
    adv = trpo_lib.gae_advantages(reward, values, done, discount=discount, gae_lambda=gae_lambda, terminal_value=after)
    return values, adv, adv + values


def squared_error(params: Layers, inputs: jax.Array, targets: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """``mean (V(h) - target)^2`` over every sample; with ``weights`` ``[N]`` (one per trajectory of a batch
    ``[N, T]``: ``trpo_trajectory_limit``'s mask) the weighted mean, a zero-weight trajectory unseen."""
    err = jnp.square(predict(params, inputs) - targets)
    if weights is None:
        return jnp.mean(err)
    w = jnp.broadcast_to(weights[:, None], err.shape)
    return jnp.sum(jnp.where(w > 0, err, 0.0) * w) / jnp.maximum(jnp.sum(w), 1e-8)


def fit(value: ValueState, inputs: jax.Array, targets: jax.Array, *, learning_rate: jax.Array | float,
        steps: int, weights: jax.Array | None = None) -> tuple[ValueState, jax.Array]:
    """``steps`` (static) full-batch Adam steps of :func:`squared_error`; ``-> (value, error before them)``.

    ``inputs [..., obs_dim]``, ``targets [...]`` (:func:`advantages`' third output, held fixed); ``weights``:
    :func:`squared_error`'s.
    """
    targets = jax.lax.stop_gradient(targets)
    adam = optax.scale_by_adam()

    def step(v: ValueState, _):
        loss, grads = jax.value_and_grad(squared_error)(v.params, inputs, targets, weights)
        updates, opt_state = adam.update(grads, v.opt_state, v.params)
        params = jax.tree_util.tree_map(lambda p, u: p - learning_rate * u, v.params, updates)
        return ValueState(params=params, opt_state=opt_state), loss

    value, losses = jax.lax.scan(step, value, None, length=steps)
    return value, losses[0]


def rebase(value: ValueState, old_mean: jax.Array, old_std: jax.Array, new_mean: jax.Array,
           new_std: jax.Array) -> ValueState:
    """``V``'s first layer for inputs normalised by ``(new_mean, new_std)`` in place of the old statistics:
    ``V`` of every raw state unchanged (the formula of :func:`olbo_jax.policy.rebase_normaliser`). Adam's
    moments are kept as they are."""
    (w, b), rest = value.params[0], value.params[1:]
    layer = (w * (new_std / old_std)[:, None], b + ((new_mean - old_mean) / old_std) @ w)
    return value.replace(params=(layer, *rest))
