"""Phase 3 of the TRPO baselines (section 5, E.4.3), and the pieces another algorithm's policy phase reuses.

MB-TRPO's phase (:func:`imagined_policy_phase`) and MF-TRPO's (:func:`real_policy_phase`) are one loop, a
scan of iterations, each a fresh batch ``[N, T, ...]`` and one TRPO step of the policy by rllab's batch
update (:func:`batch_update`: advantages from the baseline fitted on the previous batch, the step, the
baseline refitted to this batch):

* MB-TRPO (:func:`imagined_iteration`): ``trpo_iters_per_stage`` steps (E.4.3: 100), each on
  ``trpo_batch_size`` imagined samples (4000) started from buffer states; with ``model_policy_rounds`` R > 1
  (SLBO's schedule) in R rounds, the model refitted before each but the first (phase 2 fits that one);
* MF-TRPO (:func:`real_iteration`): ``mf_iters_per_stage`` steps, each on ``mf_episodes_per_iter`` real
  episodes of the stochastic policy (4000 samples: 20 episodes of 200 steps), which spend the real sample
  budget a model-based stage collects: rllab's ``BatchPolopt.train`` loop with ``TRPO``. A real batch also
  updates the observation normaliser (the policy rebased, so unchanged by it).

Another algorithm's policy phase (OLBO's, :mod:`olbo_jax.olbo`) is built from :func:`imagined_policy_phase`,
:func:`imagined_iteration` with a ``step`` of its own (how the batch is imagined, what the TRPO step
moves), :func:`advantages` and :func:`trpo_hparams` (what a step reads of the run and of the
hyperparameters), and :func:`phase_metrics` (a phase's metrics from its iterations').
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from olbo_jax import discrepancy
from olbo_jax import dynamics
from olbo_jax import phases
from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import trpo as trpo_lib
from olbo_jax.config import HParams
from olbo_jax.phases import Elites, all_finite, elites, mean_policy
from olbo_jax.train_state import COUNTS, Metrics, Setup, TrainState, split


def trpo_hparams(hp: HParams) -> trpo_lib.TRPOHParams:
    """The TRPO step's traced hyperparameters: the radius ``max_kl`` (E.4.3) and the Fisher damping."""
    return trpo_lib.TRPOHParams(max_kl=hp.max_kl, damping=hp.cg_damping)


def advantages(s: Setup, state: TrainState, hp: HParams, batch: rollout.Transition):
    """:func:`olbo_jax.policy.advantages` of a batch ``[N, T, ...]`` under the run's normaliser and value function:
    ``(baseline features, values, normalised GAE advantages, discounted returns)`` (``value_fn`` mlp: the
    normalised observations, ``V`` and the TD(lambda) targets, bootstrapped at the time limit)."""
    return pol.advantages(state.obs_norm, state.baseline, batch, discount=hp.discount, gae_lambda=hp.gae_lambda,
                          fused_gae=s.config.trpo_fused_gae, value=state.value)


def refit(s: Setup, state: TrainState, hp: HParams, features: jax.Array, targets: jax.Array) -> TrainState:
    """The run's value function fitted to a batch's :func:`advantages` (``features``, ``targets``) after its
    TRPO step, :func:`olbo_jax.policy.refit` with the run's settings (OLBO's joint step; MB-TRPO's and
    MF-TRPO's :func:`batch_update` do the same inside :func:`olbo_jax.policy.trpo_batch_update`)."""
    baseline, value = pol.refit(state.baseline, state.value, features, targets, value_lr=hp.value_lr,
                                value_fit_steps=s.config.value_fit_steps)
    return state.replace(baseline=baseline, value=value)


def value_metrics(state: TrainState, explained_variance: jax.Array) -> Metrics:
    """``value_explained_variance`` of a batch's values before the fit (rllab's diagnostic) with ``value_fn``
    mlp; nothing with the linear baseline, whose rows stay as they were."""
    return {} if state.value is None else {"value_explained_variance": explained_variance}


