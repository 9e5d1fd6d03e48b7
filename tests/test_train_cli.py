"""``olbo train`` end to end on the smoke preset: every algorithm, the files, resume, refusals."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import pytest

from olbo_jax import algorithms
from olbo_jax.config import ALGOS, SWEEPABLE

from helpers import SMOKE, assert_pinned, metrics, olbo, without_times

# every registered algorithm: those of one model loss (or none) train the shared smoke run; those that take
# their losses from --model-loss train two in one run
ONE_LOSS = [a for a in algorithms.names() if not algorithms.get(a).losses_from_config]
SEVERAL_LOSSES = [a for a in algorithms.names() if algorithms.get(a).losses_from_config]


def _pinned(name: str, algo: str, rows: list[dict]) -> None:
    """The built-in algorithms' metrics are pinned to the bit; one registered since has no pinned file."""
    if algo in ALGOS:
        assert_pinned(name, rows)


REQUIRED = {
    "seed": int, "stage": int, "run": int, "env_steps": int, "eval_return": float, "train_return": float,
    "trpo_kl": float, "trpo_surrogate_gain": float, "trpo_accepted": float, "time_stage": float,
    "time_collect": float, "time_model": float, "time_policy": float, "time_eval": float,
}
MODEL_KEYS = {"model_train_loss": float, "model_holdout_loss": float, "imagined_return": float,
              "imagined_return_median": float, "imagined_obs_zmax": float}


@pytest.mark.parametrize("algo", ONE_LOSS)
def test_each_algorithm_trains_and_writes_its_files(smoke_run, algo):
    out = smoke_run(algo)
    meta = json.loads((out / "config.json").read_text())
    assert meta["config"]["algo"] == algo and meta["config"]["env"] == "swimmer"
    assert set(meta["versions"]) >= {"jax", "mujoco", "olbo_jax"}
    assert meta["host"]["cpu"] and meta["host"]["cpu_count"] >= 1
    assert meta["devices"]
    rows = metrics(out)
    assert [r["stage"] for r in rows] == [0, 1]
    schema = dict(REQUIRED, **(MODEL_KEYS if algorithms.get(algo).model else {}))
    for r in rows:
        for key, typ in schema.items():
            assert isinstance(r[key], typ), (key, r.get(key))
        for name in SWEEPABLE:
            assert isinstance(r[name], float)
    steps = [r["env_steps"] for r in rows]
    assert steps[0] > 0 and steps[1] == 2 * steps[0]  # every stage spends the same real budget
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["1", "2"]
    _pinned(f"smoke-swimmer-{algo}", algo, rows)


