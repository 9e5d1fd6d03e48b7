"""Tests of the ensemble dynamics model.

References: hand-worked numbers (losses), numpy (normaliser statistics, linear-system rollouts, a brute-force
window check), the known linear system ``s' = A s + B a`` the fit must recover, and ``jax.scipy.stats.norm``
for the Gaussian density. Sizes are tiny so the file runs in well under a minute on two CPU cores.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from olbo_jax import buffer, dynamics
from olbo_jax.dynamics import fitting, imagination
from olbo_jax.dynamics import DynamicsConfig, FitHParams, Normaliser
from olbo_jax.rollout import Transition

OBS, ACT = 3, 2
A_TRUE = np.array([[0.9, 0.2, 0.0], [-0.2, 0.9, 0.1], [0.0, -0.1, 0.8]], np.float32)
B_TRUE = np.array([[0.5, 0.0], [0.0, 0.3], [0.2, -0.2]], np.float32)
EPISODES, T = 40, 25


def _linear_episodes(seed: int, n: int = EPISODES, t: int = T, a=A_TRUE, b=B_TRUE) -> Transition:
    """``n`` episodes of the linear system under uniform random actions, flattened to ``[n * t, ...]``."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, OBS)).astype(np.float32)
    obs, act, nxt = [], [], []
    for _ in range(t):
        u = rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32)
        s2 = s @ a.T + u @ b.T
        obs.append(s), act.append(u), nxt.append(s2)
        s = s2
    stack = lambda xs: np.stack(xs, 1).reshape(n * t, -1)  # noqa: E731  [n, t, d] -> [n t, d]
    done = np.zeros((n, t), np.float32)
    done[:, -1] = 1.0
    return Transition(
        obs=jnp.asarray(stack(obs)),
        action=jnp.asarray(stack(act)),
        reward=jnp.zeros((n * t,)),
        next_obs=jnp.asarray(stack(nxt)),
        done=jnp.asarray(done.reshape(-1)),
    )


def _buffer_of(tr: Transition, capacity: int | None = None) -> buffer.ReplayBuffer:
    n = tr.obs.shape[0]
    example = jax.tree_util.tree_map(lambda x: x[0], tr)
    return buffer.add(buffer.init(example, capacity or n), tr)


# Eager jnp ops compile one by one; the tests call these jitted instead.
_init_params = jax.jit(dynamics.init_params, static_argnums=0)
_init = jax.jit(dynamics.init, static_argnums=0)
_apply = jax.jit(dynamics.ensemble_apply)
_loss = jax.jit(dynamics.model_loss, static_argnames="norm")
_predict = jax.jit(dynamics.predict)
_imagine = jax.jit(
    dynamics.imagine, static_argnames=("policy_fn", "reward_fn", "horizon", "member_mode", "action_bound")
)


@functools.lru_cache(maxsize=None)
def _jit_fit(config: DynamicsConfig, num_steps: int):
    return jax.jit(dynamics.make_fit(config, num_steps))


def _small(**kw) -> DynamicsConfig:
    base = dict(obs_size=OBS, action_size=ACT, ensemble_size=2, hidden=(32, 32), batch_size=64)
    base.update(kw)
    return DynamicsConfig(**base)


# ----------------------------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------------------------


