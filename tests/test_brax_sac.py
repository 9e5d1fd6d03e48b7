"""``benchmarks/brax_sac.py --small``: brax's SAC runs on our env and logs one row per evaluation."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `benchmarks` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))


def test_small_run_logs_evaluations(tmp_path):
    from benchmarks import brax_sac  # imported here: it shims jax and brax for the whole process

    returned = brax_sac.main(["--out", str(tmp_path), "--small", "--seed", "3", "--concurrent", "2"])
    rows = [json.loads(line) for line in (tmp_path / "sac.jsonl").read_text().splitlines()]
    assert rows == returned
    assert len(rows) == brax_sac.SMALL["num_evals"]
    steps = [r["env_steps"] for r in rows]
    assert steps == brax_sac.eval_points(brax_sac.SMALL)
    assert steps == sorted(set(steps)) and steps[-1] >= brax_sac.SMALL["num_timesteps"]
    for r in rows:
        assert set(r) == {"env_steps", "eval_return", "wall_s", "card", "seed", "concurrent", "episode_length"}
        assert math.isfinite(r["eval_return"]) and r["seed"] == 3 and r["card"] and r["concurrent"] == 2
        assert r["episode_length"] == brax_sac.SMALL["episode_length"]
    walls = [r["wall_s"] for r in rows]
    assert walls == sorted(walls) and walls[0] > 0


def test_num_evals_sets_the_evaluation_points(capsys):
    import pytest

    from benchmarks import brax_sac

    with pytest.raises(SystemExit) as e:
        brax_sac.main(["--out", "unused", "--small", "--num-evals", "1"])
    assert e.value.code == 2 and "--num-evals must be at least 2" in capsys.readouterr().err
    # 11 evaluations (the GPU runs') put one within 10 % of each step the horizon1000 comparison reads
    points = brax_sac.eval_points(dict(brax_sac.FULL, num_evals=11))
    assert len(points) == 11
    for target in (50_000, 100_000, 200_000):
        assert min(abs(p - target) for p in points) <= 0.1 * target


def test_stop_after_ends_at_the_first_evaluation_past_it(tmp_path, monkeypatch, capsys):
    import pytest

    from benchmarks import brax_sac

    with pytest.raises(SystemExit) as e:
        brax_sac.main(["--out", "unused", "--small", "--stop-after", "-1"])
    assert e.value.code == 2 and "--stop-after must be at least 0" in capsys.readouterr().err
    # a stand-in for brax's loop, which calls progress_fn on the host after each evaluation
    points = brax_sac.eval_points(dict(brax_sac.FULL, num_evals=11))
    seen = []

    def fake_train(cfg, seed, on_eval):
        for steps in points:
            seen.append(steps)
            on_eval(steps, {"eval/episode_reward": float(steps)})

    monkeypatch.setattr(brax_sac, "train", fake_train)
    rows = brax_sac.run(tmp_path, dict(brax_sac.FULL, num_evals=11), seed=0, stop_after=46_000)
    assert [r["env_steps"] for r in rows] == [p for p in points if p <= points[2]] and points[2] >= 46_000 > points[1]
    assert seen == points[:3]  # training ended with the row it was wanted for, written before the stop
    assert [json.loads(line) for line in (tmp_path / "sac.jsonl").read_text().splitlines()] == rows
    assert [r["env_steps"] for r in brax_sac.run(tmp_path, dict(brax_sac.FULL, num_evals=11), seed=0)] == points
