"""The ensemble dynamics model of section 4.1 and appendix E: what it is, how it is scored, fitted and rolled out.

One module per concept:

* :mod:`~olbo_jax.dynamics.model`: the ensemble network (E.3), its normaliser (E.4.2) and its Gaussian
  density;
* :mod:`~olbo_jax.dynamics.loss`: the prediction losses of section 4.1, the table of norms
  (:data:`~olbo_jax.dynamics.loss.ERROR_NORMS`) that is the only place a loss is declared;
* :mod:`~olbo_jax.dynamics.fitting`: fitting the ensemble to the buffer's windows, with the held-out slots
  (E.4.2);
* :mod:`~olbo_jax.dynamics.imagination`: imagined rollouts, the scan that :mod:`olbo_jax.augmented` runs too.

Every public name of the four is re-exported here (``dynamics.fit``, ``dynamics.imagine``, ...).
"""

from olbo_jax.dynamics.fitting import (
    DynamicsConfig,
    DynamicsState,
    ExtraLoss,
    FitHParams,
    adam_step,
    elite_members,
    fit,
    fit_steps,
    holdout_error,
    holdout_mask,
    init,
    make_fit,
    window_starts,
)
from olbo_jax.dynamics.imagination import (
    MEMBER_MODES,
    NextStateFn,
    PolicyFn,
    RewardFn,
    imagine,
    imagine_scan,
    member_returns,
    sample_start_obs,
)
from olbo_jax.dynamics.loss import ERROR_NORMS, NORMS, error_norm, model_loss
from olbo_jax.dynamics.model import (
    MEMBER_TILE,
    Normaliser,
    Params,
    PyTree,
    bound_obs,
    denormalise_delta,
    ensemble_apply,
    gaussian_log_prob,
    identity_normaliser,
    init_params,
    log_prob,
    member_apply,
    normalise_delta,
    normalise_inputs,
    normaliser_from_data,
    predict,
)
from olbo_jax.rollout import Transition  # the data every function here takes

__all__ = [
    "DynamicsConfig", "DynamicsState", "ERROR_NORMS", "ExtraLoss", "FitHParams", "MEMBER_MODES", "MEMBER_TILE", "member_returns",
    "NORMS", "NextStateFn", "Normaliser", "Params", "PolicyFn", "PyTree", "RewardFn", "Transition", "adam_step",
    "bound_obs", "denormalise_delta", "elite_members", "ensemble_apply", "error_norm", "fit", "fit_steps", "gaussian_log_prob",
    "holdout_error", "holdout_mask", "identity_normaliser", "imagine", "imagine_scan", "init", "init_params", "log_prob",
    "make_fit", "member_apply", "model_loss", "normalise_delta", "normalise_inputs", "normaliser_from_data",
    "predict", "sample_start_obs", "window_starts",
]
