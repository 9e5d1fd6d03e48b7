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

``model_policy_rounds`` R (static, 1 by default; model-based algorithms only) is SLBO's schedule (Luo et al.
2019, whose code alternates, per stage, 20 rounds of 100 model steps and 40 TRPO steps): phases 2 and 3
become R rounds of (fit the model for ``ceil(fit steps / R)`` steps, then ``trpo_iters_per_stage / R`` TRPO
steps), a stage's model taking ``R * ceil(fit steps / R)`` steps in all. The phases stay four programs:
phase 2 fits round 1's model (its metrics and ``time_model`` are round 1's), phase 3 takes round 1's
TRPO steps and then rounds 2..R in one scan (``time_policy`` includes their fits), reporting the last
round's fit as ``model_train_loss_last_round`` and ``model_holdout_loss_last_round``. A step limit and the
validation act within each round. OLBO's joint stages, which alternate already, ignore it.

``eval_with_collect`` (static, off by default; model-based algorithms only) moves phase 4 into the next
stage's phase 1: one scan runs the ``episodes_per_stage`` exploration episodes and the ``eval_episodes``
mean-action ones (OU sigma 0), and only the first reach the buffer, the normaliser, ``env_steps`` and
``train_return``. On a GPU a scan's cost hardly grows with its batch (the physics is latency-bound,
benchmarks/RESULTS.md), so a second scan a stage is saved. Stage ``k``'s row then evaluates the policy at the *start* of stage ``k``, the one trained
on ``eval_env_steps = k * episodes_per_stage * episode_length`` real steps, so a curve starts at the
initial policy at 0 steps; phase 4 runs no episodes, and the policy after the last stage is evaluated by
the collection phase run once more on the final state (:meth:`olbo_jax.sweep.Sweep.final_eval`). The PRNG
stream is the flag-off one, so the two settings train on the same random draws.

The algorithms are configurations of this one stage: each is a registered spec (:mod:`olbo_jax.algorithms`)
that says whether there is a model, its loss norm and which policy phase runs, and :func:`make_stage`
composes the phases (:mod:`olbo_jax.phases`, :mod:`olbo_jax.policy_phases`) from it. ``mse-``, ``l1-`` and
``l2-mb-trpo`` differ only in the model loss's norm (``mb-trpo`` trains several of them in one program, the
norm a traced index per run, ``HParams.model_loss``); ``mf-trpo`` has no model and spends the same real
sample budget on TRPO steps over real batches (:mod:`olbo_jax.policy_phases`).

``olbo`` (section 5, :mod:`olbo_jax.olbo`) is L1-MB-TRPO for its first ``warmup_stages`` stages (3); from
then on phase 3 is the joint phase: rounds of model steps of the L1 loss on real minibatches and TRPO steps
of the augmented policy ``pi~ = (pi, M)`` of appendix E.1 on its own imagined rollouts. Phase 2 (the full
fit) still runs in joint stages. The choice of phase 3 is a ``lax.cond`` on the traced stage counter, so a
sweep stays one program.

D^G (eq. (4.8), :mod:`olbo_jax.discrepancy`), for any model-based algorithm with a non-zero ``dg_coef``: a
critic ``V`` is trained on the imagined batches of phase 3 during the first ``dg_critic_stages`` stages and
frozen after; from then on ``dg_coef * D^G`` joins the model's loss in phase 2 (and in OLBO's model steps).
Phase 2 reports ``dg_eps1``, ``dg_eps_max``, ``dg_bound`` and the norm bound of eq. (4.2), ``norm_bound``.
With every ``dg_coef`` 0 (a static check) there is no critic and the programs are the baselines'.

:func:`make_stage` builds per-run pure functions ``phase(state, hparams, stage=None) -> (state, metrics)``,
one per name of :data:`PHASES`; ``step`` is their composition, the whole stage as one program.
:mod:`olbo_jax.sweep` vmaps them over runs. Nothing leaves the device inside a phase.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax

from olbo_jax import dynamics
from olbo_jax import olbo
from olbo_jax import phases
from olbo_jax import policy as pol
from olbo_jax import policy_phases
from olbo_jax import train_state
from olbo_jax import trpo as trpo_lib
from olbo_jax.config import Config, HParams
from olbo_jax.train_state import Metrics, TrainState  # noqa: F401  (TrainState: the public name, olbo_jax.TrainState)

