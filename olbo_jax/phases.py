"""The phases every algorithm's stage shares (section 5; :mod:`olbo_jax.stage`), and the run's first state.

Each is ``phase(setup, state, hparams, stage=None) -> (state, metrics)`` (:mod:`olbo_jax.train_state`):

1. :func:`collect`: real episodes with the mean action plus OU noise into the buffer (E.4.1);
2. :func:`fit_model`: the ensemble on the buffer with the algorithm's loss norm (section 4.1, E.4.2), plus
   D^G (eq. (4.8)) if on (:func:`dg_extra_loss`);
3. the algorithm's policy phase (:data:`olbo_jax.stage.POLICY_PHASES`): MB-TRPO's or MF-TRPO's
   (:mod:`olbo_jax.policy_phases`), or OLBO's (:mod:`olbo_jax.olbo`);
4. :func:`evaluate`: fresh real episodes with the mean action.

An algorithm without a model has :func:`skip` for phases 1 and 2: its policy phase collects its own batches.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from olbo_jax import augmented
from olbo_jax import buffer as buffer_lib
from olbo_jax import discrepancy
from olbo_jax import dynamics
from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import value_fn
from olbo_jax.config import HParams
from olbo_jax.train_state import Metrics, Setup, TrainState, split


def mean_policy(params_and_norm, obs, key):
    """The policy's mean action, as a rollout's ``policy((params, norm), obs, key)`` (OU noise, if any, is
    the rollout's)."""
    params, norm = params_and_norm
    return pol.mean_action(params, norm, obs)


def all_finite(tree) -> jax.Array:
    """Whether every float leaf of ``tree`` is finite: the ``finite_*`` metrics."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def init(s: Setup, key: jax.Array) -> TrainState:
    """A run's first state: the policy, and with a model the ensemble and the empty buffer."""
    config, env = s.config, s.env
    k_policy, k_model, key = jax.random.split(key, 3)
    params = pol.policy_init(k_policy, env.observation_size, env.action_size, s.policy_config)
    model = buf = None
    if s.spec.model:
        model = dynamics.init(s.dyn_config, k_model)
        example = rollout.Transition(
            obs=jnp.zeros((env.observation_size,)),
            action=jnp.zeros((env.action_size,)),
            reward=jnp.zeros(()),
            next_obs=jnp.zeros((env.observation_size,)),
            done=jnp.zeros(()),
        )
        buf = buffer_lib.init(example, config.buffer_capacity)
    log_std = augmented.model_log_std_init(env.observation_size, config.model_std_init) if s.spec.model_noise else None
    # the critic's key is folded out of the run's key, so the rest of the run draws what the baseline draws
    critic = (
        discrepancy.critic_init(jax.random.fold_in(k_model, 1), env.observation_size, config.dg_critic_hidden)
        if s.use_dg
        else None
    )
    # V's key is folded out of the policy's: the run's stream stays the linear baseline's
    value = (value_fn.value_init(jax.random.fold_in(k_policy, 1), env.observation_size, config.value_hidden)
             if config.value_fn == "mlp" else None)
    return TrainState(
        policy=params,
        obs_norm=pol.normaliser_init(env.observation_size),
        baseline=pol.baseline_init(env.observation_size),
        trpo_state=s.optimizer.init(params),
        model=model,
        buffer=buf,
        key=key,
        stage=jnp.zeros((), jnp.int32),
        env_steps=jnp.zeros((), jnp.int32),
        model_log_std=log_std,
        critic=critic,
        value=value,
    )


def skip(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phases 1 and 2 of an algorithm without a model: nothing (its policy phase collects its own data)."""
    return state, {}


def collect(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phase 1: real episodes with mean action + OU noise into the buffer (E.4.1).

    With ``eval_with_collect`` the same scan also runs the ``eval_episodes`` of the stage-start policy's
    mean action (OU sigma 0), which phase 4 would otherwise run after the policy phase: they report
    ``eval_return`` and ``eval_env_steps`` (the real steps that policy was trained on, ``env_steps``
    before this collection) and touch nothing else. Their key is folded out of the exploration's, so the
    run draws the numbers it draws with the flag off.
    """
    state, key = split(state)
    groups = [(key, s.config.episodes_per_stage, hp.ou_sigma)]
    if s.config.eval_with_collect:
        groups.append((jax.random.fold_in(key, 1), s.config.eval_episodes, 0.0))
    keys, sizes, sigmas = zip(*groups)
    batch, *evaluation = rollout.collect_groups(
        s.env, mean_policy, (state.policy, state.obs_norm), keys,
        num_episodes=sizes, episode_length=s.config.episode_length, ou_theta=hp.ou_theta, ou_sigma=sigmas,
    )
    metrics = {"train_return": rollout.episode_returns(batch).mean(),
               "physics_unstable": sum(rollout.physics_unstable(b) for b in (batch, *evaluation))}
    if evaluation:
        metrics.update(eval_return=rollout.episode_returns(evaluation[0]).mean(), eval_env_steps=state.env_steps)
    norm = pol.normaliser_update(state.obs_norm, batch.obs)
    state = state.replace(
        buffer=buffer_lib.add(state.buffer, rollout.flatten(rollout.stored(batch))),
        obs_norm=norm,
        policy=pol.rebase_normaliser(state.policy, state.obs_norm, norm),
        value=pol.rebase_value(state.value, state.obs_norm, norm),
        env_steps=state.env_steps + batch.reward.size,
    )
    return state, metrics


def dg_extra_loss(s: Setup, state: TrainState, hp: HParams):
    """The D^G term of the model objective (eq. (4.8)), or ``None`` when D^G is off (a static choice).

    Weighted by ``dg_coef`` once the critic is frozen (stage >= ``dg_critic_stages``, section 5), by 0
    before: a traced switch.
    """
    if not s.use_dg:
        return None
    coef = hp.dg_coef * (state.stage >= s.config.dg_critic_stages).astype(jnp.float32)
    return functools.partial(
        discrepancy.dg_loss, state.critic, discount=hp.discount, delta=hp.kl_radius, coef=coef,
        max_weight=hp.dg_max_weight,
    )


def model_norm_index(s: Setup, hp: HParams) -> jax.Array | None:
    """The run's model-loss norm as a traced index (``mb-trpo`` over several norms), else ``None``: the
    static ``dyn_config.norm``."""
    return hp.model_loss if s.config.traced_model_loss else None


class Elites(NamedTuple):
    """The members imagination draws from (:func:`elites`): ``members`` ``[E]`` int32, every member ranked by
    held-out error, and ``count``, an int32 scalar: the first ``count`` are the elites (traced, so that runs
    with different ``model_elites`` share one program)."""

    members: jax.Array
    count: jax.Array


def elites(s: Setup, state: TrainState, hp: HParams) -> tuple[Elites | None, Metrics]:
    """The members imagination draws from, and ``model_elite_holdout_loss``, their mean held-out loss; with
    every run's ``model_elites`` 0, ``(None, {})``: every member, and the program without the lever.

    PETS' and MBPO's elites (Chua et al. 2018; Janner et al. 2019): the ``hp.model_elites`` members of lowest
    held-out one-step loss (the run's loss norm; :func:`olbo_jax.dynamics.holdout_error`), ranked from the
    model and buffer in ``state`` (a policy phase calls it once, after its fit), ties by index
    (:func:`olbo_jax.dynamics.elite_members`); a run of 0 beside runs of k draws from all ``E`` members,
    ranked (the same distribution as without the lever, other bits). Nothing is stored: the checkpointed
    state is the one without the lever.
    """
    if not s.config.uses_elites:
        return None, {}
    norm = model_norm_index(s, hp)
    errors = dynamics.holdout_error(state.model.params, state.model.normaliser, state.buffer, s.dyn_config,
                                    s.dyn_config.norm if norm is None else norm)
    size = s.dyn_config.ensemble_size
    members = dynamics.elite_members(errors, size)
    count = jnp.where(hp.model_elites > 0, hp.model_elites, size).astype(jnp.int32)
    chosen = jnp.where(jnp.arange(size) < count, errors[members], 0.0)  # a NaN error ranks last, unchosen
    return Elites(members, count), {"model_elite_holdout_loss": chosen.sum() / count}


def round_fit_steps(s: Setup) -> int:
    """The gradient steps of one of a stage's ``model_policy_rounds`` R fits, ``ceil(s.fit_steps / R)`` (all
    of E.4.2's ``s.fit_steps`` at R = 1): R rounds take ``R * ceil(s.fit_steps / R) >= s.fit_steps``."""
    return -(-s.fit_steps // s.config.model_policy_rounds)


def model_fit(s: Setup, state: TrainState, hp: HParams, num_steps: int) -> tuple[TrainState, jax.Array, Metrics]:
    """One fit of the ensemble: :func:`dynamics.fit`'s ``num_steps`` Adam steps on the buffer with the
    algorithm's norm, plus D^G if on (:func:`dg_extra_loss`), from a key split off the run's;
    ``-> (state, that key, dynamics.fit's metrics)``.

    Phase 2's, and with ``model_policy_rounds`` > 1 each later round's inside the policy phase
    (:func:`olbo_jax.policy_phases.imagined_policy_phase`), of :func:`round_fit_steps` each.
    """
    state, key = split(state)
    model, m = dynamics.fit(
        state.model, state.buffer, key,
        dynamics.FitHParams(learning_rate=hp.model_lr, norm_index=model_norm_index(s, hp), patience=hp.model_patience),
        config=s.dyn_config, num_steps=num_steps, extra_loss=dg_extra_loss(s, state, hp),
    )
    return state.replace(model=model), key, m


def fit_model(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None, *,
              num_steps: int | None = None) -> tuple[TrainState, Metrics]:
    """Phase 2: the ensemble on the buffer with the algorithm's norm (section 4.1, E.4.2), plus D^G if on
    (:func:`model_fit`), for ``num_steps`` steps (default :func:`round_fit_steps`: with
    ``model_policy_rounds`` > 1 the first round's fit, whose metrics these are).

    With D^G on, the bounds (eqs. (4.7), (4.8), (4.2)) of the fitted model are measured on
    ``model_batch_size`` real transitions drawn from the buffer.

    With ``model_eval_every`` > 0 the fit stops each member early on its held-out loss (patience
    ``hp.model_patience``, traced; :func:`olbo_jax.dynamics.fit`) and returns each member's best-held-out
    params, whose loss ``model_holdout_loss`` is; ``model_steps_taken`` is the fraction of the fit's steps
    the members trained, averaged over them (each round's fit stops early alike).
    """
    state, key, m = model_fit(s, state, hp, round_fit_steps(s) if num_steps is None else num_steps)
    model = state.model
    metrics = {
        "model_train_loss": m["train_loss_mean"],
        "model_holdout_loss": m["holdout_loss_mean"],
        "model_holdout_loss_before": m["holdout_loss_before_mean"],
        "finite_model": all_finite(model.params),
    }
    if s.dyn_config.eval_every > 0:
        metrics["model_steps_taken"] = m["steps_taken_mean"]
    if s.use_dg:
        real = buffer_lib.sample(state.buffer, jax.random.fold_in(key, 1), s.config.model_batch_size)
        metrics.update(discrepancy.bound_metrics(
            state.critic, model.params, model.normaliser, real, discount=hp.discount, delta=hp.kl_radius
        ))
        metrics["dg_active"] = (state.stage >= s.config.dg_critic_stages).astype(jnp.float32)
    return state, metrics


def evaluate(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phase 4: fresh real episodes with the mean action, no noise; not counted in ``env_steps``.

    With ``eval_with_collect`` no episodes: the next stage's collection evaluates this policy
    (:func:`collect`). The key is drawn either way, so flag on and off train on the same draws.
    """
    state, key = split(state)
    metrics = {"policy_std": jnp.exp(state.policy.log_std).mean(), "env_steps": state.env_steps}
    if not s.config.eval_with_collect:
        batch = rollout.collect(
            s.env, mean_policy, (state.policy, state.obs_norm), key,
            num_episodes=s.config.eval_episodes, episode_length=s.config.episode_length, ou_sigma=0.0,
        )
        metrics["eval_return"] = rollout.episode_returns(batch).mean()
        metrics["physics_unstable"] = rollout.physics_unstable(batch)
    return state.replace(stage=state.stage + 1), metrics
