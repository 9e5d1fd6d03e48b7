"""A trained policy out of its run folder: loaded, evaluated, exported, rendered, run in Gymnasium.

The runs are conftest's shared smoke runs (swimmer, seed 0, 2 stages, one per algorithm), which
tests/test_train_cli.py trains anyway. References: orbax's restore of the whole checkpoint for what
``load_policy`` reads; ``olbo_jax.envs.make(physics="mujoco")`` for the Gymnasium envs; the JAX policy for
the numpy forward pass of docs/usage.md; ``olbo eval``'s returns for Gymnasium's vector env's.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import warnings
from pathlib import Path

import gymnasium
from gymnasium.utils.env_checker import check_env
import imageio.v3 as iio
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

import olbo_jax
import olbo_jax.gym  # registers the Gymnasium ids
from olbo_jax import algorithms, cli, envs, policy_io, render
from olbo_jax.runlog import RunDirError

from helpers import metrics

ONE_LOSS = [a for a in algorithms.names() if not algorithms.get(a).losses_from_config]
USAGE = Path(__file__).resolve().parent.parent / "docs" / "usage.md"


def _saved(run_dir: Path, stage: int) -> dict:
    """The whole saved state of checkpoint ``stage``, as orbax restores it with no structure given."""
    return ocp.StandardCheckpointer().restore(run_dir.absolute() / "checkpoints" / str(stage) / "default")


@pytest.mark.parametrize("algo", ONE_LOSS)
def test_load_policy_reads_the_policy_of_every_algorithm(smoke_run, algo):
    run_dir = smoke_run(algo)
    policy = olbo_jax.load_policy(run_dir, seed=0)
    assert (policy.env, policy.config.algo, policy.seed, policy.stage) == ("swimmer", algo, 0, 2)
    assert policy.env_steps == metrics(run_dir)[-1]["env_steps"]
    saved = _saved(run_dir, 2)
    for (w, b), (w_saved, b_saved) in zip(policy.params.layers, saved["policy"]["layers"], strict=True):
        np.testing.assert_array_equal(w, w_saved[0])
        np.testing.assert_array_equal(b, b_saved[0])
    np.testing.assert_array_equal(policy.obs_norm.mean, saved["obs_norm"]["mean"][0])
    obs = np.ones((3, envs.make("swimmer", physics="mujoco").observation_size), np.float32)
    mean = jax.jit(policy.act)(obs)
    assert mean.shape == (3, 2) and np.all(np.isfinite(mean))
    assert not np.allclose(policy.act(obs, jax.random.PRNGKey(0)), mean)  # a key samples the Gaussian
    older = olbo_jax.load_policy(run_dir, seed=0, stage=1)
    assert older.stage == 1 and not np.array_equal(older.params.layers[0][0], policy.params.layers[0][0])


def test_only_the_policy_entries_are_read(smoke_run):
    from olbo_jax import checkpoint

    stage, entries = checkpoint.restore_entries(smoke_run("l1-mb-trpo") / "checkpoints", ("policy", "obs_norm"))
    assert stage == 2 and set(entries) == {"policy", "obs_norm"}  # no buffer, no model


def test_a_damaged_newest_checkpoint_falls_back_to_the_older_one(smoke_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(smoke_run("l1-mb-trpo"), run_dir)
    for f in (run_dir / "checkpoints" / "2" / "default").rglob("*"):
        if f.is_file() and f.name not in ("commit_success.txt",):
            f.write_bytes(b"")  # a torn write
    assert olbo_jax.load_policy(run_dir, seed=0).stage == 1
    assert "checkpoint 2" in capsys.readouterr().err


def test_a_warp_run_loads_and_evaluates_without_warp(smoke_run, tmp_path):
    run_dir = tmp_path / "warp-run"
    shutil.copytree(smoke_run("l1-mb-trpo"), run_dir)
    meta = json.loads((run_dir / "config.json").read_text())
    meta["config"]["physics"] = "warp"  # what a run on a GPU writes
    (run_dir / "config.json").write_text(json.dumps(meta))
    policy = olbo_jax.load_policy(run_dir, seed=0)
    assert policy.config.physics == "warp"
    if envs.physics.warp_unavailable():
        assert "warp" not in sys.modules
        assert policy_io.eval_physics(policy.config) == "mujoco"
        assert np.isfinite(policy_io.evaluate(policy, episodes=2)).all()


def test_selecting_runs(smoke_run):
    run_dir = smoke_run("l1-mb-trpo")
    with pytest.raises(RunDirError, match="no run .* has seed=3; its runs: seed=0"):
        olbo_jax.load_policy(run_dir, seed=3)
    with pytest.raises(RunDirError, match="unknown run selector"):
        olbo_jax.load_policy(run_dir, learning_rate=1.0)
    with pytest.raises(RunDirError, match="no checkpoint after 5 stages"):
        olbo_jax.load_policy(run_dir, seed=0, stage=5)
    assert olbo_jax.load_policy(run_dir, max_kl=0.01).seed == 0  # a hyperparameter selects too


def _docs_block(marker: str) -> str:
    match = re.search(rf"<!-- {marker} -->\n```python\n(.*?)```", USAGE.read_text(), re.S)
    assert match, f"docs/usage.md lacks the {marker} block"
    return match.group(1)


def test_the_exported_arrays_and_the_documented_numpy_forward_pass_are_the_policy(smoke_run, tmp_path):
    policy = olbo_jax.load_policy(smoke_run("l1-mb-trpo"), seed=0)
    path = policy_io.export_npz(policy, tmp_path / "policy.npz")
    with pytest.raises(RunDirError, match="exists"):
        policy_io.export_npz(policy, path)
    obs = np.random.default_rng(0).normal(size=(64, policy.obs_norm.mean.shape[0])).astype(np.float32) * 3
    scope = {"np": np}
    exec(_docs_block("example:numpy-forward"), scope)  # defines act(obs) from np.load("policy.npz")
    got = scope["load"](path)(obs)
    np.testing.assert_allclose(got, np.asarray(jax.jit(policy.act)(obs)), rtol=0, atol=1e-6)
    with np.load(path) as arrays:
        assert str(arrays["env"]) == "swimmer" and int(arrays["stage"]) == 2


# --- Gymnasium -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", sorted(olbo_jax.gym.IDS))
def test_gymnasium_env_is_the_task(env_id):
    """Steps gymnasium.make(id) and envs.make(name, physics="mujoco") with the same actions (some outside
    [-1, 1]): the same observations and rewards to the bit, truncated at max_episode_steps."""
    name = olbo_jax.gym.IDS[env_id]
    env = envs.make(name, physics="mujoco")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    gym_env = gymnasium.make(env_id, max_episode_steps=12)
    actions = np.random.default_rng(1).uniform(-1.3, 1.3, (12, env.action_size)).astype(np.float32)
    for seed in (0, 7):
        state = reset(jax.random.PRNGKey(seed))
        obs, _ = gym_env.reset(seed=seed)
        np.testing.assert_array_equal(obs, state.obs)
        for t, action in enumerate(actions):
            state = step(state, action)
            obs, reward, terminated, truncated, _ = gym_env.step(action)
            np.testing.assert_array_equal(obs, state.obs)
            assert reward == float(state.reward)
            assert not terminated and truncated == (t == len(actions) - 1)


@pytest.mark.parametrize("env_id", sorted(olbo_jax.gym.IDS))
def test_gymnasium_env_checker_passes(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array", width=64, height=48)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings
        # but for this advice: observations (velocities) are unbounded, as gymnasium's own MuJoCo envs declare
        warnings.filterwarnings("ignore", message=".*space (minimum|maximum) value is -?infinity")
        check_env(env.unwrapped)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


def test_the_policy_returns_in_gymnasium_what_olbo_eval_reports(smoke_run, capsys):
    """Gymnasium's vector env of the task, the policy acting on its batch of observations, from
    reset(seed=5) (episodes 5, 6, 7): the returns of ``olbo eval --episodes 3 --episode-seed 5``."""
    run_dir = smoke_run("l1-mb-trpo")
    assert cli.main(["eval", str(run_dir), "--episodes", "3", "--episode-seed", "5", "--physics", "mujoco", "--json"]) == 0
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    policy = olbo_jax.load_policy(run_dir, seed=0)
    vec = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make("olbo_jax/Swimmer-v0")] * 3)
    obs, _ = vec.reset(seed=5)
    act = jax.jit(policy.act)
    returns = np.zeros(3)
    for _ in range(policy.config.episode_length):
        obs, reward, _, _, _ = vec.step(np.asarray(act(obs)))
        returns += reward
    np.testing.assert_allclose(returns, row["returns"], rtol=1e-5)
    assert row["eval_return"] == pytest.approx(returns.mean(), rel=1e-5)


# --- the command line ----------------------------------------------------------------------------------


def test_olbo_eval_prints_a_table(smoke_run, capsys):
    run_dir = smoke_run("l1-mb-trpo")
    assert cli.main(["eval", str(run_dir), "--episodes", "2"]) == 0
    head, row = capsys.readouterr().out.splitlines()
    assert head.split() == ["run", "seed", "stage", "env_steps", "physics", "episodes", "return"]
    mean = policy_io.evaluate(olbo_jax.load_policy(run_dir, seed=0), episodes=2).mean()
    assert row.split()[:6] == ["0", "0", "2", "160", policy_io.eval_physics(olbo_jax.load_policy(run_dir).config), "2"]
    assert row.split()[6] == f"{mean:.2f}"


@pytest.mark.parametrize("argv, message", [
    (["eval", "{tmp}/nothing"], "does not exist"),
    (["eval", "{run}", "--seed", "9"], "has seed=9"),
    (["eval", "{run}", "--stage", "7"], "no checkpoint after 7 stages"),
    (["eval", "{run}", "--physics", "bogus"], "unknown engine"),
    (["eval", "{run}", "--episodes", "0"], "positive integer"),
    (["export", "{run}", "--output", "{tmp}/exists.npz"], "exists; pass --force"),
    (["export", "{run}", "--output", "{tmp}/no/such/folder/p.npz"], "does not exist"),
    (["render", "{run}", "--output", "{tmp}/video.avi"], "must end in .mp4 or .gif"),
    (["render", "{run}", "--output", "{tmp}/exists.npz.gif", "--seconds", "0"], "positive"),
])
def test_bad_input_is_one_line_and_status_2(smoke_run, tmp_path, capsys, argv, message):
    (tmp_path / "exists.npz").write_bytes(b"the user's file")
    argv = [a.format(tmp=tmp_path, run=smoke_run("l1-mb-trpo")) for a in argv]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert len(captured.err.strip().splitlines()) == 1 and message in captured.err, captured.err
    assert (tmp_path / "exists.npz").read_bytes() == b"the user's file"


def test_olbo_export_and_force(smoke_run, tmp_path, capsys):
    out = tmp_path / "policy.npz"
    out.write_bytes(b"old")
    assert cli.main(["export", str(smoke_run("mf-trpo")), "--output", str(out), "--force"]) == 0
    with np.load(out) as arrays:
        assert str(arrays["algo"]) == "mf-trpo" and int(arrays["num_layers"]) == 3


# --- videos --------------------------------------------------------------------------------------------


def test_olbo_render_writes_a_video_of_the_policy(smoke_run, tmp_path, capsys):
    """0.4 s of swimmer (env steps of 0.04 s): the start and 10 steps, 11 frames, in both formats."""
    run_dir = smoke_run("l1-mb-trpo")
    for name in ("swimmer.gif", "swimmer.mp4"):
        out = tmp_path / name
        assert cli.main(["render", str(run_dir), "--output", str(out), "--seconds", "0.4", "--width", "160",
                         "--height", "120"]) == 0, capsys.readouterr().err
        frames = iio.imread(out, index=None)
        assert frames.shape[:3] == (11, 120, 160)
        assert frames[0].std() > 10  # a scene, not a blank buffer
        assert np.abs(frames[0].astype(float) - frames[-1]).mean() > 0.5  # the swimmer moved
    assert cli.main(["render", str(run_dir), "--output", str(out), "--seconds", "0.4"]) == 2
    assert "exists" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_render_without_opengl_names_what_to_install(smoke_run, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render, "BACKENDS", ("no_such_backend",))
    assert cli.main(["render", str(smoke_run("l1-mb-trpo")), "--output", str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "apt-get install libegl1" in err, err
    assert not list(tmp_path.iterdir())
