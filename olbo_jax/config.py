"""Run configuration: frozen dataclasses, the ``paper``, ``quick`` and ``smoke`` presets, validation.

Two kinds of field (STYLE.md, item 3):

* **static** fields set shapes and loop counts (episodes per stage, network sizes, TRPO iterations...):
  one compiled program per value;
* **sweepable** fields are numeric hyperparameters (:data:`SWEEPABLE`). Each holds a tuple of values; the
  run trains every combination of them with every seed, vmapped in one compiled program. Inside the
  program they are the traced leaves of :class:`HParams`.

Each field is declared once, in :class:`Config`, with what it is, its valid range, whether it is
sweepable and every preset's value; :data:`SWEEPABLE`, :class:`HParams`, :func:`preset_values`,
:func:`validate` and the command line's ``--help`` (:func:`help_text`) are read off those declarations.

The ``paper`` preset is appendix E of the paper (E.3 architectures, E.4.1 data collection, E.4.2 model
learning, E.4.3 TRPO) and is :class:`Config`'s defaults; ``quick`` is a CPU run that visibly learns
(docs/experiments/quickstart.md); ``smoke`` shrinks every size so a CPU finishes a run, compile included, in about a
minute.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
from flax import struct

from olbo_jax import algorithms, engines
from olbo_jax.dynamics.loss import NORMS

# the built-in algorithms (olbo_jax.algorithms; algorithms.names() lists any registered since); each
# algorithm's model-loss norm is its spec's (AlgorithmSpec.model_norm, read by Config.model_losses)
ALGOS = algorithms.names()
VALUE_FNS = ("linear", "mlp")  # Config.value_fn: rllab's linear feature baseline, or olbo_jax.value_fn's MLP
MODEL_LOSSES = NORMS  # the model loss norms, in the order HParams.model_loss indexes (olbo_jax.dynamics.loss)

# what each preset is for (``olbo train --help``). A preset is declared by its line here and its values
# beside the fields it changes (``_field``'s keywords); everything else reads them from there
PRESET_ABOUT = {
    "paper": "appendix E of the paper",
    # on 2 cores: the paper's algorithm and stage at a tenth of its sizes, episodes of 100 steps (the README's
    # first command; how long it takes is in docs/usage.md, not in --help, where it would age)
    "quick": "a CPU-sized run that visibly learns",
    "smoke": "tiny sizes, for tests",
}
PRESETS = tuple(PRESET_ABOUT)  # the first is Config's defaults


class ConfigError(ValueError):
    """A config value that cannot run; the message names the field."""


# --- field declarations --------------------------------------------------------------------------------


class Range(NamedTuple):
    """The values :func:`validate` accepts for a field (each value, for a sweepable one).

    ``text`` completes "must be ..." in both the error and ``--help``; ``ok`` tests one value.
    """

    text: str
    ok: Callable[[Any], bool]


_POSITIVE = Range("positive", lambda v: v > 0)
_ABOVE_0 = Range("> 0", lambda v: v > 0)
_AT_LEAST_0 = Range(">= 0", lambda v: v >= 0)
_UNIT = Range("in [0, 1]", lambda v: 0 <= v <= 1)
_COUNT = Range("a whole number >= 0 (0: all)", lambda v: v >= 0 and float(v).is_integer())


class PerEnv(NamedTuple):
    """A preset's value that depends on the env: ``PerEnv(150, {"swimmer": 60})``; other envs get ``default``."""

    default: Any
    envs: dict[str, Any]

    def get(self, env: str) -> Any:
        return self.envs.get(env, self.default)


def _field(default: Any, help: str, *, range: Range | None = None, sweepable: bool = False, **presets: Any):
    """A :class:`Config` field with everything said of it in one place.

    Args:
      default: the ``paper`` preset's value, which is the dataclass default (a :class:`PerEnv`: its
        ``default``; the paper's per-env values then come from :func:`preset_values`).
      help: what the field is, for ``--help``.
      range: what :func:`validate` accepts, if more than the field's type says.
      sweepable: the field is a tuple of values, a traced leaf of :class:`HParams` (:data:`SWEEPABLE`).
      presets: the other presets' values (``quick=12, smoke=2``), plain or :class:`PerEnv`; a preset that
        does not name the field keeps the paper's value.
    """
    unknown = sorted(set(presets) - set(PRESETS[1:]))
    if unknown:  # a misspelt preset would silently set nothing
        raise TypeError(f"unknown preset(s) {', '.join(unknown)}; known presets: {', '.join(PRESETS)}")
    metadata = {"help": help, "range": range, "sweepable": sweepable, "presets": {PRESETS[0]: default, **presets}}
    return dataclasses.field(default=default.default if isinstance(default, PerEnv) else default, metadata=metadata)


