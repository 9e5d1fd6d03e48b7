"""The learned value function (``--value-fn mlp``, :mod:`olbo_jax.value_fn`): its bootstrapped GAE against numpy,
its Adam fit against a known value, and a smoke run that trains and resumes; the linear default is held to
its pinned numbers by tests/test_train_cli.py and tests/test_olbo.py."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import config as cfg
from olbo_jax import policy as pol
from olbo_jax import rollout
from olbo_jax import value_fn

from helpers import SMOKE, metrics, olbo, without_times


def _numpy_value(params, h):
    *hidden, (w, b) = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in params]
    for wh, bh in hidden:
        h = np.tanh(h @ wh + bh)
    return (h @ w + b)[..., 0]


def _numpy_gae(reward, value, next_value, done, gamma, lam):
    """GAE by its definition, one step at a time: ``V(s_{t+1})`` is ``next_value[t]`` after a ``done``."""
    adv = np.zeros_like(reward)
    for n in range(reward.shape[0]):
        running = 0.0
        for t in reversed(range(reward.shape[1])):
            nxt = next_value[n, t] if done[n, t] else value[n, t + 1]
            running = reward[n, t] + gamma * nxt - value[n, t] + (0.0 if done[n, t] else gamma * lam * running)
            adv[n, t] = running
    return adv


def test_the_bootstrapped_gae_of_a_hand_made_batch_is_numpy_s():
    """Two trajectories of 4 steps, the first made of two episodes of 2 (a done in its middle): the GAE,
    bootstrapped with V(next_obs) at each done, and the TD(lambda) targets A + V; normalised obs in, as
    :func:`olbo_jax.policy.advantages` feeds them."""
    rng = np.random.default_rng(0)
    value = value_fn.value_init(jax.random.PRNGKey(0), 3, (5,))
    # a non-zero output layer (value_init's is zero: V = 0 before its first fit)
    value = value.replace(params=(value.params[0], (jnp.asarray(rng.normal(size=(5, 1)), jnp.float32),
                                                    jnp.asarray([0.7], jnp.float32))))
    obs = rng.normal(size=(2, 4, 3)).astype(np.float32)
    next_obs = rng.normal(size=(2, 4, 3)).astype(np.float32)
    reward = rng.normal(size=(2, 4)).astype(np.float32)
    done = np.array([[0, 1, 0, 1], [0, 0, 0, 1]], np.float32)
    norm = pol.ObsNormaliser(jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray([1.5, 0.5, 2.0]), jnp.asarray(10.0))
    batch = rollout.Transition(obs, np.zeros((2, 4, 1), np.float32), reward, next_obs, done)
    gamma, lam = 0.9, 0.8
    inputs, values, adv, targets = jax.jit(lambda v: pol.advantages(norm, None, batch, discount=gamma, gae_lambda=lam,
                                                                    value=v))(value)

    h = (obs - np.asarray(norm.mean)) / np.asarray(norm.std)
    h_next = (next_obs - np.asarray(norm.mean)) / np.asarray(norm.std)
    v, v_next = _numpy_value(value.params, h), _numpy_value(value.params, h_next)
    want = _numpy_gae(reward.astype(np.float64), v, v_next, done, gamma, lam)
    np.testing.assert_allclose(inputs, h, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(values, v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(targets, want + v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(adv, (want - want.mean()) / (want.std() + 1e-8), rtol=1e-4, atol=1e-5)
    # the last step's target by hand: r + gamma V(s'), the bootstrap (the linear baseline's would be r alone)
    np.testing.assert_allclose(targets[1, 3], reward[1, 3] + gamma * v_next[1, 3], rtol=1e-5)


def test_the_fit_reduces_the_squared_error_on_a_fixed_batch():
    rng = np.random.default_rng(1)
    inputs = jnp.asarray(rng.normal(size=(8, 25, 4)), jnp.float32)
    targets = jnp.asarray(np.sin(np.asarray(inputs).sum(-1)) * 20.0, jnp.float32)
    value = value_fn.value_init(jax.random.PRNGKey(1), 4)
    fit = jax.jit(lambda v: value_fn.fit(v, inputs, targets, learning_rate=1e-3, steps=20))
    error = jax.jit(lambda v: value_fn.squared_error(v.params, inputs, targets))
    errors = [float(error(value))]
    for _ in range(3):
        value, before = fit(value)
        assert math.isclose(float(before), errors[-1], rel_tol=1e-5)  # fit reports the error before its steps
        errors.append(float(error(value)))
    assert errors == sorted(errors, reverse=True) and errors[-1] < 0.9 * errors[0], errors


def test_td_lambda_fits_converge_to_the_value_of_a_cycle_beyond_the_truncation():
    """A deterministic cycle of 4 states (reward 1 on leaving state 0), seen only in trajectories of 4 steps
    that end at a time limit: alternating bootstrapped GAE targets and fits, V converges to the infinite-horizon
    value ``gamma^((4 - k) % 4) / (1 - gamma^4)``, which no truncated return reaches."""
    gamma, lam, n = 0.9, 0.9, 4
    states = np.eye(n, dtype=np.float32)
    order = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n  # trajectory i starts at state i
    obs, next_obs = states[order], states[(order + 1) % n]
    reward = (order == 0).astype(np.float32)
    done = np.zeros((n, n), np.float32)
    done[:, -1] = 1.0

    def iteration(value, _):
        values, adv, targets = value_fn.advantages(value, obs, next_obs, reward, done, discount=gamma, gae_lambda=lam)
        value, _ = value_fn.fit(value, obs, targets, learning_rate=1e-2, steps=20)
        return value, None

    value, _ = jax.jit(lambda v: jax.lax.scan(iteration, v, None, length=300))(
        value_fn.value_init(jax.random.PRNGKey(2), n, (32, 32)))
    want = gamma ** ((n - np.arange(n)) % n) / (1 - gamma**n)
    np.testing.assert_allclose(value_fn.predict(value.params, states), want, rtol=0.02)
    assert want.min() > reward.sum(-1).max()  # beyond every trajectory's own return of 1


def test_the_mlp_value_function_run_trains_and_resumes_to_the_uninterrupted_run(tmp_path):
    args = (*SMOKE, "--algo", "l1-mb-trpo", "--seeds", "0", "--value-fn", "mlp", "--gae-lambda", "0.95")
    full, part = tmp_path / "full", tmp_path / "part"
    proc = olbo("train", *args, "--out", str(full))
    assert proc.returncode == 0, proc.stderr
    rows = metrics(full)
    assert len(rows) == 2
    for row in rows:
        assert all(math.isfinite(v) for v in row.values() if isinstance(v, float)), row
    assert "trpo_value_explained_variance" in rows[0] and rows[0]["value_lr"] == 1e-3
    assert olbo("train", *args, "--stages", "1", "--out", str(part)).returncode == 0
    proc = olbo("train", *args, "--stages", "2", "--out", str(part), "--resume")
    assert proc.returncode == 0, proc.stderr
    assert "resuming after stage 1" in proc.stderr
    assert without_times(metrics(part)) == without_times(rows)


@pytest.mark.parametrize("algo", ["mf-trpo", "olbo"])
def test_every_algorithm_takes_the_mlp_value_function(algo):
    """MF-TRPO's real batches (the V rebased with the normaliser each batch) and OLBO's joint step (smoke: the
    joint phase at the second stage) fit the same V."""
    from olbo_jax import sweep

    config = cfg.make_config("swimmer", algo, "smoke", value_fn="mlp", value_fit_steps=3)
    run = sweep.Sweep(config)
    state = run.init()
    for _ in range(2):
        state, m, _ = run.run_stage(state, fused=True)
    leaves = jax.tree_util.tree_leaves(state.value)
    assert leaves and all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    assert float(jnp.abs(state.value.params[-1][0]).max()) > 0  # fitted: the zero output layer moved
    assert bool(jnp.all(jnp.isfinite(m["trpo_value_explained_variance"])))


def test_the_linear_baseline_carries_no_value_function():
    from olbo_jax import phases, stage
    from conftest import compiled_env

    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke")
    state = phases.init(stage.setup(config, compiled_env("swimmer").env), jax.random.PRNGKey(0))
    assert state.value is None and jax.tree_util.tree_leaves(state.value) == []


@pytest.mark.parametrize("overrides, message", [
    ({"value_fn": "gp"}, "value-fn: one of linear, mlp, got 'gp'"),
    ({"value_hidden": (64, 0)}, "value-hidden: positive layer sizes"),
    ({"value_fit_steps": 0}, "value-fit-steps: must be positive"),
    ({"value_lr": (0.0,)}, "value-lr: must be > 0"),
])
def test_the_value_options_are_validated(overrides, message):
    with pytest.raises(cfg.ConfigError, match=message.replace("(", r"\(")):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", **overrides)


def test_bad_value_fn_input_is_one_line_and_exit_2(tmp_path):
    proc = olbo("train", *SMOKE, "--value-fn", "gp", "--out", str(tmp_path / "run"))
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "value-fn" in proc.stderr
