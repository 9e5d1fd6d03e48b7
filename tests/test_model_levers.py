"""The model-quality levers of #85 against model exploitation: imagination with the elites
(``--model-elites``) and early stopping of the model's fit on the held-out loss (``--model-eval-every``,
``--model-patience``).

References: hand-ranked errors; the documented key schedule of :func:`dynamics.imagine_scan`'s draws; a
NumPy replay of the stopping rule from the errors the fit reports; the plain fit's Adam state; separate
static runs for the traced patience.
"""

from __future__ import annotations

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import buffer, dynamics
from olbo_jax import config as cfg
from olbo_jax import stage
from olbo_jax.dynamics import DynamicsConfig, FitHParams
from olbo_jax.rollout import Transition

from conftest import compiled_env

OBS, ACT, T = 3, 2, 10
A_TRUE = np.array([[0.9, 0.2, 0.0], [-0.2, 0.9, 0.1], [0.0, -0.1, 0.8]], np.float32)
B_TRUE = np.array([[0.5, 0.0], [0.0, 0.3], [0.2, -0.2]], np.float32)


def _episodes(seed: int, n: int = 8) -> Transition:
    """``n`` episodes of ``T`` steps, flattened; the even ones (held out with ``holdout_every`` 2 and whole
    episodes per block) follow ``s' = -A s + B a``, the odd ones (trained on) ``s' = A s + B a``: training
    helps the held-out error at first (the common ``B a``) and then stops helping, so members stop."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, OBS)).astype(np.float32)
    sign = np.where(np.arange(n) % 2 == 0, -1.0, 1.0).astype(np.float32)[:, None]
    obs, act, nxt = [], [], []
    for _ in range(T):
        u = rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32)
        s2 = sign * (s @ A_TRUE.T) + u @ B_TRUE.T
        obs.append(s), act.append(u), nxt.append(s2)
        s = s2
    flat = lambda xs: jnp.asarray(np.stack(xs, 1).reshape(n * T, -1))  # noqa: E731  [n, t, d] -> [n t, d]
    done = np.zeros((n, T), np.float32)
    done[:, -1] = 1.0
    return Transition(flat(obs), flat(act), jnp.zeros((n * T,)), flat(nxt), jnp.asarray(done.reshape(-1)))


def _buffer(tr: Transition) -> buffer.ReplayBuffer:
    return buffer.add(buffer.init(jax.tree_util.tree_map(lambda x: x[0], tr), tr.obs.shape[0]), tr)


def _config(eval_every: int) -> DynamicsConfig:
    return DynamicsConfig(obs_size=OBS, action_size=ACT, ensemble_size=2, hidden=(16,), batch_size=16,
                          holdout_every=2, holdout_block=T, eval_every=eval_every)


@functools.lru_cache(maxsize=None)
def _fit(eval_every: int, num_steps: int):
    return jax.jit(dynamics.make_fit(_config(eval_every), num_steps))


_init = jax.jit(dynamics.init, static_argnums=0)
EVERY, STEPS, LR = 4, 40, 1e-2


@pytest.fixture(scope="module")
def data():
    return _init(_config(EVERY), jax.random.PRNGKey(0)), _buffer(_episodes(0))


def _run(data, patience, eval_every=EVERY, steps=STEPS):
    state, buf = data
    return _fit(eval_every, steps)(state, buf, jax.random.PRNGKey(1), FitHParams(learning_rate=LR, patience=patience))


def _member(tree, e):
    return jax.tree_util.tree_map(lambda x: x[e], tree)


def _expected_steps(before, evals, patience):
    """The stopping rule replayed in NumPy from the reported errors: the steps a member trains."""
    best, misses = before, 0
    for j, err in enumerate(evals):
        if err < best:
            best, misses = err, 0
        else:
            misses += 1
            if misses > patience:
                return (j + 1) * EVERY
    return len(evals) * EVERY


# ----------------------------------------------------------------------------------------------------------
# early stopping
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("patience", [0.0, 1.0, 1e9])
def test_each_member_stops_by_the_rule_and_returns_its_best_held_out_snapshot(data, patience):
    state, buf = data
    out, m = _run(data, patience)
    before, evals = np.asarray(m["holdout_loss_before"]), np.asarray(m["holdout_evals"])
    assert evals.shape == (STEPS // EVERY, 2)
    for e in range(2):
        want = _expected_steps(before[e], evals[:, e], patience)
        np.testing.assert_allclose(m["steps_taken"][e], want / STEPS, rtol=1e-6)
    if patience == 0.0:  # the data make a member miss; it is frozen there
        assert float(m["steps_taken"].min()) < 1.0
    if patience == 1e9:
        np.testing.assert_array_equal(m["steps_taken"], [1.0, 1.0])
    # the returned params are each member's best: the least error of its start and every evaluation
    # (STEPS is a multiple of EVERY: the last evaluation scores the final params)
    got = dynamics.holdout_error(out.params, out.normaliser, buf, _config(EVERY), "mse")
    np.testing.assert_allclose(got, np.minimum(before, evals.min(0)), rtol=1e-6)
    np.testing.assert_allclose(m["holdout_loss"], got, rtol=1e-6)
    assert not np.allclose(out.params[0]["w"][0], state.params[0]["w"][0])  # trained


def test_a_frozen_member_stops_changing(data):
    """Patience 0: the member that misses freezes at the same step in a fit of twice the length, and its
    params and Adam moments there are the short fit's; the other member keeps training."""
    short, m_short = _run(data, 0.0)
    long, m_long = _run(data, 0.0, steps=2 * STEPS)
    frozen = int(np.argmin(m_short["steps_taken"]))
    assert float(m_short["steps_taken"][frozen]) < 1.0
    np.testing.assert_allclose(m_long["steps_taken"][frozen] * 2 * STEPS, m_short["steps_taken"][frozen] * STEPS)
    for tree in (lambda s: s.params, lambda s: s.opt_state.mu, lambda s: s.opt_state.nu):
        for a, b in zip(jax.tree_util.tree_leaves(_member(tree(short), frozen)),
                        jax.tree_util.tree_leaves(_member(tree(long), frozen))):
            np.testing.assert_array_equal(a, b)
    if float(m_long["steps_taken"][1 - frozen]) == 1.0:  # the other member trained on
        assert not np.allclose(short.opt_state.mu[0]["w"][1 - frozen], long.opt_state.mu[0]["w"][1 - frozen])


