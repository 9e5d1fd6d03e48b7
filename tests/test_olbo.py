"""OLBO: the augmented policy of appendix E.1, the bound D^G of eq. (4.8) and its critic, and the CLI runs.

References nobody here wrote: scipy's multivariate normal log-density, the textbook KL of two full-covariance
Gaussians, a Monte-Carlo estimate of the augmented KL, and numbers worked out by hand.
"""

from __future__ import annotations

import functools
import math
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from olbo_jax import augmented as aug
from olbo_jax import config as cfg
from olbo_jax import discrepancy as dg
from olbo_jax import dynamics
from olbo_jax import phases
from olbo_jax import policy as pol
from olbo_jax import policy_phases
from olbo_jax import trpo as trpo_lib
from olbo_jax.rollout import Transition
from olbo_jax.train_state import Setup, TrainState

from helpers import assert_pinned, metrics, olbo

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `benchmarks` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))

from benchmarks import joint_step  # noqa: E402

OBS, ACT, E = 2, 2, 2


def _normaliser():
    return dynamics.Normaliser(
        obs_mean=jnp.array([0.1, -0.2]), obs_std=jnp.array([0.5, 2.0]),
        action_mean=jnp.array([0.05, 0.0]), action_std=jnp.array([0.9, 1.1]),
        delta_mean=jnp.array([0.01, 0.02]), delta_std=jnp.array([0.3, 0.7]),
    )


def _params(key, log_std=(-1.0, -0.5)) -> aug.AugmentedParams:
    """A tanh policy with one hidden layer of 4 and a *linear* 2-member model (one layer: no ReLU)."""
    k_pi, k_w, k_b = jax.random.split(key, 3)
    policy = pol.policy_init(k_pi, OBS, ACT, pol.GaussianMLPPolicy(hidden=(4,)))
    policy = policy._replace(log_std=jnp.array([-0.3, 0.2]))
    model = [{"w": 0.5 * jax.random.normal(k_w, (E, OBS + ACT, OBS)), "b": 0.1 * jax.random.normal(k_b, (E, OBS))}]
    return aug.AugmentedParams(policy, model, jnp.array(log_std))


def _obs_norm():
    return pol.ObsNormaliser(jnp.array([0.2, -0.1]), jnp.array([1.5, 0.7]), jnp.array(10.0))


def _model_mean_np(params, norm, s, a, k):
    """``s + delta_mean + delta_std (x W_k + b_k)``, by hand in numpy (the model sees the action clipped)."""
    n = jax.tree_util.tree_map(np.asarray, norm)
    x = np.concatenate([(s - n.obs_mean) / n.obs_std, (np.clip(a, -1, 1) - n.action_mean) / n.action_std])
    z = x @ np.asarray(params.model[0]["w"][k]) + np.asarray(params.model[0]["b"][k])
    return s + n.delta_mean + n.delta_std * z


def _gauss_kl(m0, c0, m1, c1):
    """KL(N(m0, C0) || N(m1, C1)) of full-covariance Gaussians (the textbook formula, numpy float64)."""
    inv = np.linalg.inv(c1)
    d = m1 - m0
    return 0.5 * (np.trace(inv @ c0) + d @ inv @ d - len(m0) + np.log(np.linalg.det(c1) / np.linalg.det(c0)))


def _batch(key, n=6):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.random.normal(k1, (n, OBS))
    action = 1.2 * jax.random.normal(k2, (n, ACT))  # some beyond the bound: the model sees them clipped
    next_obs = obs + 0.3 * jax.random.normal(k3, (n, OBS))
    member = jax.random.randint(k4, (n,), 0, E)
    return obs, action, next_obs, member


def test_log_density_is_the_policy_s_plus_the_sampled_member_s():
    params, norm, obs_norm = _params(jax.random.PRNGKey(0)), _normaliser(), _obs_norm()
    obs, action, next_obs, member = _batch(jax.random.PRNGKey(1))
    got = np.asarray(aug.log_prob(params, obs_norm, norm, obs, action, next_obs, member))
    mean_pi, log_std_pi = (np.asarray(x) for x in pol.policy_dist(params.policy, obs_norm, obs))
    std_model = np.asarray(norm.delta_std) * np.exp(np.asarray(params.model_log_std))
    for i in range(obs.shape[0]):
        s, a, s1, k = (np.asarray(x[i]) for x in (obs, action, next_obs, member))
        ref = stats.multivariate_normal.logpdf(a, mean_pi[i], np.diag(np.exp(2 * log_std_pi[i])))
        ref += stats.multivariate_normal.logpdf(s1, _model_mean_np(params, norm, s, a, int(k)), np.diag(std_model**2))
        np.testing.assert_allclose(got[i], ref, rtol=1e-5, atol=1e-5)
    # the member matters: the other member's density is different
    other = aug.log_prob(params, obs_norm, norm, obs, action, next_obs, 1 - member)
    assert np.all(np.abs(np.asarray(other) - got) > 1e-3)


