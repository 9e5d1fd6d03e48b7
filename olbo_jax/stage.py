"""The stage of section 5: collect real data, fit the model, optimise the policy, evaluate.

"We call each 'model-TRPO-data' iteration a stage" (section 5). One stage of a model-based algorithm:

1. **collect** ``episodes_per_stage`` real episodes (E.4.1: 60 swimmer, 150 halfcheetah) with the policy's
   mean action plus Ornstein-Uhlenbeck noise, add them to the FIFO buffer (5 stages' worth), fold their
   observations into the policy's normaliser;
2. **fit the model**: the ensemble on the buffer with the algorithm's loss norm (section 4.1, E.4.2);
3. **improve the policy**: ``trpo_iters_per_stage`` TRPO steps (E.4.3: 100), each on a fresh imagined
   batch of ``trpo_batch_size`` samples (4000) started from buffer states;
4. **evaluate** the new policy on ``eval_episodes`` fresh real episodes with its mean action (these
   steps are not counted in ``env_steps``).

The algorithms are configurations of this one stage (``config.algo``): ``mse-``, ``l1-`` and
``l2-mb-trpo`` differ only in the model loss's norm; ``mf-trpo`` has no model and spends the same real
sample budget on TRPO steps over real batches (:mod:`olbo_jax.mf_trpo`).

:func:`make_stage` builds per-run pure functions ``phase(state, hparams) -> (state, metrics)``;
``step`` is their composition, the whole stage as one program. :mod:`olbo_jax.sweep` vmaps them over
runs. Nothing leaves the device inside a phase.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from olbo_jax import buffer as buffer_lib
from olbo_jax import dynamics
from olbo_jax import mf_trpo
from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import trpo as trpo_lib
from olbo_jax.config import Config, HParams

Metrics = dict[str, jax.Array]
Phase = Callable[["TrainState", HParams], tuple["TrainState", Metrics]]


@struct.dataclass
class TrainState:
    """Everything one run carries from stage to stage (a checkpoint saves all of it).

    ``model`` and ``buffer`` are ``None`` for ``mf-trpo``. ``stage`` counts completed stages and
    ``env_steps`` the real steps collected (evaluation excluded).
    """

    policy: pol.PolicyParams
    obs_norm: pol.ObsNormalizer
    baseline: jax.Array  # [2 obs_dim + 4], rllab's linear feature baseline
    trpo_state: trpo_lib.TRPOState
    model: dynamics.DynamicsState | None
    buffer: buffer_lib.ReplayBuffer | None
    key: jax.Array
    stage: jax.Array
    env_steps: jax.Array


class Stage(NamedTuple):
    """Per-run pure functions of one (env, algorithm, static sizes)."""

    init: Callable[[jax.Array], TrainState]  # key -> state
    collect: Phase
    fit_model: Phase
    improve_policy: Phase
    evaluate: Phase
    step: Phase  # the four in order: one program for the whole stage
    phase_names: tuple[str, ...]


def dynamics_config(config: Config, env) -> dynamics.DynamicsConfig:
    """The model's static settings; whole episodes are held out for the held-out error."""
    return dynamics.DynamicsConfig(
        obs_size=env.observation_size,
        action_size=env.action_size,
        ensemble_size=config.ensemble_size,
        hidden=config.model_hidden,
        norm=config.model_norm,
        horizon_h=config.model_loss_horizon,
        batch_size=config.model_batch_size,
        # one episode in ten (one in two for a buffer of under 20 episodes) never trains the model
        holdout_every=10 if config.buffer_stages * config.episodes_per_stage >= 20 else 2,
        holdout_block=config.episode_length,
        update_normaliser_every_stage=config.update_normaliser_every_stage,
    )


def _trpo_hparams(hp: HParams) -> trpo_lib.TRPOHParams:
    return trpo_lib.TRPOHParams(max_kl=hp.max_kl, damping=hp.cg_damping)


def _split(state: TrainState) -> tuple[TrainState, jax.Array]:
    key, sub = jax.random.split(state.key)
    return state.replace(key=key), sub