def test_vmapped_forward_equals_per_member_loop_and_members_differ():
    config = DynamicsConfig(obs_size=OBS, action_size=ACT, ensemble_size=4, hidden=(16, 8))
    params = _init_params(config, jax.random.PRNGKey(0))
    assert params[0]["w"].shape == (4, OBS + ACT, 16) and params[-1]["w"].shape == (4, 8, OBS)
    x = jax.random.normal(jax.random.PRNGKey(1), (7, OBS + ACT))
    xs = jax.random.normal(jax.random.PRNGKey(2), (4, 7, OBS + ACT))
    fused = _apply(params, x)
    fused_each = _apply(params, xs)
    assert fused.shape == (4, 7, OBS)
    for e in range(4):
        member = jax.tree_util.tree_map(lambda p: p[e], params)
        h = np.asarray(x)
        h_each = np.asarray(xs[e])
        for i, layer in enumerate(member):  # numpy forward of one member, the reference
            w, b = np.asarray(layer["w"]), np.asarray(layer["b"])
            h, h_each = h @ w + b, h_each @ w + b
            if i < len(member) - 1:
                h, h_each = np.maximum(h, 0), np.maximum(h_each, 0)
        np.testing.assert_allclose(fused[e], h, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(fused_each[e], h_each, rtol=1e-5, atol=1e-5)
    for e in range(1, 4):  # different keys: different weights and different outputs
        assert not np.allclose(params[0]["w"][0], params[0]["w"][e])
        assert not np.allclose(fused[0], fused[e])


@pytest.mark.parametrize("rows, draw", [(300, "uniform"), (300, "one member"), (256, "last member"), (9, "uniform")])
def test_each_row_s_own_member_is_the_ensemble_s_output_selected(rows, draw):
    """member_apply runs each row's member alone (sorted rows, tiles of 32 here) and equals every member's
    output, then each row's; 9 rows take the all-members path itself (fewer rows than the tiles)."""
    config = DynamicsConfig(obs_size=OBS, action_size=ACT, ensemble_size=4, hidden=(16, 8))
    params = _init_params(config, jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (rows, OBS + ACT))
    member = {"uniform": jax.random.randint(jax.random.PRNGKey(2), (rows,), 0, 4),
              "one member": jnp.ones((rows,), jnp.int32), "last member": jnp.full((rows,), 3, jnp.int32)}[draw]
    apply = jax.jit(functools.partial(dynamics.member_apply, tile=32))
    selected = _apply(params, x)[member, jnp.arange(rows)]
    np.testing.assert_allclose(apply(params, x, member), selected, rtol=1e-6, atol=1e-6)
    cotangent = jax.random.normal(jax.random.PRNGKey(3), selected.shape)  # and the gradient of the parameters
    grads = [jax.grad(lambda p, f=f: jnp.sum(f(p) * cotangent))(params)
             for f in (lambda p: apply(p, x, member), lambda p: _apply(p, x)[member, jnp.arange(rows)])]
    for a, b in zip(*map(jax.tree_util.tree_leaves, grads)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="norm"):
        DynamicsConfig(obs_size=1, action_size=1, norm="huber")
    with pytest.raises(ValueError, match="holdout"):
        DynamicsConfig(obs_size=1, action_size=1, holdout_every=1)
    assert hash(DynamicsConfig(obs_size=1, action_size=1, hidden=[4, 4])) == hash(
        DynamicsConfig(obs_size=1, action_size=1, hidden=(4, 4))
    )


# ----------------------------------------------------------------------------------------------------------
# Normaliser
# ----------------------------------------------------------------------------------------------------------


def test_normaliser_statistics_ignore_invalid_rows_and_round_trip():
    tr = _linear_episodes(3, n=4, t=5)  # 20 rows
    mask = jnp.arange(20) < 13
    nrm = dynamics.normaliser_from_data(tr, mask)
    ref = lambda x: (np.mean(np.asarray(x)[:13], 0), np.std(np.asarray(x)[:13], 0))  # noqa: E731
    for (m, s), x in [
        ((nrm.obs_mean, nrm.obs_std), tr.obs),
        ((nrm.action_mean, nrm.action_std), tr.action),
        ((nrm.delta_mean, nrm.delta_std), tr.next_obs - tr.obs),
    ]:
        np.testing.assert_allclose(m, ref(x)[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s, ref(x)[1], rtol=1e-5, atol=1e-6)
    delta = tr.next_obs - tr.obs
    z = dynamics.normalise_delta(nrm, delta)
    np.testing.assert_allclose(jnp.mean(z[:13], 0), 0.0, atol=1e-5)
    np.testing.assert_allclose(jnp.std(z[:13], 0), 1.0, atol=1e-5)
    np.testing.assert_allclose(dynamics.denormalise_delta(nrm, z), delta, rtol=1e-5, atol=1e-6)
    x = dynamics.normalise_inputs(nrm, tr.obs, tr.action)
    np.testing.assert_allclose(x[:, :OBS], (tr.obs - nrm.obs_mean) / nrm.obs_std, rtol=1e-6)


def test_normaliser_std_floor_guards_constant_dimensions():
    tr = _linear_episodes(0, n=2, t=3)
    tr = tr._replace(action=tr.action.at[:, 1].set(0.25))  # a constant action dimension
    nrm = dynamics.normaliser_from_data(tr, jnp.ones((6,), bool), std_floor=1e-6)
    assert float(nrm.action_std[1]) == pytest.approx(1e-6)
    assert np.all(np.isfinite(dynamics.normalise_inputs(nrm, tr.obs, tr.action)))


# ----------------------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------------------


def _constant_model(outputs) -> dynamics.Params:
    """A 2-member net whose output is the constant ``outputs[e]`` (zero weights, last bias = output)."""
    config = DynamicsConfig(obs_size=2, action_size=1, ensemble_size=2, hidden=(4,))
    params = jax.tree_util.tree_map(jnp.zeros_like, _init_params(config, jax.random.PRNGKey(0)))
    params[-1]["b"] = jnp.asarray(outputs, jnp.float32)
    return params


@pytest.mark.parametrize(
    "norm, expected",
    [
        ("mse", [(18 + 1) / 2, (8 + 1) / 2]),
        ("l2", [(np.sqrt(18) + 1) / 2, (np.sqrt(8) + 1) / 2]),
        ("l1", [(6 + 1) / 2, (4 + 1) / 2]),
    ],
)
def test_each_norm_equals_hand_worked_value(norm, expected):
    # delta_std = 2, delta_mean = 0, so the target is z = (s' - s) / 2:
    #   sample 1: s' - s = [-4, 4] -> z = [-2, 2];   sample 2: s' - s = [0, -2] -> z = [0, -1].
    # member 0 outputs z_hat = [1, -1]: errors z_hat - z = [3, -3] and [1, 0]
    #   mse (9 + 9, 1) -> 19/2;  l2 (sqrt 18, 1) -> (sqrt 18 + 1)/2;  l1 (6, 1) -> 7/2.
    # member 1 outputs z_hat = [0, 0]: errors [2, -2] and [0, 1]
    #   mse (8, 1) -> 9/2;       l2 (sqrt 8, 1) -> (sqrt 8 + 1)/2;    l1 (4, 1) -> 5/2.
    nrm = Normaliser(
        obs_mean=jnp.zeros(2), obs_std=jnp.ones(2), action_mean=jnp.zeros(1), action_std=jnp.ones(1),
        delta_mean=jnp.zeros(2), delta_std=jnp.full((2,), 2.0),
    )  # fmt: skip
    params = _constant_model([[1.0, -1.0], [0.0, 0.0]])
    obs = jnp.array([[1.0, 1.0], [0.5, -0.5]])
    delta = jnp.array([[-4.0, 4.0], [0.0, -2.0]])
    batch = Transition(obs, jnp.zeros((2, 1)), jnp.zeros(2), obs + delta, jnp.zeros(2))
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2,) + x.shape), batch)  # [E, B, ...]
    got = _loss(params, nrm, batch, norm)
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_l2_norm_has_finite_zero_gradient_at_zero_error():
    g = jax.grad(lambda e: dynamics.error_norm(e, "l2").sum())(jnp.zeros((3, 4)))
    np.testing.assert_array_equal(g, 0.0)
    g = jax.grad(lambda e: dynamics.error_norm(e, "l2").sum())(jnp.array([[3.0, 4.0]]))
    np.testing.assert_allclose(g, [[0.6, 0.8]], rtol=1e-6)


