"""The model's prediction loss (section 4.1): a norm of the error, over one step or ``H``.

Why a norm. With the imaginary value function ``L``-Lipschitz in a norm (eq. (4.1)), the discrepancy of the
model's value is bounded by ``L`` times that norm of the prediction error, averaged over the observed
state-action pairs (section 4.1): a reason to train with the norm itself rather than its square. Section 5
compares the three losses of :data:`ERROR_NORMS`.

Error. The error of a prediction is measured in normalised-delta space, ``e = (s'_hat - s') / delta_std``
(for one step this is ``z_hat - z``), and reduced over the ``obs_dim`` axis by one of the norms
(``DynamicsConfig.norm``)::

    "mse": ||e||_2^2 = sum_i e_i^2     (the squared l2 norm, the usual choice: a *sum* over dims)
    "l2":  ||e||_2   = sqrt(sum_i e_i^2)  (the norm itself, which section 4.1 argues for)
    "l1":  ||e||_1   = sum_i |e_i|

then averaged over the batch (and over the ``H`` steps of the H-step loss, :func:`model_loss`). Members are
independent: the training objective is the *sum* of the members' losses, so each member gets exactly the
gradient of its own loss (and Adam, being element-wise, treats each member as if trained alone).

A loss is declared once, by its entry in :data:`ERROR_NORMS`. :data:`NORMS`, its names in the table's order,
is what the rest reads: :mod:`olbo_jax.config` validates a run's loss names against it and codes each by its
position, the traced index of :func:`error_norm`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from olbo_jax.dynamics.model import Normaliser, Params, predict
from olbo_jax.rollout import Transition


def _safe_norm(sq_sum: jax.Array) -> jax.Array:
    """``sqrt`` whose gradient at 0 is 0 rather than NaN (the double-where trick), exact elsewhere."""
    pos = sq_sum > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq_sum, 1.0)), 0.0)


# name -> the norm of an error, ``[..., obs_dim] -> [...]``. A traced norm index counts the entries in this
# order (error_norm, HParams.model_loss): add at the end, never reorder, or a saved run's codes name other
# losses
ERROR_NORMS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "mse": lambda err: jnp.sum(jnp.square(err), axis=-1),
    "l2": lambda err: _safe_norm(jnp.sum(jnp.square(err), axis=-1)),
    "l1": lambda err: jnp.sum(jnp.abs(err), axis=-1),
}
NORMS = tuple(ERROR_NORMS)


def error_norm(err: jax.Array, norm: str | jax.Array) -> jax.Array:
    """``[..., obs_dim] -> [...]``: the norm named ``norm`` in :data:`ERROR_NORMS` of each error.

    ``norm`` may also be a traced int32 index into :data:`NORMS`: all of them are computed (elementwise, cheap
    beside the network) and the indexed one is selected, with the value and gradient of that norm alone.
    """
    if not isinstance(norm, str):
        return jnp.select([norm == i for i in range(len(NORMS))], [error_norm(err, n) for n in NORMS])
    if norm not in ERROR_NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
    return ERROR_NORMS[norm](err)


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
      norm: a name of :data:`ERROR_NORMS` or a traced index into :data:`NORMS` (:func:`error_norm`).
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