def test_with_every_step_trained_the_fit_is_the_plain_fit(data):
    """An endless patience trains what the fit without evaluations trains: the same Adam moments and step
    losses; the plain fit (eval_every 0) has no stopping metrics and returns its last params."""
    plain, m_plain = _run(data, 0.0, eval_every=0)
    assert "steps_taken" not in m_plain and "holdout_evals" not in m_plain
    stopped, m = _run(data, 1e9)
    np.testing.assert_array_equal(m["steps_taken"], [1.0, 1.0])
    for a, b in zip(jax.tree_util.tree_leaves(plain.opt_state), jax.tree_util.tree_leaves(stopped.opt_state)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(m["train_loss"], m_plain["train_loss"], rtol=1e-6)
    # where the last evaluation is a member's best, its returned params are the plain fit's
    evals = np.asarray(m["holdout_evals"])
    for e in np.nonzero(evals[-1] <= evals.min(0))[0]:
        for a, b in zip(jax.tree_util.tree_leaves(_member(plain.params, e)), jax.tree_util.tree_leaves(_member(stopped.params, e))):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_a_vmap_over_the_traced_patience_is_the_separate_runs(data):
    state, buf = data
    patience = jnp.array([0.0, 1e9])
    sweep = jax.jit(jax.vmap(dynamics.make_fit(_config(EVERY), STEPS), in_axes=(None, None, None, 0)))
    swept, m = sweep(state, buf, jax.random.PRNGKey(1), FitHParams(learning_rate=jnp.full((2,), LR), patience=patience))
    assert not np.array_equal(m["steps_taken"][0], m["steps_taken"][1])  # the two runs differ
    for run, p in enumerate((0.0, 1e9)):
        alone, m_alone = _run(data, p)
        np.testing.assert_array_equal(m["steps_taken"][run], m_alone["steps_taken"])
        for a, b in zip(jax.tree_util.tree_leaves(_member(swept.params, run)), jax.tree_util.tree_leaves(alone.params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_without_held_out_data_nothing_stops():
    """No held-out slot: every evaluation counts as an improvement and the last params come back."""
    config = DynamicsConfig(obs_size=OBS, action_size=ACT, ensemble_size=2, hidden=(16,), batch_size=16,
                            holdout_every=0, eval_every=EVERY)
    state, buf = _init(config, jax.random.PRNGKey(0)), _buffer(_episodes(0))
    out, m = jax.jit(dynamics.make_fit(config, STEPS))(state, buf, jax.random.PRNGKey(1), FitHParams(patience=0.0))
    np.testing.assert_array_equal(m["steps_taken"], [1.0, 1.0])
    plain, _ = jax.jit(dynamics.make_fit(dataclasses.replace(config, eval_every=0), STEPS))(
        state, buf, jax.random.PRNGKey(1), FitHParams())
    for a, b in zip(jax.tree_util.tree_leaves(out.params), jax.tree_util.tree_leaves(plain.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------------------------------------
# elites
# ----------------------------------------------------------------------------------------------------------


def test_elites_are_the_lowest_errors_ties_by_index_nan_last():
    errors = jnp.array([0.3, 0.1, jnp.nan, 0.1, 0.2])
    np.testing.assert_array_equal(dynamics.elite_members(errors, 3), [1, 3, 4])
    np.testing.assert_array_equal(dynamics.elite_members(errors, 5), [1, 3, 4, 0, 2])
    with pytest.raises(ValueError):
        dynamics.elite_members(errors, 0)


def _members_of_scan(key, members, mode, batch=64, horizon=7, ensemble=5, num_members=None):
    """The members :func:`dynamics.imagine_scan` draws (a model that ignores them); ``num_members`` enters
    the program traced."""

    def run(key, members, num_members):
        _, drawn = dynamics.imagine_scan(
            lambda obs, action, member, k: obs + 0.0 * action.sum(-1, keepdims=True), lambda p, obs, k: obs[:, :1],
            None, lambda o, a, n: a[..., 0], dynamics.identity_normaliser(2, 1), jnp.zeros((batch, 2)), key,
            horizon=horizon, ensemble_size=ensemble, member_mode=mode, obs_bound=0.0, keep_sample=False,
            members=members, num_members=num_members)
        return drawn

    return np.asarray(jax.jit(run)(key, members, num_members))


@pytest.mark.parametrize("mode", dynamics.MEMBER_MODES)
def test_imagination_draws_exactly_the_elites_and_without_them_the_draws_of_before(mode):
    key = jax.random.PRNGKey(4)
    errors = jnp.array([0.5, 0.2, 0.9, 0.1, 0.3])
    elites = dynamics.elite_members(errors, 2)  # members 3 and 1
    drawn = _members_of_scan(key, elites, mode)
    assert set(np.unique(drawn)) == {1, 3}
    # members None: the documented schedule, the one of every run before the option, to the bit
    batch, horizon = drawn.shape
    key_member, key_scan = jax.random.split(key)
    if mode == "fixed":
        want = np.repeat(np.asarray(jax.random.randint(key_member, (batch,), 0, 5))[:, None], horizon, 1)
    else:
        want = np.stack([np.asarray(jax.random.randint(jax.random.split(k, 3)[1], (batch,), 0, 5))
                         for k in jax.random.split(key_scan, horizon)], 1)
    np.testing.assert_array_equal(_members_of_scan(key, None, mode), want)
    # the elites' draws are the same uniform indices, mapped through the elite set
    np.testing.assert_array_equal(drawn, np.asarray(elites)[_members_of_scan(key, None, mode, ensemble=2)])
    # the traced count: every member ranked, the first 2 drawn, in one program for any count: the static draws
    ranked = dynamics.elite_members(errors, 5)
    np.testing.assert_array_equal(_members_of_scan(key, ranked, mode, num_members=jnp.int32(2)), drawn)
    assert set(np.unique(_members_of_scan(key, ranked, mode, num_members=jnp.int32(4)))) == {0, 1, 3, 4}


ENSEMBLE = 3


@pytest.fixture(scope="module")
def fitted():
    """A smoke L1-MB-TRPO state after one collection and fit, with member 1 poisoned (NaN weights): its
    held-out loss is NaN, so it ranks last."""
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", ensemble_size=ENSEMBLE)
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    built = stage.make_stage(config, compiled_env("swimmer").env)
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(3)), hp)
    state, _ = jax.jit(built.model)(state, hp)
    params = [{k: v.at[1].set(jnp.nan) for k, v in layer.items()} for layer in state.model.params]
    return state.replace(model=state.model.replace(params=params))


@pytest.mark.parametrize("validate", [0, 1])
def test_the_policy_phase_imagines_in_the_elites_alone(fitted, validate):
    """With 2 elites of 3 the poisoned member draws no step: the imagined returns and the policy stay finite;
    with every member (model-elites 0) the NaN member's steps reach the batches. The same through the
    validation's masked scan (fraction 0: it never stops; which members it scores:
    test_member_returns_score_the_given_members)."""
    results = {}
    for elites in (0, 2):
        config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", ensemble_size=ENSEMBLE, model_elites=elites,
                                 trpo_validate_every=validate, trpo_validation_fraction=0.0 if validate else 0.7)
        hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
        phase = jax.jit(stage.make_stage(config, compiled_env("swimmer").env).policy)
        results[elites] = phase(fitted, hp)
    _, m_all = results[0]
    state, m = results[2]
    assert not np.isfinite(float(m_all["imagined_return"])) and "model_elite_holdout_loss" not in m_all
    assert np.isfinite(float(m["imagined_return"])) and bool(m["finite_policy"])
    dyn_config = stage.dynamics_config(cfg.make_config("swimmer", "l1-mb-trpo", "smoke", ensemble_size=ENSEMBLE),
                                       compiled_env("swimmer").env)
    errors = dynamics.holdout_error(fitted.model.params, fitted.model.normaliser, fitted.buffer, dyn_config, "l1")
    assert np.isnan(float(errors[1]))
    np.testing.assert_allclose(m["model_elite_holdout_loss"], np.asarray(errors)[[0, 2]].mean(), rtol=1e-6)


@pytest.mark.parametrize("validate", [0, 1])
def test_a_traced_number_of_elites_is_the_static_one(fitted, validate):
    """``--model-elites 0 2`` is one program whose second run is ``--model-elites 2``'s (every member
    ranked, the first 2 drawn: the same draws), and whose first draws from every member, the poisoned one too."""
    env = compiled_env("swimmer").env

    def policy(elites):
        config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", ensemble_size=ENSEMBLE, model_elites=elites,
                                 trpo_validate_every=validate, trpo_validation_fraction=0.0 if validate else 0.7)
        return config, stage.make_stage(config, env).policy

    config, phase = policy((2,))
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    static, m_static = jax.jit(phase)(fitted, hp)
    config, phase = policy((0, 2))
    hps = cfg.stack_hparams(cfg.sweep_runs(config))
    assert np.asarray(hps.model_elites).tolist() == [0.0, 2.0]
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), fitted)
    traced, m_traced = jax.jit(jax.vmap(phase))(states, hps)
    assert not np.isfinite(float(m_traced["imagined_return"][0]))  # all members: the NaN one's steps too
    second = jax.tree_util.tree_map(lambda x: x[1], (traced.policy, m_traced["imagined_return"],
                                                     m_traced["model_elite_holdout_loss"]))
    for a, b in zip(jax.tree_util.tree_leaves(second),
                    jax.tree_util.tree_leaves((static.policy, m_static["imagined_return"],
                                               m_static["model_elite_holdout_loss"]))):
        # the vmapped program sums in another order, and 3 TRPO steps carry it (about 3e-5 on this CPU); a
        # step on batches of other members moves the policy by about 1e-2
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)