def test_imagined_rollouts_take_the_sampled_member_s_prediction_as_the_next_state():
    params, norm, obs_norm = _params(jax.random.PRNGKey(0), log_std=(-30.0, -30.0)), _normaliser(), _obs_norm()
    start = jax.random.normal(jax.random.PRNGKey(19), (16, OBS))
    reward = lambda s, a, s1: s1[..., 0]  # noqa: E731
    batch, member = aug.imagine(params, obs_norm, norm, reward, start, jax.random.PRNGKey(20), horizon=3)
    assert batch.obs.shape == (16, 3, OBS) and member.shape == (16, 3)
    assert len(np.unique(np.asarray(member))) == E  # "random": members drawn per step
    every = dynamics.predict(params.model, norm, batch.obs.reshape(-1, OBS), jnp.clip(batch.action, -1, 1).reshape(-1, ACT))
    mean = np.asarray(every)[np.asarray(member).ravel(), np.arange(48)].reshape(16, 3, OBS)  # std e^-30: the mean
    np.testing.assert_allclose(np.asarray(batch.next_obs), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 1:]), np.asarray(batch.next_obs[:, :-1]))
    np.testing.assert_allclose(np.asarray(batch.reward), np.asarray(batch.next_obs[..., 0]))
    fixed = aug.imagine(params, obs_norm, norm, reward, start, jax.random.PRNGKey(20), horizon=3, member_mode="fixed")[1]
    assert np.all(np.asarray(fixed) == np.asarray(fixed[:, :1]))


def test_a_state_bound_clips_the_state_m_tilde_reads_off_the_action_not_the_action():
    """With ``obs_bound`` the next step and the reward see ``bound_obs(s')``; the transition keeps the
    sample ``s'``, the action part of ``pi~`` whose density the joint step takes."""
    params, norm, obs_norm = _params(jax.random.PRNGKey(0), log_std=(-30.0, -30.0)), _normaliser(), _obs_norm()
    params = params._replace(model=[{"w": 3.0 + params.model[0]["w"], "b": params.model[0]["b"]}])  # runs away
    start = jax.random.normal(jax.random.PRNGKey(19), (16, OBS))
    reward = lambda s, a, s1: s1[..., 0]  # noqa: E731
    batch, member = aug.imagine(params, obs_norm, norm, reward, start, jax.random.PRNGKey(20), horizon=4,
                                obs_bound=jnp.float32(1.5))
    bounded = dynamics.bound_obs(norm, batch.next_obs, 1.5)
    assert np.any(np.asarray(bounded) != np.asarray(batch.next_obs))  # some samples left the box
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 1:]), np.asarray(bounded[:, :-1]))
    np.testing.assert_allclose(np.asarray(batch.reward), np.asarray(bounded[..., 0]))
    every = dynamics.predict(params.model, norm, batch.obs.reshape(-1, OBS), jnp.clip(batch.action, -1, 1).reshape(-1, ACT))
    mean = np.asarray(every)[np.asarray(member).ravel(), np.arange(64)].reshape(16, 4, OBS)
    np.testing.assert_allclose(np.asarray(batch.next_obs), mean, rtol=1e-5, atol=1e-5)  # the unclipped sample


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(algo="mf-trpo", dg_coef=1e-3), "dg-coef: the discrepancy loss needs a model-based algorithm"),
        (dict(olbo_trpo_steps=3), "olbo-trpo-iters-per-stage: must be a multiple of olbo-trpo-steps (3)"),
        (dict(dg_tau=2.0), "dg-tau: must be in [0, 1]"),
        (dict(dg_coef=-1.0), "dg-coef: must be >= 0"),
        (dict(warmup_stages=-1), "warmup-stages: must be >= 0"),
        (dict(model_std_init=0.0), "model-std-init: must be > 0"),
        (dict(kl_radius=0.0), "kl-radius: must be > 0"),
        (dict(olbo_model_kl_weight=0.0), "olbo-model-kl-weight: must be > 0"),
        (dict(imagine_obs_bound=-1.0), "imagine-obs-bound: must be >= 0"),
        (dict(dg_max_weight=-0.5), "dg-max-weight: must be >= 0"),
    ],
)
def test_bad_olbo_settings_name_the_field(overrides, message):
    algo = overrides.pop("algo", "olbo")
    with pytest.raises(cfg.ConfigError, match=re.escape(message)):
        cfg.make_config("swimmer", algo, "smoke", **overrides)


