"""The discrepancy bounds of section 4 on the learned model, and the critic they need.

The bound ``D^G`` of section 4.2. With ``V = V^{pi, M^}`` the value of the policy in the model,

    G(s, a) = V(M^(s, a)) - V(M*(s, a))                                                    (4.5)
    eps_1 = E_{S ~ rho^{pi_ref}} |G(S)|,     eps_max = max_S |G(S)|                          (4.7)
    D^G(M^, pi) = kappa eps_1 + kappa^2 delta eps_max,     kappa = gamma / (1 - gamma)      (4.8)

On real transitions ``(s, a, s'_real)`` of the buffer, ``M*(s, a)`` is the observed ``s'_real`` and
``M^(s, a)`` the member's mean prediction, so ``G = V(M^(s, a)) - V(s'_real)`` needs only ``V``. It is zero
when the model reproduces the data (requirement R2 of section 3). Estimates here: ``eps_1`` is the mean of
``|G|`` over a minibatch and ``eps_max`` its maximum over the same minibatch, per ensemble member (each
member is a model of its own and gets its own bound, as each gets its own loss in
:func:`olbo_jax.dynamics.model_loss`). ``delta`` is the KL radius of eq. (4.3) (``Config.kl_radius``).

The critic (section 5, E.3). ``V`` is a fully connected network ``obs -> 100 -> 100 -> 1`` with ReLU (the
activation E.3 gives for model learning; DDPG's critic uses ReLU too), trained "following the setting in
DDPG": TD(0) on imagined transitions, ``y = r + gamma V_target(s')`` (imagined episodes end at a time
limit, so ``s'`` is always bootstrapped), Adam, and a target network updated softly,
``target <- (1 - tau) target + tau online``. "We slowdown the soft update rate 100 times": DDPG's
``tau = 1e-3`` becomes ``1e-5`` (``Config.dg_tau``). DDPG's initialisation: hidden layers uniform in
``+-1/sqrt(fan_in)``, the output layer in ``+-3e-3``. Inputs are standardised with statistics copied from
the model's normaliser while the critic trains and frozen with it, so a frozen critic is a fixed function.
"After 3 stages, we fix the critic network parameters and add the discrepancy loss (4.8) to the L1
objective": :func:`critic_update` is the identity from stage ``Config.dg_critic_stages`` on, and
:func:`dg_loss` is weighted by ``dg_coef`` from then on only.

The norm-based bound of Proposition 4.1 (eq. (4.2)), ``kappa L E ||M^(S, A) - M*(S, A)||``, is reported
beside it (:func:`norm_bound`) with ``L`` estimated as the largest ``||grad_s V(s)||_2`` over the states
of the batch (real states and model predictions): the local Lipschitz constant of the critic in the l2
norm, a lower estimate of the global ``L`` of eq. (4.1).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from olbo_jax import dynamics
from olbo_jax.rollout import Transition

CriticParams = list  # [(w [in, out], b [out])] per layer, the last has out = 1


@struct.dataclass
class CriticState:
    """The critic ``V(s)``, its target network, Adam's state and its frozen input statistics.

    ``input_mean``, ``input_std``: ``[obs_dim]``; ``updates``: int32, critic updates taken.
    """

    params: CriticParams
    target: CriticParams
    opt_state: optax.OptState
    input_mean: jax.Array
    input_std: jax.Array
    updates: jax.Array


def kappa(discount: jax.Array | float) -> jax.Array:
    """``kappa = gamma / (1 - gamma)`` (section 2)."""
    return discount / (1.0 - discount)


def critic_init(key: jax.Array, obs_dim: int, hidden: tuple[int, ...] = (100, 100)) -> CriticState:
    """DDPG's initialisation; the target starts equal to the online network."""
    sizes = (obs_dim, *hidden, 1)
    keys = jax.random.split(key, len(sizes) - 1)
    params = []
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        bound = 3e-3 if i == len(sizes) - 2 else 1.0 / jnp.sqrt(n_in)
        kw, kb = jax.random.split(k)
        params.append((
            jax.random.uniform(kw, (n_in, n_out), minval=-bound, maxval=bound),
            jax.random.uniform(kb, (n_out,), minval=-bound, maxval=bound),
        ))
    return CriticState(
        params=params,
        target=params,
        opt_state=optax.scale_by_adam().init(params),
        input_mean=jnp.zeros((obs_dim,)),
        input_std=jnp.ones((obs_dim,)),
        updates=jnp.zeros((), jnp.int32),
    )


