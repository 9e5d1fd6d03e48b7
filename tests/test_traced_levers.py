"""The traced levers of a sample-efficiency search (#85): each traced form equals its static one.

``trpo_step_limit = k`` (a masked scan of ``trpo_iters_per_stage`` steps) leaves the policy where a phase of
``k`` steps does; ``trpo_trajectory_limit = n`` (weights over the imagined batch) takes the TRPO step of the
batch's first ``n`` trajectories; the entropy bonus adds its analytic gradient; one program sweeps a limit.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import config as cfg
from olbo_jax import dynamics
from olbo_jax import policy as pol
from olbo_jax import stage
from olbo_jax import trpo as trpo_lib

from conftest import compiled_env


def _hp(config):
    """The first run's hyperparameters of ``config``."""
    return jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))


def _policy_phase(iters: int, **overrides):
    """L1-MB-TRPO's smoke policy phase on the MJX swimmer with ``iters`` TRPO steps, jitted, and its hparams."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_iters_per_stage=iters, **overrides)
    return jax.jit(stage.make_stage(config, compiled_env("swimmer").env).policy), _hp(config)


def _assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


@pytest.fixture(scope="module")
def fitted():
    """The policy phase's input: a smoke run's state after one collection and model fit."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke")
    built = stage.make_stage(config, compiled_env("swimmer").env)
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(3)), _hp(config))
    state, _ = jax.jit(built.model)(state, _hp(config))
    return state


def test_a_step_limit_leaves_the_state_where_a_phase_of_as_many_steps_does(fitted):
    """The first k steps of the masked scan draw the keys of a k-step phase (each step splits the run's key,
    and a dropped step's split is dropped with it), so policy, baseline, key and step count agree."""
    phase, hp = _policy_phase(5, trpo_step_limit=2)
    limited, m = phase(fitted, hp)
    phase, hp = _policy_phase(2)
    plain, m_plain = phase(fitted, hp)
    assert float(m["trpo_steps_taken"]) == pytest.approx(2 / 5)
    assert "trpo_steps_taken" not in m_plain  # the defaults run the plain scan
    _assert_trees_close(limited.policy, plain.policy)
    # the baseline's coefficients solve a ridge regression on features as unlike as o^2, t^3 and 1, which
    # amplifies the two programs' rounding: norm-wise they differed by 1.1e-3 at the tests' XLA settings
    # (conftest; 0 at XLA's defaults), a step more or fewer moves them by 4x their norm
    assert np.linalg.norm(limited.baseline - plain.baseline) <= 1e-2 * np.linalg.norm(plain.baseline)
    np.testing.assert_array_equal(limited.key, plain.key)
    assert int(limited.trpo_state.count) == int(plain.trpo_state.count) == 2
    # dropped steps count as KL 0: the mean over 5 of the 2 applied
    assert float(m["trpo_kl"]) == pytest.approx(float(m_plain["trpo_kl"]) * 2 / 5, rel=1e-4, abs=1e-7)


def _imagined_batch(state, n: int, key):
    start = dynamics.sample_start_obs(state.buffer, key, n)
    return dynamics.imagine(state.model.params, state.model.normaliser, pol.policy_fn, (state.policy, state.obs_norm),
                            compiled_env("swimmer").env.reward, start, jax.random.fold_in(key, 1), horizon=20)


def test_a_trajectory_limit_takes_the_step_of_the_batch_of_its_first_trajectories(fitted):
    """Weights 1 for the first 6 of 12 imagined trajectories, 0 for the rest: the surrogate, the KL, the new policy and the
    refitted baseline's values of the first 6 alone, even with the others' observations poisoned."""
    optimizer = trpo_lib.trpo(cg_iters=5, max_backtracks=5)
    update = jax.jit(lambda st, b, w: pol.trpo_batch_update(
        st, b, optimizer, discount=0.99, gae_lambda=0.95, trpo_hparams=trpo_lib.TRPOHParams(), clipped_actions=False,
        weights=w)[:2])
    # a baseline fitted on a first batch, so that the advantages depend on it
    state, _ = update(fitted, _imagined_batch(fitted, 12, jax.random.PRNGKey(7)), None)
    batch = _imagined_batch(state, 12, jax.random.PRNGKey(8))
    weights = (jnp.arange(12) < 6).astype(jnp.float32)
    poisoned = batch._replace(obs=batch.obs.at[6:].set(jnp.nan), reward=batch.reward.at[7:].set(1e30))
    first = jax.tree_util.tree_map(lambda x: x[:6], batch)
    want, want_info = update(state, first, None)
    for b in (batch, poisoned):
        got, info = update(state, b, weights)
        for name in ("surrogate_before", "surrogate_after", "kl_after", "step_size"):
            np.testing.assert_allclose(getattr(info, name), getattr(want_info, name), rtol=1e-5, atol=1e-7, err_msg=name)
        assert bool(info.accepted) and int(info.num_backtracks) == int(want_info.num_backtracks)
        _assert_trees_close(got.policy, want.policy)
        # the ridge fit's coefficients are ill-conditioned (t, t^2, t^3 of 20 steps): compare its values
        features = pol.baseline_features((first.obs - state.obs_norm.mean) / state.obs_norm.std)
        values, want_values = pol.baseline_predict(got.baseline, features), pol.baseline_predict(want.baseline, features)
        np.testing.assert_allclose(values, want_values, rtol=1e-4, atol=1e-4 * np.abs(want_values).max())