def test_paper_and_smoke_sizes_of_olbo():
    paper, smoke = cfg.make_config("halfcheetah", "olbo"), cfg.make_config("swimmer", "olbo", "smoke")
    assert (paper.warmup_stages, paper.olbo_model_steps, paper.olbo_trpo_steps, paper.olbo_rounds) == (3, 40, 10, 80)
    assert paper.model_norm == "l1" and not paper.olbo_policy_kl and not paper.uses_discrepancy
    assert smoke.warmup_stages < smoke.stages  # a smoke run reaches the joint phase
    assert cfg.make_config("halfcheetah", "l1-mb-trpo", dg_coef=(0.0, 1e-3)).uses_discrepancy


def test_olbo_defaults_to_block_cg_and_a_saved_config_keeps_the_cg_it_ran_with():
    """One CG per block is the default; a config.json from before the field ran the shared CG and
    loads so; a baseline's saved value selects nothing and gives way to the default (resume compares them).
    Curves keep their names: "olbo-block-cg" where a run used one CG per block, whatever the default."""
    from olbo_jax import plot

    saved = cfg.make_config("swimmer", "olbo", "smoke").to_json()
    before = {k: v for k, v in saved.items() if k != "olbo_block_cg"}
    assert saved["olbo_block_cg"] is True and cfg.Config.from_json(saved).olbo_block_cg
    assert not cfg.Config.from_json(before).olbo_block_cg
    assert not cfg.Config.from_json({**saved, "olbo_block_cg": False}).olbo_block_cg
    baseline = cfg.make_config("swimmer", "l1-mb-trpo", "smoke")
    assert cfg.Config.from_json({**baseline.to_json(), "olbo_block_cg": False}) == baseline
    assert [plot._shown_settings(c, [])[0] for c in (saved, before, baseline.to_json())] == [["olbo_block_cg"], [], []]


def _perturbed(params, key):
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(tree, [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])


def test_joint_kl_is_the_policy_kl_plus_the_expected_model_kl():
    params, norm, obs_norm = _params(jax.random.PRNGKey(0)), _normaliser(), _obs_norm()
    new = _perturbed(params, jax.random.PRNGKey(2))
    obs, action, next_obs, member = _batch(jax.random.PRNGKey(3), n=8)
    batch = Transition(obs, action, jnp.zeros(8), next_obs, jnp.zeros(8))
    _, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, jnp.zeros(8))
    policy_kl, model_kl = aug.kl_parts(params, new, obs_norm, norm, obs, action, member)

    pis = [tuple(np.asarray(x, np.float64) for x in pol.policy_dist(p.policy, obs_norm, obs)) for p in (params, new)]
    ref_policy, ref_model = [], []
    for i in range(8):
        (m0, l0), (m1, l1) = ((m[i], l[i]) for m, l in pis)
        ref_policy.append(_gauss_kl(m0, np.diag(np.exp(2 * l0)), m1, np.diag(np.exp(2 * l1))))
        s, a, k = np.asarray(obs[i]), np.asarray(action[i]), int(member[i])
        c0, c1 = (np.diag((np.asarray(norm.delta_std) * np.exp(np.asarray(p.model_log_std))) ** 2) for p in (params, new))
        ref_model.append(_gauss_kl(_model_mean_np(params, norm, s, a, k), c0, _model_mean_np(new, norm, s, a, k), c1))
    np.testing.assert_allclose(float(policy_kl), np.mean(ref_policy), rtol=1e-4)
    np.testing.assert_allclose(float(model_kl), np.mean(ref_model), rtol=1e-4)
    np.testing.assert_allclose(float(kl_fn(new)), np.mean(ref_policy) + np.mean(ref_model), rtol=1e-4)
    assert float(kl_fn(params)) == pytest.approx(0.0, abs=1e-6)