def _mean_policy(params_and_norm, obs, key):
    params, norm = params_and_norm
    return pol.mean_action(params, norm, obs)


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def trpo_batch_update(
    state: TrainState,
    batch: rollout.Transition,
    hp: HParams,
    optimizer: trpo_lib.TRPO,
    *,
    clipped_actions: bool,
) -> tuple[TrainState, Metrics]:
    """One TRPO step of the policy on a batch ``[N, T, ...]`` (real or imagined), rllab's order.

    Values come from the baseline fitted on the previous batch; GAE advantages, normalised; the TRPO
    step; then the baseline is refitted to this batch's discounted returns.
    """
    norm = state.obs_norm
    features = pol.baseline_features((batch.obs - norm.mean) / norm.std)
    values = pol.baseline_predict(state.baseline, features)
    adv = trpo_lib.gae_advantages(batch.reward, values, batch.done, discount=hp.discount, gae_lambda=hp.gae_lambda)
    returns = trpo_lib.discounted_returns(batch.reward, batch.done, discount=hp.discount)
    surrogate_fn, kl_fn = pol.trpo_objectives(
        state.policy, norm, batch.obs, batch.action, trpo_lib.normalize_advantages(adv), clipped_actions=clipped_actions
    )
    params, trpo_state, info = optimizer.update(
        state.trpo_state, state.policy, surrogate_fn=surrogate_fn, kl_fn=kl_fn, hparams=_trpo_hparams(hp)
    )
    baseline = pol.baseline_fit(features, returns)
    metrics = {
        "batch_return": rollout.episode_returns(batch).mean(),
        "kl": info.kl_after,
        "surrogate_gain": info.surrogate_after - info.surrogate_before,
        "accepted": info.accepted.astype(jnp.float32),
    }
    return state.replace(policy=params, baseline=baseline, trpo_state=trpo_state), metrics


class _Setup(NamedTuple):
    """The static pieces every phase reads (bound with ``functools.partial``)."""

    config: Config
    env: Any
    optimizer: trpo_lib.TRPO
    policy_config: pol.GaussianMLPPolicy
    dyn_config: dynamics.DynamicsConfig | None
    fit_steps: int


def _init(s: _Setup, key: jax.Array) -> TrainState:
    config, env = s.config, s.env
    k_policy, k_model, key = jax.random.split(key, 3)
    params = pol.policy_init(k_policy, env.observation_size, env.action_size, s.policy_config)
    model = buf = None
    if config.is_model_based:
        model = dynamics.init(s.dyn_config, k_model)
        example = rollout.Transition(
            obs=jnp.zeros((env.observation_size,)),
            action=jnp.zeros((env.action_size,)),
            reward=jnp.zeros(()),
            next_obs=jnp.zeros((env.observation_size,)),
            done=jnp.zeros(()),
        )
        buf = buffer_lib.init(example, config.buffer_capacity)
    return TrainState(
        policy=params,
        obs_norm=pol.normalizer_init(env.observation_size),
        baseline=pol.baseline_init(env.observation_size),
        trpo_state=s.optimizer.init(params),
        model=model,
        buffer=buf,
        key=key,
        stage=jnp.zeros((), jnp.int32),
        env_steps=jnp.zeros((), jnp.int32),
    )


def _collect(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 1: real episodes with mean action + OU noise into the buffer (E.4.1)."""
    if not s.config.is_model_based:
        return state, {}  # mf-trpo collects inside its TRPO iterations
    state, key = _split(state)
    batch = rollout.collect(
        s.env,
        _mean_policy,
        (state.policy, state.obs_norm),
        key,
        num_episodes=s.config.episodes_per_stage,
        episode_length=s.config.episode_length,
        ou_theta=hp.ou_theta,
        ou_sigma=hp.ou_sigma,
    )
    norm = pol.normalizer_update(state.obs_norm, batch.obs)
    state = state.replace(
        buffer=buffer_lib.add(state.buffer, rollout.flatten(batch)),
        obs_norm=norm,
        policy=pol.rebase_normalizer(state.policy, state.obs_norm, norm),
        env_steps=state.env_steps + batch.reward.size,
    )
    return state, {"train_return": rollout.episode_returns(batch).mean()}


def _fit_model(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 2: the ensemble on the buffer with the algorithm's norm (section 4.1, E.4.2)."""
    if not s.config.is_model_based:
        return state, {}
    state, key = _split(state)
    model, m = dynamics.fit(
        state.model, state.buffer, key, dynamics.FitHParams(learning_rate=hp.model_lr),
        config=s.dyn_config, num_steps=s.fit_steps,
    )
    metrics = {
        "model_train_loss": m["train_loss_mean"],
        "model_holdout_loss": m["holdout_loss_mean"],
        "model_holdout_loss_before": m["holdout_loss_before_mean"],
        "finite_model": _all_finite(model.params),
    }
    return state.replace(model=model), metrics


def _imagined_iteration(s: _Setup, hp: HParams, state: TrainState, _) -> tuple[TrainState, Metrics]:
    """One TRPO step on a fresh imagined batch started from buffer states (E.4.3)."""
    state, key = _split(state)
    k_start, k_imagine = jax.random.split(key)
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)
    batch = dynamics.imagine(
        state.model.params, state.model.normaliser, pol.policy_fn, (state.policy, state.obs_norm),
        s.env.reward, start, k_imagine, horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member,
    )
    # imagined actions are the Gaussian samples themselves (the model sees them clipped)
    return trpo_batch_update(state, batch, hp, s.optimizer, clipped_actions=False)


