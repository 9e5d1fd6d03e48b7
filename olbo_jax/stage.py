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

``eval_with_collect`` (static, off by default; model-based algorithms only) moves phase 4 into the next
stage's phase 1: one scan runs the ``episodes_per_stage`` exploration episodes and the ``eval_episodes``
mean-action ones (OU sigma 0), and only the first reach the buffer, the normaliser, ``env_steps`` and
``train_return``. On a GPU a scan's cost hardly grows with its batch (the physics is latency-bound,
benchmarks/RESULTS.md), so a second scan a stage is saved. Stage ``k``'s row then evaluates the policy at the *start* of stage ``k``, the one trained
on ``eval_env_steps = k * episodes_per_stage * episode_length`` real steps, so a curve starts at the
initial policy at 0 steps; phase 4 runs no episodes, and the policy after the last stage is evaluated by
the collection phase run once more on the final state (:meth:`olbo_jax.sweep.Sweep.final_eval`). The PRNG
stream is the flag-off one, so the two settings train on the same random draws.

The algorithms are configurations of this one stage (``config.algo``): ``mse-``, ``l1-`` and
``l2-mb-trpo`` differ only in the model loss's norm (``mb-trpo`` trains several of them in one program, the
norm a traced index per run, ``HParams.model_loss``); ``mf-trpo`` has no model and spends the same real
sample budget on TRPO steps over real batches (:mod:`olbo_jax.mf_trpo`).

``olbo`` (section 5) is L1-MB-TRPO for its first ``warmup_stages`` stages (3); from then on phase 3 is the
joint phase: ``olbo_trpo_iters_per_stage / olbo_trpo_steps`` rounds (800 / 10 = 80) of
``olbo_model_steps`` (40) Adam steps of the model's L1 loss on real minibatches, then ``olbo_trpo_steps``
(10) TRPO steps of the augmented policy ``pi~ = (pi, M)`` of appendix E.1 (:mod:`olbo_jax.augmented`) on
its own imagined rollouts, which move the policy, the model and the model's noise together (their natural
gradient by one CG per block, policy and model; ``olbo_block_cg`` false: one shared CG over ``pi~``). Phase 2 (the
full fit) still runs in joint stages: it first fits the model, as moved by the last stage's joint steps, to
the newly collected data, and the alternation starts from there. The choice of phase 3 is a ``lax.cond`` on
the traced stage counter, so a sweep stays one program (vmapped, XLA evaluates both branches).

D^G (eq. (4.8), :mod:`olbo_jax.discrepancy`), for any model-based algorithm with a non-zero ``dg_coef``: a
critic ``V`` is trained on the imagined batches of phase 3 during the first ``dg_critic_stages`` stages and
frozen after; from then on ``dg_coef * D^G`` joins the model's loss in phase 2 (and in OLBO's model steps).
Phase 2 reports ``dg_eps1``, ``dg_eps_max``, ``dg_bound`` and the norm bound of eq. (4.2), ``norm_bound``.
With every ``dg_coef`` 0 (a static check) there is no critic and the programs are the baselines'.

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
# phase(state, hparams, stage=None) -> (state, metrics); ``stage`` is the optional unbatched stage counter
# that only phase 3 reads (:func:`_improve_policy`), so that every phase and the step run alike
Phase = Callable[..., tuple["TrainState", Metrics]]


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
    obs_norm: pol.ObsNormalizer
    baseline: jax.Array  # [2 obs_dim + 4], rllab's linear feature baseline
    trpo_state: trpo_lib.TRPOState
    model: dynamics.DynamicsState | None
    buffer: buffer_lib.ReplayBuffer | None
    key: jax.Array
    stage: jax.Array
    env_steps: jax.Array
    model_log_std: jax.Array | None = None
    critic: discrepancy.CriticState | None = None


class Stage(NamedTuple):
    """Per-run pure functions of one (env, algorithm, static sizes)."""

    init: Callable[[jax.Array], TrainState]  # key -> state
    collect: Phase
    fit_model: Phase
    improve_policy: Phase  # the one phase that reads the optional stage counter (see _improve_policy)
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


def _advantages(state: TrainState, batch: rollout.Transition, hp: HParams):
    """:func:`olbo_jax.policy.advantages` of a batch ``[N, T, ...]`` under the run's normaliser and baseline."""
    return pol.advantages(state.obs_norm, state.baseline, batch, discount=hp.discount, gae_lambda=hp.gae_lambda)