@pytest.mark.parametrize("algo", SEVERAL_LOSSES)
def test_mb_trpo_trains_several_model_losses_in_one_run(tmp_path, algo):
    out = tmp_path / "run"
    proc = olbo("train", *SMOKE, "--algo", algo, "--model-loss", "l1", "mse", "--seeds", "0", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = metrics(out)
    assert [(r["stage"], r["model_loss"], r["seed"]) for r in rows] == [(0, "l1", 0), (0, "mse", 0), (1, "l1", 0), (1, "mse", 0)]
    assert rows[0]["train_return"] == rows[1]["train_return"]  # one seed: the same first data
    assert rows[0]["model_train_loss"] != rows[1]["model_train_loss"]
    _pinned(f"smoke-swimmer-{algo}-l1-mse", algo, rows)
    # each loss's policy loads on its own (olbo_jax.policy_io); the seed alone names both
    from olbo_jax import policy_io
    from olbo_jax.runlog import RunDirError

    assert [p.run["model_loss"] for p in policy_io.load_policies(out, seed=0)] == ["l1", "mse"]
    assert policy_io.load_policy(out, model_loss="mse").run["run"] == 1
    with pytest.raises(RunDirError, match="2 runs .* match"):
        policy_io.load_policy(out, seed=0)


def test_model_based_budget_is_the_papers(smoke_run):
    rows = metrics(smoke_run("l1-mb-trpo"))
    assert rows[0]["env_steps"] == 4 * 20  # smoke: 4 episodes of 20 steps a stage


def test_resume_after_a_stop_equals_the_uninterrupted_run(smoke_run, tmp_path):
    full = smoke_run("l1-mb-trpo")
    out = tmp_path / "run"
    assert olbo("train", *SMOKE, "--algo", "l1-mb-trpo", "--stages", "1", "--out", str(out)).returncode == 0
    assert len(metrics(out)) == 1
    proc = olbo("train", *SMOKE, "--algo", "l1-mb-trpo", "--stages", "2", "--out", str(out), "--resume")
    assert proc.returncode == 0, proc.stderr
    assert "resuming after stage 1" in proc.stderr
    assert without_times(metrics(out)) == without_times(metrics(full))  # bit for bit on a CPU


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_folder_holding_a_run_is_refused_without_resume(smoke_run):
    out = smoke_run("l1-mb-trpo")
    before = _digest(out)
    proc = olbo("train", *SMOKE, "--algo", "l1-mb-trpo", "--out", str(out))
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "already holds a run" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert _digest(out) == before


@pytest.mark.parametrize(
    "args, message",
    [
        (("--env", "ant"), "unknown env 'ant'"),
        (("--algo", "ppo"), "unknown algorithm 'ppo'"),
        (("--preset", "huge"), "unknown preset 'huge'"),
        (("--stages", "-1"), "positive integer"),
        (("--episodes-per-stage", "0"), "episodes-per-stage: must be positive"),
        (("--max-kl", "abc"), "expected a number"),
        (("--discount", "1.5"), "discount: must be in (0, 1)"),
        (("--max-kl", "0"), "max-kl: must be > 0"),
        (("--algo", "mb-trpo"), "model-loss: mb-trpo needs one or more of mse, l2, l1"),
        (("--algo", "mb-trpo", "--model-loss", "l1", "huber"), "model-loss: one of mse, l2, l1, got 'huber'"),
        (("--model-loss", "l2"), "model-loss: only mb-trpo takes it"),
        (("--algo", "mf-trpo", "--eval-with-collect"), "eval-with-collect: mf-trpo has no collection phase"),
        (("--eval-with-collect", "maybe"), "expected true or false, got 'maybe'"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    """``cli.main`` in this process (a traceback would fail the test as an exception); the process
    boundary (the exit status a shell sees) is checked once, below."""
    from olbo_jax import cli

    out = tmp_path / "run"
    base = ["train", "--env", "swimmer", "--preset", "smoke", "--out", str(out)]
    code = cli.main([*base, *args])  # returns 2: a SystemExit (argparse's own error path) fails the test
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_bad_input_exits_2_from_the_shell(tmp_path):
    out = tmp_path / "run"
    proc = olbo("train", "--env", "ant", "--preset", "smoke", "--out", str(out), process=True)
    assert proc.returncode == 2, proc.stderr
    assert "unknown env 'ant'" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert not out.exists()


def test_resume_with_nothing_to_resume(tmp_path):
    proc = olbo("train", *SMOKE, "--algo", "l1-mb-trpo", "--out", str(tmp_path / "none"), "--resume")
    assert proc.returncode == 2 and "holds no run to resume" in proc.stderr


def test_resume_that_contradicts_the_checkpoint_names_the_field(smoke_run):
    out = smoke_run("l1-mb-trpo")
    proc = olbo("train", *SMOKE, "--algo", "l2-mb-trpo", "--out", str(out), "--resume")
    assert proc.returncode == 2
    assert "algo is 'l1-mb-trpo' in the checkpoint" in proc.stderr


def test_help_lists_every_option_with_its_default():
    proc = olbo("train", "--help")
    assert proc.returncode == 0
    for option in ("--env", "--algo", "--preset", "--seeds", "--stages", "--out", "--resume", "--model-lr", "--max-kl",
                   "--episodes-per-stage", "--trpo-iters-per-stage", "--ensemble-size"):
        assert option in proc.stdout
    assert "default: 0.001" in proc.stdout  # model-lr, E.4.2


def test_plot_draws_a_png(smoke_run, tmp_path):
    png = tmp_path / "curves.png"
    proc = olbo("plot", str(smoke_run("l1-mb-trpo")), str(smoke_run("mf-trpo")), "--output", str(png))
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_the_compilation_cache_folder_follows_option_then_jax_s_variable_then_xdg(tmp_path):
    import jax

    from olbo_jax import cli

    env = {"XDG_CACHE_HOME": "/x", "JAX_COMPILATION_CACHE_DIR": "/j"}
    assert cli.compile_cache_dir("/o", env) == "/o"
    assert cli.compile_cache_dir("off", env) is None
    assert cli.compile_cache_dir(None, env) == "/j"
    assert cli.compile_cache_dir(None, {"XDG_CACHE_HOME": "/x"}) == "/x/olbo-jax/xla"
    assert cli.compile_cache_dir(None, {}).endswith("/.cache/olbo-jax/xla")
    # olbo train sets it before anything else (here the unknown env then stops the run: exit 2)
    before = jax.config.jax_compilation_cache_dir
    try:
        code = cli.main(["train", "--env", "nope", "--out", str(tmp_path / "r"), "--compile-cache", str(tmp_path / "c")])
        assert code == 2 and jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    assert not (tmp_path / "r").exists()


def test_a_bare_boolean_option_is_true():
    from olbo_jax import cli

    def parse(*args):
        return cli._build_parser().parse_args(["train", "--out", "x", *args])

    assert parse().eval_with_collect is None  # the preset's value (False)
    assert parse("--eval-with-collect").eval_with_collect is True
    assert parse("--eval-with-collect", "false").eval_with_collect is False
    args = parse("--olbo-policy-kl", "true", "--eval-with-collect", "--seeds", "3")
    assert args.olbo_policy_kl is True and args.eval_with_collect is True and args.seeds == [3]


def test_eval_with_collect_writes_the_final_eval_and_its_curve_starts_at_zero(tmp_path, capsys):
    from olbo_jax import config as cfg
    from olbo_jax import plot, train

    out = tmp_path / "run"
    args = ("train", *SMOKE, "--algo", "l1-mb-trpo", "--seeds", "0", "--eval-with-collect", "--out", str(out), "--resume")
    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", seeds=(0,), stages=1, eval_with_collect=True)
    # a 1-stage run whose budget (the deadline) ran out in its last stage: done, but no final evaluation
    assert train.train(config, out, progress=False, deadline=time.monotonic() - 1) == 0
    assert len(metrics(out)) == 1 and not (out / "final_eval.jsonl").exists()
    assert "deadline: the final policy is not evaluated" in capsys.readouterr().err
    proc = olbo(*args)  # extended to the smoke preset's 2 stages
    assert proc.returncode == 0, proc.stderr
    rows = metrics(out)  # one per run per stage; row k evaluates the policy trained on k stages' steps
    assert [(r["stage"], r["eval_env_steps"], r["env_steps"]) for r in rows] == [(0, 0, 80), (1, 80, 160)]
    (final,) = [json.loads(line) for line in (out / "final_eval.jsonl").read_text().splitlines()]
    ids = {k: rows[-1][k] for k in ("run", "seed", *SWEEPABLE)}
    assert {k: final[k] for k in ids} == ids and (final["stage"], final["env_steps"]) == (2, 160)
    assert isinstance(final["eval_return"], float)
    ((x, mean, _, n),) = plot.curves([out]).values()
    assert n == 1 and list(x) == [0, 80, 160]
    assert list(mean) == pytest.approx([rows[0]["eval_return"], rows[1]["eval_return"], final["eval_return"]])
    # a resume of the finished run trains nothing and evaluates the final policy again: the same numbers
    (out / "final_eval.jsonl").unlink()
    proc = olbo(*args)
    assert proc.returncode == 0, proc.stderr
    assert metrics(out) == rows and json.loads((out / "final_eval.jsonl").read_text()) == final


def test_a_finished_run_ends_with_its_first_and_last_return(tmp_path):
    """The last line of a run names the eval return it started and ended at, over the runs that did not
    fail, and how to plot it."""
    from olbo_jax import train

    rows = [{"run": r, "seed": r, "stage": s, "env_steps": 1000 * (s + 1), "eval_return": float(10 * s + r)}
            for s in range(3) for r in range(2)]
    rows.append({"run": 2, "seed": 2, "stage": 0, "env_steps": 1000, "eval_return": float("nan"), "failed": True})
    line = train.summary(tmp_path, rows)
    assert "eval return 20.5 +- 0.5 at 3,000 real env steps, from 0.5 +- 0.5 at 1,000 (2 runs)" in line
    assert f"olbo plot {tmp_path}" in line