def _sweepable(default: float, help: str, range: Range) -> Any:
    """A sweepable field: its default is a single value."""
    return _field((default,), help, range=range, sweepable=True)


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run needs. Sizes are static; :data:`SWEEPABLE` fields are tuples of values."""

    env: str = _field("halfcheetah", "the task (olbo_jax.envs)")
    # make_config resolves auto, so config.json names the engine that ran
    physics: str = _field(engines.AUTO, f"the physics engine: {engines.describe()}; config.json names the one that ran")
    algo: str = _field("l1-mb-trpo", "the algorithm")
    preset: str = _field("paper", "the preset, whose values stand wherever no option is given")
    seeds: tuple[int, ...] = _field((0,), "the seeds, each trained with every hyperparameter combination")
    stages: int = _field(20, "stages of collecting, fitting the model and improving the policy (section 5)",
                         range=_POSITIVE, quick=48, smoke=2)

    # data collection (E.4.1)
    episodes_per_stage: int = _field(PerEnv(150, {"swimmer": 60}),
                                     "real exploration episodes a stage collects (E.4.1)",
                                     range=_POSITIVE, quick=10, smoke=4)
    episode_length: int = _field(200, "steps of a real episode (E.4.1)", range=_POSITIVE, quick=100, smoke=20)
    buffer_stages: int = _field(5, "stages of data the FIFO replay buffer keeps (E.4.1)", range=_POSITIVE)
    eval_episodes: int = _field(10, "real episodes of the policy's mean action that evaluate it each stage",
                                range=_POSITIVE, quick=10, smoke=2)
    # one 200-step scan a stage fewer; row k's eval_env_steps = k * episodes_per_stage * episode_length
    eval_with_collect: bool = _field(
        False,
        "evaluate each stage's policy inside the next stage's collection scan (model-based algorithms only): "
        "row k's eval_return is then the policy at the start of stage k, and the final policy's is in "
        "final_eval.jsonl",
    )

    # dynamics model (E.3, E.4.2)
    ensemble_size: int = _field(5, "members of the dynamics model's ensemble (E.3)", range=_POSITIVE, quick=3, smoke=2)
    model_hidden: tuple[int, ...] = _field((500, 500), "each member's hidden layer sizes (E.3)",
                                           quick=(64, 64), smoke=(32, 32))
    model_batch_size: int = _field(512, "each member's minibatch in model fitting (E.4.2)", range=_POSITIVE,
                                   quick=128, smoke=32)
    model_epochs_first_stage: float = _field(
        40.0, "model epochs at the first stage; stage n fits this / min(n, 5) epochs of its larger buffer, the same "
        "number of steps every stage (E.4.2)",
        range=_POSITIVE, quick=20.0, smoke=4.0,
    )
    model_loss_horizon: int = _field(1, "H of the model's H-step loss (section 4.1; 1: the one-step loss)",
                                     range=_POSITIVE)
    update_normaliser_every_stage: bool = _field(
        False, "recompute the model's input normaliser at every fit, not from the first stage's data alone (E.4.2)")
    # model quality against model exploitation (#85): dynamics.elite_members, dynamics.fitting._train_early_stopping
    model_eval_every: int = _field(
        0, "early stopping of the model's fit: every N gradient steps each member's held-out loss is measured, its "
        "best params kept, and a member with more than model-patience evaluations in a row without improvement is "
        "frozen; the fit returns each member's best (0: off, every step trained)", range=_AT_LEAST_0)
    imagine_member: str = _field(
        "random", "the member an imagined step takes: random (a fresh draw each step, as ME-TRPO) or fixed (one "
        "draw per trajectory)")

    # policy and TRPO (E.3, E.4.3)
    policy_hidden: tuple[int, ...] = _field((32, 32), "the Gaussian policy's hidden layer sizes (E.3)", smoke=(16, 16))
    policy_out_scale: float = _field(
        1.0, "the policy's output layer starts at its Glorot weights times this (1: rllab's, E.3; 0.01 starts every "
        "seed near the mean action 0)", range=_POSITIVE, quick=0.01)
    trpo_validate_every: int = _field(
        0, "ME-TRPO's ensemble validation: every N TRPO steps of a stage's imagined policy phase, the mean action's "
        "imagined return under each model member alone is compared with the last check's; once fewer than "
        "trpo-validation-fraction of the members improve, the stage (with model-policy-rounds: the round, whose model "
        "the next round refits) takes no more TRPO steps (0: off, every step taken)",
        range=_AT_LEAST_0)
    trpo_iters_per_stage: int = _field(100, "TRPO steps a stage takes on imagined data (E.4.3)", range=_POSITIVE,
                                       quick=20, smoke=3)
    # SLBO's schedule (Luo et al. 2019; facebookresearch/slbo: 20 rounds of 100 model steps and 40 TRPO steps);
    # stage.py's module docstring, policy_phases.imagined_policy_phase
    model_policy_rounds: int = _field(
        1, "N rounds a stage of (fit the model for ceil(E.4.2's fit steps / N) Adam steps, then take "
        "trpo-iters-per-stage / N TRPO steps), SLBO's schedule (its code: 20 rounds; 1: one fit, then every step); "
        "mb-trpo's stages and olbo's warm-up stages, not olbo's joint stages (which alternate already) nor mf-trpo "
        "(no model)", range=_POSITIVE)
    trpo_batch_size: int = _field(4000, "imagined samples of a TRPO step (E.4.3)", range=_POSITIVE,
                                  quick=2000, smoke=80)
    imagine_horizon: int = _field(200, "steps of an imagined trajectory (E.4.3)", range=_POSITIVE,
                                  quick=100, smoke=20)
    cg_iters: int = _field(10, "conjugate-gradient iterations of a natural gradient (E.4.3)", range=_POSITIVE, smoke=5)
    max_backtracks: int = _field(15, "line-search backtracks of a TRPO step (E.4.3)", range=_POSITIVE, smoke=5)
    # how a TRPO step is run, not what it computes (benchmarks/RESULTS.md, kernels per TRPO step)
    imagine_unroll: int = _field(
        1, "unroll factor of the imagined rollout's scan: fewer loop trips per TRPO step, a longer program; "
        "the same arithmetic, whose last bits XLA may fuse differently", range=_POSITIVE)
    trpo_fused_gae: bool = _field(
        False, "a TRPO batch's advantages and returns in one scan, not two (half the loop trips; the same "
        "arithmetic, whose last bits XLA may fuse differently)")
    trpo_line_search: str = _field(
        "sequential", "the TRPO line search: sequential (the candidates in order, stopping at the first "
        "acceptable) or batched (all max-backtracks candidates in one vmapped pass, the first acceptable taken: "
        "no loop, more arithmetic; the reported surrogate and KL may differ in their last bits)")

    # the value function of the policy's advantages (olbo_jax.value_fn; issue #85): every algorithm's TRPO batch
    value_fn: str = _field(
        "linear", "the value function of the policy's advantages: linear (rllab's linear feature baseline, fitted to "
        "returns that stop at a trajectory's end) or mlp (an MLP V(s) fitted by Adam to TD(lambda) targets, whose GAE "
        "bootstraps V(next obs) at each trajectory's time limit: imagined rollouts then optimise the return beyond "
        "imagine-horizon; SLBO runs it with gae-lambda 0.95)")
    value_hidden: tuple[int, ...] = _field((64, 64), "value-fn mlp: the value function's tanh hidden layer sizes")
    value_fit_steps: int = _field(20, "value-fn mlp: full-batch Adam steps fitting V to each TRPO batch, after its "
                                  "TRPO step", range=_POSITIVE)

    # OLBO (section 5, appendix E.1): warm start, then the alternation of model steps and joint TRPO steps.
    # smoke: OLBO reaches its joint phase at the second stage
    warmup_stages: int = _field(3, 'olbo: stages of L1-MB-TRPO before the joint phase ("9e4 steps", section 5)',
                                range=_AT_LEAST_0, smoke=1)
    olbo_model_steps: int = _field(40, "olbo: L1 model steps on real data per round", range=_POSITIVE,
                                   quick=10, smoke=2)
    olbo_trpo_steps: int = _field(10, "olbo: TRPO steps on pi~ = (pi, M) per round", range=_POSITIVE,
                                  quick=5, smoke=2)
    olbo_trpo_iters_per_stage: int = _field(800, "olbo: TRPO steps of a joint stage in all (800: 80 rounds)",
                                            range=_POSITIVE, quick=20, smoke=4)
    olbo_policy_kl: bool = _field(
        False, "olbo: also enforce d_KL(pi, pi_k) <= kl-radius, eq. (4.3) (the paper drops it)")
    # why block CG is the default: docs/usage.md and docs/experiments/olbo-block-cg.md (the measured returns
    # live there, not in --help, where they would age). A config.json without the field ran with the shared
    # CG, the default then (Config.from_json)
    olbo_block_cg: bool = _field(
        True,
        "olbo's joint TRPO step solves its natural gradient by one CG per block (policy, model); false: by one "
        "shared CG over pi~ = (pi, M) (rllab's TRPO on the augmented policy), whose iterations go to the "
        "model's curvature and leave the policy almost none of the step (docs/usage.md)",
    )
    model_std_init: float = _field(0.1, "olbo: initial std of pi~'s model noise, in normalised-delta units",
                                   range=Range("> 0", lambda v: math.isfinite(v) and v > 0))

    # the critic of the discrepancy bound D^G (eq. (4.8), E.3); off while every dg_coef is 0
    dg_critic_hidden: tuple[int, ...] = _field((100, 100), "the D^G critic's hidden layer sizes (E.3)")
    # smoke: frozen after the first stage
    dg_critic_stages: int = _field(3, "the D^G critic trains in stages before this one, then is frozen and D^G "
                                   "joins the model loss", range=_AT_LEAST_0, smoke=1)
    dg_critic_steps: int = _field(1, "the D^G critic's TD(0) steps per imagined TRPO batch", range=_POSITIVE)

    # the three baselines of section 5 share everything but this, collection and evaluation included
    model_loss: tuple[str, ...] = _field(
        (), f"mb-trpo only: one or more of {', '.join(MODEL_LOSSES)}, every one trained with every seed in one "
        "program (the three MB-TRPO baselines at the cost of about one)")

    # sweepable numeric hyperparameters
    model_lr: tuple[float, ...] = _sweepable(1e-3, "the model's Adam learning rate (E.4.2)", _ABOVE_0)
    max_kl: tuple[float, ...] = _sweepable(0.01, "TRPO's step size: the KL of one step (E.4.3)", _ABOVE_0)
    discount: tuple[float, ...] = _sweepable(0.99, "the discount gamma", Range("in (0, 1)", lambda v: 0 < v < 1))
    gae_lambda: tuple[float, ...] = _sweepable(1.0, "GAE's lambda of the policy's advantages", _UNIT)
    cg_damping: tuple[float, ...] = _sweepable(1e-5, "damping of the Fisher-vector products", _AT_LEAST_0)
    ou_theta: tuple[float, ...] = _sweepable(0.15, "the exploration's Ornstein-Uhlenbeck mean reversion", _ABOVE_0)
    ou_sigma: tuple[float, ...] = _sweepable(0.3, "the exploration's Ornstein-Uhlenbeck noise scale", _AT_LEAST_0)
    # 0.1 = sqrt(max_kl): the KL of one TRPO step
    trpo_validation_fraction: tuple[float, ...] = _sweepable(
        0.7, "the fraction of members that must improve at each validation (trpo-validate-every; ME-TRPO: 0.7)", _UNIT)
    value_lr: tuple[float, ...] = _sweepable(1e-3, "value-fn mlp: the value function's Adam learning rate", _ABOVE_0)
    kl_radius: tuple[float, ...] = _sweepable(0.1, "delta of eqs. (4.3), (4.8): the trust region's radius", _ABOVE_0)
    dg_coef: tuple[float, ...] = _sweepable(0.0, "weight of D^G in the model loss (the paper: 1e-3); 0 is off",
                                            _AT_LEAST_0)
    dg_critic_lr: tuple[float, ...] = _sweepable(1e-3, "the D^G critic's Adam learning rate (DDPG's critic rate)",
                                                 _ABOVE_0)
    dg_tau: tuple[float, ...] = _sweepable(
        1e-5, "the D^G critic's target soft update: DDPG's 1e-3, 100 times slower (section 5)", _UNIT)
    # docs/experiments/dg-bounded.md
    dg_max_weight: tuple[float, ...] = _sweepable(
        1.0, "w of the model loss's D^G = kappa eps_1 + w kappa^2 delta eps_max: 1 is eq. (4.8); 0 leaves the mean "
        "term alone, an ablation", _AT_LEAST_0)
    # augmented.trpo_objectives; docs/experiments/olbo-block-cg.md
    olbo_model_kl_weight: tuple[float, ...] = _sweepable(
        1.0, "w of olbo's joint trust region KL(pi_old || pi) + w KL(M_old || M) <= max-kl: 1 is the KL of pi~ "
        "itself (the paper); with olbo-block-cg a larger w moves the model less per step and leaves the policy "
        "more of it; with the shared CG it starves the policy further", _ABOVE_0)
    # dynamics.bound_obs; docs/experiments/obs-bound.md
    imagine_obs_bound: tuple[float, ...] = _sweepable(
        0.0, "imagined states clipped to the model's obs mean +- this many stds; 0 is the paper's: unbounded, "
        "where a few trajectories can diverge", Range(">= 0 (0: no bound)", lambda v: v >= 0))
    # levers of a sample-efficiency search (#85), traced so one program trains many arms; last, so the
    # leaves before them keep their order. policy.trpo_objectives, policy_phases.masked_iterations
    entropy_coef: tuple[float, ...] = _sweepable(
        0.0, "the TRPO surrogate's bonus of this times the mean entropy of the policy (SLBO: 0.005; 0: none); "
        "mb-trpo's and mf-trpo's steps and olbo's warm start, not olbo's joint steps", _AT_LEAST_0)
    trpo_step_limit: tuple[float, ...] = _sweepable(
        0.0, "TRPO steps a stage's imagined policy phase applies (each round's, with model-policy-rounds), at most "
        "trpo-iters-per-stage / model-policy-rounds (the static maximum, every step computed: the later ones "
        "dropped)", _COUNT)
    trpo_trajectory_limit: tuple[float, ...] = _sweepable(
        0.0, "the imagined trajectories of a TRPO batch that count, at most trpo-batch-size / imagine-horizon "
        "(the static maximum, every one imagined: the later ones weigh 0)", _COUNT)
    model_patience: tuple[float, ...] = _sweepable(
        5.0, "model-eval-every: the evaluations in a row without a lower held-out loss a member tolerates before it "
        "is frozen (0: frozen at its first; MBPO: 5)", Range("a whole number >= 0", lambda v: v >= 0 and float(v).is_integer()))
    model_elites: tuple[float, ...] = _sweepable(
        0.0, "imagine with the k members of lowest held-out one-step loss after each stage's fit (PETS' and MBPO's "
        "elites), at most ensemble-size: mb-trpo's imagined steps, their validation and olbo's warm start and joint "
        "steps draw their members from them (0: all members; traced: a sweep over k is one program)", _COUNT)

    # host loop
    checkpoint_every: int = _field(1, "save a checkpoint every this many stages", range=_POSITIVE)
    keep_checkpoints: int = _field(3, "the latest checkpoints kept", range=_POSITIVE)

    def to_json(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in dataclasses.fields(self)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Config":
        """The config a run folder's ``config.json`` was made with, as it ran.

        ``olbo_block_cg``: an OLBO run saved before the field existed used the shared CG; for any other
        algorithm the field selects nothing, so the current default stands (a resume does not refuse a
        baseline over it).
        """
        known = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items() if k in known}
        kwargs.setdefault("physics", "jax")  # a run from before the engine choice ran MJX's JAX engine
        if kwargs.get("algo") == "olbo":
            kwargs.setdefault("olbo_block_cg", False)
        else:
            kwargs.pop("olbo_block_cg", None)
        return cls(**kwargs)

    @property
    def spec(self) -> algorithms.AlgorithmSpec:
        """The registered spec of ``algo`` (:mod:`olbo_jax.algorithms`)."""
        return algorithms.get(self.algo)

    @property
    def is_model_based(self) -> bool:
        return self.spec.model

    @property
    def is_olbo(self) -> bool:
        """The state carries ``pi~``'s model noise (OLBO's joint phase, appendix E.1)."""
        return self.spec.model_noise

    @property
    def uses_discrepancy(self) -> bool:
        """D^G is on (a static check): some ``dg_coef`` is non-zero and the algorithm has a model."""
        return self.is_model_based and any(v != 0 for v in self.dg_coef)

    @property
    def uses_entropy_bonus(self) -> bool:
        """The surrogate has its entropy term (a static check): some ``entropy_coef`` is non-zero. Off, the
        term is not in the program at all, which stays the one without the lever to the bit."""
        return any(v != 0 for v in self.entropy_coef)

    @property
    def uses_step_limit(self) -> bool:
        """Some run applies fewer than ``trpo_iters_per_stage`` steps (a static check): the masked scan."""
        return any(v != 0 for v in self.trpo_step_limit)

    @property
    def uses_trajectory_limit(self) -> bool:
        """Some run's TRPO batches weigh fewer trajectories than imagined (a static check): the weighted step."""
        return any(v != 0 for v in self.trpo_trajectory_limit)

    @property
    def uses_elites(self) -> bool:
        """Some run imagines with ``model_elites`` members, not all (a static check; every run 0: all, the
        program without the lever; a run of 0 beside one of k draws from all E members ranked)."""
        return any(v != 0 for v in self.model_elites)

    @property
    def trpo_iters_per_round(self) -> int:
        """TRPO steps of one of a stage's ``model_policy_rounds`` rounds (all ``trpo_iters_per_stage`` at 1)."""
        return self.trpo_iters_per_stage // self.model_policy_rounds

    @property
    def olbo_rounds(self) -> int:
        """OLBO: (model steps, TRPO steps) rounds of a joint stage, ``800 / 10 = 80`` (section 5)."""
        return self.olbo_trpo_iters_per_stage // self.olbo_trpo_steps

    @property
    def model_losses(self) -> tuple[str, ...]:
        """The loss norm of every run's model, one entry per run group (``mb-trpo``: ``model_loss``)."""
        spec = self.spec
        return self.model_loss if spec.losses_from_config else (spec.model_norm or "l1",)

    @property
    def model_norm(self) -> str:
        """The static loss norm; for an ``mb-trpo`` sweep over several, the first (the runs' own is traced)."""
        return self.model_losses[0]

    @property
    def traced_model_loss(self) -> bool:
        """Several loss norms in one program: the norm is the traced ``HParams.model_loss``."""
        return len(self.model_losses) > 1

    @property
    def imagined_trajectories(self) -> int:
        """Trajectories per imagined TRPO batch: ``trpo_batch_size / imagine_horizon`` (E.4.3)."""
        return self.trpo_batch_size // self.imagine_horizon

    @property
    def mf_episodes_per_iter(self) -> int:
        """MF-TRPO: real episodes per TRPO batch (4000 samples = 20 episodes of 200 steps)."""
        return max(1, self.trpo_batch_size // self.episode_length)

    @property
    def mf_iters_per_stage(self) -> int:
        """MF-TRPO: TRPO iterations per stage, spending the model-based stage's real-sample budget."""
        return max(1, self.episodes_per_stage // self.mf_episodes_per_iter)

    @property
    def steps_per_stage(self) -> int:
        """Real env steps a stage collects (counted in ``env_steps``; evaluation episodes are not)."""
        if self.is_model_based:
            return self.episodes_per_stage * self.episode_length
        return self.mf_iters_per_stage * self.mf_episodes_per_iter * self.episode_length

    @property
    def buffer_capacity(self) -> int:
        return self.buffer_stages * self.episodes_per_stage * self.episode_length

    @property
    def sweep_size(self) -> int:
        return len(self.seeds) * len(self.model_losses) * math.prod(len(getattr(self, n)) for n in SWEEPABLE)


_FIELDS = {f.name: f for f in dataclasses.fields(Config)}
SWEEPABLE = tuple(name for name, f in _FIELDS.items() if f.metadata["sweepable"])

# Generated rather than written out, which would be a second list of the sweepable fields to keep in step: a
# float32 leaf per SWEEPABLE name in Config's order, then ``model_loss`` (int32). flax flattens the leaves in
# this order, so it is the order of every vmapped input; a new sweepable field is one line in Config.
HParams = struct.dataclass(type("HParams", (), {
    "__module__": __name__,
    "__doc__": "The traced numeric hyperparameters of one run (leading ``[R]`` axis when vmapped over a sweep): "
               "one field per :data:`SWEEPABLE` name, then ``model_loss``, an int32 index into "
               ":data:`MODEL_LOSSES`, read only when ``Config.traced_model_loss``.",
    "__annotations__": {**{name: jnp.ndarray for name in SWEEPABLE}, "model_loss": jnp.ndarray},
}))


def sweep_runs(config: Config) -> list[dict[str, Any]]:
    """Every (model loss, seed, hyperparameter combination) of the sweep, in run order.

    Each item is ``{"run": r, "seed": s, <sweepable name>: value, ...}``, plus ``"model_loss"`` for
    ``mb-trpo``; model losses vary slowest, then hyperparameter combinations, seeds fastest.
    """
    runs = []
    for loss in config.model_losses:
        for combo in itertools.product(*(getattr(config, n) for n in SWEEPABLE)):
            for seed in config.seeds:
                run = {"run": len(runs), "seed": int(seed), **dict(zip(SWEEPABLE, combo))}
                if config.spec.losses_from_config:
                    run["model_loss"] = loss
                runs.append(run)
    return runs


def stack_hparams(runs: list[dict[str, Any]]) -> HParams:
    """``[R]``-stacked :class:`HParams` of :func:`sweep_runs`' items (float32; ``model_loss`` int32)."""
    losses = [MODEL_LOSSES.index(r.get("model_loss", "l1")) for r in runs]
    return HParams(**{n: jnp.asarray([r[n] for r in runs], jnp.float32) for n in SWEEPABLE},
                   model_loss=jnp.asarray(losses, jnp.int32))


# --- presets and help, read off the fields' declarations ------------------------------------------------


def _declared(name: str, preset: str, env: str) -> Any:
    presets = _FIELDS[name].metadata["presets"]
    value = presets.get(preset, presets[PRESETS[0]])
    return value.get(env) if isinstance(value, PerEnv) else value


def preset_values(preset: str, env: str) -> dict[str, Any]:
    """The field values ``preset`` sets for ``env``: those that differ from :class:`Config`'s defaults.

    The paper's episodes per stage depend on the env (E.4.1: swimmer 60, halfcheetah 150).
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; known presets: {', '.join(PRESETS)}")
    declared = {name: _declared(name, preset, env) for name in _FIELDS}
    return {name: value for name, value in declared.items() if value != _FIELDS[name].default}


def _shown(value: Any) -> str:
    if isinstance(value, PerEnv):
        return f"{_shown(value.default)} ({', '.join(f'{env}: {_shown(v)}' for env, v in value.envs.items())})"
    if isinstance(value, tuple):
        return " ".join(map(str, value)) or "none"
    return str(value)


def help_text(name: str) -> str:
    """What the field ``name`` is, its range, its default and the other presets' values, for ``--help``:
    ``"real exploration episodes a stage collects (E.4.1); must be positive; default: 150 (swimmer: 60);
    quick: 10; smoke: 4"``."""
    meta = _FIELDS[name].metadata
    parts = [meta["help"]]
    if meta["range"] is not None:
        parts.append(f"must be {meta['range'].text}")
    presets = meta["presets"]
    parts += [f"{'default' if p == PRESETS[0] else p}: {_shown(presets[p])}" for p in PRESETS if p in presets]
    return "; ".join(parts)


def make_config(env: str, algo: str, preset: str = "paper", **overrides: Any) -> Config:
    """The resolved config: defaults, then the preset, then ``overrides``; validated."""
    from olbo_jax import envs  # late: the env registry imports MJX

    if env not in envs.names():
        raise ConfigError(f"unknown env {env!r}; known envs: {', '.join(envs.names())}")
    if algo not in algorithms.names():
        raise ConfigError(f"unknown algorithm {algo!r}; known algorithms: {', '.join(algorithms.names())}")
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ConfigError(f"unknown config field(s): {', '.join(unknown)}")
    values = {**preset_values(preset, env), **{k: v for k, v in overrides.items() if v is not None}}
    for name in (*SWEEPABLE, "model_loss"):
        if name in values and not isinstance(values[name], (tuple, list)):
            values[name] = (values[name],)
    for name in ("seeds", "model_hidden", "policy_hidden", "dg_critic_hidden", "value_hidden", "model_loss", *SWEEPABLE):
        if name in values:
            values[name] = tuple(values[name])
    try:
        values["physics"] = engines.resolve(values.get("physics", engines.AUTO))
    except engines.PhysicsUnavailable as err:
        raise ConfigError(str(err)) from None
    config = Config(env=env, algo=algo, preset=preset, **values)
    validate(config)
    return config


# --- validation -----------------------------------------------------------------------------------------


def _require(ok: bool, field: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{field.replace('_', '-')}: {message}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def validate(config: Config) -> None:
    """Raises :class:`ConfigError` naming the first field that cannot run. Nothing compiles before this.

    In turn: each field's type, each field's :class:`Range`, the shapes of seeds and layer sizes, the
    constraints between fields, then the algorithm's own (:func:`_validate_algorithm`).
    """
    for f in _FIELDS.values():
        value = getattr(config, f.name)
        if f.type in ("int", int):
            _require(isinstance(value, int) and not isinstance(value, bool), f.name, f"expected an integer, got {value!r}")
        if f.type in ("float", float):
            _require(_is_number(value), f.name, f"expected a number, got {value!r}")
        if f.type in ("bool", bool):
            _require(isinstance(value, bool), f.name, f"expected true or false, got {value!r}")
    for f in _FIELDS.values():
        if f.metadata["range"] is None:
            continue
        ok, text = f.metadata["range"].ok, f.metadata["range"].text
        values = getattr(config, f.name)
        if f.metadata["sweepable"]:
            _require(len(values) > 0, f.name, "at least one value")
            for v in values:
                _require(_is_number(v) and math.isfinite(v), f.name, f"expected a number, got {v!r}")
        for v in values if f.metadata["sweepable"] else (values,):
            _require(ok(v), f.name, f"must be {text}, got {v}")
    _require(len(config.seeds) > 0, "seeds", "at least one seed")
    _require(len(set(config.seeds)) == len(config.seeds), "seeds", "seeds must be distinct")
    for s in config.seeds:
        _require(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31, "seeds", f"seeds are integers in [0, 2^31), got {s!r}")
    for name in ("model_hidden", "policy_hidden", "dg_critic_hidden", "value_hidden"):
        sizes = getattr(config, name)
        _require(len(sizes) > 0 and all(isinstance(h, int) and h > 0 for h in sizes), name, f"positive layer sizes, got {sizes}")
    _require(config.imagine_member in ("random", "fixed"), "imagine_member", "one of random, fixed")
    _require(config.trpo_line_search in ("sequential", "batched"), "trpo_line_search", "one of sequential, batched")
    _require(config.value_fn in VALUE_FNS, "value_fn", f"one of {', '.join(VALUE_FNS)}, got {config.value_fn!r}")
    _require(
        config.olbo_trpo_iters_per_stage % config.olbo_trpo_steps == 0,
        "olbo_trpo_iters_per_stage",
        f"must be a multiple of olbo-trpo-steps ({config.olbo_trpo_steps}), got {config.olbo_trpo_iters_per_stage}",
    )
    _require(
        config.trpo_batch_size % config.imagine_horizon == 0,
        "trpo_batch_size",
        f"must be a multiple of imagine-horizon ({config.imagine_horizon}), got {config.trpo_batch_size}",
    )
    # before the step limit's bound, which is a round's steps; an algorithm without a model has no rounds
    _require(
        config.is_model_based or config.model_policy_rounds == 1,
        "model_policy_rounds", f"{config.algo} has no model to fit between its TRPO steps (it must be 1)",
    )
    _require(
        config.trpo_iters_per_stage % config.model_policy_rounds == 0,
        "model_policy_rounds",
        f"must divide trpo-iters-per-stage ({config.trpo_iters_per_stage}) into rounds of as many TRPO steps, "
        f"got {config.model_policy_rounds}",
    )
    per_round = ("trpo-iters-per-stage / model-policy-rounds" if config.model_policy_rounds > 1
                 else "trpo-iters-per-stage")
    for name, most, what in (("trpo_step_limit", config.trpo_iters_per_round, per_round),
                             ("trpo_trajectory_limit", config.imagined_trajectories,
                              "trpo-batch-size / imagine-horizon")):
        top = max(getattr(config, name))
        _require(top <= most, name, f"at most {what} ({most}), the static maximum, got {top:g}")
    _require(
        max(config.model_elites) <= config.ensemble_size,
        "model_elites",
        f"at most ensemble-size ({config.ensemble_size}), got {max(config.model_elites):g}",
    )
    _require(
        config.model_loss_horizon <= config.episode_length,
        "model_loss_horizon",
        f"at most episode-length ({config.episode_length})",
    )
    _validate_algorithm(config)


def _validate_algorithm(config: Config) -> None:
    """The rules that depend on ``config.algo``, read off its spec (:mod:`olbo_jax.algorithms`): a model
    loss list for the algorithms that take their norms from it alone; no collection phase to evaluate in and
    no discrepancy loss without a model."""
    spec = config.spec
    _require(
        spec.model or not config.eval_with_collect,
        "eval_with_collect", f"{config.algo} has no collection phase to evaluate in (it collects inside its TRPO steps)",
    )
    for name in ("model_elites", "model_eval_every"):
        value = getattr(config, name)
        _require(spec.model or not any(value if isinstance(value, tuple) else (value,)), name, f"{config.algo} has no model")
    _require(
        spec.model or all(v == 0 for v in config.dg_coef),
        "dg_coef", f"the discrepancy loss needs a model-based algorithm, not {config.algo}",
    )
    if spec.losses_from_config:
        _require(len(config.model_loss) > 0, "model_loss", f"{config.algo} needs one or more of {', '.join(MODEL_LOSSES)}")
        for v in config.model_loss:
            _require(v in MODEL_LOSSES, "model_loss", f"one of {', '.join(MODEL_LOSSES)}, got {v!r}")
        _require(len(set(config.model_loss)) == len(config.model_loss), "model_loss", "losses must be distinct")
    else:
        takers = ", ".join(n for n in algorithms.names() if algorithms.get(n).losses_from_config)
        _require(not config.model_loss, "model_loss", f"only {takers} takes it, not {config.algo}")
