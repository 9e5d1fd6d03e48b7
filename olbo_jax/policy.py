"""Gaussian MLP policy (appendix E.3), observation normaliser, and rllab's linear feature baseline.

The policy is rllab's ``GaussianMLPPolicy``: a mean network of two tanh layers of 32 units with a linear
output (Glorot-uniform weights, zero biases), and a state-independent log-std vector initialised to
``log(1.0)``, floored at ``log(1e-6)`` as rllab's ``min_std``. Observations are normalised by an
:class:`ObsNormaliser` that TRPO does not optimise: it is passed beside the parameters.

Architecture lives in the parameter shapes, so every function below takes ``params`` and no config;
:class:`GaussianMLPPolicy` (static) is read only by :func:`policy_init`.

Clipped actions. ``rollout.collect`` stores the executed action ``clip(a, -1, 1)``, not the Gaussian
sample. The likelihood of an executed action is then that of a censored Gaussian
(:func:`log_prob_clipped`): the density inside ``(-1, 1)``, the tail mass at a bound. Its score is an
unbiased policy gradient of the same return rllab optimised, with lower variance (Fujita & Maeda 2018,
"Clipped Action Policy Gradient"). The KL of two censored Gaussians is at most that of the Gaussians
(data processing), so the Gaussian :func:`kl` that TRPO constrains stays a valid, conservative radius.

Baseline: rllab's ``LinearFeatureBaseline`` by default. It is what rllab's TRPO ran with (so "TRPO as in
rllab", E.4.3, holds), it is fitted in closed form (no optimiser state, no epochs, no learning rate to sweep)
and it is cheap inside one jitted stage vmapped over seeds. ``value_fn = "mlp"`` replaces it with an MLP
``V(s)`` fitted by Adam, whose GAE bootstraps each trajectory's time limit (:mod:`olbo_jax.value_fn`);
:func:`advantages`, :func:`refit` and :func:`trpo_batch_update` serve both.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.special import log_ndtr

from olbo_jax import trpo as trpo_lib
from olbo_jax import value_fn

MIN_LOG_STD = math.log(1e-6)  # rllab's GaussianMLPPolicy min_std
_LOG_2PI = math.log(2.0 * math.pi)


# --- policy ---------------------------------------------------------------------------------------
@struct.dataclass
class GaussianMLPPolicy:
    """Static policy config: shapes only (appendix E.3)."""

    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(32, 32))
    init_std: float = struct.field(pytree_node=False, default=1.0)
    out_scale: float = struct.field(pytree_node=False, default=1.0)


class PolicyParams(NamedTuple):
    """The parameters TRPO optimises.

    ``layers[i] = (w [in, out], b [out])``; the last layer is linear and outputs the mean ``[act_dim]``.
    ``log_std`` is ``[act_dim]``, state independent.
    """

    layers: tuple[tuple[jax.Array, jax.Array], ...]
    log_std: jax.Array


@struct.dataclass
class ObsNormaliser:
    """Running observation statistics; ``policy_dist`` reads ``(obs - mean) / std``.

    ``mean``, ``std`` are ``[obs_dim]``; ``count`` is the number of observations folded in (0 at init,
    where mean 0 and std 1 make the normaliser the identity).
    """

    mean: jax.Array
    std: jax.Array
    count: jax.Array


def policy_init(key: jax.Array, obs_dim: int, act_dim: int, config: GaussianMLPPolicy = GaussianMLPPolicy()):
    """Glorot-uniform weights, zero biases, ``log_std = log(init_std)`` (rllab's defaults); the output
    layer's weights times ``out_scale``.

    ``out_scale = 1`` is rllab's policy. A small one (0.01, the gain Stable-Baselines3's and CleanRL's PPO
    give their orthogonally initialised action layer) starts every seed near the mean action 0, so that what the seeds do at first
    differs by what they learn rather than by their random initial weights; the ``quick`` preset uses it.
    """
    sizes = (obs_dim, *config.hidden, act_dim)
    keys = jax.random.split(key, len(sizes) - 1)
    glorot = jax.nn.initializers.glorot_uniform()
    layers = tuple(
        (glorot(k, (n_in, n_out), jnp.float32), jnp.zeros((n_out,), jnp.float32))
        for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:])
    )
    w, b = layers[-1]
    layers = (*layers[:-1], (w * config.out_scale, b))  # times 1 is exact: rllab's weights to the bit
    return PolicyParams(layers, jnp.full((act_dim,), math.log(config.init_std), jnp.float32))


def normaliser_init(obs_dim: int) -> ObsNormaliser:
    """The identity normaliser: mean 0, std 1, count 0."""
    return ObsNormaliser(jnp.zeros((obs_dim,)), jnp.ones((obs_dim,)), jnp.zeros(()))


def normaliser_update(norm: ObsNormaliser, obs: jax.Array, *, var_floor: float = 1e-4) -> ObsNormaliser:
    """Folds ``obs [..., obs_dim]`` into the running mean and variance (Chan et al.'s parallel formula).

    ``std = sqrt(var + var_floor)`` keeps near-constant coordinates (swimmer's start state) from being
    blown up by a tiny std; with the default floor no coordinate is scaled up by more than 100.
    """
    x = obs.reshape(-1, obs.shape[-1])
    n = jnp.asarray(x.shape[0], jnp.float32)
    batch_mean, batch_var = x.mean(0), x.var(0)
    total = norm.count + n
    delta = batch_mean - norm.mean
    mean = norm.mean + delta * n / total
    old_var = jnp.where(norm.count > 0, norm.std**2 - var_floor, 0.0)
    m2 = old_var * norm.count + batch_var * n + delta**2 * norm.count * n / total
    return ObsNormaliser(mean, jnp.sqrt(m2 / total + var_floor), total)


def rebase_normaliser(params: PolicyParams, old: ObsNormaliser, new: ObsNormaliser) -> PolicyParams:
    """First-layer weights that make ``policy_dist(params', new, .) == policy_dist(params, old, .)``.

    With ``W' = W * (s'/s)[:, None]`` and ``b' = b + ((m' - m)/s) @ W``,
    ``((x - m')/s') @ W' + b' = ((x - m)/s) @ W + b`` for every ``x``: changing the normaliser between
    TRPO iterations changes the conditioning of the next step, never the policy that collected data.
    """
    (w, b), rest = params.layers[0], params.layers[1:]
    w_new = w * (new.std / old.std)[:, None]
    b_new = b + ((new.mean - old.mean) / old.std) @ w
    return params._replace(layers=((w_new, b_new), *rest))


def policy_dist(params: PolicyParams, norm: ObsNormaliser, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``obs [..., obs_dim] -> (mean [..., act_dim], log_std [..., act_dim])``."""
    h = (obs - norm.mean) / norm.std
    *hidden, (w_out, b_out) = params.layers
    for w, b in hidden:
        h = jnp.tanh(h @ w + b)
    mean = h @ w_out + b_out
    log_std = jnp.broadcast_to(jnp.maximum(params.log_std, MIN_LOG_STD), mean.shape)
    return mean, log_std


def log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density ``[..., act_dim] -> [...]``."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def log_prob_clipped(
    mean: jax.Array, log_std: jax.Array, action: jax.Array, low: float = -1.0, high: float = 1.0
) -> jax.Array:
    """Log-likelihood ``[...]`` of ``clip(a, low, high)`` with ``a ~ N(mean, std^2)`` (censored Gaussian).

    Per coordinate: the Gaussian log-density inside ``(low, high)``, ``log Phi((low - mean)/std)`` at
    ``action <= low`` and ``log Phi((mean - high)/std)`` at ``action >= high``.
    """
    inv_std = jnp.exp(-log_std)
    z = (action - mean) * inv_std
    inside = -0.5 * z**2 - log_std - 0.5 * _LOG_2PI
    lower = log_ndtr((low - mean) * inv_std)
    upper = log_ndtr((mean - high) * inv_std)
    per_dim = jnp.where(action <= low, lower, jnp.where(action >= high, upper, inside))
    return jnp.sum(per_dim, axis=-1)