def test_joint_kl_is_the_kl_of_the_augmented_distribution():
    """Chain rule: at one state, kl_fn on samples of pi~_old = a Monte-Carlo E[log pi~_old - log pi~_new]."""
    params, norm, obs_norm = _params(jax.random.PRNGKey(4)), _normaliser(), _obs_norm()
    new = _perturbed(params, jax.random.PRNGKey(5))
    n = 200_000
    start = jnp.tile(jnp.array([[0.3, -0.4]]), (n, 1))
    batch, member = aug.imagine(params, obs_norm, norm, lambda s, a, s1: jnp.zeros(s.shape[:-1]), start,
                                jax.random.PRNGKey(6), horizon=1)
    _, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, jnp.zeros((n, 1)))
    args = (obs_norm, norm, batch.obs, batch.action, batch.next_obs, member)
    log_ratio = np.asarray(aug.log_prob(params, *args) - aug.log_prob(new, *args), np.float64).ravel()
    se = log_ratio.std() / math.sqrt(n)
    assert float(kl_fn(new)) > 20 * se  # the check below is not trivially satisfied
    assert abs(float(kl_fn(new)) - log_ratio.mean()) < 4 * se


def _trpo_case(key):
    """pi~_old, an imagined batch of its own (8 trajectories of 5 steps) and normalised advantages."""
    params, norm, obs_norm = _params(key), _normaliser(), _obs_norm()
    start = jax.random.normal(jax.random.fold_in(key, 1), (8, OBS))
    reward = lambda s, a, s1: -jnp.sum(jnp.square(s1 - jnp.array([1.0, 0.5])), -1)  # noqa: E731
    batch, member = aug.imagine(params, obs_norm, norm, reward, start, jax.random.fold_in(key, 2), horizon=5)
    returns = trpo_lib.discounted_returns(batch.reward, batch.done, discount=0.9)
    return params, norm, obs_norm, batch, member, trpo_lib.normalise_advantages(returns)


def _tree_dist(a, b) -> float:
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_a_trpo_step_on_the_augmented_policy_moves_the_model_within_the_radius():
    params, norm, obs_norm, batch, member, adv = _trpo_case(jax.random.PRNGKey(7))
    surrogate_fn, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, adv)
    opt = trpo_lib.trpo(cg_iters=10, max_backtracks=15)
    hp = trpo_lib.TRPOHParams(max_kl=0.01)
    new, _, info = jax.jit(lambda p: opt.update(opt.init(p), p, surrogate_fn=surrogate_fn, kl_fn=kl_fn, hparams=hp))(params)
    assert bool(info.accepted)
    assert float(info.surrogate_after) > float(info.surrogate_before)
    assert _tree_dist(new.model, params.model) > 1e-4 and _tree_dist(new.model_log_std, params.model_log_std) > 1e-5
    assert _tree_dist(new.policy, params.policy) > 1e-4
    policy_kl, model_kl = aug.kl_parts(params, new, obs_norm, norm, batch.obs, batch.action, member)
    assert float(model_kl) > 1e-4  # the model's distribution moved, not only its parameters
    assert float(kl_fn(new)) <= 0.01 * (1 + 1e-5)
    np.testing.assert_allclose(float(policy_kl + model_kl), float(info.kl_after), rtol=1e-5)


def test_a_heavier_model_kl_leaves_the_policy_more_of_the_step():
    """kl_fn = KL_pi + w KL_M: the step holds the weighted sum to max_kl, and a larger w moves the model less
    and the policy more (w is traced: one compiled step serves both)."""
    params, norm, obs_norm, batch, member, adv = _trpo_case(jax.random.PRNGKey(7))
    opt, hp = trpo_lib.trpo(cg_iters=10, max_backtracks=15), trpo_lib.TRPOHParams(max_kl=0.01)

    @jax.jit
    def step(w):
        surr, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, adv, model_kl_weight=w)
        new, _, info = opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=hp)
        return info, aug.kl_parts(params, new, obs_norm, norm, batch.obs, batch.action, member)

    (even, (p1, m1)), (heavy, (p2, m2)) = step(1.0), step(100.0)
    assert bool(even.accepted) and bool(heavy.accepted)
    np.testing.assert_allclose(float(p2 + 100.0 * m2), float(heavy.kl_after), rtol=1e-4)  # float32 sums
    assert float(heavy.kl_after) <= 0.01 * (1 + 1e-5)
    assert float(m2) < float(m1) and float(p2) > float(p1)
    assert float(p2) / float(p2 + m2) > float(p1) / float(p1 + m1)