def _real_iteration(s: _Setup, hp: HParams, state: TrainState, _) -> tuple[TrainState, Metrics]:
    """One MF-TRPO iteration (:func:`olbo_jax.mf_trpo.mf_trpo_iteration`) on the run's state."""
    state, key = _split(state)
    mf_config = mf_trpo.MFTRPOConfig(
        num_episodes=s.config.mf_episodes_per_iter,
        episode_length=s.config.episode_length,
        policy=s.policy_config,
        cg_iters=s.config.cg_iters,
        max_backtracks=s.config.max_backtracks,
    )
    mf_hp = mf_trpo.MFTRPOHParams(discount=hp.discount, gae_lambda=hp.gae_lambda, trpo=_trpo_hparams(hp))
    mf_state = mf_trpo.MFTRPOState(state.policy, state.obs_norm, state.baseline, state.trpo_state, state.env_steps)
    mf_state, m = mf_trpo.mf_trpo_iteration(mf_state, key, mf_hp, env=s.env, config=mf_config)
    state = state.replace(
        policy=mf_state.params, obs_norm=mf_state.norm, baseline=mf_state.baseline,
        trpo_state=mf_state.trpo_state, env_steps=mf_state.env_steps,
    )
    metrics = {
        "batch_return": m["return"],
        "kl": m["kl_after"],
        "surrogate_gain": m["surrogate_after"] - m["surrogate_before"],
        "accepted": m["accepted"].astype(jnp.float32),
    }
    return state, metrics


def _improve_policy(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 3: TRPO iterations, on imagined batches (model-based) or real ones (mf-trpo)."""
    if s.config.is_model_based:
        body, length = functools.partial(_imagined_iteration, s, hp), s.config.trpo_iters_per_stage
    else:
        body, length = functools.partial(_real_iteration, s, hp), s.config.mf_iters_per_stage
    state, m = jax.lax.scan(body, state, None, length=length)
    metrics = {f"trpo_{k}": v.mean() for k, v in m.items() if k != "batch_return"}
    # model-based: the return of imagined batches; mf-trpo: of the real batches (its exploration)
    metrics["imagined_return" if s.config.is_model_based else "train_return"] = m["batch_return"].mean()
    metrics["finite_policy"] = _all_finite(state.policy)
    return state, metrics


def _evaluate(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 4: fresh real episodes with the mean action, no noise; not counted in ``env_steps``."""
    state, key = _split(state)
    batch = rollout.collect(
        s.env, _mean_policy, (state.policy, state.obs_norm), key,
        num_episodes=s.config.eval_episodes, episode_length=s.config.episode_length, ou_sigma=0.0,
    )
    metrics = {
        "eval_return": rollout.episode_returns(batch).mean(),
        "policy_std": jnp.exp(state.policy.log_std).mean(),
        "env_steps": state.env_steps,
    }
    return state.replace(stage=state.stage + 1), metrics


def _step(phases: tuple[Phase, ...], state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    metrics: Metrics = {}
    for phase in phases:
        state, m = phase(state, hp)
        metrics.update(m)
    return state, metrics


def make_stage(config: Config, env) -> Stage:
    """The stage of ``config.algo`` on ``env`` (``olbo_jax.envs.make(config.env, ...)``)."""
    model_based = config.is_model_based
    setup = _Setup(
        config=config,
        env=env,
        optimizer=trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks),
        policy_config=pol.GaussianMLPPolicy(hidden=config.policy_hidden),
        dyn_config=dynamics_config(config, env) if model_based else None,
        fit_steps=(
            dynamics.fit_steps(config.steps_per_stage, config.model_batch_size, config.model_epochs_first_stage)
            if model_based
            else 0
        ),
    )
    phases = tuple(functools.partial(f, setup) for f in (_collect, _fit_model, _improve_policy, _evaluate))
    return Stage(
        functools.partial(_init, setup), *phases, functools.partial(_step, phases),
        phase_names=("collect", "model", "policy", "eval"),
    )
