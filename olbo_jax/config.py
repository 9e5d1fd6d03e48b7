"""Run configuration: frozen dataclasses, the ``paper`` and ``smoke`` presets, validation.

Two kinds of field (STYLE.md, item 3):

* **static** fields set shapes and loop counts (episodes per stage, network sizes, TRPO iterations...):
  one compiled program per value;
* **sweepable** fields are numeric hyperparameters (:data:`SWEEPABLE`). Each holds a tuple of values; the
  run trains every combination of them with every seed, vmapped in one compiled program. Inside the
  program they are the traced leaves of :class:`HParams`.

The ``paper`` preset is appendix E of the paper (E.3 architectures, E.4.1 data collection, E.4.2 model
learning, E.4.3 TRPO); ``smoke`` shrinks every size so a CPU finishes a run, compile included, in about a
minute.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import jax.numpy as jnp
from flax import struct

from olbo_jax import algorithms
from olbo_jax.dynamics import NORMS

# the built-in algorithms (olbo_jax.algorithms; algorithms.names() lists any registered since)
ALGOS = algorithms.names()
PRESETS = ("paper", "quick", "smoke")
# model-loss norm of each built-in algorithm with a fixed one (section 5: the three baselines differ only
# here); ``mb-trpo`` takes its norms from ``Config.model_loss``, several of them in one program
MODEL_NORM = {n: s.model_norm for n in ALGOS if (s := algorithms.get(n)).model_norm is not None}
MODEL_LOSSES = NORMS  # the model loss norms, in the order HParams.model_loss indexes (dynamics.error_norm)

SWEEPABLE = (
    "model_lr",
    "max_kl",
    "discount",
    "gae_lambda",
    "cg_damping",
    "ou_theta",
    "ou_sigma",
    "kl_radius",
    "dg_coef",
    "dg_critic_lr",
    "dg_tau",
    "dg_max_weight",
    "olbo_model_kl_weight",
    "imagine_obs_bound",
)


class ConfigError(ValueError):
    """A config value that cannot run; the message names the field."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run needs. Sizes are static; :data:`SWEEPABLE` fields are tuples of values."""

    env: str = "halfcheetah"
    # physics engine (olbo_jax.envs.physics): jax, warp, mujoco, or auto (Warp on a CUDA GPU with warp-lang,
    # else C MuJoCo); make_config resolves auto, so config.json names the engine that ran
    physics: str = "auto"
    algo: str = "l1-mb-trpo"
    preset: str = "paper"
    seeds: tuple[int, ...] = (0,)
    stages: int = 20

    # data collection (E.4.1)
    episodes_per_stage: int = 150
    episode_length: int = 200
    buffer_stages: int = 5
    eval_episodes: int = 10
    # evaluate each stage's policy inside the next stage's collection scan (stage.py): one 200-step scan a
    # stage fewer; row k's eval_return is then the policy at the start of stage k, trained on
    # eval_env_steps = k * episodes_per_stage * episode_length steps, and the final policy's is in
    # final_eval.jsonl. Model-based algorithms only
    eval_with_collect: bool = False

    # dynamics model (E.3, E.4.2)
    ensemble_size: int = 5
    model_hidden: tuple[int, ...] = (500, 500)
    model_batch_size: int = 512
    model_epochs_first_stage: float = 40.0
    model_loss_horizon: int = 1
    update_normaliser_every_stage: bool = False
    imagine_member: str = "random"

    # policy and TRPO (E.3, E.4.3)
    policy_hidden: tuple[int, ...] = (32, 32)
    trpo_iters_per_stage: int = 100
    trpo_batch_size: int = 4000
    imagine_horizon: int = 200
    cg_iters: int = 10
    max_backtracks: int = 15

    # OLBO (section 5, appendix E.1): warm start, then the alternation of model steps and joint TRPO steps
    warmup_stages: int = 3  # stages of L1-MB-TRPO before the joint phase ("9e4 steps", section 5)
    olbo_model_steps: int = 40  # L1 model steps on real data per round
    olbo_trpo_steps: int = 10  # TRPO steps on pi~ = (pi, M) per round
    olbo_trpo_iters_per_stage: int = 800  # TRPO steps of a joint stage in all (80 rounds)
    olbo_policy_kl: bool = False  # also enforce d_KL(pi, pi_k) <= kl_radius, eq. (4.3) (the paper drops it)
    # the joint step's natural gradient by one CG per block, the policy's and the model's (trpo.py), the
    # default: with it OLBO ends HalfCheetah's 720k steps at 746 +- 57 against L1-MB-TRPO's
    # 555 +- 124, the paper's claim (p = 0.034). false: one shared CG over pi~ (rllab's TRPO on the augmented
    # policy), whose 10 iterations fit the 1.3M-parameter model's curvature and give the model 99.97 % of
    # each step: OLBO then ends at 160 +- 114, the claim reversed (p = 0.002; docs/experiments/olbo-block-cg.md). A
    # config.json without the field ran with the shared CG, the default then (Config.from_json)
    olbo_block_cg: bool = True
    model_std_init: float = 0.1  # initial std of pi~'s model noise, in normalised-delta units

    # the critic of the discrepancy bound D^G (eq. (4.8), E.3); off while every dg_coef is 0
    dg_critic_hidden: tuple[int, ...] = (100, 100)  # E.3
    dg_critic_stages: int = 3  # the critic trains in stages < this, then is frozen and D^G joins the loss
    dg_critic_steps: int = 1  # TD(0) steps per imagined TRPO batch

    # mb-trpo only: the model losses it trains, each with every seed and hyperparameter, in one program
    # (the three baselines of section 5 share everything but this, collection and evaluation included)
    model_loss: tuple[str, ...] = ()

    # sweepable numeric hyperparameters
    model_lr: tuple[float, ...] = (1e-3,)
    max_kl: tuple[float, ...] = (0.01,)
    discount: tuple[float, ...] = (0.99,)
    gae_lambda: tuple[float, ...] = (1.0,)
    cg_damping: tuple[float, ...] = (1e-5,)
    ou_theta: tuple[float, ...] = (0.15,)
    ou_sigma: tuple[float, ...] = (0.3,)
    kl_radius: tuple[float, ...] = (0.1,)  # delta of eqs. (4.3), (4.8); sqrt(max_kl): one TRPO step's KL
    dg_coef: tuple[float, ...] = (0.0,)  # weight of D^G in the model loss (the paper: 1e-3); 0 is off
    dg_critic_lr: tuple[float, ...] = (1e-3,)  # Adam, DDPG's critic rate
    dg_tau: tuple[float, ...] = (1e-5,)  # target soft update: DDPG's 1e-3, 100 times slower (section 5)
    # w of the model loss's D^G = kappa eps_1 + w kappa^2 delta eps_max: 1 is eq. (4.8); 0 leaves the mean
    # term alone, an ablation (docs/experiments/dg-bounded.md)
    dg_max_weight: tuple[float, ...] = (1.0,)
    # w of OLBO's joint trust region KL(pi_old || pi) + w KL(M_old || M) <= max_kl (augmented.trpo_objectives):
    # 1 is the KL of pi~ itself (the paper); with olbo_block_cg a larger w moves the model less per step and
    # leaves the policy more of it (docs/experiments/olbo-block-cg.md); with the shared CG it starves the policy further
    olbo_model_kl_weight: tuple[float, ...] = (1.0,)
    # imagined states clipped to the model's obs mean +- this many stds (dynamics.bound_obs); 0 is the
    # paper's: unbounded, where a few trajectories can diverge (docs/experiments/obs-bound.md)
    imagine_obs_bound: tuple[float, ...] = (0.0,)

    # host loop
    checkpoint_every: int = 1
    keep_checkpoints: int = 3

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