def test_block_cg_steps_the_augmented_policy_inside_the_joint_radius():
    """trpo(block_cg=True) on blocks(pi~): one CG for the policy, one for the model; the joint KL is held."""
    params, norm, obs_norm, batch, member, adv = _trpo_case(jax.random.PRNGKey(7))
    surrogate_fn, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, adv)
    assert aug.from_blocks(aug.blocks(params)) == params
    opt, hp = trpo_lib.trpo(cg_iters=10, max_backtracks=15, block_cg=True), trpo_lib.TRPOHParams(max_kl=0.01)
    new, _, info = jax.jit(lambda b: opt.update(
        opt.init(b), b, hparams=hp,
        surrogate_fn=lambda x: surrogate_fn(aug.from_blocks(x)), kl_fn=lambda x: kl_fn(aug.from_blocks(x))))(aug.blocks(params))
    new = aug.from_blocks(new)
    assert bool(info.accepted) and float(info.surrogate_after) > float(info.surrogate_before)
    policy_kl, model_kl = aug.kl_parts(params, new, obs_norm, norm, batch.obs, batch.action, member)
    assert float(policy_kl) > 1e-5 and float(model_kl) > 1e-5
    np.testing.assert_allclose(float(policy_kl + model_kl), float(info.kl_after), rtol=1e-4)
    assert float(info.kl_after) <= 0.01 * (1 + 1e-5)


@pytest.mark.parametrize("block_cg", [True, False])
def test_the_optimised_joint_step_takes_the_step_the_one_before_it_took(block_cg):
    """The optimisation made the joint step cheaper, not different: each transition's own member alone
    (dynamics.member_apply), pi~_old's distributions once, one primal pass for all of a CG's Fisher products,
    the policy's CG without the model's passes. On a fixed batch at float32 it takes the step of the
    computation before it (benchmarks/joint_step.reference_step, every member then the sampled one's) to
    float rounding: each parameter within 1e-5 of the step's size (and a few float32 ulps of its value), with
    the same line-search candidate."""
    case = joint_step.make_case(jax.random.PRNGKey(3), hidden=(16, 16), trajectories=4, horizon=50)
    params, batch = case[0], case[3]
    assert batch.reward.size == 200  # (2 tiles + 4) x 128 rows < 5 x 200: member_apply's grouped forward
    ref, ref_info = jax.jit(functools.partial(joint_step.reference_step, block_cg=block_cg))(*case)
    new, info = jax.jit(functools.partial(joint_step.optimised_step, block_cg=block_cg))(*case)
    step = _tree_dist(ref, params)
    assert bool(ref_info.accepted) and step > 1e-4
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-5 * step)
    assert bool(info.accepted) and int(info.num_backtracks) == int(ref_info.num_backtracks)
    for a, b, name in zip(info, ref_info, trpo_lib.TRPOInfo._fields):
        # the surrogate is a mean of exp(log pi~ - log pi~_old), log-densities of ~100 (17 dims of std 3e-4):
        # float32 leaves it ~1e-5 relative, and the reference evaluated alone differs from itself by 1e-6
        rtol = 1e-4 if name.startswith("surrogate") else 1e-5
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=rtol, atol=1e-9, err_msg=name)


def test_a_joint_stage_with_block_cg_runs_and_holds_the_radius():
    from olbo_jax.sweep import Sweep

    sweep = Sweep(cfg.make_config("swimmer", "olbo", "smoke", warmup_stages=0, olbo_block_cg=True))
    _, m, _ = sweep.run_stage(sweep.init())
    m = {k: float(np.asarray(v)[0]) for k, v in m.items()}
    assert m["olbo_joint"] == 1.0 and m["trpo_accepted"] > 0 and m["olbo_model_kl"] > 0 and m["olbo_policy_kl"] > 0
    assert 0 < m["trpo_kl"] <= 0.01 * (1 + 1e-5)


def test_the_policy_neighbourhood_of_eq_4_3_holds_when_asked():
    params, norm, obs_norm, batch, member, adv = _trpo_case(jax.random.PRNGKey(7))
    opt, hp = trpo_lib.trpo(cg_iters=10, max_backtracks=15), trpo_lib.TRPOHParams(max_kl=0.01)

    @jax.jit
    def step(policy_ref, delta):
        surr, kl_fn = aug.trpo_objectives(params, obs_norm, norm, batch, member, adv, policy_ref=policy_ref, delta=delta)
        new, _, info = opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=hp)
        return new, info, aug.policy_neighbourhood_kl(new.policy, params.policy, obs_norm, batch.obs)

    free, _, free_kl = step(None, 0.0)
    delta = 0.5 * math.sqrt(float(free_kl))  # a radius the unconstrained step leaves
    held, info, held_kl = step(params.policy, delta)
    assert bool(info.accepted) and float(held_kl) <= delta**2 < float(free_kl)
    assert _tree_dist(held.model, params.model) > 1e-5