def kl(mean0: jax.Array, log_std0: jax.Array, mean1: jax.Array, log_std1: jax.Array) -> jax.Array:
    """``KL(N0 || N1)`` of diagonal Gaussians, ``[..., act_dim] -> [...]`` (rllab's ``kl_sym`` order).

    ``sum(log s1/s0 + (s0^2 + (m0 - m1)^2) / (2 s1^2) - 1/2)``.
    """
    var_ratio = jnp.exp(2.0 * (log_std0 - log_std1))
    sq = (mean0 - mean1) ** 2 * jnp.exp(-2.0 * log_std1)
    return jnp.sum(log_std1 - log_std0 + 0.5 * (var_ratio + sq) - 0.5, axis=-1)


def entropy(log_std: jax.Array) -> jax.Array:
    """Diagonal Gaussian entropy ``[..., act_dim] -> [...]``."""
    return jnp.sum(log_std + 0.5 * (_LOG_2PI + 1.0), axis=-1)


def sample(params: PolicyParams, norm: ObsNormaliser, obs: jax.Array, key: jax.Array) -> jax.Array:
    """``a ~ N(mean(obs), std^2)``, ``[..., act_dim]`` (not clipped: the env clips)."""
    mean, log_std = policy_dist(params, norm, obs)
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def mean_action(params: PolicyParams, norm: ObsNormaliser, obs: jax.Array) -> jax.Array:
    """The deterministic action ``mean(obs)``, ``[..., act_dim]`` (for evaluation)."""
    return policy_dist(params, norm, obs)[0]