def test_a_traced_norm_index_gives_that_norm_s_value_and_gradient():
    """The loss as a traced choice (an mb-trpo sweep over norms) against the static norms."""
    err = jax.random.normal(jax.random.PRNGKey(3), (4, 5)).at[0].set(0.0)  # a zero row: l2's kink
    for i, norm in enumerate(dynamics.NORMS):
        static = lambda e, n=norm: dynamics.error_norm(e, n).sum()
        traced = jax.jit(lambda e, k: dynamics.error_norm(e, k).sum())
        np.testing.assert_allclose(traced(err, jnp.int32(i)), static(err), rtol=1e-6)
        g = jax.grad(traced)(err, jnp.int32(i))
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, jax.grad(static)(err), rtol=1e-6, atol=1e-7)
    from olbo_jax.config import MODEL_LOSSES

    assert MODEL_LOSSES == dynamics.NORMS  # the config's run codes index this tuple


def test_h_step_loss_with_h1_equals_one_step_loss():
    config = _small()
    tr = _linear_episodes(1, n=2, t=8)
    params = _init_params(config, jax.random.PRNGKey(3))
    nrm = dynamics.normaliser_from_data(tr, jnp.ones((16,), bool))
    one = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2,) + x.shape), tr)  # [E, B, ...]
    windows = jax.tree_util.tree_map(lambda x: x[:, :, None], one)  # [E, B, 1, ...]
    for norm in dynamics.NORMS:
        np.testing.assert_allclose(
            _loss(params, nrm, windows, norm), _loss(params, nrm, one, norm),
            rtol=1e-6,
        )  # fmt: skip


