"""The state a run carries and the phases the stage composes (section 5; :mod:`olbo_jax.stage`).

Every phase is ``phase(setup, state, hparams, stage=None) -> (state, metrics)``: ``setup`` (:class:`Setup`)
the static pieces, bound with ``functools.partial``; ``stage`` the optional unbatched stage counter, which
only a policy phase that switches on it reads (OLBO's, :func:`olbo_jax.olbo.policy_phase`), so that every
phase and the whole stage run alike.

1. :func:`collect`: real episodes with the mean action plus OU noise into the buffer (E.4.1);
2. :func:`fit_model`: the ensemble on the buffer with the algorithm's loss norm (section 4.1, E.4.2), plus
   D^G (eq. (4.8)) if on;
3. a policy phase, the algorithm's (:data:`olbo_jax.stage.POLICY_PHASES`): :func:`imagined_policy_phase`
   (MB-TRPO), :func:`real_policy_phase` (MF-TRPO) or OLBO's;
4. :func:`evaluate`: fresh real episodes with the mean action.

An algorithm without a model has :func:`skip` for phases 1 and 2: its policy phase collects its own batches.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from olbo_jax import algorithms
from olbo_jax import augmented
from olbo_jax import buffer as buffer_lib
from olbo_jax import discrepancy
from olbo_jax import dynamics
from olbo_jax import mf_trpo
from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import trpo as trpo_lib
from olbo_jax.config import Config, HParams

Metrics = dict[str, jax.Array]

# the metrics that several phases of a stage report and the stage adds up (any other is one phase's):
# the real env steps that met unstable physics (olbo_jax.envs.physics), in collection, evaluation and
# MF-TRPO's batches
COUNTS = ("physics_unstable",)


def merge(into: dict, m: dict) -> dict:
    """``into`` updated with a phase's metrics ``m``, the :data:`COUNTS` added up."""
    for k, v in m.items():
        into[k] = into[k] + v if k in COUNTS and k in into else v
    return into


@struct.dataclass
class TrainState:
    """Everything one run carries from stage to stage (a checkpoint saves all of it).

    ``model`` and ``buffer`` are ``None`` for ``mf-trpo``. ``stage`` counts completed stages and
    ``env_steps`` the real steps collected (evaluation excluded). ``model_log_std`` (``[obs_dim]``, the
    model's noise of the augmented policy, appendix E.1) is ``None`` but for ``olbo``; ``critic`` (the
    ``V`` of the bound D^G, eq. (4.8)) is ``None`` unless some ``dg_coef`` is non-zero. ``None`` fields are
    empty pytrees: the baselines' states, programs and checkpoints are those they had without them.
    """

    policy: pol.PolicyParams
    obs_norm: pol.ObsNormaliser
    baseline: jax.Array  # [2 obs_dim + 4], rllab's linear feature baseline
    trpo_state: trpo_lib.TRPOState
    model: dynamics.DynamicsState | None
    buffer: buffer_lib.ReplayBuffer | None
    key: jax.Array
    stage: jax.Array
    env_steps: jax.Array
    model_log_std: jax.Array | None = None
    critic: discrepancy.CriticState | None = None


class Setup(NamedTuple):
    """The static pieces every phase reads (bound with ``functools.partial``)."""

    config: Config
    spec: algorithms.AlgorithmSpec
    env: Any
    optimizer: trpo_lib.TRPO
    policy_config: pol.GaussianMLPPolicy
    dyn_config: dynamics.DynamicsConfig | None
    fit_steps: int
    use_dg: bool = False  # config.uses_discrepancy: the critic and the D^G term exist


# phase(setup, state, hparams, stage=None) -> (state, metrics)
PhaseFn = Callable[..., tuple[TrainState, Metrics]]


def trpo_hparams(hp: HParams) -> trpo_lib.TRPOHParams:
    return trpo_lib.TRPOHParams(max_kl=hp.max_kl, damping=hp.cg_damping)


def split(state: TrainState) -> tuple[TrainState, jax.Array]:
    """``(state with a fresh key, a key to use)``: every draw of a phase comes from the run's own key."""
    key, sub = jax.random.split(state.key)
    return state.replace(key=key), sub


