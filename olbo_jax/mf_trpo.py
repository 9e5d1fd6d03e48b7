"""Model-free TRPO on real MJX episodes: the MF-TRPO reference curve of Figure 1.

One iteration (rllab's ``BatchPolopt.train`` loop body, with ``TRPO`` as the optimiser):

1. collect ``num_episodes`` episodes of the stochastic policy (no OU noise), ``[N, T]``;
   ``N T = 4000`` by default (20 episodes of 200 steps, E.4.3);
2. values from the baseline fitted on the *previous* batch (rllab fits after computing advantages, so a
   batch's baseline never saw its own returns), GAE advantages, normalised;
3. one TRPO step (:mod:`olbo_jax.trpo`) on the policy;
4. the baseline refitted to this batch's discounted returns, the observation normaliser updated with this
   batch and the first policy layer rebased so the policy itself is unchanged by the new normaliser.

``mf_trpo_iteration`` is pure; jit it with ``static_argnames=("env", "config")`` and it compiles once.
Everything numeric in :class:`MFTRPOHParams` is traced, so seeds and radii are ``vmap`` axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import trpo as trpo_lib


@struct.dataclass
class MFTRPOConfig:
    """Static sizes. ``episode_length=None`` means the env's own (200 for the paper's tasks)."""

    num_episodes: int = struct.field(pytree_node=False, default=20)
    episode_length: int | None = struct.field(pytree_node=False, default=None)
    policy: pol.GaussianMLPPolicy = struct.field(pytree_node=False, default=pol.GaussianMLPPolicy())
    cg_iters: int = struct.field(pytree_node=False, default=10)
    max_backtracks: int = struct.field(pytree_node=False, default=15)


@struct.dataclass
class MFTRPOHParams:
    """Traced hyperparameters (rllab's defaults): discount, GAE lambda, baseline ridge, the TRPO step."""

    discount: float | jax.Array = 0.99
    gae_lambda: float | jax.Array = 1.0
    baseline_reg: float | jax.Array = 1e-5
    trpo: trpo_lib.TRPOHParams = trpo_lib.TRPOHParams()


@struct.dataclass
class MFTRPOState:
    """``params`` (optimised by TRPO), ``norm`` (running obs statistics), ``baseline`` coefficients
    ``[2 obs_dim + 4]``, the TRPO state and the count of env steps taken."""

    params: pol.PolicyParams
    norm: pol.ObsNormalizer
    baseline: jax.Array
    trpo_state: trpo_lib.TRPOState
    env_steps: jax.Array


def batch_size(env, config: MFTRPOConfig) -> int:
    """Samples per iteration, ``num_episodes * episode_length``."""
    return config.num_episodes * _horizon(env, config)


def _horizon(env, config: MFTRPOConfig) -> int:
    return env.episode_length if config.episode_length is None else int(config.episode_length)


def _optimizer(config: MFTRPOConfig) -> trpo_lib.TRPO:
    return trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks)


def mf_trpo_init(key: jax.Array, *, env, config: MFTRPOConfig = MFTRPOConfig()) -> MFTRPOState:
    """A fresh policy (std 1), identity normaliser and a zero baseline."""
    obs_dim, act_dim = env.observation_size, env.action_size
    params = pol.policy_init(key, obs_dim, act_dim, config.policy)
    return MFTRPOState(
        params=params,
        norm=pol.normalizer_init(obs_dim),
        baseline=pol.baseline_init(obs_dim),
        trpo_state=_optimizer(config).init(params),
        env_steps=jnp.zeros((), jnp.int32),
    )


def mf_trpo_iteration(
    state: MFTRPOState,
    key: jax.Array,
    hparams: MFTRPOHParams = MFTRPOHParams(),
    *,
    env,
    config: MFTRPOConfig = MFTRPOConfig(),
) -> tuple[MFTRPOState, dict[str, jax.Array]]:
    """Collect a batch, take one TRPO step; returns ``(state, metrics)`` (scalars).

    ``metrics["return"]`` is the mean undiscounted return of the episodes collected with the policy
    *before* the step (rllab's ``AverageReturn``).
    """
    horizon = _horizon(env, config)
    batch = rollout.collect(
        env,
        pol.policy_fn,
        (state.params, state.norm),
        key,
        num_episodes=config.num_episodes,
        episode_length=horizon,
        ou_sigma=0.0,
    )
    time = jnp.broadcast_to(jnp.arange(horizon, dtype=jnp.float32), batch.reward.shape)
    features = pol.baseline_features((batch.obs - state.norm.mean) / state.norm.std, time)
    values = pol.baseline_predict(state.baseline, features)  # [N, T]
    advantages = trpo_lib.gae_advantages(
        batch.reward, values, batch.done, discount=hparams.discount, gae_lambda=hparams.gae_lambda
    )
    returns = trpo_lib.discounted_returns(batch.reward, batch.done, discount=hparams.discount)

    surrogate_fn, kl_fn = pol.trpo_objectives(
        state.params, state.norm, batch.obs, batch.action, trpo_lib.normalize_advantages(advantages)
    )
    params, trpo_state, info = _optimizer(config).update(
        state.trpo_state, state.params, surrogate_fn=surrogate_fn, kl_fn=kl_fn, hparams=hparams.trpo
    )

    norm = pol.normalizer_update(state.norm, batch.obs)
    params = pol.rebase_normalizer(params, state.norm, norm)
    new_features = pol.baseline_features((batch.obs - norm.mean) / norm.std, time)
    baseline = pol.baseline_fit(new_features, returns, hparams.baseline_reg)

    metrics = {
        "return": rollout.episode_returns(batch).mean(),
        "explained_variance": _explained_variance(values, returns),
        "entropy": pol.entropy(params.log_std),
        **info._asdict(),
    }
    new_state = MFTRPOState(params, norm, baseline, trpo_state, state.env_steps + batch.reward.size)
    return new_state, metrics


def _explained_variance(pred: jax.Array, target: jax.Array) -> jax.Array:
    """``1 - Var(target - pred) / Var(target)`` (rllab's ``ExplainedVariance`` diagnostic)."""
    return 1.0 - jnp.var(target - pred) / (jnp.var(target) + 1e-8)