def batch_update(s: Setup, state: TrainState, hp: HParams, batch: rollout.Transition, *, real: bool,
                 weights: jax.Array | None = None):
    """One TRPO step of the policy on ``batch`` ``[N, T, ...]``, :func:`olbo_jax.policy.trpo_batch_update`
    with the setup's optimizer; ``-> (state, TRPOInfo, metrics)``, the metrics :func:`value_metrics`'.

    ``real``: a batch of real episodes (MF-TRPO), which stores the executed, clipped actions and updates the
    observation normaliser; an imagined batch stores the Gaussian samples themselves (the model sees them
    clipped) and leaves the normaliser to the collection phase. ``weights`` ``[N]``: how much each of the
    batch's trajectories counts (:func:`trajectory_weights`); the surrogate has ``hp.entropy_coef`` times
    the policy's entropy where the config has the bonus (``Config.uses_entropy_bonus``).
    """
    state, info, explained = pol.trpo_batch_update(
        state, batch, s.optimizer, discount=hp.discount, gae_lambda=hp.gae_lambda, trpo_hparams=trpo_hparams(hp),
        clipped_actions=real, update_normaliser=real, fused_gae=s.config.trpo_fused_gae, value_lr=hp.value_lr,
        value_fit_steps=s.config.value_fit_steps, weights=weights,
        entropy_coef=hp.entropy_coef if s.config.uses_entropy_bonus else None,
    )
    return state, info, value_metrics(state, explained)


def trajectory_weights(s: Setup, hp: HParams) -> jax.Array | None:
    """How much each of an imagined batch's ``imagined_trajectories`` trajectories counts, ``[N]``: 1 for the
    first ``hp.trpo_trajectory_limit`` (every one where it is 0), 0 for the rest; ``None`` where no run of
    the config limits them (the unweighted step, to the bit)."""
    if not s.config.uses_trajectory_limit:
        return None
    n = s.config.imagined_trajectories
    limit = jnp.where(hp.trpo_trajectory_limit > 0, hp.trpo_trajectory_limit, n)
    return (jnp.arange(n) < limit).astype(jnp.float32)


def _trpo_metrics(info: trpo_lib.TRPOInfo) -> Metrics:
    """A TRPO step's KL, surrogate gain and acceptance."""
    return {
        "kl": info.kl_after,
        "surrogate_gain": info.surrogate_after - info.surrogate_before,
        "accepted": info.accepted.astype(jnp.float32),
    }


def policy_step(s: Setup, state: TrainState, hp: HParams, start: jax.Array, key: jax.Array,
                ranked: Elites | None = None):
    """MB-TRPO's step of :func:`imagined_iteration`: the policy's imagined batch ``[B, T, ...]`` from
    ``start`` ``[B, obs_dim]`` (E.4.3), its members drawn from ``ranked``'s elites (``None``: all;
    :func:`olbo_jax.phases.elites`), then :func:`batch_update` on it, its trajectories weighted by
    :func:`trajectory_weights`; ``-> (state, batch, TRPOInfo, metrics)``."""
    batch = dynamics.imagine(
        state.model.params, state.model.normaliser, pol.policy_fn, (state.policy, state.obs_norm),
        s.env.reward, start, key, horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member,
        obs_bound=hp.imagine_obs_bound, unroll=s.config.imagine_unroll,
        **({} if ranked is None else {"members": ranked.members, "num_members": ranked.count}),
    )
    state, info, metrics = batch_update(s, state, hp, batch, real=False, weights=trajectory_weights(s, hp))
    return state, batch, info, metrics