def test_h_step_loss_feeds_predictions_back():
    # A model whose z_hat is the constant c (delta_std = 1): s_hat_1 = s_0 + c, s_hat_2 = s_0 + 2c.
    # True deltas 0: step errors c and 2c, so "l1" is (|c|_1 + 2|c|_1) / 2 = 1.5 |c|_1 = 1.5 * 3 = 4.5.
    params = _constant_model([[1.0, -2.0], [0.0, 0.0]])
    nrm = dynamics.identity_normaliser(2, 1)
    s = jnp.ones((1, 2, 2))  # [B = 1, H = 2, obs]
    batch = Transition(s, jnp.zeros((1, 2, 1)), jnp.zeros((1, 2)), s, jnp.zeros((1, 2)))
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2,) + x.shape), batch)
    np.testing.assert_allclose(_loss(params, nrm, batch, "l1"), [4.5, 0.0], rtol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# Fitting
# ----------------------------------------------------------------------------------------------------------


def test_fit_steps_gives_40_over_min_n_5_epochs_at_every_stage():
    assert dynamics.fit_steps(150 * 200, 512) == 2344  # ceil(40 * 30000 / 512)
    d, b = 1024, 512
    steps = dynamics.fit_steps(d, b)
    for n in range(1, 9):  # dataset min(n, 5) d, epochs 40 / min(n, 5)
        assert steps * b == pytest.approx(40 / min(n, 5) * min(n, 5) * d)


def test_window_starts_matches_brute_force():
    config = _small(horizon_h=3, holdout_every=4, holdout_block=2)
    tr = _linear_episodes(2, n=3, t=7)  # 21 rows, episodes end at rows 6, 13, 20
    buf = _buffer_of(tr, capacity=30)
    buf = buffer.add(buf, jax.tree_util.tree_map(lambda x: x[:12], tr))  # 33 rows in 30: wraps, full
    got = np.asarray(dynamics.window_starts(buf, config))
    done, held = np.asarray(buf.data.done), dynamics.holdout_mask(config, 30)
    newest = (int(buf.insert) - 1) % 30
    expected = np.zeros(30, bool)
    for i in range(30):  # every slot valid (full); the window i..i+2 must be training slots, no early end
        slots = [(i + h) % 30 for h in range(3)]
        no_early_end = all(done[j] == 0 and j != newest for j in slots[:2])
        expected[i] = all(not held[j] for j in slots) and no_early_end
    np.testing.assert_array_equal(got, expected)
    assert expected.sum() > 0
    # rows 0..11 were rewritten by the second add, which ended mid-episode at slot 2 (the newest)
    assert newest == 2 and not got[1] and not got[2]


def test_member_orders_are_distinct_permutations_of_the_eligible_slots():
    eligible = jnp.arange(50) % 3 != 0
    orders = np.asarray(fitting._member_orders(jax.random.PRNGKey(0), eligible, 3))
    n = int(eligible.sum())
    for row in orders:
        assert sorted(row[:n]) == list(np.nonzero(np.asarray(eligible))[0])
        assert sorted(row) == list(range(50))
    assert not np.array_equal(orders[0, :n], orders[1, :n])


@pytest.mark.parametrize("norm", dynamics.NORMS)
def test_fit_recovers_a_linear_system(norm):
    config = _small(norm=norm)
    buf = _buffer_of(_linear_episodes(0))  # 1000 transitions, every 10th held out
    state = _init(config, jax.random.PRNGKey(0))
    fit = _jit_fit(config, 4000)  # about 0.5 s of running after a 2-3 s compile
    state, metrics = fit(state, buf, jax.random.PRNGKey(1), FitHParams(learning_rate=3e-3))
    assert metrics["holdout_loss"].shape == (2,) and int(metrics["num_train_starts"]) == 900
    # seen: held-out loss / loss at init 3e-4 (mse, a squared error), 0.009 (l2), 0.011 (l1)
    ratio = float(metrics["holdout_loss_mean"]) / float(metrics["holdout_loss_before_mean"])
    assert ratio < (0.003 if norm == "mse" else 0.03), ratio
    # fresh states and actions: relative error of the predicted change of state (seen 0.01 - 0.024)
    test = _linear_episodes(99, n=20, t=10)
    pred = _predict(state.params, state.normaliser, test.obs, test.action)  # [E, B, obs]
    delta = test.next_obs - test.obs
    rel = jnp.linalg.norm(pred - test.next_obs, axis=-1).mean(-1) / jnp.linalg.norm(delta, axis=-1).mean()
    assert float(rel.max()) < 0.05, rel


def test_fit_sweeps_the_learning_rate_by_vmap_and_compiles_once():
    config = _small(ensemble_size=1)
    buf = _buffer_of(_linear_episodes(4, n=8, t=10))
    state = _init(config, jax.random.PRNGKey(0))
    fit = _jit_fit(config, 20)
    lrs = jnp.array([0.0, 1e-3, 1e-2])
    sweep = jax.jit(jax.vmap(dynamics.make_fit(config, 20), in_axes=(None, None, None, 0)))
    out, metrics = sweep(state, buf, jax.random.PRNGKey(1), FitHParams(learning_rate=lrs))
    w = out.params[0]["w"]  # [lr, E, in, out]
    np.testing.assert_array_equal(w[0], state.params[0]["w"])  # lr 0: nothing moves
    assert not np.allclose(w[1], state.params[0]["w"]) and not np.allclose(w[1], w[2])
    assert metrics["holdout_loss_mean"].shape == (3,)
    assert int(out.num_fits[0]) == 1
    # the normaliser is set at the first fit and kept afterwards (E.4.2: the first stage's data)
    s1, _ = fit(state, buf, jax.random.PRNGKey(2), FitHParams())
    shifted = _linear_episodes(5, n=8, t=10)
    other = _buffer_of(shifted._replace(obs=shifted.obs + 3.0))
    s2, _ = fit(s1, other, jax.random.PRNGKey(3), FitHParams())
    assert fit._cache_size() == 1
    np.testing.assert_array_equal(s2.normaliser.obs_mean, s1.normaliser.obs_mean)
    every = _small(ensemble_size=1, update_normaliser_every_stage=True)
    s3, _ = _jit_fit(every, 20)(s1, other, jax.random.PRNGKey(3), FitHParams())
    assert not np.allclose(s3.normaliser.obs_mean, s1.normaliser.obs_mean)


def test_h_step_fit_runs_and_learns():
    config = _small(horizon_h=3, norm="l2")
    buf = _buffer_of(_linear_episodes(6))
    state = _init(config, jax.random.PRNGKey(0))
    fit = _jit_fit(config, 400)
    state, metrics = fit(state, buf, jax.random.PRNGKey(1), FitHParams(learning_rate=3e-3))
    assert float(metrics["holdout_loss_mean"]) < 0.2 * float(metrics["holdout_loss_before_mean"])
    # 40 episodes of 25: starts need 3 training slots in one episode
    assert 0 < int(metrics["num_train_starts"]) < 900


# ----------------------------------------------------------------------------------------------------------
# Imagined rollouts
# ----------------------------------------------------------------------------------------------------------


def _exact_linear_params(mats, nrm: Normaliser) -> dynamics.Params:
    """Members that compute ``s' = A s + B a`` exactly, with the ReLU identity ``x = relu(x) - relu(-x)``.

    On normalised inputs ``x`` the target ``z = (A s + B a - s - dm) / ds`` is affine, ``z = M x + c``, with
    ``M = diag(1/ds) [A - I, B] diag(std)`` and ``c = ([A - I, B] mean - dm) / ds``. Layers:
    ``x -> [relu(x), relu(-x)] -> identity (stays >= 0) -> [M, -M] h + c``.
    """
    n_in = OBS + ACT
    std = np.concatenate([nrm.obs_std, nrm.action_std])
    mean = np.concatenate([nrm.obs_mean, nrm.action_mean])
    layers = [[], [], []]
    for a, b in mats:
        lin = np.concatenate([a - np.eye(OBS), b], axis=1)  # [obs, in]
        m = lin * std[None] / np.asarray(nrm.delta_std)[:, None]
        c = (lin @ mean - np.asarray(nrm.delta_mean)) / np.asarray(nrm.delta_std)
        layers[0].append({"w": np.concatenate([np.eye(n_in), -np.eye(n_in)], 1), "b": np.zeros(2 * n_in)})
        layers[1].append({"w": np.eye(2 * n_in), "b": np.zeros(2 * n_in)})
        layers[2].append({"w": np.concatenate([m.T, -m.T], 0), "b": c})
    return [
        {k: jnp.asarray(np.stack([member[k] for member in layer]), jnp.float32) for k in ("w", "b")}
        for layer in layers
    ]


def _linear_policy(k_mat, obs, key):
    del key
    return jnp.tanh(obs @ k_mat)


def _reward(obs, action, next_obs):
    return next_obs[..., 0] - 0.1 * jnp.sum(jnp.square(action), -1) + 0.01 * obs[..., 1]


def _true_rollout(a, b, k_mat, s0, horizon, box=None):
    """numpy reference: states, actions and rewards of the linear system under the tanh policy; ``box``
    ``(lo, hi)`` clips each next state (before its reward and the next step)."""
    s, rewards, states = np.asarray(s0, np.float64), [], []
    for _ in range(horizon):
        u = np.tanh(s @ np.asarray(k_mat))
        s2 = s @ a.T + u @ b.T
        if box is not None:
            s2 = np.clip(s2, *box)
        rewards.append(s2[:, 0] - 0.1 * np.sum(u**2, -1) + 0.01 * s[:, 1])
        states.append(s2)
        s = s2
    return np.stack(states, 1), np.stack(rewards, 1)


NRM = Normaliser(
    obs_mean=jnp.array([0.1, -0.2, 0.3]), obs_std=jnp.array([1.5, 0.5, 2.0]),
    action_mean=jnp.array([0.05, -0.1]), action_std=jnp.array([0.6, 0.7]),
    delta_mean=jnp.array([0.01, 0.02, -0.03]), delta_std=jnp.array([0.3, 0.2, 0.4]),
)  # fmt: skip
K_MAT = jnp.array([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]])


