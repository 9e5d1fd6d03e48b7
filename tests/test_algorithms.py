"""Every registered algorithm composes a stage from its spec; one registered at run time trains a smoke stage."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from olbo_jax import algorithms, policy_phases, stage
from olbo_jax import config as cfg
from olbo_jax.sweep import Sweep, make_env


def smoke_config(algo: str, **overrides) -> cfg.Config:
    """The smoke preset on swimmer; an algorithm that takes its loss norms from the config trains l1 and mse."""
    losses = ("l1", "mse") if algorithms.get(algo).losses_from_config else None
    return cfg.make_config("swimmer", algo, "smoke", physics="mujoco", model_loss=losses, **overrides)


@pytest.mark.parametrize("algo", algorithms.names())
def test_each_registered_algorithm_s_state_is_what_its_spec_says(algo):
    spec = algorithms.get(algo)
    config = smoke_config(algo)
    built = stage.make_stage(config, make_env(config))
    state = jax.eval_shape(built.init, jax.random.PRNGKey(0))  # traced, nothing compiled
    assert (state.model is not None) == (state.buffer is not None) == spec.model
    assert (state.model_log_std is not None) == spec.model_noise
    assert built.phase_names == stage.PHASES == ("collect", "model", "policy", "eval")
    assert config.model_losses == (("l1", "mse") if spec.losses_from_config else (spec.model_norm or "l1",))
    assert spec.policy_phase in stage.POLICY_PHASES


@pytest.mark.parametrize("algo", algorithms.names())
def test_an_algorithm_without_a_model_refuses_what_needs_one(algo):
    if algorithms.get(algo).model:
        smoke_config(algo, eval_with_collect=True, dg_coef=(1e-3,))  # accepted
        return
    with pytest.raises(cfg.ConfigError, match="eval-with-collect: .*no collection phase"):
        smoke_config(algo, eval_with_collect=True)
    with pytest.raises(cfg.ConfigError, match="dg-coef: the discrepancy loss needs a model-based algorithm"):
        smoke_config(algo, dg_coef=(1e-3,))


def _toy_policy_phase(s, state, hp, stage=None):
    """MB-TRPO's policy phase, then a metric of its own: a phase function a new algorithm brings."""
    state, metrics = policy_phases.imagined_policy_phase(s, state, hp, stage)
    return state, {**metrics, "toy_policy_std": jax.numpy.exp(state.policy.log_std).mean()}


@pytest.fixture
def toy_algorithm(monkeypatch):
    """``toy-l2``: a spec and a policy phase registered at run time, as a new algorithm would be."""
    monkeypatch.setitem(stage.POLICY_PHASES, "toy", _toy_policy_phase)
    algorithms.register(algorithms.AlgorithmSpec("toy-l2", model=True, model_norm="l2", policy_phase="toy"))
    yield "toy-l2"
    algorithms.unregister("toy-l2")


def test_a_spec_registered_at_run_time_is_composed_and_trains_a_stage(toy_algorithm):
    config = smoke_config(toy_algorithm)
    assert config.model_norm == "l2" and config.is_model_based and not config.is_olbo
    sweep = Sweep(config)
    state, metrics, times = sweep.run_stage(sweep.init())
    assert set(times) == {"time_collect", "time_model", "time_policy", "time_eval", "time_stage"}
    assert int(state.stage[0]) == 1 and int(state.env_steps[0]) == config.steps_per_stage
    for key in ("toy_policy_std", "train_return", "model_train_loss", "imagined_return", "trpo_kl", "eval_return"):
        assert np.isfinite(metrics[key]).all(), key
    np.testing.assert_allclose(metrics["toy_policy_std"], metrics["policy_std"], rtol=1e-6)


def test_a_name_is_registered_once_and_an_unknown_one_is_refused():
    with pytest.raises(ValueError, match="registered already"):
        algorithms.register(algorithms.get("olbo"))
    with pytest.raises(cfg.ConfigError, match="unknown algorithm 'ppo'"):
        cfg.make_config("swimmer", "ppo", "smoke")
    with pytest.raises(ValueError, match="no model norm"):
        algorithms.AlgorithmSpec("bad", model=False, model_norm="l1", policy_phase="real")