def _exact_model_case():
    """Two identical members and real transitions generated by them: the model reproduces the data."""
    params, norm = _params(jax.random.PRNGKey(8)), _normaliser()
    model = jax.tree_util.tree_map(lambda x: jnp.stack([x[0], x[0]]), params.model)
    obs, action, _, _ = _batch(jax.random.PRNGKey(9), n=32)
    next_obs = dynamics.predict(model, norm, obs, action)[0]
    real = Transition(obs, action, jnp.zeros(32), next_obs, jnp.zeros(32))
    critic = dg.critic_init(jax.random.PRNGKey(10), OBS, (16, 16))
    critic = critic.replace(params=_perturbed(critic.params, jax.random.PRNGKey(11)))  # a V far from constant
    return model, norm, real, critic


def test_dg_is_zero_when_the_model_reproduces_the_data():
    model, norm, real, critic = _exact_model_case()
    # zero up to float32 rounding of the two evaluations of the same prediction (seen: 5e-9)
    exact = dg.bound_metrics(critic, model, norm, real, discount=0.99, delta=0.1)
    wrong = jax.tree_util.tree_map(lambda x: x + 0.05, model)
    off = dg.bound_metrics(critic, wrong, norm, real, discount=0.99, delta=0.1)
    for key in ("dg_eps1", "dg_eps_max", "dg_bound", "norm_bound"):
        assert 0 <= float(exact[key]) <= 1e-5 * float(off[key]), key
    assert float(off["dg_eps1"]) > 1e-4 and float(exact["dg_lipschitz"]) > 0
    per_member = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), real)  # [E, B, ...], as fit passes
    loss = lambda p: dg.dg_loss(critic, p, norm, per_member, discount=0.99, delta=0.1, coef=1.0)  # noqa: E731
    assert 0 <= float(loss(model)) <= 1e-5 * float(loss(wrong))
    # a model that does not reproduce the data has a loss with a gradient
    grads = jax.grad(loss)(wrong)
    assert _tree_dist(grads, jax.tree_util.tree_map(jnp.zeros_like, grads)) > 0


def test_dg_formula_by_hand():
    g = jnp.array([[1.0, -3.0], [0.5, 0.5]])
    eps_1, eps_max = dg.epsilons(g)  # |G| means 2, 0.5; maxima 3, 0.5
    np.testing.assert_allclose(np.asarray(eps_1), [2.0, 0.5])
    np.testing.assert_allclose(np.asarray(eps_max), [3.0, 0.5])
    # gamma 0.5: kappa 1, D = 2 + 1 * 0.1 * 3 = 2.3 and 0.5 + 0.05; gamma 0.9: kappa 9, D = 18 + 81 * 0.3 = 42.3
    np.testing.assert_allclose(np.asarray(dg.dg_bound(eps_1, eps_max, 0.5, 0.1)), [2.3, 0.55], rtol=1e-6)
    np.testing.assert_allclose(float(dg.dg_bound(eps_1, eps_max, 0.9, 0.1)[0]), 42.3, rtol=1e-5)
    # the max term weighted: 0 leaves kappa eps_1 (18 at gamma 0.9), 0.5 half the max term (18 + 12.15)
    np.testing.assert_allclose(np.asarray(dg.dg_bound(eps_1, eps_max, 0.9, 0.1, 0.0)), [18.0, 4.5], rtol=1e-5)
    np.testing.assert_allclose(float(dg.dg_bound(eps_1, eps_max, 0.9, 0.1, 0.5)[0]), 30.15, rtol=1e-5)


def test_dg_loss_without_its_max_term_is_the_mean_term_s_gradient():
    """``max_weight`` 0: the loss and its gradient are ``coef kappa sum_e mean_B |G|``, computed here from the
    critic and the model's predictions directly; at 1 the loss is larger by the max term."""
    model, norm, real, critic = _exact_model_case()
    wrong = jax.tree_util.tree_map(lambda x: x + 0.05, model)
    per_member = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), real)

    def mean_term(p):
        pred = dynamics.predict(p, norm, real.obs, real.action)  # [E, B, obs]
        g = dg.critic_value(critic, pred) - dg.critic_value(critic, real.next_obs)
        return 2.0 * 99.0 * jnp.abs(g).mean(-1).sum()  # coef 2, kappa 99

    def loss(p, w):
        return dg.dg_loss(critic, p, norm, per_member, discount=0.99, delta=0.1, coef=2.0, max_weight=w)

    np.testing.assert_allclose(float(loss(wrong, 0.0)), float(mean_term(wrong)), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(jax.grad(loss)(wrong, 0.0)), jax.tree_util.tree_leaves(jax.grad(mean_term)(wrong))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)
    assert float(loss(wrong, 1.0)) > float(loss(wrong, 0.0)) * 1.5