def policy_fn(params_and_norm: tuple[PolicyParams, ObsNormaliser], obs: jax.Array, key: jax.Array) -> jax.Array:
    """``rollout.collect``'s ``policy_fn``: ``((params, norm), obs [N, obs_dim], key) -> [N, act_dim]``."""
    params, norm = params_and_norm
    return sample(params, norm, obs, key)


def trpo_objectives(
    params_old: PolicyParams,
    norm: ObsNormaliser,
    obs: jax.Array,
    action: jax.Array,
    advantages: jax.Array,
    *,
    clipped_actions: bool = True,
    weights: jax.Array | None = None,
    entropy_coef: jax.Array | float | None = None,
):
    """``(surrogate_fn, kl_fn)`` of a batch, the two closures :func:`olbo_jax.trpo.trpo` needs.

    ``obs [..., obs_dim]``, ``action [..., act_dim]``, ``advantages [...]`` (normalised). The old
    distribution is computed once from ``params_old`` under ``stop_gradient``;
    ``surrogate_fn(p) = mean(exp(log pi_p(a|s) - log pi_old(a|s)) A)`` (rllab's NPO surrogate, to
    maximise) and ``kl_fn(p) = mean_s KL(pi_old(.|s) || pi_p(.|s))``. ``clipped_actions`` selects the
    censored likelihood for actions stored after clipping to [-1, 1] (see the module docstring).

    ``entropy_coef`` c: the surrogate plus ``c * mean_s H(pi_p(.|s))`` (SLBO's entropy bonus; ``None``: no
    term in the program). ``weights`` (a prefix of ``advantages``' shape, e.g. ``[N]`` of trajectories):
    every mean weighted (:func:`olbo_jax.trpo.weighted_mean`), the samples of weight 0 replaced by zeros
    first so that a diverged one adds nothing, not even to a gradient; ``None``: the plain means.
    """
    chex.assert_equal_shape_prefix([obs, action, advantages], advantages.ndim)
    if weights is not None:
        obs, action, advantages = (jnp.where(trpo_lib.broadcast_weights(weights, x.shape) > 0, x, 0.0)
                                   for x in (obs, action, advantages))
    average = functools.partial(trpo_lib.weighted_mean, weights=weights)
    mean_old, log_std_old = jax.lax.stop_gradient(policy_dist(params_old, norm, obs))
    logp_fn = log_prob_clipped if clipped_actions else log_prob
    logp_old = logp_fn(mean_old, log_std_old, action)

    def surrogate_fn(p):
        mean, log_std = policy_dist(p, norm, obs)
        surrogate = average(jnp.exp(logp_fn(mean, log_std, action) - logp_old) * advantages)
        return surrogate if entropy_coef is None else surrogate + entropy_coef * average(entropy(log_std))

    def kl_fn(p):
        mean, log_std = policy_dist(p, norm, obs)
        return average(kl(mean_old, log_std_old, mean, log_std))

    return surrogate_fn, kl_fn


