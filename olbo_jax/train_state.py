"""What a run's phases pass each other: the state a run carries, the static pieces its phases read, metrics.

Every phase (:mod:`olbo_jax.phases`, :mod:`olbo_jax.policy_phases`, :mod:`olbo_jax.olbo`) is
``phase(setup, state, hparams, stage=None) -> (state, metrics)``: ``setup`` a :class:`Setup`, built once per
stage (:func:`olbo_jax.stage.setup`) and bound with ``functools.partial``; ``state`` a :class:`TrainState`;
``hparams`` the traced :class:`olbo_jax.config.HParams`; ``stage`` the optional unbatched stage counter, which
only a policy phase that switches on it reads (OLBO's), so that every phase and the whole stage run alike.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
from flax import struct

from olbo_jax import algorithms
from olbo_jax import buffer as buffer_lib
from olbo_jax import discrepancy
from olbo_jax import dynamics
from olbo_jax import policy as pol
from olbo_jax import trpo as trpo_lib
from olbo_jax import value_fn
from olbo_jax.config import Config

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
    ``V`` of the bound D^G, eq. (4.8)) is ``None`` unless some ``dg_coef`` is non-zero; ``value`` (the MLP
    value function of the policy's advantages and its Adam state, :mod:`olbo_jax.value_fn`) is ``None`` unless
    ``value_fn`` is ``mlp``, ``baseline`` then staying at its zeros. ``None`` fields are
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
    value: value_fn.ValueState | None = None


class Setup(NamedTuple):
    """The static pieces every phase reads, each built once from the config (:func:`olbo_jax.stage.setup`)."""

    config: Config
    spec: algorithms.AlgorithmSpec
    env: Any
    optimizer: trpo_lib.TRPO  # the policy's TRPO step (MB-TRPO, MF-TRPO, OLBO's warm start)
    policy_config: pol.GaussianMLPPolicy
    dyn_config: dynamics.DynamicsConfig | None
    fit_steps: int
    use_dg: bool = False  # config.uses_discrepancy: the critic and the D^G term exist
    joint_optimizer: trpo_lib.TRPO | None = None  # OLBO: the TRPO step of pi~ = (pi, M), on its blocks


# phase(setup, state, hparams, stage=None) -> (state, metrics)
PhaseFn = Callable[..., tuple[TrainState, Metrics]]


def split(state: TrainState) -> tuple[TrainState, jax.Array]:
    """``(state with a fresh key, a key to use)``: every draw of a phase comes from the run's own key."""
    key, sub = jax.random.split(state.key)
    return state.replace(key=key), sub