def test_an_all_ones_weighting_is_the_unweighted_fit_and_normalisation():
    key_x, key_y, key_a = jax.random.split(jax.random.PRNGKey(0), 3)
    features = jax.random.normal(key_x, (5, 7, 6))
    returns = jax.random.normal(key_y, (5, 7))
    ones = jnp.ones((5,))
    np.testing.assert_array_equal(pol.baseline_fit(features, returns, weights=ones), pol.baseline_fit(features, returns))
    adv = jax.random.normal(key_a, (5, 7)) * 3.0 + 1.0
    np.testing.assert_allclose(trpo_lib.normalise_advantages(adv, weights=ones), trpo_lib.normalise_advantages(adv),
                               rtol=1e-5, atol=1e-6)


def test_the_entropy_bonus_adds_its_analytic_gradient():
    """``H = sum(log_std) + const`` for a state-independent std: the bonus adds ``c`` to each log-std's
    gradient, nothing to the mean network's, and ``c H`` to the surrogate; a traced 0 adds nothing."""
    k_p, k_o, k_a, k_adv = jax.random.split(jax.random.PRNGKey(1), 4)
    params = pol.policy_init(k_p, 3, 2)
    params = params._replace(log_std=jnp.array([-0.3, 0.2]))
    norm = pol.normaliser_init(3)
    obs, action = jax.random.normal(k_o, (4, 6, 3)), jax.random.normal(k_a, (4, 6, 2))
    adv = jax.random.normal(k_adv, (4, 6))
    coef = 0.005

    def objective(c, weights=None):
        return pol.trpo_objectives(params, norm, obs, action, adv, clipped_actions=False, weights=weights,
                                   entropy_coef=c)[0]

    for weights in (None, jnp.array([1.0, 1.0, 1.0, 0.0])):
        g0, g = jax.grad(objective(None, weights))(params), jax.grad(objective(coef, weights))(params)
        np.testing.assert_allclose(g.log_std - g0.log_std, coef * jnp.ones(2), rtol=1e-4, atol=1e-7)
        _assert_trees_close(g.layers, g0.layers, atol=1e-7)
        np.testing.assert_allclose(objective(coef, weights)(params) - objective(None, weights)(params),
                                   coef * pol.entropy(params.log_std), rtol=1e-4, atol=1e-8)
    assert objective(jnp.float32(0.0))(params) == objective(None)(params)


def test_one_program_sweeps_the_step_limit(fitted):
    """``--trpo-step-limit 0 2`` of a 3-step phase, vmapped in one program: run 0 trains what the 3-step phase
    trains, run 1 what the 2-step phase trains."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_step_limit=(0, 2))
    assert config.trpo_iters_per_stage == 3 and config.sweep_size == 2
    hp = cfg.stack_hparams(cfg.sweep_runs(config))
    phase = jax.jit(jax.vmap(stage.make_stage(config, compiled_env("swimmer").env).policy, in_axes=(None, 0)))
    swept, m = phase(fitted, hp)
    np.testing.assert_allclose(m["trpo_steps_taken"], [1.0, 2 / 3], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(swept.trpo_state.count), [3, 2])
    for run, iters in enumerate((3, 2)):
        phase, hp_plain = _policy_phase(iters)
        plain, _ = phase(fitted, hp_plain)
        # vmap batches the arithmetic (last bits, which three steps' CG and line search amplify to ~2e-5)
        _assert_trees_close(jax.tree_util.tree_map(lambda x: x[run], swept.policy), plain.policy, atol=1e-4)


@pytest.mark.parametrize("overrides", [{"trpo_step_limit": 1}, {"trpo_validate_every": 1}])
def test_olbo_s_joint_phase_writes_the_masked_warm_start_s_metrics(overrides):
    """OLBO's phase 3 is a ``lax.cond`` of L1-MB-TRPO's phase (here the masked scan) and the joint phase,
    whose outputs must agree: the joint phase reports every step taken."""
    config = cfg.make_config("swimmer", "olbo", "smoke", **overrides)
    built = stage.make_stage(config, compiled_env("swimmer").env)
    _, metrics = jax.eval_shape(built.policy, jax.eval_shape(built.init, jax.random.PRNGKey(0)), _hp(config))
    assert "trpo_steps_taken" in metrics


@pytest.mark.parametrize("overrides, field", [
    ({"trpo_step_limit": 4}, "trpo-step-limit"),  # smoke: 3 steps a stage
    ({"trpo_step_limit": 1.5}, "trpo-step-limit"),
    ({"trpo_trajectory_limit": (2, 5)}, "trpo-trajectory-limit"),  # smoke: 80 / 20 = 4 trajectories
    ({"trpo_trajectory_limit": -1}, "trpo-trajectory-limit"),
    ({"entropy_coef": -0.1}, "entropy-coef"),
])
def test_the_levers_are_validated(overrides, field):
    with pytest.raises(cfg.ConfigError, match=field):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", **overrides)