def _td_batch(key, n=64):
    obs = jax.random.normal(key, (n, OBS))
    return Transition(obs, jnp.zeros((n, ACT)), jnp.ones(n), obs, jnp.zeros(n))  # r = 1, s' = s


def test_critic_target_moves_at_the_soft_update_rate():
    assert cfg.Config().dg_tau == (1e-5,)  # DDPG's 1e-3, "100 times" slower (section 5)
    critic = dg.critic_init(jax.random.PRNGKey(12), OBS, (16, 16))
    critic = critic.replace(target=_perturbed(critic.target, jax.random.PRNGKey(13)))  # target != online
    tau = 1e-5
    new, _ = dg.critic_update(critic, _td_batch(jax.random.PRNGKey(14)), _normaliser(), discount=0.9,
                              learning_rate=1e-3, tau=tau, active=True)
    assert _tree_dist(new.params, critic.params) > 1e-5
    for t_new, t_old, online in zip(*(jax.tree_util.tree_leaves(x) for x in (new.target, critic.target, new.params))):
        np.testing.assert_allclose(np.asarray(t_new), (1 - tau) * np.asarray(t_old) + tau * np.asarray(online),
                                   rtol=1e-6, atol=1e-9)
    assert _tree_dist(new.target, critic.target) > 0


def test_critic_learns_the_value_of_a_constant_reward():
    """r = 1 forever: V = 1 / (1 - gamma) = 2 for gamma = 0.5 (tau 0.05 so that the target follows)."""
    critic = dg.critic_init(jax.random.PRNGKey(15), OBS, (16, 16))
    batch, norm = _td_batch(jax.random.PRNGKey(16)), dynamics.identity_normaliser(OBS, ACT)

    def body(c, _):
        return dg.critic_update(c, batch, norm, discount=0.5, learning_rate=1e-2, tau=0.05, active=True)

    critic, _ = jax.lax.scan(body, critic, None, length=1500)
    np.testing.assert_allclose(np.asarray(dg.critic_value(critic, batch.obs)), 2.0, atol=0.05)


def _critic_stage_state(stage: int):
    critic = dg.critic_init(jax.random.PRNGKey(17), OBS, (16, 16))
    model = dynamics.DynamicsState(params=None, opt_state=None, normaliser=_normaliser(), num_fits=jnp.ones((), jnp.int32))
    return TrainState(policy=None, obs_norm=None, baseline=None, trpo_state=None, model=model, buffer=None,
                      key=None, stage=jnp.asarray(stage, jnp.int32), env_steps=None, critic=critic)


def test_critic_is_frozen_from_the_set_stage_on_and_dg_weighs_in_only_then():
    config = cfg.Config(dg_coef=(1e-3,), dg_critic_stages=3)
    setup = Setup(config, spec=config.spec, env=None, optimizer=None, policy_config=None,
                  dyn_config=None, fit_steps=0, use_dg=config.uses_discrepancy)
    hp = cfg.stack_hparams(cfg.sweep_runs(config))
    hp = jax.tree_util.tree_map(lambda x: x[0], hp)
    batch = _td_batch(jax.random.PRNGKey(18))
    model, norm, real, _ = _exact_model_case()
    wrong = jax.tree_util.tree_map(lambda x: x + 0.05, model)
    per_member = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), real)
    for stage in range(5):
        state = _critic_stage_state(stage)
        new, m = policy_phases.train_critic(setup, state, hp, batch, {})
        frozen = stage >= 3
        same = all(bool(jnp.all(a == b)) for a, b in zip(jax.tree_util.tree_leaves(new.critic), jax.tree_util.tree_leaves(state.critic)))
        assert same == frozen, stage
        assert np.isfinite(float(m["dg_critic_loss"]))
        extra = phases.dg_extra_loss(setup, state, hp)(wrong, norm, per_member)
        assert (float(extra) > 0) == frozen, stage  # "after 3 stages, we fix the critic ... and add the loss"
    assert phases.dg_extra_loss(setup._replace(use_dg=False), state, hp) is None


# --- the command line, smoke preset -------------------------------------------------------------------

_FAST = ("--preset", "smoke", "--no-progress", "--seeds", "0")


def _finite_rows(rows):
    for r in rows:
        for key, v in r.items():
            if isinstance(v, float):
                assert math.isfinite(v), (r["stage"], key)