def mean_policy(params_and_norm, obs, key):
    params, norm = params_and_norm
    return pol.mean_action(params, norm, obs)


def all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def advantages(state: TrainState, batch: rollout.Transition, hp: HParams, fused_gae: bool = False):
    """:func:`olbo_jax.policy.advantages` of a batch ``[N, T, ...]`` under the run's normaliser and baseline."""
    return pol.advantages(state.obs_norm, state.baseline, batch, discount=hp.discount, gae_lambda=hp.gae_lambda,
                          fused_gae=fused_gae)


def trpo_metrics(info: trpo_lib.TRPOInfo) -> Metrics:
    """A TRPO step's KL, surrogate gain and acceptance."""
    return {
        "kl": info.kl_after,
        "surrogate_gain": info.surrogate_after - info.surrogate_before,
        "accepted": info.accepted.astype(jnp.float32),
    }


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


def fit_model(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phase 2: the ensemble on the buffer with the algorithm's norm (section 4.1, E.4.2), plus D^G if on.

    With D^G on, the bounds (eqs. (4.7), (4.8), (4.2)) of the fitted model are measured on
    ``model_batch_size`` real transitions drawn from the buffer.
    """
    state, key = split(state)
    model, m = dynamics.fit(
        state.model, state.buffer, key,
        dynamics.FitHParams(learning_rate=hp.model_lr, norm_index=hp.model_loss if s.config.traced_model_loss else None),
        config=s.dyn_config, num_steps=s.fit_steps, extra_loss=dg_extra_loss(s, state, hp),
    )
    metrics = {
        "model_train_loss": m["train_loss_mean"],
        "model_holdout_loss": m["holdout_loss_mean"],
        "model_holdout_loss_before": m["holdout_loss_before_mean"],
        "finite_model": all_finite(model.params),
    }
    if s.use_dg:
        real = buffer_lib.sample(state.buffer, jax.random.fold_in(key, 1), s.config.model_batch_size)
        metrics.update(discrepancy.bound_metrics(
            state.critic, model.params, model.normaliser, real, discount=hp.discount, delta=hp.kl_radius
        ))
        metrics["dg_active"] = (state.stage >= s.config.dg_critic_stages).astype(jnp.float32)
    return state.replace(model=model), metrics


def imagined_iteration(s: Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """One TRPO step on a fresh imagined batch started from buffer states (E.4.3)."""
    state, key = split(state)
    k_start, k_imagine = jax.random.split(key)
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)
    batch = dynamics.imagine(
        state.model.params, state.model.normaliser, pol.policy_fn, (state.policy, state.obs_norm),
        s.env.reward, start, k_imagine, horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member,
        obs_bound=hp.imagine_obs_bound, unroll=s.config.imagine_unroll,
    )
    # imagined actions are the Gaussian samples themselves (the model sees them clipped)
    state, info, _ = pol.trpo_batch_update(
        state, batch, s.optimizer, discount=hp.discount, gae_lambda=hp.gae_lambda, trpo_hparams=trpo_hparams(hp),
        clipped_actions=False, fused_gae=s.config.trpo_fused_gae,
    )
    metrics = {"batch_return": rollout.episode_returns(batch).mean(), **trpo_metrics(info)}
    metrics.update(imagined_batch_metrics(batch, state.model.normaliser))
    return train_critic(s, state, hp, batch, metrics)


def imagined_batch_metrics(batch: rollout.Transition, normaliser: dynamics.Normaliser) -> Metrics:
    """How far an imagined batch ``[N, T, ...]`` strays: its mean and median return, and its largest
    ``|obs - obs_mean| / obs_std`` (the model's input normalisation, E.4.2; the real data sits within a few).

    A ReLU ensemble rolled out of its data grows with its input, so a few diverging trajectories can carry
    the mean return to +-1e7 while the median stays at the scale of the real returns.
    """
    returns = rollout.episode_returns(batch)
    z = jnp.abs((batch.obs - normaliser.obs_mean) / normaliser.obs_std)
    return {"batch_return": returns.mean(), "batch_return_median": jnp.median(returns), "batch_obs_zmax": z.max()}


def train_critic(s: Setup, state: TrainState, hp: HParams, batch: rollout.Transition, metrics: Metrics):
    """D^G's critic: ``dg_critic_steps`` TD(0) steps on an imagined batch while stage < ``dg_critic_stages``."""
    if not s.use_dg:
        return state, metrics
    critic, losses = state.critic, []
    active = state.stage < s.config.dg_critic_stages
    for _ in range(s.config.dg_critic_steps):  # small and static
        critic, loss = discrepancy.critic_update(
            critic, batch, state.model.normaliser, discount=hp.discount, learning_rate=hp.dg_critic_lr,
            tau=hp.dg_tau, active=active,
        )
        losses.append(loss)
    return state.replace(critic=critic), {**metrics, "dg_critic_loss": jnp.stack(losses).mean()}


def real_iteration(s: Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """One MF-TRPO iteration (:func:`olbo_jax.mf_trpo.mf_trpo_iteration`) on the run's own state."""
    state, key = split(state)
    mf_config = mf_trpo.MFTRPOConfig(
        num_episodes=s.config.mf_episodes_per_iter,
        episode_length=s.config.episode_length,
        policy=s.policy_config,
        cg_iters=s.config.cg_iters,
        max_backtracks=s.config.max_backtracks,
    )
    mf_hp = mf_trpo.MFTRPOHParams(discount=hp.discount, gae_lambda=hp.gae_lambda, trpo=trpo_hparams(hp))
    state, m = mf_trpo.mf_trpo_iteration(state, key, mf_hp, env=s.env, config=mf_config)
    info = trpo_lib.TRPOInfo(*(m[name] for name in trpo_lib.TRPOInfo._fields))  # the step's info, as returned
    return state, {"batch_return": m["return"], "physics_unstable": m["physics_unstable"], **trpo_metrics(info)}


def iteration_metrics(m: Metrics, model_based: bool) -> Metrics:
    """Means over a phase's TRPO iterations: ``trpo_*``, the batch return, ``dg_*`` and ``olbo_*`` as named."""
    batch_keys = {"batch_return", "batch_return_median", "batch_obs_zmax", *COUNTS}
    metrics = {(k if k.startswith(("dg_", "olbo_")) else f"trpo_{k}"): v.mean() for k, v in m.items() if k not in batch_keys}
    metrics.update({k: m[k].sum() for k in COUNTS if k in m})  # counts over the iterations' real batches
    # model-based: the return of imagined batches; mf-trpo: of the real batches (its exploration)
    metrics["imagined_return" if model_based else "train_return"] = m["batch_return"].mean()
    if model_based:  # means over the phase's batches of each batch's median return and largest |z|
        metrics.update(imagined_return_median=m["batch_return_median"].mean(), imagined_obs_zmax=m["batch_obs_zmax"].mean())
    return metrics


def _iterations(s: Setup, state: TrainState, hp: HParams, iteration, length: int, model_based: bool):
    """``length`` TRPO iterations of the policy alone in one scan, then their mean metrics."""
    state, m = jax.lax.scan(lambda st, _: iteration(s, st, hp), state, None, length=length)
    metrics = iteration_metrics(m, model_based)
    metrics["finite_policy"] = all_finite(state.policy)
    return state, metrics


def imagined_policy_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None):
    """Phase 3 of MB-TRPO: ``trpo_iters_per_stage`` TRPO steps of the policy, each on a fresh imagined batch
    of ``trpo_batch_size`` samples started from buffer states (E.4.3: 100 steps of 4000)."""
    return _iterations(s, state, hp, imagined_iteration, s.config.trpo_iters_per_stage, True)


def real_policy_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None):
    """Phase 3 of MF-TRPO: ``mf_iters_per_stage`` TRPO steps on real batches, which spend the real sample
    budget a model-based stage collects (:mod:`olbo_jax.mf_trpo`)."""
    return _iterations(s, state, hp, real_iteration, s.config.mf_iters_per_stage, False)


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