@struct.dataclass
class HParams:
    """The traced numeric hyperparameters of one run (leading ``[R]`` axis when vmapped over a sweep)."""

    model_lr: jnp.ndarray
    max_kl: jnp.ndarray
    discount: jnp.ndarray
    gae_lambda: jnp.ndarray
    cg_damping: jnp.ndarray
    ou_theta: jnp.ndarray
    ou_sigma: jnp.ndarray
    kl_radius: jnp.ndarray
    dg_coef: jnp.ndarray
    dg_critic_lr: jnp.ndarray
    dg_tau: jnp.ndarray
    dg_max_weight: jnp.ndarray
    olbo_model_kl_weight: jnp.ndarray
    imagine_obs_bound: jnp.ndarray
    model_loss: jnp.ndarray  # int32 index into MODEL_LOSSES; read only when Config.traced_model_loss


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


# --- presets -------------------------------------------------------------------------------------------

_PAPER_EPISODES = {"swimmer": 60, "halfcheetah": 150, "noisy-halfcheetah": 150}  # E.4.1

_SMOKE = dict(
    stages=2,
    episodes_per_stage=4,
    episode_length=20,
    eval_episodes=2,
    ensemble_size=2,
    model_hidden=(32, 32),
    model_batch_size=32,
    model_epochs_first_stage=4.0,
    policy_hidden=(16, 16),
    trpo_iters_per_stage=3,
    trpo_batch_size=80,
    imagine_horizon=20,
    cg_iters=5,
    max_backtracks=5,
    # OLBO reaches its joint phase at the second stage; the D^G critic is frozen after the first
    warmup_stages=1,
    olbo_model_steps=2,
    olbo_trpo_steps=2,
    olbo_trpo_iters_per_stage=4,
    dg_critic_stages=1,
)