def imagined_iteration(s: Setup, state: TrainState, hp: HParams, step=policy_step) -> tuple[TrainState, Metrics]:
    """One TRPO step on a fresh imagined batch started from ``imagined_trajectories`` buffer states (E.4.3).

    ``step(s, state, hp, start, key) -> (state, batch, TRPOInfo, metrics)`` imagines the batch ``[B, T, ...]``
    from ``start`` ``[B, obs_dim]`` with ``key`` and takes the TRPO step on it (:func:`policy_step`:
    MB-TRPO's). The iteration adds the batch's metrics (:func:`imagined_batch_metrics`) and the step's, and
    with D^G on trains the critic on the batch (:func:`train_critic`).
    """
    state, key = split(state)
    k_start, k_imagine = jax.random.split(key)
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)
    state, batch, info, metrics = step(s, state, hp, start, k_imagine)
    metrics = {**imagined_batch_metrics(batch, state.model.normaliser), **_trpo_metrics(info), **metrics}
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
    """One MF-TRPO iteration: ``mf_episodes_per_iter`` real episodes of the stochastic policy (no OU noise),
    then :func:`batch_update` on them; the real steps count in ``env_steps``.

    ``batch_return`` is the mean return of the episodes, the policy's *before* the step (rllab's
    ``AverageReturn``).
    """
    state, key = split(state)
    batch = rollout.collect(
        s.env, pol.policy_fn, (state.policy, state.obs_norm), key,
        num_episodes=s.config.mf_episodes_per_iter, episode_length=s.config.episode_length, ou_sigma=0.0,
    )
    state, info, value_m = batch_update(s, state, hp, batch, real=True)
    metrics = {"batch_return": rollout.episode_returns(batch).mean(), "physics_unstable": rollout.physics_unstable(batch),
               **_trpo_metrics(info), **value_m}
    return state.replace(env_steps=state.env_steps + batch.reward.size), metrics


def phase_metrics(m: Metrics, params, model_based: bool = True) -> Metrics:
    """A policy phase's metrics from its iterations' ``m`` (leaves ``[iterations]``): means of ``trpo_*``,
    the batch return, ``dg_*`` and ``olbo_*`` as named, the :data:`~olbo_jax.train_state.COUNTS` summed, and
    ``finite_policy``: every leaf of ``params`` (what the phase moved) finite."""
    batch_keys = {"batch_return", "batch_return_median", "batch_obs_zmax", *COUNTS}
    metrics = {(k if k.startswith(("dg_", "olbo_")) else f"trpo_{k}"): v.mean() for k, v in m.items() if k not in batch_keys}
    metrics.update({k: m[k].sum() for k in COUNTS if k in m})  # counts over the iterations' real batches
    # model-based: the return of imagined batches; mf-trpo: of the real batches (its exploration)
    metrics["imagined_return" if model_based else "train_return"] = m["batch_return"].mean()
    if model_based:  # means over the phase's batches of each batch's median return and largest |z|
        metrics.update(imagined_return_median=m["batch_return_median"].mean(), imagined_obs_zmax=m["batch_obs_zmax"].mean())
    metrics["finite_policy"] = all_finite(params)
    return metrics


def _iterations(s: Setup, state: TrainState, hp: HParams, iteration, length: int, model_based: bool):
    """``length`` TRPO iterations of the policy alone in one scan, then :func:`phase_metrics`."""
    state, m = jax.lax.scan(lambda st, _: iteration(s, st, hp), state, None, length=length)
    return state, phase_metrics(m, state.policy, model_based)


# metrics only a phase of several model_policy_rounds reports: its last round's fit (phase 2 reports the first's)
ROUNDS_ONLY = ("model_train_loss_last_round", "model_holdout_loss_last_round")


def imagined_policy_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None):
    """Phase 3 of MB-TRPO: ``trpo_iters_per_stage`` TRPO steps of the policy, each on a fresh imagined batch
    of ``trpo_batch_size`` samples started from buffer states (E.4.3: 100 steps of 4000); with a
    ``trpo_step_limit`` or ``trpo_validate_every`` > 0, the masked scan (:func:`masked_iterations`), else the
    plain one.

    With ``model_elites`` > 0 each round ranks the members once, at its start (after its fit: phase 2's for
    round 1), and every batch of the round, and its validation, uses the elites alone
    (:func:`olbo_jax.phases.elites`); the metric ``model_elite_holdout_loss`` is round 1's, as the
    ``model_*`` metrics are.

    With ``model_policy_rounds`` R > 1, SLBO's schedule (Luo et al. 2019, whose code alternates 20 rounds of
    100 model steps and 40 TRPO steps a stage): phase 2 fitted round 1's model, this phase takes round 1's
    ``trpo_iters_per_round`` steps, then R - 1 rounds of (:func:`olbo_jax.phases.model_fit`, as many steps)
    in one scan (:func:`_later_rounds`). A step limit and the validation act within each round. The
    metrics are the stage's: means over every round's steps (``trpo_steps_taken`` the fraction of the
    stage's steps applied), ``finite_policy`` over the policy and the model the phase moved, and the last
    round's fit as :data:`ROUNDS_ONLY`.
    """
    state, m, elite_metrics = imagined_steps(s, state, hp)
    if s.config.model_policy_rounds == 1:
        return state, {**phase_metrics(m, state.policy, True), **elite_metrics}
    state, m, fit = _later_rounds(s, state, hp, m)
    return state, {**phase_metrics(m, (state.policy, state.model.params), True), **fit, **elite_metrics}