def value(params: CriticParams, input_mean: jax.Array, input_std: jax.Array, obs: jax.Array) -> jax.Array:
    """``V(s)``: ``obs [..., obs_dim] -> [...]``, ReLU between layers."""
    h = (obs - input_mean) / input_std
    for w, b in params[:-1]:
        h = jax.nn.relu(h @ w + b)
    w, b = params[-1]
    return (h @ w + b)[..., 0]


def critic_value(critic: CriticState, obs: jax.Array) -> jax.Array:
    """The online critic at ``obs [..., obs_dim]`` -> ``[...]``."""
    return value(critic.params, critic.input_mean, critic.input_std, obs)


def td_loss(params: CriticParams, critic: CriticState, batch: Transition, discount: jax.Array | float) -> jax.Array:
    """``mean (V(s) - r - gamma V_target(s'))^2`` over a batch ``[..., dim]`` (TD(0), the target fixed)."""
    target = value(critic.target, critic.input_mean, critic.input_std, batch.next_obs)
    y = jax.lax.stop_gradient(batch.reward + discount * target)
    return jnp.mean(jnp.square(value(params, critic.input_mean, critic.input_std, batch.obs) - y))


def soft_update(target: Any, online: Any, tau: jax.Array | float) -> Any:
    """``(1 - tau) target + tau online``, leaf by leaf (DDPG's target update)."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def critic_update(
    critic: CriticState,
    batch: Transition,
    normaliser: dynamics.Normaliser,
    *,
    discount: jax.Array | float,
    learning_rate: jax.Array | float,
    tau: jax.Array | float,
    active: jax.Array | bool,
) -> tuple[CriticState, jax.Array]:
    """One Adam step on :func:`td_loss`, then the soft target update; the identity when not ``active``.

    ``batch``: imagined transitions ``[..., dim]``; ``normaliser``: the model's, whose observation
    statistics become the critic's input statistics while it trains. ``active`` is traced (the stage
    index against ``Config.dg_critic_stages``), so freezing needs no recompilation.
    Returns ``(critic, td_loss before the step)``.
    """
    critic_in = critic.replace(input_mean=normaliser.obs_mean, input_std=normaliser.obs_std)
    loss, grads = jax.value_and_grad(td_loss)(critic_in.params, critic_in, batch, discount)
    updates, opt_state = optax.scale_by_adam().update(grads, critic.opt_state, critic.params)
    params = jax.tree_util.tree_map(lambda p, u: p - learning_rate * u, critic.params, updates)
    new = critic_in.replace(
        params=params, target=soft_update(critic.target, params, tau), opt_state=opt_state, updates=critic.updates + 1
    )
    return jax.tree_util.tree_map(lambda n, o: jnp.where(active, n, o), new, critic), loss


def _first_step(batch: Transition) -> Transition:
    """``[E, B, H, ...]`` windows -> their first transitions ``[E, B, ...]``; ``[E, B, ...]`` unchanged."""
    if batch.obs.ndim == 4:
        return jax.tree_util.tree_map(lambda x: x[:, :, 0], batch)
    return batch


def g_values(
    critic: CriticState, model: dynamics.Params, normaliser: dynamics.Normaliser, batch: Transition
) -> jax.Array:
    """``G = V(M^(s, a)) - V(s'_real)`` of eq. (4.5) on real transitions, ``[E, B]``.

    ``batch``: ``[B, ...]`` (every member on the same transitions), ``[E, B, ...]`` or ``[E, B, H, ...]`` (the
    first step of each window). The gradient w.r.t. the model flows through ``V(M^(s, a))``.
    """
    batch = batch if batch.obs.ndim == 2 else _first_step(batch)
    return _predictions_and_g(critic, model, normaliser, batch)[1]


def _predictions_and_g(critic, model, normaliser, batch) -> tuple[jax.Array, jax.Array]:
    """``(M^(s, a) [E, B, obs], G [E, B])`` on one step of real transitions."""
    pred = dynamics.predict(model, normaliser, batch.obs, batch.action)  # [E, B, obs]
    return pred, critic_value(critic, pred) - critic_value(critic, batch.next_obs)


def epsilons(g: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(eps_1, eps_max)`` of eq. (4.7) per member: mean and max of ``|G|`` over the batch, ``[E, B] -> [E]``."""
    a = jnp.abs(g)
    return a.mean(-1), a.max(-1)


def dg_bound(
    eps_1: jax.Array,
    eps_max: jax.Array,
    discount: jax.Array | float,
    delta: jax.Array | float,
    max_weight: jax.Array | float = 1.0,
) -> jax.Array:
    """``D^G = kappa eps_1 + w kappa^2 delta eps_max``, eq. (4.8) at ``max_weight`` w = 1.

    ``w`` = 0 keeps the mean term alone (``Config.dg_max_weight``, an ablation); the bound reported in the
    metrics is always eq. (4.8)'s.
    """
    k = kappa(discount)
    return k * eps_1 + max_weight * k * k * delta * eps_max


def dg_loss(
    critic: CriticState,
    model: dynamics.Params,
    normaliser: dynamics.Normaliser,
    batch: Transition,
    *,
    discount: jax.Array | float,
    delta: jax.Array | float,
    coef: jax.Array | float,
    max_weight: jax.Array | float = 1.0,
) -> jax.Array:
    """``coef * sum_e D^G_e``: the discrepancy term added to the model's L1 objective (section 5), with
    the max term weighted by ``max_weight`` (:func:`dg_bound`; 1 is eq. (4.8)).

    Summed over members as :func:`olbo_jax.dynamics.fit` sums their losses, so each member gets the gradient
    of its own bound. The critic is a constant here (only the model is differentiated). Signature fits
    :func:`olbo_jax.dynamics.fit`'s ``extra_loss`` once ``critic`` and the keywords are bound.
    """
    critic = jax.lax.stop_gradient(critic)
    eps_1, eps_max = epsilons(g_values(critic, model, normaliser, batch))
    return coef * dg_bound(eps_1, eps_max, discount, delta, max_weight).sum()


def lipschitz_estimate(critic: CriticState, obs: jax.Array) -> jax.Array:
    """``max_s ||grad_s V(s)||_2`` over ``obs [..., obs_dim]``: the critic's local l2 Lipschitz constant."""
    flat = obs.reshape(-1, obs.shape[-1])
    grads = jax.vmap(jax.grad(lambda s: critic_value(critic, s)))(flat)
    return jnp.sqrt(jnp.max(jnp.sum(jnp.square(grads), -1)))


def norm_bound(lipschitz: jax.Array, model_error: jax.Array, discount: jax.Array | float) -> jax.Array:
    """``kappa L E ||M^(S, A) - M*(S, A)||``, the right side of eq. (4.2) (Proposition 4.1)."""
    return kappa(discount) * lipschitz * model_error


def bound_metrics(
    critic: CriticState, model: dynamics.Params, normaliser: dynamics.Normaliser, batch: Transition, *,
    discount: jax.Array | float, delta: jax.Array | float,
) -> dict[str, jax.Array]:
    """Both bounds on real transitions ``[B, ...]``, averaged over members.

    ``dg_eps1``, ``dg_eps_max`` (eq. (4.7)), ``dg_bound`` (eq. (4.8)); ``dg_lipschitz`` (``L`` estimated by
    :func:`lipschitz_estimate` on the real next states and the predictions), ``model_l2_error``
    (``E ||M^(s, a) - s'_real||_2`` in raw state units) and ``norm_bound`` (eq. (4.2) with them).
    """
    pred, g = _predictions_and_g(critic, model, normaliser, batch)
    eps_1, eps_max = epsilons(g)
    lipschitz = lipschitz_estimate(critic, jnp.concatenate([batch.next_obs[None], pred], 0))
    error = jnp.sqrt(jnp.sum(jnp.square(pred - batch.next_obs), -1)).mean()
    return {
        "dg_eps1": eps_1.mean(),
        "dg_eps_max": eps_max.mean(),
        "dg_bound": dg_bound(eps_1, eps_max, discount, delta).mean(),
        "dg_lipschitz": lipschitz,
        "model_l2_error": error,
        "norm_bound": norm_bound(lipschitz, error, discount),
    }