# a CPU-sized run that visibly learns in about two minutes on 2 cores (the README's first command): the
# paper's algorithm and stage at a tenth of its sizes, episodes of 100 steps
_QUICK = dict(
    stages=12,
    episodes_per_stage=10,
    episode_length=100,
    eval_episodes=5,
    ensemble_size=3,
    model_hidden=(64, 64),
    model_batch_size=128,
    model_epochs_first_stage=20.0,
    trpo_iters_per_stage=20,
    trpo_batch_size=2000,
    imagine_horizon=100,
    warmup_stages=3,
    olbo_model_steps=10,
    olbo_trpo_steps=5,
    olbo_trpo_iters_per_stage=20,
)


def preset_values(preset: str, env: str) -> dict[str, Any]:
    """The field values a preset sets for ``env`` (fields it does not name keep the defaults above)."""
    if preset == "paper":
        return {"episodes_per_stage": _PAPER_EPISODES.get(env, 150)}
    if preset == "smoke":
        return dict(_SMOKE)
    if preset == "quick":
        return dict(_QUICK)
    raise ConfigError(f"unknown preset {preset!r}; known presets: {', '.join(PRESETS)}")


def make_config(env: str, algo: str, preset: str = "paper", **overrides: Any) -> Config:
    """The resolved config: defaults, then the preset, then ``overrides``; validated."""
    from olbo_jax import envs  # late: the env registry imports MJX
    from olbo_jax.envs import physics

    if env not in envs.names():
        raise ConfigError(f"unknown env {env!r}; known envs: {', '.join(envs.names())}")
    if algo not in algorithms.names():
        raise ConfigError(f"unknown algorithm {algo!r}; known algorithms: {', '.join(algorithms.names())}")
    fields = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ConfigError(f"unknown config field(s): {', '.join(unknown)}")
    values = {**preset_values(preset, env), **{k: v for k, v in overrides.items() if v is not None}}
    for name in (*SWEEPABLE, "model_loss"):
        if name in values and not isinstance(values[name], (tuple, list)):
            values[name] = (values[name],)
    for name in ("seeds", "model_hidden", "policy_hidden", "dg_critic_hidden", "model_loss", *SWEEPABLE):
        if name in values:
            values[name] = tuple(values[name])
    try:
        values["physics"] = physics.resolve(values.get("physics", "auto"))
    except physics.PhysicsUnavailable as err:
        raise ConfigError(str(err)) from None
    config = Config(env=env, algo=algo, preset=preset, **values)
    validate(config)
    return config