# --- rllab's LinearFeatureBaseline -----------------------------------------------------------------
def baseline_features(obs: jax.Array, time: jax.Array | None = None) -> jax.Array:
    """rllab's features ``[o, o^2, t/100, (t/100)^2, (t/100)^3, 1]`` with ``o = clip(obs, -10, 10)``.

    ``obs`` is ``[..., T, obs_dim]`` (pass normalised observations); ``time [..., T]`` is the step index
    within the episode, ``arange(T)`` by default (episodes that start at column 0, as ``collect``'s).
    Returns ``[..., T, 2 obs_dim + 4]``.
    """
    o = jnp.clip(obs, -10.0, 10.0)
    if time is None:
        time = jnp.broadcast_to(jnp.arange(obs.shape[-2], dtype=obs.dtype), obs.shape[:-1])
    t = (time / 100.0)[..., None].astype(obs.dtype)
    return jnp.concatenate([o, o**2, t, t**2, t**3, jnp.ones_like(t)], axis=-1)


def num_baseline_features(obs_dim: int) -> int:
    """Length of :func:`baseline_features`' last axis, ``2 obs_dim + 4``."""
    return 2 * obs_dim + 4


def baseline_init(obs_dim: int) -> jax.Array:
    """Zero coefficients ``[2 obs_dim + 4]``: rllab's unfitted baseline predicts 0."""
    return jnp.zeros((num_baseline_features(obs_dim),))


def baseline_fit(features: jax.Array, returns: jax.Array, reg_coeff: float = 1e-5, max_tries: int = 5,
                 weights: jax.Array | None = None) -> jax.Array:
    """Ridge regression of ``returns [...]`` on ``features [..., F]``: coefficients ``[F]``.

    rllab's fit: solve ``(X^T X + reg I) c = X^T y``, retrying with ``reg * 10`` (up to ``max_tries``)
    while the solution is not finite. rllab solved in float64; in float32 we first scale each column of
    ``X`` to unit norm (``X D``, Jacobi preconditioning: ``t^3`` and ``1`` differ by orders of magnitude)
    and solve ``(D X^T X D + reg D^2) c' = D X^T y``, ``c = D c'``, the same solution, with the Gram
    products at full float32 precision (no TF32 on GPUs): far cheaper than ``jnp.linalg.lstsq`` (an SVD) on
    the augmented system (benchmarks/RESULTS.md, Precision).

    ``weights`` (a prefix of ``returns``' shape, e.g. ``[N]`` of trajectories): the weighted fit, each row
    times ``sqrt(w)`` (rows of weight 0 set to 0), so weights 1 give the unweighted fit's operands exactly.
    """
    x = features.reshape(-1, features.shape[-1])
    y = returns.reshape(-1)
    if weights is not None:
        root = jnp.sqrt(trpo_lib.broadcast_weights(weights, returns.shape).reshape(-1).astype(x.dtype))
        x = jnp.where(root[:, None] > 0, x * root[:, None], 0.0)
        y = jnp.where(root > 0, y * root, 0.0)
    hi = jax.lax.Precision.HIGHEST
    d = jax.lax.rsqrt(jnp.sum(x * x, axis=0) + 1e-12)  # [F]; an all-zero column gets a huge reg and c = 0
    xs = x * d
    gram = jnp.matmul(xs.T, xs, precision=hi)
    rhs = jnp.matmul(xs.T, y, precision=hi)

    def not_done(carry):
        k, _, coeffs = carry
        return (k < max_tries) & ~jnp.all(jnp.isfinite(coeffs))

    def retry(carry):
        k, reg, _ = carry
        return k + 1, reg * 10.0, d * jnp.linalg.solve(gram + reg * jnp.diag(d * d), rhs)

    nan = jnp.full(d.shape, jnp.nan, x.dtype)
    _, _, coeffs = jax.lax.while_loop(not_done, retry, (0, jnp.asarray(reg_coeff, x.dtype), nan))
    return jnp.where(jnp.isfinite(coeffs), coeffs, 0.0)