def imagined_steps(s: Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics, Metrics]:
    """One round's ``trpo_iters_per_round`` TRPO steps (a stage's at ``model_policy_rounds`` 1) on imagined
    batches of the elites (:func:`olbo_jax.phases.elites`, ranked here; all members without them), masked
    (:func:`masked_iterations`) or plain; ``-> (state, the metrics per iteration, leaves [iterations], the
    elites' metrics)``."""
    ranked, elite_metrics = elites(s, state, hp)
    step = policy_step if ranked is None else functools.partial(policy_step, ranked=ranked)
    if masks_steps(s):
        state, m = masked_iterations(s, state, hp, step=step, ranked=ranked)
    else:
        state, m = jax.lax.scan(lambda st, _: imagined_iteration(s, st, hp, step), state, None,
                                length=s.config.trpo_iters_per_round)
    return state, m, elite_metrics


def _later_rounds(s: Setup, state: TrainState, hp: HParams, first: Metrics):
    """Rounds 2..R of :func:`imagined_policy_phase`, each a fit then :func:`imagined_steps`, as one scan
    (a Python loop would put R - 1 copies of the fit and of the TRPO scan in the program);
    ``-> (state, every round's iteration metrics [trpo_iters_per_stage], the last fit's ROUNDS_ONLY)``.

    Keys: each round's fit splits the run's key (:func:`olbo_jax.phases.model_fit`), then each of its TRPO
    steps does, as phase 2 and round 1's steps do: the stream of a phase of hand-composed fits and steps.
    """
    def round_(st: TrainState, _):
        st, _key, fit = phases.model_fit(s, st, hp, phases.round_fit_steps(s))
        st, m, _ = imagined_steps(s, st, hp)
        return st, (m, fit["train_loss_mean"], fit["holdout_loss_mean"])

    state, (m, train_loss, holdout_loss) = jax.lax.scan(round_, state, None, length=s.config.model_policy_rounds - 1)
    m = {k: jnp.concatenate([first[k], v.reshape(-1, *v.shape[2:])]) for k, v in m.items()}  # rounds in order
    return state, m, dict(zip(ROUNDS_ONLY, (train_loss[-1], holdout_loss[-1])))


def masks_steps(s: Setup) -> bool:
    """The imagined phase runs :func:`masked_iterations` (some run's ``trpo_step_limit``, or the validation;
    static): its metrics then have ``trpo_steps_taken``, which a phase beside it in a ``lax.cond`` must match."""
    return s.config.trpo_validate_every > 0 or s.config.uses_step_limit


