"""Model-free TRPO on real episodes (any physics engine): the MF-TRPO reference curve of Figure 1.

One iteration (rllab's ``BatchPolopt.train`` loop body, with ``TRPO`` as the optimiser):

1. collect ``num_episodes`` episodes of the stochastic policy (no OU noise), ``[N, T]``;
   ``N T = 4000`` by default (20 episodes of 200 steps, E.4.3);

then :func:`olbo_jax.policy.trpo_batch_update`, the batch step MB-TRPO takes on imagined batches too:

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
    """``policy`` (optimised by TRPO), ``obs_norm`` (running obs statistics), ``baseline`` coefficients
    ``[2 obs_dim + 4]``, the TRPO state and the count of env steps taken.

    The fields of the stage's ``TrainState`` of the same names: :func:`mf_trpo_iteration` reads and
    replaces only these, so it runs on either (the stage's MF-TRPO phase passes its own state).
    """

    policy: pol.PolicyParams
    obs_norm: pol.ObsNormaliser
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
        policy=params,
        obs_norm=pol.normaliser_init(obs_dim),
        baseline=pol.baseline_init(obs_dim),
        trpo_state=_optimizer(config).init(params),
        env_steps=jnp.zeros((), jnp.int32),
    )


def mf_trpo_iteration(
    state,
    key: jax.Array,
    hparams: MFTRPOHParams = MFTRPOHParams(),
    *,
    env,
    config: MFTRPOConfig = MFTRPOConfig(),
) -> tuple[MFTRPOState, dict[str, jax.Array]]:
    """Collect a batch, take one TRPO step; returns ``(state, metrics)`` (scalars).

    ``state``: an :class:`MFTRPOState`, or any state with its fields (the stage's ``TrainState``).

    ``metrics["return"]`` is the mean undiscounted return of the episodes collected with the policy
    *before* the step (rllab's ``AverageReturn``).
    """
    horizon = _horizon(env, config)
    batch = rollout.collect(
        env,
        pol.policy_fn,
        (state.policy, state.obs_norm),
        key,
        num_episodes=config.num_episodes,
        episode_length=horizon,
        ou_sigma=0.0,
    )
    state, info, explained = pol.trpo_batch_update(
        state, batch, _optimizer(config), discount=hparams.discount, gae_lambda=hparams.gae_lambda,
        trpo_hparams=hparams.trpo, clipped_actions=True, update_normaliser=True, baseline_reg=hparams.baseline_reg,
    )
    metrics = {
        "return": rollout.episode_returns(batch).mean(),
        "physics_unstable": rollout.physics_unstable(batch),
        "explained_variance": explained,
        "entropy": pol.entropy(state.policy.log_std),
        **info._asdict(),
    }
    return state.replace(env_steps=state.env_steps + batch.reward.size), metrics