def baseline_predict(coeffs: jax.Array, features: jax.Array) -> jax.Array:
    """``features [..., F] @ coeffs [F] -> [...]``."""
    return features @ coeffs


def explained_variance(pred: jax.Array, target: jax.Array) -> jax.Array:
    """``1 - Var(target - pred) / Var(target)`` (rllab's ``ExplainedVariance`` diagnostic)."""
    return 1.0 - jnp.var(target - pred) / (jnp.var(target) + 1e-8)


# --- rllab's batch step: advantages, TRPO, baseline ------------------------------------------------
def value_inputs(norm: ObsNormaliser, obs: jax.Array, value=None) -> jax.Array:
    """What the value function reads of ``obs [..., T, obs_dim]`` under ``norm``: rllab's
    :func:`baseline_features` of the normalised observation, or with ``value`` (a
    :class:`olbo_jax.value_fn.ValueState`: ``value_fn = "mlp"``) that observation itself."""
    h = (obs - norm.mean) / norm.std
    return h if value is not None else baseline_features(h)


def rebase_value(value, old: ObsNormaliser, new: ObsNormaliser):
    """The MLP value function for inputs normalised by ``new`` (:func:`olbo_jax.value_fn.rebase`: ``V`` of each
    raw state unchanged), as :func:`rebase_normaliser` is for the policy; ``None`` (the linear baseline, refitted
    on fresh features every batch) stays ``None``."""
    return None if value is None else value_fn.rebase(value, old.mean, old.std, new.mean, new.std)