def _trpo_metrics(info: trpo_lib.TRPOInfo) -> Metrics:
    return {
        "kl": info.kl_after,
        "surrogate_gain": info.surrogate_after - info.surrogate_before,
        "accepted": info.accepted.astype(jnp.float32),
    }


class _Setup(NamedTuple):
    """The static pieces every phase reads (bound with ``functools.partial``)."""

    config: Config
    env: Any
    optimizer: trpo_lib.TRPO
    joint_optimizer: trpo_lib.TRPO  # OLBO's joint step, on augmented.blocks(pi~): one CG per block if olbo_block_cg
    policy_config: pol.GaussianMLPPolicy
    dyn_config: dynamics.DynamicsConfig | None
    fit_steps: int
    use_dg: bool = False  # config.uses_discrepancy: the critic and the D^G term exist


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
    log_std = augmented.model_log_std_init(env.observation_size, config.model_std_init) if config.is_olbo else None
    # the critic's key is folded out of the run's key, so the rest of the run draws what the baseline draws
    critic = (
        discrepancy.critic_init(jax.random.fold_in(k_model, 1), env.observation_size, config.dg_critic_hidden)
        if s.use_dg
        else None
    )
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
        model_log_std=log_std,
        critic=critic,
    )


def _collect(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 1: real episodes with mean action + OU noise into the buffer (E.4.1).

    With ``eval_with_collect`` the same scan also runs the ``eval_episodes`` of the stage-start policy's
    mean action (OU sigma 0), which phase 4 would otherwise run after the policy phase: they report
    ``eval_return`` and ``eval_env_steps`` (the real steps that policy was trained on, ``env_steps``
    before this collection) and touch nothing else. Their key is folded out of the exploration's, so the
    run draws the numbers it draws with the flag off.
    """
    if not s.config.is_model_based:
        return state, {}  # mf-trpo collects inside its TRPO iterations
    state, key = _split(state)
    groups = [(key, s.config.episodes_per_stage, hp.ou_sigma)]
    if s.config.eval_with_collect:
        groups.append((jax.random.fold_in(key, 1), s.config.eval_episodes, 0.0))
    keys, sizes, sigmas = zip(*groups)
    batch, *evaluation = rollout.collect_groups(
        s.env, _mean_policy, (state.policy, state.obs_norm), keys,
        num_episodes=sizes, episode_length=s.config.episode_length, ou_theta=hp.ou_theta, ou_sigma=sigmas,
    )
    metrics = {"train_return": rollout.episode_returns(batch).mean()}
    if evaluation:
        metrics.update(eval_return=rollout.episode_returns(evaluation[0]).mean(), eval_env_steps=state.env_steps)
    norm = pol.normalizer_update(state.obs_norm, batch.obs)
    state = state.replace(
        buffer=buffer_lib.add(state.buffer, rollout.flatten(batch)),
        obs_norm=norm,
        policy=pol.rebase_normalizer(state.policy, state.obs_norm, norm),
        env_steps=state.env_steps + batch.reward.size,
    )
    return state, metrics


def _dg_extra_loss(s: _Setup, state: TrainState, hp: HParams):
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


def _fit_model(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 2: the ensemble on the buffer with the algorithm's norm (section 4.1, E.4.2), plus D^G if on.

    With D^G on, the bounds (eqs. (4.7), (4.8), (4.2)) of the fitted model are measured on
    ``model_batch_size`` real transitions drawn from the buffer.
    """
    if not s.config.is_model_based:
        return state, {}
    state, key = _split(state)
    model, m = dynamics.fit(
        state.model, state.buffer, key,
        dynamics.FitHParams(learning_rate=hp.model_lr, norm_index=hp.model_loss if s.config.traced_model_loss else None),
        config=s.dyn_config, num_steps=s.fit_steps, extra_loss=_dg_extra_loss(s, state, hp),
    )
    metrics = {
        "model_train_loss": m["train_loss_mean"],
        "model_holdout_loss": m["holdout_loss_mean"],
        "model_holdout_loss_before": m["holdout_loss_before_mean"],
        "finite_model": _all_finite(model.params),
    }
    if s.use_dg:
        real = buffer_lib.sample(state.buffer, jax.random.fold_in(key, 1), s.config.model_batch_size)
        metrics.update(discrepancy.bound_metrics(
            state.critic, model.params, model.normaliser, real, discount=hp.discount, delta=hp.kl_radius
        ))
        metrics["dg_active"] = (state.stage >= s.config.dg_critic_stages).astype(jnp.float32)
    return state.replace(model=model), metrics


def _imagined_iteration(s: _Setup, hp: HParams, state: TrainState, _) -> tuple[TrainState, Metrics]:
    """One TRPO step on a fresh imagined batch started from buffer states (E.4.3)."""
    state, key = _split(state)
    k_start, k_imagine = jax.random.split(key)
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)
    batch = dynamics.imagine(
        state.model.params, state.model.normaliser, pol.policy_fn, (state.policy, state.obs_norm),
        s.env.reward, start, k_imagine, horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member,
        obs_bound=hp.imagine_obs_bound,
    )
    # imagined actions are the Gaussian samples themselves (the model sees them clipped)
    state, info, _ = pol.trpo_batch_update(
        state, batch, s.optimizer, discount=hp.discount, gae_lambda=hp.gae_lambda, trpo_hparams=_trpo_hparams(hp),
        clipped_actions=False,
    )
    metrics = {"batch_return": rollout.episode_returns(batch).mean(), **_trpo_metrics(info)}
    metrics.update(_imagined_batch_metrics(batch, state.model.normaliser))
    return _train_critic(s, hp, state, batch, metrics)