def _require(ok: bool, field: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{field.replace('_', '-')}: {message}")


def validate(config: Config) -> None:
    """Raises :class:`ConfigError` naming the first field that cannot run. Nothing compiles before this."""
    for f in dataclasses.fields(Config):
        value = getattr(config, f.name)
        if f.type in ("int", int):
            _require(isinstance(value, int) and not isinstance(value, bool), f.name, f"expected an integer, got {value!r}")
        if f.type in ("float", float):
            _require(isinstance(value, (int, float)) and not isinstance(value, bool), f.name, f"expected a number, got {value!r}")
        if f.type in ("bool", bool):
            _require(isinstance(value, bool), f.name, f"expected true or false, got {value!r}")
    positive = (
        "stages", "episodes_per_stage", "episode_length", "buffer_stages", "eval_episodes", "ensemble_size",
        "model_batch_size", "model_loss_horizon", "trpo_iters_per_stage", "trpo_batch_size",
        "imagine_horizon", "cg_iters", "max_backtracks", "checkpoint_every", "keep_checkpoints",
        "olbo_model_steps", "olbo_trpo_steps", "olbo_trpo_iters_per_stage", "dg_critic_steps",
    )
    for name in positive:
        _require(getattr(config, name) > 0, name, f"must be positive, got {getattr(config, name)}")
    _require(config.model_epochs_first_stage > 0, "model_epochs_first_stage", "must be positive")
    _require(len(config.seeds) > 0, "seeds", "at least one seed")
    _require(len(set(config.seeds)) == len(config.seeds), "seeds", "seeds must be distinct")
    for s in config.seeds:
        _require(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31, "seeds", f"seeds are integers in [0, 2^31), got {s!r}")
    for name in ("warmup_stages", "dg_critic_stages"):
        _require(getattr(config, name) >= 0, name, f"must be >= 0, got {getattr(config, name)}")
    _require(
        config.olbo_trpo_iters_per_stage % config.olbo_trpo_steps == 0,
        "olbo_trpo_iters_per_stage",
        f"must be a multiple of olbo-trpo-steps ({config.olbo_trpo_steps}), got {config.olbo_trpo_iters_per_stage}",
    )
    _require(
        math.isfinite(config.model_std_init) and config.model_std_init > 0,
        "model_std_init", f"must be > 0, got {config.model_std_init}",
    )
    for name in ("model_hidden", "policy_hidden", "dg_critic_hidden"):
        sizes = getattr(config, name)
        _require(len(sizes) > 0 and all(isinstance(h, int) and h > 0 for h in sizes), name, f"positive layer sizes, got {sizes}")
    _require(config.imagine_member in ("random", "fixed"), "imagine_member", "one of random, fixed")
    _require(
        config.trpo_batch_size % config.imagine_horizon == 0,
        "trpo_batch_size",
        f"must be a multiple of imagine-horizon ({config.imagine_horizon}), got {config.trpo_batch_size}",
    )
    _require(
        config.model_loss_horizon <= config.episode_length,
        "model_loss_horizon",
        f"at most episode-length ({config.episode_length})",
    )
    ranges = {
        "model_lr": (lambda v: v > 0, "> 0"),
        "max_kl": (lambda v: v > 0, "> 0"),
        "discount": (lambda v: 0 < v < 1, "in (0, 1)"),
        "gae_lambda": (lambda v: 0 <= v <= 1, "in [0, 1]"),
        "cg_damping": (lambda v: v >= 0, ">= 0"),
        "ou_theta": (lambda v: v > 0, "> 0"),
        "ou_sigma": (lambda v: v >= 0, ">= 0"),
        "kl_radius": (lambda v: v > 0, "> 0"),
        "dg_coef": (lambda v: v >= 0, ">= 0"),
        "dg_critic_lr": (lambda v: v > 0, "> 0"),
        "dg_tau": (lambda v: 0 <= v <= 1, "in [0, 1]"),
        "dg_max_weight": (lambda v: v >= 0, ">= 0"),
        "olbo_model_kl_weight": (lambda v: v > 0, "> 0"),
        "imagine_obs_bound": (lambda v: v >= 0, ">= 0 (0: no bound)"),
    }
    for name, (ok, text) in ranges.items():
        values = getattr(config, name)
        _require(len(values) > 0, name, "at least one value")
        for v in values:
            _require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), name, f"expected a number, got {v!r}")
            _require(ok(v), name, f"must be {text}, got {v}")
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