def test_olbo_warm_starts_as_l1_mb_trpo_then_trains_policy_and_model_jointly(smoke_run):
    # the options of the session's shared L1-MB-TRPO smoke run, with OLBO for the algorithm
    rows, l1 = metrics(smoke_run("olbo")), metrics(smoke_run("l1-mb-trpo"))
    assert [r["stage"] for r in rows] == [0, 1]  # smoke: warm start 1 stage, then the joint phase
    _finite_rows(rows)
    warm, joint = rows
    assert set(warm) == set(joint)  # every stage writes the same metrics
    # the warm-start stage is L1-MB-TRPO's (the same data and model; the policy to float rounding)
    assert warm["train_return"] == l1[0]["train_return"] and warm["model_train_loss"] == l1[0]["model_train_loss"]
    for key in ("imagined_return", "trpo_kl", "eval_return"):
        assert warm[key] == pytest.approx(l1[0][key], rel=1e-4, abs=1e-6), key
    assert warm["olbo_joint"] == 0.0 and warm["olbo_model_kl"] == 0.0 and warm["olbo_model_std"] == pytest.approx(0.1)
    # the joint phase: TRPO moved the model's distribution, within the joint radius, and the L1 steps ran
    assert joint["olbo_joint"] == 1.0 and joint["trpo_accepted"] > 0
    assert joint["olbo_model_kl"] > 0 and joint["olbo_model_loss"] > 0
    assert 0 < joint["trpo_kl"] <= joint["max_kl"] * (1 + 1e-5)
    assert joint["trpo_kl"] == pytest.approx(joint["olbo_policy_kl"] + joint["olbo_model_kl"], rel=1e-3, abs=1e-7)
    assert_pinned("smoke-swimmer-olbo", rows)


def test_l1_mb_trpo_with_the_discrepancy_loss_on_noisy_halfcheetah(tmp_path):
    out = tmp_path / "dg"
    # the max term at its weight of eq. (4.8) and without it (run 1), one program
    proc = olbo("train", "--env", "noisy-halfcheetah", "--algo", "l1-mb-trpo", *_FAST, "--dg-coef", "1e-3",
                "--dg-max-weight", "1", "0", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = sorted(metrics(out), key=lambda r: (r["run"], r["stage"]))
    assert [(r["run"], r["stage"], r["dg_max_weight"]) for r in rows] == [(0, 0, 1.0), (0, 1, 1.0), (1, 0, 0.0), (1, 1, 0.0)]
    _finite_rows(rows)
    # before D^G joins the loss the two runs are one; after, the weight changes the model's fit
    assert rows[0]["model_train_loss"] == pytest.approx(rows[2]["model_train_loss"], rel=1e-6)
    assert rows[1]["model_train_loss"] != pytest.approx(rows[3]["model_train_loss"], rel=1e-6)
    for r in rows:
        assert r["dg_coef"] == 1e-3
        for key in ("dg_eps1", "dg_eps_max", "dg_bound", "norm_bound", "dg_critic_loss"):
            assert r[key] > 0, key
        kappa = r["discount"] / (1 - r["discount"])  # eq. (4.8), member means of linear terms
        assert r["dg_bound"] == pytest.approx(kappa * r["dg_eps1"] + kappa**2 * r["kl_radius"] * r["dg_eps_max"], rel=1e-4)
        assert r["dg_eps_max"] >= r["dg_eps1"]
    assert_pinned("noisy-halfcheetah-l1-dg", rows)
    # smoke: the critic trains in stage 0 and is frozen after it; the loss term weighs in from stage 1
    assert [r["dg_active"] for r in rows] == [0.0, 1.0, 0.0, 1.0]


def test_a_sweep_s_shared_stage_counter_keeps_olbo_s_phase_choice_a_branch():
    """Under vmap a batched predicate turns ``lax.cond`` into both branches and a select; the sweep passes
    the stage counter unbatched, so only the warm-up or the joint phase runs (traced, not compiled)."""
    from olbo_jax.sweep import Sweep

    config = cfg.make_config("halfcheetah", "olbo", "smoke", seeds=(0, 1))
    sweep = Sweep(config)
    state = sweep.abstract_state()
    shared = jax.make_jaxpr(jax.vmap(sweep.stage.policy, in_axes=(0, 0, None)))(state, sweep.hparams, jnp.int32(0))
    batched = jax.make_jaxpr(jax.vmap(sweep.stage.policy))(state, sweep.hparams)
    assert "cond" in {e.primitive.name for e in shared.jaxpr.eqns}
    assert "cond" not in {e.primitive.name for e in batched.jaxpr.eqns}