def _imagined_batch_metrics(batch: rollout.Transition, normaliser: dynamics.Normaliser) -> Metrics:
    """How far an imagined batch ``[N, T, ...]`` strays: its mean and median return, and its largest
    ``|obs - obs_mean| / obs_std`` (the model's input normalisation, E.4.2; the real data sits within a few).

    A ReLU ensemble rolled out of its data grows with its input, so a few diverging trajectories can carry
    the mean return to +-1e7 while the median stays at the scale of the real returns.
    """
    returns = rollout.episode_returns(batch)
    z = jnp.abs((batch.obs - normaliser.obs_mean) / normaliser.obs_std)
    return {"batch_return": returns.mean(), "batch_return_median": jnp.median(returns), "batch_obs_zmax": z.max()}


def _train_critic(s: _Setup, hp: HParams, state: TrainState, batch: rollout.Transition, metrics: Metrics):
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
    state, m = mf_trpo.mf_trpo_iteration(state, key, mf_hp, env=s.env, config=mf_config)
    metrics = {
        "batch_return": m["return"],
        "kl": m["kl_after"],
        "surrogate_gain": m["surrogate_after"] - m["surrogate_before"],
        "accepted": m["accepted"].astype(jnp.float32),
    }
    return state, metrics


def _iteration_metrics(m: Metrics, model_based: bool) -> Metrics:
    """Means over a phase's TRPO iterations: ``trpo_*``, the batch return, ``dg_*`` and ``olbo_*`` as named."""
    batch_keys = {"batch_return", "batch_return_median", "batch_obs_zmax"}
    metrics = {(k if k.startswith(("dg_", "olbo_")) else f"trpo_{k}"): v.mean() for k, v in m.items() if k not in batch_keys}
    # model-based: the return of imagined batches; mf-trpo: of the real batches (its exploration)
    metrics["imagined_return" if model_based else "train_return"] = m["batch_return"].mean()
    if model_based:  # means over the phase's batches of each batch's median return and largest |z|
        metrics.update(imagined_return_median=m["batch_return_median"].mean(), imagined_obs_zmax=m["batch_obs_zmax"].mean())
    return metrics


def _policy_phase(s: _Setup, hp: HParams, state: TrainState) -> tuple[TrainState, Metrics]:
    """TRPO iterations of the policy alone, on imagined batches (model-based) or real ones (mf-trpo)."""
    if s.config.is_model_based:
        body, length = functools.partial(_imagined_iteration, s, hp), s.config.trpo_iters_per_stage
    else:
        body, length = functools.partial(_real_iteration, s, hp), s.config.mf_iters_per_stage
    state, m = jax.lax.scan(body, state, None, length=length)
    metrics = _iteration_metrics(m, s.config.is_model_based)
    metrics["finite_policy"] = _all_finite(state.policy)
    return state, metrics


# --- OLBO's joint phase (section 5, appendix E.1) --------------------------------------------------------

# metrics only the joint phase measures; a warm-start stage reports them as 0 (the keys of every stage agree)
_JOINT_ONLY = ("olbo_policy_kl", "olbo_model_kl", "olbo_policy_dkl", "olbo_model_loss", "olbo_joint")


