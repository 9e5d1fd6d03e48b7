"""MF-TRPO's policy phase learns on a tiny point-mass task and plugs into the MJX swimmer."""

import jax
import jax.numpy as jnp
import numpy as np

from olbo_jax import config as cfg
from olbo_jax import policy as pol
from olbo_jax import stage

from conftest import compiled_env
from point_mass import PointMass


def _mf_stage(env, episodes: int, episode_length: int, preset: str = "paper", **overrides):
    """MF-TRPO's stage on ``env``: TRPO batches of ``episodes`` real episodes, one batch a policy phase; and
    the first run's hyperparameters."""
    config = cfg.make_config("swimmer", "mf-trpo", preset, episode_length=episode_length, episodes_per_stage=episodes,
                             trpo_batch_size=episodes * episode_length, **overrides)
    assert config.mf_episodes_per_iter == episodes and config.mf_iters_per_stage == 1
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    return stage.make_stage(config, env), hp


def test_mf_trpo_improves_the_point_mass_return():
    # A zero-mean policy with std 1 scores about -22 over 20 steps; the optimum is about -7. With 400
    # samples per iteration and the paper's radius 0.01, rllab's TRPO gets to about -13 in 10 iterations.
    built, hp = _mf_stage(PointMass(episode_length=20), episodes=20, episode_length=20)  # 400 samples
    policy_phase = jax.jit(built.policy)
    state = built.init(jax.random.PRNGKey(0))
    returns, accepted = [], []
    compiled_before = policy_phase._cache_size()
    for _ in range(10):
        state, metrics = policy_phase(state, hp)
        returns.append(float(metrics["train_return"]))
        accepted.append(bool(metrics["trpo_accepted"]))
        assert float(metrics["trpo_kl"]) <= 0.01
    assert policy_phase._cache_size() == compiled_before + 1  # ten calls, one compile
    assert int(state.env_steps) == 4000 and int(state.trpo_state.count) == 10
    assert sum(accepted) >= 8
    assert np.mean(returns[-2:]) > returns[0] + 4.0, returns


def test_default_batch_is_4000_samples_of_swimmer_and_a_stage_spends_the_model_based_budget():
    config = cfg.make_config("swimmer", "mf-trpo")
    assert config.mf_episodes_per_iter * config.episode_length == 4000  # 20 episodes of 200 steps (E.4.3)
    assert config.mf_iters_per_stage == 3  # 60 episodes a stage (E.4.1)
    assert config.steps_per_stage == cfg.make_config("swimmer", "l1-mb-trpo").steps_per_stage == 12000


def test_mf_trpo_runs_on_the_mjx_swimmer():
    env = compiled_env("swimmer").env  # shared with the other tests; the horizon is the config's
    built, hp = _mf_stage(env, episodes=4, episode_length=20, preset="smoke", cg_iters=10, max_backtracks=15)
    policy_phase = jax.jit(built.policy)
    state0 = built.init(jax.random.PRNGKey(0))
    state, metrics = policy_phase(state0, hp)
    state, metrics = policy_phase(state, hp)
    for k, v in metrics.items():
        assert np.isfinite(np.asarray(v)).all(), k
    assert bool(metrics["finite_policy"]) and int(metrics["physics_unstable"]) == 0
    assert float(metrics["trpo_accepted"]) == 1.0 and float(metrics["trpo_kl"]) <= 0.01
    assert state.policy.layers[0][0].shape == (env.observation_size, 16)
    assert int(state.obs_norm.count) == 2 * 4 * 20  # each real batch updates the normaliser
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.abs(a - b).max()), state.policy, state0.policy)
    assert max(jax.tree_util.tree_leaves(moved)) > 0
    # the baseline was fitted: it predicts something other than rllab's initial zero
    assert float(jnp.abs(state.baseline).max()) > 0
    assert state.baseline.shape == (pol.num_baseline_features(env.observation_size),)
