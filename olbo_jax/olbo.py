"""OLBO's policy phase (section 5): L1-MB-TRPO's warm start, then the joint phase of ``pi~ = (pi, M)``.

Algorithm 1 maximises the lower bound over the policy *and* the model. Section 5 runs it as L1-MB-TRPO
for the first ``warmup_stages`` stages (3, "9e4 steps"), then alternates, in each later stage's phase 3,
``olbo_rounds = olbo_trpo_iters_per_stage / olbo_trpo_steps`` rounds (800 / 10 = 80) of

* ``olbo_model_steps`` (40) Adam steps of the model's L1 loss (+ D^G, eq. (4.8), if on) on real minibatches
  ("minimising the term D(M, pi) with respect to the model stochastically");
* ``olbo_trpo_steps`` (10) TRPO steps of the augmented policy ``pi~ = (pi, M)`` of appendix E.1
  (:mod:`olbo_jax.augmented`) on its own imagined rollouts, which move the policy, the model and the
  model's noise together (their natural gradient by one CG per block, policy and model; ``olbo_block_cg``
  false: one shared CG over ``pi~``).

Phase 2 (the full fit) still runs in joint stages: it first fits the model, as moved by the last stage's
joint steps, to the newly collected data, and the alternation starts from there. The choice of phase 3 is
a ``lax.cond`` on the stage counter, so a sweep stays one program (:func:`policy_phase`).
``model_policy_rounds`` (SLBO's schedule) splits the warm start's stages into rounds of fit and TRPO steps,
as L1-MB-TRPO's; a joint stage, which alternates already, ignores it: its phase 2 is the whole fit
(:func:`model_phase`) and its rounds' metrics are 0.

A joint TRPO step is MB-TRPO's iteration (:func:`olbo_jax.policy_phases.imagined_iteration`: start states
from the buffer, the batch's metrics, D^G's critic) with :func:`joint_step` in place of the policy's: the
batch imagined by ``pi~`` and the step taken on ``pi~``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from olbo_jax import augmented
from olbo_jax import dynamics
from olbo_jax import phases
from olbo_jax import policy as pol
from olbo_jax import policy_phases
from olbo_jax.config import HParams
from olbo_jax.train_state import Metrics, Setup, TrainState, split

# metrics only the joint phase measures; a warm-start stage reports them as 0 (the keys of every stage agree)
JOINT_ONLY = ("olbo_policy_kl", "olbo_model_kl", "olbo_policy_dkl", "olbo_model_loss", "olbo_joint")


def model_step(s: Setup, state: TrainState, hp: HParams, slots: tuple[jax.Array, jax.Array]) -> tuple[TrainState, jax.Array]:
    """One Adam step of the model's L1 loss (+ D^G if on) on a real minibatch ``[E, B, H, ...]``.

    The alternation's model-learning step (section 5): each member draws ``model_batch_size`` windows
    uniformly, with replacement, from the buffer's training slots (``slots``: their indices, and how many),
    unlike :func:`olbo_jax.dynamics.fit`'s epochs over a shuffled order; the step itself is fit's
    (:func:`olbo_jax.dynamics.adam_step`: the same Adam state and traced learning rate). Returns the
    members' mean loss.
    """
    state, key = split(state)
    index, count = slots
    cfg = s.dyn_config
    start = index[jax.random.randint(key, (cfg.ensemble_size, cfg.batch_size), 0, count)]  # [E, B]
    model = state.model
    params, opt_state, losses = dynamics.adam_step(
        model.params, model.opt_state, model.normaliser, state.buffer.data, start, hp.model_lr,
        horizon=cfg.horizon_h, norm=cfg.norm, extra_loss=phases.dg_extra_loss(s, state, hp),
    )
    return state.replace(model=model.replace(params=params, opt_state=opt_state)), losses.mean()


def joint_step(s: Setup, state: TrainState, hp: HParams, start: jax.Array, key: jax.Array, policy_ref: pol.PolicyParams,
               ranked: phases.Elites | None = None):
    """OLBO's step of :func:`olbo_jax.policy_phases.imagined_iteration`: one TRPO step of ``pi~ = (pi, M)``
    jointly (appendix E.1) on a fresh batch of its own rollouts from ``start`` ``[B, obs_dim]``.

    rllab's order, as :func:`olbo_jax.policy.trpo_batch_update`: advantages from the value function fitted on
    the previous batch, the step, then the value function refitted to this batch (the linear baseline, or
    with ``value_fn`` mlp the MLP ``V``, its GAE bootstrapped at the imagined horizon:
    :func:`olbo_jax.policy_phases.refit`). ``policy_ref`` is ``pi_k``, the
    centre of the optional neighbourhood ``d_KL(pi, pi_k) <= kl_radius`` of eq. (4.3). ``ranked``: the
    elites the rollouts draw their members from (``None``: all; :func:`joint_phase`).
    """
    params = augmented.AugmentedParams(state.policy, state.model.params, state.model_log_std)
    normaliser = state.model.normaliser
    batch, member = augmented.imagine(
        params, state.obs_norm, normaliser, s.env.reward, start, key,
        horizon=s.config.imagine_horizon, member_mode=s.config.imagine_member, obs_bound=hp.imagine_obs_bound,
        unroll=s.config.imagine_unroll,
        **({} if ranked is None else {"members": ranked.members, "num_members": ranked.count}),
    )
    features, values, adv, returns = policy_phases.advantages(s, state, hp, batch)
    new, trpo_state, info = augmented.trpo_step(
        s.joint_optimizer, state.trpo_state, params, state.obs_norm, normaliser, batch, member, adv,
        hparams=policy_phases.trpo_hparams(hp), policy_ref=policy_ref if s.config.olbo_policy_kl else None,
        delta=hp.kl_radius, model_kl_weight=hp.olbo_model_kl_weight,
    )
    policy_kl, model_kl = augmented.kl_parts(params, new, state.obs_norm, normaliser, batch.obs, batch.action, member)
    state = state.replace(
        policy=new.policy, model=state.model.replace(params=new.model), model_log_std=new.model_log_std,
        trpo_state=trpo_state,
    )
    state = policy_phases.refit(s, state, hp, features, returns)
    metrics = {
        **policy_phases.value_metrics(state, pol.explained_variance(values, returns)),
        "olbo_policy_kl": policy_kl,
        "olbo_model_kl": model_kl,
        "olbo_policy_dkl": jnp.sqrt(jnp.maximum(  # d_KL(pi, pi_k) of eq. (4.3); rounding can make the KL -0
            augmented.policy_neighbourhood_kl(new.policy, policy_ref, state.obs_norm, batch.obs), 0.0)),
    }
    return state, batch, info, metrics


def joint_round(s: Setup, state: TrainState, hp: HParams, policy_ref, slots, ranked=None) -> tuple[TrainState, Metrics]:
    """``olbo_model_steps`` model-learning steps on real data, then ``olbo_trpo_steps`` joint TRPO steps (their
    rollouts drawing from ``ranked``'s elites, where given)."""
    state, losses = jax.lax.scan(
        lambda st, _: model_step(s, st, hp, slots), state, None, length=s.config.olbo_model_steps
    )
    step = functools.partial(joint_step, policy_ref=policy_ref, ranked=ranked)
    state, m = jax.lax.scan(
        lambda st, _: policy_phases.imagined_iteration(s, st, hp, step), state, None, length=s.config.olbo_trpo_steps
    )
    return state, {"olbo_model_loss": losses.mean(), **{k: v.mean() for k, v in m.items()}}


def joint_phase(s: Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """OLBO's policy phase after the warm start: ``olbo_rounds`` rounds of :func:`joint_round` (section 5).

    ``800 / 10 = 80`` rounds of (40 model steps, 10 TRPO steps on ``pi~``) at the paper's sizes. The policy
    at the phase's start is ``pi_k``, the centre of the optional neighbourhood of eq. (4.3).

    With ``model_elites`` > 0 the members are ranked once, at the phase's start (after the stage's fit, as
    the warm start ranks them, :func:`olbo_jax.phases.elites`), and every joint rollout draws from those
    elites. The model steps still train every member on its own loss, without early stopping (their draws
    are OLBO's own, :func:`model_step`); a member left out of the rollouts takes no joint step (its block of
    the surrogate's gradient is 0). The ranking is not redone as the rounds move the model.
    """
    eligible = dynamics.window_starts(state.buffer, s.dyn_config)
    slots = (jnp.nonzero(eligible, size=eligible.shape[0], fill_value=0)[0], jnp.maximum(eligible.sum(), 1))
    policy_ref = state.policy
    ranked, elite_metrics = phases.elites(s, state, hp)
    state, m = jax.lax.scan(
        lambda st, _: joint_round(s, st, hp, policy_ref, slots, ranked), state, None, length=s.config.olbo_rounds
    )
    metrics = policy_phases.phase_metrics(m, (state.policy, state.model.params, state.model_log_std))
    if policy_phases.masks_steps(s):  # the warm start's key; the joint phase is neither limited nor validated
        metrics["trpo_steps_taken"] = jnp.ones(())
    if s.config.model_policy_rounds > 1:  # the warm start's rounds; the joint phase alternates its own way
        metrics.update({k: jnp.zeros(()) for k in policy_phases.ROUNDS_ONLY})
    return state, {**metrics, **elite_metrics, "olbo_joint": jnp.ones(())}


def warmup_phase(s: Setup, state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
    """OLBO's warm start: exactly L1-MB-TRPO's policy phase; the joint-only metrics are 0."""
    state, metrics = policy_phases.imagined_policy_phase(s, state, hp)
    return state, {**metrics, **{k: jnp.zeros(()) for k in JOINT_ONLY}}


def model_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phase 2 of OLBO with ``model_policy_rounds`` > 1: a warm-up stage's fit is its first round's
    (:func:`olbo_jax.phases.round_fit_steps`), a joint stage's E.4.2's whole fit, as without rounds; a
    ``lax.cond`` on the stage counter as in :func:`policy_phase`. (With one round the two are one:
    :func:`olbo_jax.phases.fit_model` itself is phase 2.)"""
    return jax.lax.cond(
        (state.stage if stage is None else stage) < s.config.warmup_stages,
        lambda st: phases.fit_model(s, st, hp),
        lambda st: phases.fit_model(s, st, hp, num_steps=s.fit_steps),
        state,
    )


def policy_phase(s: Setup, state: TrainState, hp: HParams, stage: jax.Array | None = None) -> tuple[TrainState, Metrics]:
    """Phase 3 of OLBO: stages ``< warmup_stages`` run L1-MB-TRPO's phase, later ones the joint phase.

    The choice is a ``lax.cond`` on the traced stage counter, so both are one program. ``stage`` (int32
    scalar) overrides ``state.stage`` as the counter: a sweep passes it unbatched (every run of a sweep is
    at the same stage), so under ``vmap`` the cond stays a branch and only the taken phase runs; with a
    batched counter XLA would evaluate both phases and select per run.
    """
    state, metrics = jax.lax.cond(
        (state.stage if stage is None else stage) < s.config.warmup_stages,
        lambda st: warmup_phase(s, st, hp),
        lambda st: joint_phase(s, st, hp),
        state,
    )
    return state, {**metrics, "olbo_model_std": jnp.exp(state.model_log_std).mean()}