def masked_iterations(s: Setup, state: TrainState, hp: HParams, step=policy_step,
                      ranked: Elites | None = None) -> tuple[TrainState, Metrics]:
    """:func:`imagined_iteration`'s TRPO steps, stopped at the first of ``hp.trpo_step_limit`` steps applied
    (0: no limit) and a failed check of ME-TRPO's validation (with ``trpo_validate_every`` > 0,
    :func:`validation`); the metrics per iteration, as :func:`imagined_steps`'.

    The scan keeps its static length ``trpo_iters_per_round`` (a stage's ``trpo_iters_per_stage`` with one
    round; with several, the limit and the validation start afresh in each round, on its refitted model): a
    step after the stop is computed and dropped
    (a masked step, which under ``vmap`` is what any per-run stop costs; so is the key it drew: a run stopped
    after k steps ends the phase in the state a phase of k steps ends in), its KL and acceptance count as 0,
    and ``trpo_steps_taken`` is the fraction of the stage's steps that were applied. ``step`` is
    :func:`imagined_iteration`'s, ``ranked`` the elites the validation scores (``None``: all).
    """
    length = s.config.trpo_iters_per_round
    limit = jnp.where(hp.trpo_step_limit > 0, hp.trpo_step_limit, length)
    check, first = validation(s, state, hp, ranked)

    def iteration(carry, i):
        st, last, stopped = carry
        stopped = stopped | (i >= limit)
        new, m = imagined_iteration(s, st, hp, step)
        keep = lambda old, upd: jnp.where(stopped, old, upd)  # noqa: E731
        st = jax.tree_util.tree_map(keep, st, new)
        m = {**m, "kl": jnp.where(stopped, 0.0, m["kl"]), "accepted": jnp.where(stopped, 0.0, m["accepted"]),
             "steps_taken": (~stopped).astype(jnp.float32)}
        now, failed = check(st, i, last)
        return (st, now, stopped | failed), m

    (state, _, _), m = jax.lax.scan(iteration, (state, first, jnp.array(False)), jnp.arange(length))
    return state, m


def validation(s: Setup, state: TrainState, hp: HParams, ranked: Elites | None = None):
    """ME-TRPO's validation (Kurutach et al. 2018, 4.2) as ``(check, first)``: ``check(st, i, last) ->
    (now, failed)`` after step ``i``, ``first`` the scores at the phase's start; with ``trpo_validate_every``
    0, a check that never fails and scores nothing.

    At the phase's start and after every ``trpo_validate_every`` steps, :func:`dynamics.member_returns`
    scores the mean action under each member alone; a check at which fewer than
    ``hp.trpo_validation_fraction`` of the members improve on the previous check stops the stage's
    policy updates (with ``model_policy_rounds`` > 1, the round's: each round checks its own refitted
    model from its own start). The validation's start states are drawn once a round from the buffer
    (``imagined_trajectories`` of them), from a key folded out of the run's, which the steps' draws do not
    see: a validation that never stops (fraction 0) trains what the phase trains without it.

    With the elites (``ranked``, :func:`olbo_jax.phases.elites`) the fraction is of them: the members the
    batches are imagined in are those the policy could exploit. Every member is scored, in rank order, and
    the first ``ranked.count`` counted (a traced count: one program for every run's).
    """
    every = s.config.trpo_validate_every
    if every == 0:
        return (lambda st, i, last: (last, jnp.array(False))), jnp.zeros(())
    # the validation's draws leave the run's key as it is, so the steps draw what they draw without it
    k_start, k_returns = jax.random.split(jax.random.fold_in(state.key, 0x7A11D))
    start = dynamics.sample_start_obs(state.buffer, k_start, s.config.imagined_trajectories)

    def returns(st: TrainState) -> jax.Array:
        return dynamics.member_returns(
            st.model.params, st.model.normaliser, mean_policy, (st.policy, st.obs_norm),
            s.env.reward, start, k_returns, horizon=s.config.imagine_horizon, obs_bound=hp.imagine_obs_bound,
            members=None if ranked is None else ranked.members)

    def improved(now: jax.Array, last: jax.Array) -> jax.Array:  # the fraction of the (elite) members improving
        up = (now > last).astype(jnp.float32)
        if ranked is None:
            return jnp.mean(up)
        return jnp.sum(jnp.where(jnp.arange(up.shape[0]) < ranked.count, up, 0.0)) / ranked.count

    def check(st: TrainState, i: jax.Array, last: jax.Array):
        due = (i + 1) % every == 0  # the scan's index, the same in every run: a real branch under vmap
        now = jax.lax.cond(due, returns, lambda _: last, st)
        return now, due & (improved(now, last) < hp.trpo_validation_fraction)

    return check, returns(state)


def real_policy_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None):
    """Phase 3 of MF-TRPO: ``mf_iters_per_stage`` TRPO steps on real batches, which spend the real sample
    budget a model-based stage collects."""
    return _iterations(s, state, hp, real_iteration, s.config.mf_iters_per_stage, False)