# phase(state, hparams, stage=None) -> (state, metrics); ``stage`` is the optional unbatched stage counter
# that only a policy phase switching on it reads (OLBO's), so that every phase and the step run alike
Phase = Callable[..., tuple[TrainState, Metrics]]

# the phases of a stage, in order; also the names of their programs (Sweep.run_phase) and wall times (time_*)
PHASES = ("collect", "model", "policy", "eval")

# an algorithm spec's ``policy_phase`` -> its phase function, ``(setup, state, hparams, stage=None)``
POLICY_PHASES: dict[str, train_state.PhaseFn] = {
    "imagined": policy_phases.imagined_policy_phase,
    "real": policy_phases.real_policy_phase,
    "olbo": olbo.policy_phase,
}


def register_policy_phase(name: str, phase: train_state.PhaseFn) -> None:
    """Adds a policy phase that an :class:`olbo_jax.algorithms.AlgorithmSpec` can name."""
    if name in POLICY_PHASES:
        raise ValueError(f"policy phase {name!r} is registered already")
    POLICY_PHASES[name] = phase


class Stage(NamedTuple):
    """Per-run pure functions of one (env, algorithm, static sizes); a phase's attribute is its name."""

    init: Callable[[jax.Array], TrainState]  # key -> state
    collect: Phase
    model: Phase
    policy: Phase  # the one phase that may read the optional stage counter (olbo.policy_phase)
    eval: Phase
    step: Phase  # the four in order: one program for the whole stage

    @property
    def phase_names(self) -> tuple[str, ...]:
        return PHASES

    def phase(self, name: str) -> Phase:
        """The phase ``name`` of :data:`PHASES`, or ``"step"``: the whole stage."""
        if name not in (*PHASES, "step"):
            raise KeyError(f"unknown phase {name!r}; phases: {', '.join(PHASES)}, step")
        return getattr(self, name)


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
        eval_every=config.model_eval_every,
    )


def setup(config: Config, env) -> train_state.Setup:
    """The static pieces of ``config``'s phases on ``env``: every component setting, built once here."""
    spec = config.spec
    return train_state.Setup(
        config=config,
        spec=spec,
        env=env,
        optimizer=trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks,
                                line_search=config.trpo_line_search),
        policy_config=pol.GaussianMLPPolicy(hidden=config.policy_hidden, out_scale=config.policy_out_scale),
        dyn_config=dynamics_config(config, env) if spec.model else None,
        use_dg=config.uses_discrepancy,
        fit_steps=(
            dynamics.fit_steps(config.steps_per_stage, config.model_batch_size, config.model_epochs_first_stage)
            if spec.model
            else 0
        ),
        # the joint step's TRPO, on augmented.blocks of pi~: one CG per block if olbo_block_cg
        joint_optimizer=(
            trpo_lib.trpo(cg_iters=config.cg_iters, max_backtracks=config.max_backtracks,
                          block_cg=config.olbo_block_cg, line_search=config.trpo_line_search)
            if spec.model_noise
            else None
        ),
    )


def _step(stage_phases: tuple[Phase, ...], state: TrainState, hp: HParams, stage: jax.Array | None = None):
    """The four phases in order, each given ``stage``."""
    metrics: Metrics = {}
    for phase in stage_phases:
        state, m = phase(state, hp, stage)
        train_state.merge(metrics, m)
    return state, metrics


def make_stage(config: Config, env) -> Stage:
    """The stage of ``config.algo`` on ``env`` (``olbo_jax.envs.make(config.env, ...)``), composed from the
    algorithm's spec: with a model, collect and fit; without, nothing there (the policy phase collects);
    the spec's policy phase; evaluate."""
    s = setup(config, env)
    spec = s.spec
    if spec.policy_phase not in POLICY_PHASES:
        raise ValueError(f"{spec.name}: unknown policy phase {spec.policy_phase!r}; known: {', '.join(POLICY_PHASES)}")
    # OLBO's joint stages fit as a stage without rounds does: its phase 2 switches on the stage counter
    model_phase = olbo.model_phase if spec.policy_phase == "olbo" and config.model_policy_rounds > 1 else phases.fit_model
    functions = (
        phases.collect if spec.model else phases.skip,
        model_phase if spec.model else phases.skip,
        POLICY_PHASES[spec.policy_phase],
        phases.evaluate,
    )
    bound = tuple(functools.partial(f, s) for f in functions)
    return Stage(functools.partial(phases.init, s), *bound, functools.partial(_step, bound))