def advantages(
    norm: ObsNormaliser, baseline: jax.Array, batch, *, discount: jax.Array | float, gae_lambda: jax.Array | float,
    fused_gae: bool = False, value=None, weights: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """rllab's targets of a batch ``[N, T, ...]`` (a :class:`olbo_jax.rollout.Transition`, real or imagined):
    ``(baseline features, values, normalised GAE advantages, discounted returns)``, leaves ``[N, T, ...]``.

    The values come from ``baseline``, fitted on the *previous* batch: rllab fits after computing the
    advantages, so a batch's baseline never saw its own returns. ``fused_gae`` (static): the advantages and
    the returns in one scan (:func:`olbo_jax.trpo.gae_and_returns`, half the loop trips), each element
    computed as apart; inside a whole program XLA may fuse it differently (last bits).

    With ``value`` (a :class:`olbo_jax.value_fn.ValueState`, ``value_fn = "mlp"``; ``baseline`` then unread):
    ``(normalised observations, V, normalised GAE advantages, TD(lambda) targets)``, the GAE bootstrapped with
    ``V(next_obs)`` at each trajectory's time limit (:func:`olbo_jax.value_fn.advantages`; ``fused_gae`` has no
    second scan to fuse there).

    ``weights`` ``[N]``: the normalisation's weighted statistics (:func:`olbo_jax.trpo.normalise_advantages`).
    """
    features = value_inputs(norm, batch.obs, value)
    if value is not None:
        values, adv, targets = value_fn.advantages(
            value, features, value_inputs(norm, batch.next_obs, value), batch.reward, batch.done,
            discount=discount, gae_lambda=gae_lambda,
        )
        return features, values, trpo_lib.normalise_advantages(adv, weights=weights), targets
    values = baseline_predict(baseline, features)
    if fused_gae:
        adv, returns = trpo_lib.gae_and_returns(batch.reward, values, batch.done, discount=discount, gae_lambda=gae_lambda)
    else:
        adv = trpo_lib.gae_advantages(batch.reward, values, batch.done, discount=discount, gae_lambda=gae_lambda)
        returns = trpo_lib.discounted_returns(batch.reward, batch.done, discount=discount)
    return features, values, trpo_lib.normalise_advantages(adv, weights=weights), returns


def refit(baseline: jax.Array, value, features: jax.Array, targets: jax.Array, *,
          baseline_reg: jax.Array | float = 1e-5, value_lr: jax.Array | float = 1e-3, value_fit_steps: int = 20,
          weights: jax.Array | None = None):
    """The value function fitted to this batch, after its TRPO step (rllab's order): ``-> (baseline, value)``.

    ``features``, ``targets``: :func:`advantages`' first and last outputs (under the normaliser now in use).
    The linear baseline (``value`` ``None``): :func:`baseline_fit`; the MLP: ``value_fit_steps`` (static) Adam
    steps at ``value_lr`` (:func:`olbo_jax.value_fn.fit`), the baseline left as it is. ``weights`` ``[N]``: each
    trajectory's part in the fit (``trpo_trajectory_limit``; ``None``: each alike).
    """
    if value is None:
        return baseline_fit(features, targets, baseline_reg, weights=weights), None
    return baseline, value_fn.fit(value, features, targets, learning_rate=value_lr, steps=value_fit_steps,
                                  weights=weights)[0]


def trpo_batch_update(
    state,
    batch,
    optimizer: trpo_lib.TRPO,
    *,
    discount: jax.Array | float,
    gae_lambda: jax.Array | float,
    trpo_hparams: trpo_lib.TRPOHParams,
    clipped_actions: bool,
    update_normaliser: bool = False,
    baseline_reg: jax.Array | float = 1e-5,
    fused_gae: bool = False,
    value_lr: jax.Array | float = 1e-3,
    value_fit_steps: int = 20,
    weights: jax.Array | None = None,
    entropy_coef: jax.Array | float | None = None,
):
    """One TRPO step of the policy on a batch ``[N, T, ...]``, rllab's ``BatchPolopt.train`` body: the one
    batch update of MB-TRPO's imagined batches and MF-TRPO's real ones.

    :func:`advantages` (``fused_gae``: in one scan); the TRPO step on :func:`trpo_objectives` (``clipped_actions``: the batch stores the
    executed, clipped actions, as real episodes do; imagined batches store the Gaussian samples); with
    ``update_normaliser`` (MF-TRPO: a real batch) the batch's observations are folded into ``obs_norm``
    and the policy rebased (:func:`rebase_normaliser`, the policy unchanged); last, the baseline refitted
    to this batch's discounted returns, on the features under the normaliser now in use (:func:`refit`; with
    ``state.value``, the MLP value function: rebased with the policy, then fitted to the batch's TD(lambda)
    targets by ``value_fit_steps`` Adam steps at ``value_lr``).

    Args:
      state: any ``flax.struct`` dataclass with fields ``policy``, ``obs_norm``, ``baseline``, ``value``
        (``None`` for the linear baseline) and ``trpo_state`` (the stage's
        :class:`olbo_jax.train_state.TrainState`); only those change.
      weights: ``[N]``, how much each trajectory counts in the advantages' normalisation, the TRPO
        objectives and the baseline's fit (``None``: each alike, the unweighted code);
      entropy_coef: the surrogate's entropy bonus (:func:`trpo_objectives`; ``None``: none).
    Returns:
      ``(state, TRPOInfo, explained variance of the values)``.
    """
    norm, value = state.obs_norm, state.value
    features, values, adv, returns = advantages(
        norm, state.baseline, batch, discount=discount, gae_lambda=gae_lambda, fused_gae=fused_gae, value=value,
        weights=weights,
    )
    surrogate_fn, kl_fn = trpo_objectives(state.policy, norm, batch.obs, batch.action, adv, clipped_actions=clipped_actions,
                                          weights=weights, entropy_coef=entropy_coef)
    params, trpo_state, info = optimizer.update(
        state.trpo_state, state.policy, surrogate_fn=surrogate_fn, kl_fn=kl_fn, hparams=trpo_hparams
    )
    if update_normaliser:
        new_norm = normaliser_update(norm, batch.obs)
        params = rebase_normaliser(params, norm, new_norm)
        value = rebase_value(value, norm, new_norm)
        norm = new_norm
        features = value_inputs(norm, batch.obs, value)
    baseline, value = refit(state.baseline, value, features, returns, baseline_reg=baseline_reg, value_lr=value_lr,
                            value_fit_steps=value_fit_steps, weights=weights)
    state = state.replace(policy=params, obs_norm=norm, baseline=baseline, value=value, trpo_state=trpo_state)
    return state, info, explained_variance(values, returns)