def test_imagined_rewards_of_an_exact_model_equal_the_true_ones():
    params = _exact_linear_params([(A_TRUE, B_TRUE)] * 3, NRM)
    s0 = jax.random.normal(jax.random.PRNGKey(0), (16, OBS))
    run = jax.jit(
        functools.partial(dynamics.imagine, policy_fn=_linear_policy, reward_fn=_reward, horizon=12),
    )
    traj = run(params, NRM, policy_params=K_MAT, start_obs=s0, key=jax.random.PRNGKey(1))
    states, rewards = _true_rollout(A_TRUE, B_TRUE, K_MAT, s0, 12)
    assert traj.obs.shape == (16, 12, OBS) and traj.reward.shape == (16, 12)
    np.testing.assert_allclose(traj.next_obs, states, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(traj.reward, rewards, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(traj.obs[:, 1:], traj.next_obs[:, :-1])
    np.testing.assert_array_equal(traj.done[:, -1], 1.0)
    np.testing.assert_array_equal(traj.done[:, :-1], 0.0)


def test_a_bound_on_imagined_states_clips_each_next_state_before_its_reward_and_the_next_step():
    """An unstable exact model (eigenvalues 1.6) runs away; bounded at 2 stds it stays in the box, step for
    step as the clipped numpy system; a traced bound of 0 is no bound."""
    a_unstable = 1.6 * np.eye(OBS, dtype=np.float32)
    params = _exact_linear_params([(a_unstable, B_TRUE)] * 2, NRM)
    s0 = jax.random.normal(jax.random.PRNGKey(0), (16, OBS))
    run = jax.jit(functools.partial(dynamics.imagine, policy_fn=_linear_policy, reward_fn=_reward, horizon=12))
    lo, hi = (np.asarray(NRM.obs_mean) + sign * 2.0 * np.asarray(NRM.obs_std) for sign in (-1, 1))
    bounded = run(params, NRM, policy_params=K_MAT, start_obs=s0, key=jax.random.PRNGKey(1), obs_bound=jnp.float32(2.0))
    states, rewards = _true_rollout(a_unstable, B_TRUE, K_MAT, s0, 12, box=(lo, hi))
    np.testing.assert_allclose(bounded.next_obs, states, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(bounded.reward, rewards, rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(bounded.next_obs) >= lo - 1e-6) and np.all(np.asarray(bounded.next_obs) <= hi + 1e-6)
    assert np.mean(np.isclose(np.asarray(bounded.next_obs), hi) | np.isclose(np.asarray(bounded.next_obs), lo)) > 0.5
    free = run(params, NRM, policy_params=K_MAT, start_obs=s0, key=jax.random.PRNGKey(1), obs_bound=jnp.float32(0.0))
    np.testing.assert_allclose(free.next_obs, _true_rollout(a_unstable, B_TRUE, K_MAT, s0, 12)[0], rtol=1e-4, atol=1e-3)
    assert np.abs(np.asarray(free.next_obs[:, -1])).max() > 10 * hi.max()


@pytest.mark.parametrize("mode", dynamics.MEMBER_MODES)
def test_member_modes(mode):
    # member 0 and 1 are two different exact linear systems; "fixed" keeps one per trajectory
    a2 = 0.5 * A_TRUE
    params = _exact_linear_params([(A_TRUE, B_TRUE), (a2, B_TRUE)], NRM)
    s0 = jax.random.normal(jax.random.PRNGKey(0), (64, OBS))
    traj = _imagine(
        params, NRM, _linear_policy, K_MAT, _reward, s0, jax.random.PRNGKey(5), horizon=6, member_mode=mode
    )
    one = [_true_rollout(a, B_TRUE, K_MAT, s0, 6)[0] for a in (A_TRUE, a2)]
    whole = [np.all(np.abs(np.asarray(traj.next_obs) - ref) < 1e-4, axis=(1, 2)) for ref in one]
    if mode == "fixed":
        assert np.all(whole[0] | whole[1]) and whole[0].any() and whole[1].any()
    else:  # per-step draws: each step is one member's prediction from the previous imagined state
        assert not np.all(whole[0] | whole[1])
        obs = np.asarray(traj.obs, np.float64)
        act = np.tanh(obs @ np.asarray(K_MAT))
        steps = [obs @ a.T + act @ B_TRUE.T for a in (A_TRUE, a2)]
        hit = [np.all(np.abs(np.asarray(traj.next_obs) - s) < 1e-4, -1) for s in steps]
        assert np.all(hit[0] | hit[1]) and 0.3 < hit[0].mean() < 0.7


def test_output_noise_is_gaussian_in_normalised_delta_space_and_log_prob_matches():
    params = _exact_linear_params([(A_TRUE, B_TRUE)] * 2, NRM)
    s0 = jnp.tile(jnp.array([[0.2, -0.1, 0.4]]), (4000, 1))
    traj = _imagine(
        params, NRM, _linear_policy, K_MAT, _reward, s0, jax.random.PRNGKey(2), horizon=1, noise_std=0.5
    )
    mean = _predict(params, NRM, s0, _linear_policy(K_MAT, s0, None))[0]
    eps = (traj.next_obs[:, 0] - mean) / NRM.delta_std
    np.testing.assert_allclose(jnp.std(eps, 0), 0.5, rtol=0.05)
    np.testing.assert_allclose(jnp.mean(eps, 0), 0.0, atol=0.03)
    log_std = jnp.log(jnp.array([0.5, 0.7, 1.3]))
    act = _linear_policy(K_MAT, s0[:5], None)
    got = dynamics.log_prob(params, NRM, s0[:5], act, traj.next_obs[:5, 0], log_std)
    scale = jnp.exp(log_std) * NRM.delta_std
    ref = jax.scipy.stats.norm.logpdf(traj.next_obs[:5, 0], mean[:5], scale).sum(-1)
    assert got.shape == (2, 5)
    np.testing.assert_allclose(got[0], ref, rtol=1e-5)


def test_sample_start_obs_draws_valid_states():
    tr = _linear_episodes(7, n=2, t=5)
    buf = _buffer_of(tr, capacity=20)  # 10 valid of 20
    s = dynamics.sample_start_obs(buf, jax.random.PRNGKey(0), 256)
    assert s.shape == (256, OBS)
    rows = {tuple(np.round(r, 5)) for r in np.asarray(tr.obs)}
    assert all(tuple(np.round(r, 5)) in rows for r in np.asarray(s))


@pytest.mark.parametrize("mode", dynamics.MEMBER_MODES)
@pytest.mark.parametrize("unroll", [1, 4])
def test_draws_made_ahead_of_the_scan_are_the_stepwise_draws_to_the_bit(mode, unroll):
    params = _exact_linear_params([(A_TRUE, B_TRUE), (0.5 * A_TRUE, B_TRUE), (A_TRUE, 0.5 * B_TRUE)], NRM)
    s0 = jax.random.normal(jax.random.PRNGKey(0), (8, OBS))

    def noisy_policy(k_mat, obs, key):  # a Gaussian policy: its draw stays in the step
        return jnp.tanh(obs @ k_mat) + 0.3 * jax.random.normal(key, (obs.shape[0], ACT))

    from benchmarks.floor import before_step, stepwise_imagine_scan  # the scan as it was, every draw inside its step

    kw = dict(horizon=12, member_mode=mode, noise_std=jnp.float32(0.1), policy_fn=noisy_policy, reward_fn=_reward)
    got = jax.jit(functools.partial(dynamics.imagine, unroll=unroll, **kw))(
        params, NRM, policy_params=K_MAT, start_obs=s0, key=jax.random.PRNGKey(3))
    with before_step():
        assert imagination.imagine_scan is stepwise_imagine_scan  # the scan that dynamics.imagine looks up
        want = jax.jit(functools.partial(dynamics.imagine, **kw))(params, NRM, policy_params=K_MAT, start_obs=s0,
                                                                   key=jax.random.PRNGKey(3))
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