def test_member_returns_score_the_given_members(fitted):
    from olbo_jax.phases import mean_policy

    state, env = fitted, compiled_env("swimmer").env
    start = dynamics.sample_start_obs(state.buffer, jax.random.PRNGKey(1), 4)
    returns = jax.jit(lambda members: dynamics.member_returns(
        state.model.params, state.model.normaliser, mean_policy, (state.policy, state.obs_norm), env.reward, start,
        jax.random.PRNGKey(2), horizon=6, members=members))
    every = np.asarray(returns(None))
    assert np.isnan(every[1]) and np.isfinite(every[[0, 2]]).all()
    np.testing.assert_allclose(returns(jnp.array([2, 0], jnp.int32)), every[[2, 0]], rtol=1e-6)


@pytest.mark.parametrize("overrides, message", [
    ({"model_elites": 3}, "model-elites: at most ensemble-size (2)"),  # smoke: 2 members
    ({"model_elites": -1}, "model-elites"),
    ({"model_eval_every": -1}, "model-eval-every"),
    ({"model_patience": 1.5}, "model-patience"),
    ({"model_patience": -1}, "model-patience"),
])
def test_the_levers_are_validated(overrides, message):
    with pytest.raises(cfg.ConfigError, match=re.escape(message)):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", **overrides)


@pytest.mark.parametrize("field", ["model_elites", "model_eval_every"])
def test_the_levers_need_a_model(field):
    with pytest.raises(cfg.ConfigError, match=f"{field.replace('_', '-')}: mf-trpo has no model"):
        cfg.make_config("swimmer", "mf-trpo", "smoke", **{field: 1})


# A run with both levers and SLBO's rounds, OLBO's and L1-MB-TRPO's, trains and resumes exactly:
# tests/test_rounds.py::test_a_run_of_two_rounds_with_the_model_levers_trains_and_resumes