def _model_step(s: _Setup, hp: HParams, slots: tuple[jax.Array, jax.Array], state: TrainState, _) -> tuple[TrainState, jax.Array]:
    """One Adam step of the model's L1 loss (+ D^G if on) on a real minibatch ``[E, B, H, ...]``.

    The alternation's model-learning step ("minimising the term D(M, pi) with respect to the model
    stochastically", section 5): each member draws ``model_batch_size`` windows uniformly, with
    replacement, from the buffer's training slots (``slots``: their indices, and how many), unlike
    :func:`olbo_jax.dynamics.fit`'s epochs over a shuffled order; the step itself is fit's
    (:func:`olbo_jax.dynamics.adam_step`: the same Adam state and traced learning rate). Returns the
    members' mean loss.
    """
    state, key = _split(state)
    index, count = slots
    cfg = s.dyn_config
    start = index[jax.random.randint(key, (cfg.ensemble_size, cfg.batch_size), 0, count)]  # [E, B]
    model = state.model
    params, opt_state, losses = dynamics.adam_step(
        model.params, model.opt_state, model.normaliser, state.buffer.data, start, hp.model_lr,
        horizon=cfg.horizon_h, norm=cfg.norm, extra_loss=_dg_extra_loss(s, state, hp),
    )
    return state.replace(model=model.replace(params=params, opt_state=opt_state)), losses.mean()


def _joint_iteration(s: _Setup, hp: HParams, policy_ref: pol.PolicyParams, state: TrainState, _) -> tuple[TrainState, Metrics]:
    """One TRPO step of ``pi~ = (pi, M)`` jointly (appendix E.1) on a fresh batch of its own rollouts."""
    state, key = _split(state)
    k_start, k_imagine = jax.random.split(key)
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)
    params = augmented.AugmentedParams(state.policy, state.model.params, state.model_log_std)
    normaliser = state.model.normaliser
    batch, member = augmented.imagine(
        params, state.obs_norm, normaliser, s.env.reward, start, k_imagine,
        horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member, obs_bound=hp.imagine_obs_bound,
    )
    features, _, adv, returns = _advantages(state, batch, hp)
    new, trpo_state, info = augmented.trpo_step(
        s.joint_optimizer, state.trpo_state, params, state.obs_norm, normaliser, batch, member, adv,
        hparams=_trpo_hparams(hp), policy_ref=policy_ref if s.config.olbo_policy_kl else None, delta=hp.kl_radius,
        model_kl_weight=hp.olbo_model_kl_weight,
    )
    policy_kl, model_kl = augmented.kl_parts(params, new, state.obs_norm, normaliser, batch.obs, batch.action, member)
    state = state.replace(
        policy=new.policy, model=state.model.replace(params=new.model), model_log_std=new.model_log_std,
        baseline=pol.baseline_fit(features, returns), trpo_state=trpo_state,
    )
    metrics = {
        **_imagined_batch_metrics(batch, normaliser),
        **_trpo_metrics(info),
        "olbo_policy_kl": policy_kl,
        "olbo_model_kl": model_kl,
        "olbo_policy_dkl": jnp.sqrt(jnp.maximum(  # d_KL(pi, pi_k) of eq. (4.3); rounding can make the KL -0
            augmented.policy_neighbourhood_kl(new.policy, policy_ref, state.obs_norm, batch.obs), 0.0)),
    }
    return _train_critic(s, hp, state, batch, metrics)


def _joint_round(s: _Setup, hp: HParams, policy_ref, slots, state: TrainState, _) -> tuple[TrainState, Metrics]:
    """``olbo_model_steps`` model-learning steps on real data, then ``olbo_trpo_steps`` joint TRPO steps."""
    state, losses = jax.lax.scan(functools.partial(_model_step, s, hp, slots), state, None, length=s.config.olbo_model_steps)
    state, m = jax.lax.scan(
        functools.partial(_joint_iteration, s, hp, policy_ref), state, None, length=s.config.olbo_trpo_steps
    )
    return state, {"olbo_model_loss": losses.mean(), **{k: v.mean() for k, v in m.items()}}


def _joint_phase(s: _Setup, hp: HParams, state: TrainState) -> tuple[TrainState, Metrics]:
    """OLBO's policy phase after the warm start: ``olbo_rounds`` rounds of :func:`_joint_round` (section 5).

    ``800 / 10 = 80`` rounds of (40 model steps, 10 TRPO steps on ``pi~``) at the paper's sizes. The policy
    at the phase's start is ``pi_k``, the centre of the optional neighbourhood of eq. (4.3).
    """
    eligible = dynamics.window_starts(state.buffer, s.dyn_config)
    slots = (jnp.nonzero(eligible, size=eligible.shape[0], fill_value=0)[0], jnp.maximum(eligible.sum(), 1))
    body = functools.partial(_joint_round, s, hp, state.policy, slots)
    state, m = jax.lax.scan(body, state, None, length=s.config.olbo_rounds)
    metrics = _iteration_metrics(m, True)
    metrics.update(olbo_joint=jnp.ones(()), finite_policy=_all_finite((state.policy, state.model.params, state.model_log_std)))
    return state, metrics


