"""Sweeps: one compiled program for seeds x hyperparameters, the same curves as separate runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from olbo_jax import config as cfg
from olbo_jax.sweep import Sweep, devices_for

from helpers import SMOKE, _must_hold, metrics, olbo, shared_sweep, without_times


def _train(algo="l1-mb-trpo", **overrides):
    """Metrics ``[stage] -> {name: [R]}`` of an in-process smoke sweep on swimmer (L1-MB-TRPO)."""
    config = cfg.make_config("swimmer", algo, "smoke", **overrides)
    sweep = shared_sweep(config)
    state, out = sweep.init(), []
    for _ in range(config.stages):
        state, m, _ = sweep.run_stage(state)
        out.append(m)
    return sweep, out


# Runs of one program are bit-reproducible (the resume and reproducibility tests check that). A run
# inside a vmapped sweep and the same run alone are two programs whose batched matmuls round differently
# (~1 ulp: the first real returns differ in the 7th digit), and training amplifies that as it amplifies
# any perturbation: after a few TRPO steps on a smoke-sized model the returns of the two drift apart by
# as much as two seeds differ. So what is compared is what precedes the amplification: the first
# stage's real data and the model fitted on it, to 1e-4 (other seeds or values differ in the first
# digits), and the step count of every stage.
_ROUNDING = ("train_return", "model_holdout_loss_before", "model_train_loss", "model_holdout_loss")


def _assert_same_run(sweep_metrics, r, alone_metrics):
    for key in _ROUNDING:
        np.testing.assert_allclose(sweep_metrics[0][key][r], alone_metrics[0][key][0], rtol=1e-4, err_msg=key)
    for stage in range(len(alone_metrics)):
        assert sweep_metrics[stage]["env_steps"][r] == alone_metrics[stage]["env_steps"][0]


def test_a_seed_in_a_sweep_gets_the_curve_it_gets_alone():
    # two runs: the same program as the hyperparameter test's, compiled once
    sweep, many = _train(seeds=(0, 1))
    assert [r["seed"] for r in sweep.runs] == [0, 1]
    _, alone = _train(seeds=(1,))
    _assert_same_run(many, 1, alone)
    # and the seeds really differ, by far more than the tolerance
    assert abs(many[0]["train_return"][0] - many[0]["train_return"][1]) > 1e-2 * abs(many[0]["train_return"][1])


def test_a_hyperparameter_list_gives_each_value_its_own_run():
    sweep, both = _train(model_lr=(1e-3, 3e-3))
    assert [r["model_lr"] for r in sweep.runs] == [1e-3, 3e-3]
    _, alone = _train(model_lr=(3e-3,))
    _assert_same_run(both, 1, alone)
    # the collected data is the same (same seed), the fitted models are not
    assert both[0]["train_return"][0] == both[0]["train_return"][1]
    assert abs(both[0]["model_train_loss"][0] - both[0]["model_train_loss"][1]) > 1e-4


def test_a_stage_compiles_once():
    sweep = shared_sweep(cfg.make_config("swimmer", "l1-mb-trpo", "smoke"))
    state = sweep.init()
    for _ in range(2):
        state, _, _ = sweep.run_stage(state)
    assert all(sweep._programs[name]._cache_size() == 1 for name in sweep.stage.phase_names)


def test_devices_used_divide_the_sweep():
    import jax

    devs = [jax.devices()[0]] * 4  # only the count matters here
    assert len(devices_for(4, devs)) == 4
    assert len(devices_for(6, devs)) == 3
    assert len(devices_for(5, devs)) == 1


def test_four_host_devices_give_the_curves_of_one(tmp_path, smoke_run):
    """Seeds 0-3 sharded one per device over 4 CPU devices = each seed alone on one device."""
    out = tmp_path / "sharded"
    proc = olbo(
        "train", *SMOKE, "--algo", "l1-mb-trpo", "--seeds", "3", "2", "1", "0", "--out", str(out),
        env={"XLA_FLAGS": "--xla_force_host_platform_device_count=4"},
    )
    assert proc.returncode == 0, proc.stderr
    assert "4 run(s) on 4 cpu device(s)" in proc.stderr
    assert len(json.loads((out / "config.json").read_text())["devices"]) == 4
    sharded = without_times(metrics(out))
    alone = without_times(metrics(smoke_run("l1-mb-trpo")))  # seed 0 alone, on one device
    # each device runs a batch of one run; the partitioned program rounds a little differently from the
    # unsharded one, so (as above) the first stage's data and model agree to float rounding. Seed 0 is
    # the sweep's last run, on the last device
    mine = [r for r in sharded if r["seed"] == 0]
    assert {r["run"] for r in mine} == {3}
    assert [r["stage"] for r in mine] == [a["stage"] for a in alone]
    assert [r["env_steps"] for r in mine] == [a["env_steps"] for a in alone]
    for key in _ROUNDING:
        assert mine[0][key] == pytest.approx(alone[0][key], rel=1e-4), key
    # and every later row is what a correct run gives, as on another CPU (docs/usage.md, What agrees with what)
    for got, want in zip(mine, alone):
        _must_hold("sharded", {**got, "run": want["run"]}, want)
    others = [r for r in sharded if r["seed"] != 0 and r["stage"] == 0]
    assert all(abs(o["train_return"] - alone[0]["train_return"]) > 1e-3 for o in others)


def test_mb_trpo_trains_each_model_loss_as_its_own_baseline_in_one_program():
    sweep, both = _train("mb-trpo", seeds=(1,), model_loss=("l1", "mse"))
    assert [(r["model_loss"], r["seed"]) for r in sweep.runs] == [("l1", 1), ("mse", 1)]
    _, alone = _train(seeds=(1,))  # l1-mb-trpo, seed 1: the first test's program
    _assert_same_run(both, 0, alone)
    # the same first data, a different loss: the mse run's model losses are not the l1 run's
    assert both[0]["train_return"][0] == both[0]["train_return"][1]
    assert abs(both[0]["model_train_loss"][1] - both[0]["model_train_loss"][0]) > 1e-2 * both[0]["model_train_loss"][0]


def test_an_mb_trpo_run_is_plotted_under_its_loss_s_baseline(tmp_path):
    from olbo_jax import plot

    config = cfg.make_config("swimmer", "mb-trpo", "smoke", seeds=(0, 1), model_loss=("l2", "mse"))
    (tmp_path / "config.json").write_text(json.dumps({"config": config.to_json(), "sweepable": list(cfg.SWEEPABLE)}))
    rows = [{**r, "stage": k, "env_steps": 80 * (k + 1), "eval_return": float(r["run"] + k)}
            for k in range(2) for r in cfg.sweep_runs(config)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    curves = plot.curves([tmp_path])
    assert sorted(curves) == ["l2-mb-trpo (swimmer)", "mse-mb-trpo (swimmer)"]
    x, mean, _, n = curves["mse-mb-trpo (swimmer)"]
    assert n == 2 and list(x) == [80, 160] and list(mean) == [2.5, 3.5]


def test_eval_with_collect_evaluates_the_stage_start_policy_in_the_collection_scan():
    """The fused collection feeds the buffer what the plain one does and evaluates the policy it starts from."""
    import jax

    from olbo_jax import phases, rollout

    off = shared_sweep(cfg.make_config("swimmer", "l1-mb-trpo", "smoke"))
    on = Sweep(cfg.make_config("swimmer", "l1-mb-trpo", "smoke", eval_with_collect=True))
    start = on.init()
    plain, _ = off.run_phase("collect", off.init(), 0)
    fused, m = on.run_phase("collect", start, 0)
    # the first N episodes are the plain collection's (a batch of N + E rounds the physics ~1e-6 apart)
    for x, y in zip(jax.tree_util.tree_leaves((fused.buffer, fused.obs_norm)), jax.tree_util.tree_leaves((plain.buffer, plain.obs_norm))):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    assert int(fused.buffer.count[0]) == int(plain.buffer.count[0]) == 4 * 20
    assert int(fused.env_steps[0]) == int(plain.env_steps[0]) == 4 * 20
    np.testing.assert_array_equal(fused.key, plain.key)  # the PRNG stream is the flag-off one
    # eval_return: E = 2 mean-action episodes of the initial policy, the key folded out of the collection's
    config = on.config
    policy, norm = jax.tree_util.tree_map(lambda x: x[0], (start.policy, start.obs_norm))
    key = jax.random.fold_in(jax.random.split(start.key[0])[1], 1)
    alone = jax.jit(rollout.collect, static_argnames=("env", "policy_fn", "num_episodes", "episode_length"))(
        on.env, phases.mean_policy, (policy, norm), key, num_episodes=config.eval_episodes,
        episode_length=config.episode_length, ou_sigma=0.0,
    )
    assert np.isfinite(m["eval_return"][0])
    np.testing.assert_allclose(m["eval_return"][0], rollout.episode_returns(alone).mean(), rtol=1e-5)
    assert abs(m["eval_return"][0] - m["train_return"][0]) > 1e-3  # not the exploration episodes' return
    # eval_env_steps: the real steps the evaluated policy was trained on, env_steps before the collection
    assert int(m["eval_env_steps"][0]) == 0
    _, m2 = on.run_phase("collect", fused, 0)
    assert int(m2["eval_env_steps"][0]) == 4 * 20
    # phase 4 runs no episodes then: its metrics have no eval_return
    _, m4 = on.run_phase("eval", fused, 0)
    assert "eval_return" not in m4 and int(m4["env_steps"][0]) == 4 * 20
