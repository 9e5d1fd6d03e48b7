"""``olbo train --tensorboard``: the event files hold every metric of every run, read back here."""

from __future__ import annotations

import struct
import sys

import pytest

from olbo_jax import cli, tblog
from olbo_jax.config import SWEEPABLE

from helpers import SMOKE, metrics, olbo

pytest.importorskip("tensorboardX")


def read_events(folder):
    """Every event of the TFRecord files in ``folder``: 8 bytes length, 4 its CRC, the record, 4 its CRC."""
    from tensorboardX.proto import event_pb2

    events = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            events.append(event_pb2.Event.FromString(data[i + 12:i + 12 + n]))
            i += 12 + n + 4
    return events


def scalars(folder) -> dict[tuple[str, int], float]:
    return {(v.tag, e.step): v.simple_value for e in read_events(folder) for v in e.summary.value}


def test_every_metric_of_every_run_is_a_scalar_tagged_by_seed_and_hyperparameters(tmp_path):
    out = tmp_path / "run"
    proc = olbo("train", *SMOKE, "--algo", "l1-mb-trpo", "--seeds", "0", "1", "--model-lr", "1e-3", "3e-4",
                "--stages", "2", "--out", str(out), "--tensorboard")
    assert proc.returncode == 0, proc.stderr
    rows = metrics(out)
    folders = sorted(p.name for p in (out / "tensorboard").iterdir())
    assert folders == ["seed=0,model_lr=0.0003", "seed=0,model_lr=0.001", "seed=1,model_lr=0.0003", "seed=1,model_lr=0.001"]
    # the run's keys (seed, every hyperparameter) name its folder; everything else is a curve
    keys = {"run", "seed", "stage", *SWEEPABLE}
    for row in rows:
        got = scalars(out / "tensorboard" / f"seed={row['seed']},model_lr={row['model_lr']:g}")
        want = {(k, row["env_steps"]): float(v) for k, v in row.items() if k not in keys and isinstance(v, (int, float))}
        assert ("model_holdout_loss", row["env_steps"]) in want and {k: got[k] for k in want} == pytest.approx(want, rel=1e-6)
        assert not {tag for tag, _ in got} & keys


def test_run_names_carry_only_what_the_sweep_varies():
    runs = [{"run": 0, "seed": 0, "max_kl": 0.01, "model_lr": 1e-3, "model_loss": "l1"},
            {"run": 1, "seed": 1, "max_kl": 0.01, "model_lr": 1e-3, "model_loss": "mse"}]
    assert tblog.swept_keys(runs) == ("model_loss",)
    assert [tblog.run_name(r, ("model_loss",)) for r in runs] == ["seed=0,model_loss=l1", "seed=1,model_loss=mse"]


def test_a_resume_purges_the_steps_it_repeats(tmp_path):
    runs = [{"run": 0, "seed": 0, "model_lr": 1e-3}]
    w = tblog.Writer(tmp_path, runs)
    w.write([{"run": 0, "seed": 0, "stage": 0, "env_steps": 80, "eval_return": 1.0, "model_lr": 1e-3}])
    w.close()
    w = tblog.Writer(tmp_path, runs, resume_after=80)
    w.write([{"run": 0, "seed": 0, "stage": 1, "env_steps": 160, "eval_return": 2.0, "model_lr": 1e-3}])
    w.close()
    events = read_events(tmp_path / "tensorboard" / "seed=0")
    # TensorBoard drops the earlier file's events at steps >= a START session log's step
    starts = [e.step for e in events if e.HasField("session_log") and e.session_log.status == e.session_log.START]
    assert starts == [81]
    assert scalars(tmp_path / "tensorboard" / "seed=0") == {("eval_return", 80): 1.0, ("env_steps", 80): 80.0,
                                                             ("eval_return", 160): 2.0, ("env_steps", 160): 160.0}


def test_without_tensorboardx_the_flag_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    out = tmp_path / "run"
    assert cli.main(["train", *SMOKE, "--out", str(out), "--tensorboard"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tensorboardX" in err and "olbo-jax[tensorboard]" in err
    assert not out.exists()