def _warmup_phase(s: _Setup, hp: HParams, state: TrainState) -> tuple[TrainState, Metrics]:
    """OLBO's warm start: exactly L1-MB-TRPO's policy phase; the joint-only metrics are 0."""
    state, metrics = _policy_phase(s, hp, state)
    return state, {**metrics, **{k: jnp.zeros(()) for k in _JOINT_ONLY}}


def _improve_policy(
    s: _Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None
) -> tuple[TrainState, Metrics]:
    """Phase 3: TRPO iterations, on imagined batches (model-based) or real ones (mf-trpo).

    OLBO: stages ``< warmup_stages`` run L1-MB-TRPO's phase, later ones the joint phase; the choice is a
    ``lax.cond`` on the traced stage counter, so both are one program. ``stage`` (int32 scalar) overrides
    ``state.stage`` as the counter: a sweep passes it unbatched (every run of a sweep is at the same
    stage), so under ``vmap`` the cond stays a branch and only the taken phase runs; with a batched
    counter XLA would evaluate both phases and select per run.
    """
    if not s.config.is_olbo:
        return _policy_phase(s, hp, state)
    state, metrics = jax.lax.cond(
        (state.stage if stage is None else stage) < s.config.warmup_stages,
        functools.partial(_warmup_phase, s, hp),
        functools.partial(_joint_phase, s, hp),
        state,
    )
    return state, {**metrics, "olbo_model_std": jnp.exp(state.model_log_std).mean()}


def _evaluate(s: _Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """Phase 4: fresh real episodes with the mean action, no noise; not counted in ``env_steps``.

    With ``eval_with_collect`` no episodes: the next stage's collection evaluates this policy
    (:func:`_collect`). The key is drawn either way, so flag on and off train on the same draws.
    """
    state, key = _split(state)
    metrics = {"policy_std": jnp.exp(state.policy.log_std).mean(), "env_steps": state.env_steps}
    if not s.config.eval_with_collect:
        batch = rollout.collect(
            s.env, _mean_policy, (state.policy, state.obs_norm), key,
            num_episodes=s.config.eval_episodes, episode_length=s.config.episode_length, ou_sigma=0.0,
        )
        metrics["eval_return"] = rollout.episode_returns(batch).mean()
    return state.replace(stage=state.stage + 1), metrics


def _step(
    phases: tuple[Phase, ...], state: TrainState, hp: HParams, stage: jax.Array | None = None
) -> tuple[TrainState, Metrics]:
    """The four phases in order, each given ``stage`` (only phase 3 reads it, :func:`_improve_policy`)."""
    metrics: Metrics = {}
    for phase in phases:
        state, m = phase(state, hp, stage)
        metrics.update(m)
    return state, metrics


def _ignoring_stage(phase: Callable[[TrainState, HParams], tuple[TrainState, Metrics]]) -> Phase:
    """``phase`` with the optional stage counter of :data:`Phase`, which it does not read."""

    def run(state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
        del stage
        return phase(state, hp)

    return run


def make_stage(config: Config, env) -> Stage:
    """The stage of ``config.algo`` on ``env`` (``olbo_jax.envs.make(config.env, ...)``)."""
    model_based = config.is_model_based
    setup = _Setup(
        config=config,
        env=env,
        optimizer=trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks),
        joint_optimizer=trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks,
                                      block_cg=config.olbo_block_cg),
        policy_config=pol.GaussianMLPPolicy(hidden=config.policy_hidden),
        dyn_config=dynamics_config(config, env) if model_based else None,
        use_dg=config.uses_discrepancy,
        fit_steps=(
            dynamics.fit_steps(config.steps_per_stage, config.model_batch_size, config.model_epochs_first_stage)
            if model_based
            else 0
        ),
    )
    collect, fit_model, evaluate = (_ignoring_stage(functools.partial(f, setup)) for f in (_collect, _fit_model, _evaluate))
    phases = (collect, fit_model, functools.partial(_improve_policy, setup), evaluate)
    return Stage(
        functools.partial(_init, setup), *phases, functools.partial(_step, phases),
        phase_names=("collect", "model", "policy", "eval"),
    )
