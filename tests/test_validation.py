"""ME-TRPO's ensemble validation (``--trpo-validate-every``): the per-member returns it compares, and a
stop that leaves the policy where the unvalidated phase was after as many steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import config as cfg
from olbo_jax import dynamics
from olbo_jax import stage
from olbo_jax.phases import mean_policy

from conftest import compiled_env


ENSEMBLE = 5  # members of the smoke model here: a check asks each of them


def _policy_phase(iters: int, **overrides):
    """L1-MB-TRPO's smoke policy phase on the MJX swimmer with ``iters`` TRPO steps, jitted, and the first
    run's hyperparameters."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_iters_per_stage=iters, ensemble_size=ENSEMBLE,
                             **overrides)
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    return jax.jit(stage.make_stage(config, compiled_env("swimmer").env).policy), hp


@pytest.fixture(scope="module")
def fitted():
    """The policy phase's input: a smoke run's state after one collection and model fit."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", ensemble_size=ENSEMBLE)
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    built = stage.make_stage(config, compiled_env("swimmer").env)
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(3)), hp)
    state, _ = jax.jit(built.model)(state, hp)
    return state


def test_member_returns_are_each_members_own_imagined_return(fitted):
    """Member e's return equals :func:`dynamics.imagine`'s through an ensemble of E copies of member e,
    where the member drawn does not matter."""
    state = fitted
    model, env = state.model, compiled_env("swimmer").env
    start = dynamics.sample_start_obs(state.buffer, jax.random.PRNGKey(1), 6)
    key = jax.random.PRNGKey(2)
    got = jax.jit(lambda p: dynamics.member_returns(p, model.normaliser, mean_policy, (state.policy, state.obs_norm),
                                                    env.reward, start, key, horizon=8))(model.params)
    ensemble = ENSEMBLE
    assert got.shape == (ensemble,)
    for e in range(ensemble):
        copies = jax.tree_util.tree_map(lambda x: jnp.repeat(x[e:e + 1], ensemble, axis=0), model.params)
        traj = dynamics.imagine(copies, model.normaliser, mean_policy, (state.policy, state.obs_norm), env.reward,
                                start, key, horizon=8)
        np.testing.assert_allclose(got[e], traj.reward.sum(-1).mean(), rtol=1e-5, atol=1e-5)
    assert len(set(np.asarray(got).round(4))) == ensemble  # the members differ


def test_a_validation_that_never_stops_trains_what_the_phase_trains_without_it(fitted):
    phase, hp = _policy_phase(4)
    plain, _ = phase(fitted, hp)
    phase, hp = _policy_phase(4, trpo_validate_every=1, trpo_validation_fraction=0.0)
    validated, m = phase(fitted, hp)
    assert float(m["trpo_steps_taken"]) == 1.0
    # two programs of the same steps round differently: after 4 TRPO steps (CG and a line search each) the
    # weights (up to 0.17) differed by 6.4e-6 at most at the tests' XLA settings (conftest; 0 at XLA's
    # defaults); a step fewer moves them by 0.096
    for a, b in zip(jax.tree_util.tree_leaves(plain.policy), jax.tree_util.tree_leaves(validated.policy)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=5e-5)
    assert int(validated.trpo_state.count) == int(plain.trpo_state.count)


def test_a_stop_leaves_the_policy_where_the_unvalidated_phase_is_after_as_many_steps(fitted):
    """Fraction 1 (all five members must improve at every check) stops the smoke model's phase early; the
    steps it took are the unvalidated phase's first ones, and none after."""
    length, every = 6, 2
    phase, hp = _policy_phase(length, trpo_validate_every=every, trpo_validation_fraction=1.0)
    validated, m = phase(fitted, hp)
    taken = round(float(m["trpo_steps_taken"]) * length)
    assert 0 < taken < length and taken % every == 0, taken
    phase, hp = _policy_phase(taken)
    plain, _ = phase(fitted, hp)
    for a, b in zip(jax.tree_util.tree_leaves(plain.policy), jax.tree_util.tree_leaves(validated.policy)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert 0.0 <= float(m["trpo_kl"]) <= 0.01 * taken / length * (1 + 1e-4)


def test_the_validation_options_are_validated():
    with pytest.raises(cfg.ConfigError, match="trpo-validation-fraction"):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_validation_fraction=1.5)
    with pytest.raises(cfg.ConfigError, match="trpo-validate-every"):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_validate_every=-1)
