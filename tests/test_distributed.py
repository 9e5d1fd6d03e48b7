"""Many hosts through jax.distributed: two processes on loopback, each training its share of the sweep."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from helpers import SMOKE, metrics, olbo, without_times


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(out, *args: str) -> list[str]:
    """``olbo train`` of the smoke sweep over seeds 0 and 1 in two processes on loopback; their stderrs."""
    port = _free_port()
    common = ["train", *SMOKE, "--algo", "l1-mb-trpo", "--seeds", "0", "1", "--out", str(out),
              "--num-processes", "2", "--coordinator", f"127.0.0.1:{port}", *args]
    procs = [
        subprocess.Popen([sys.executable, "-m", "olbo_jax", *common, "--process-id", str(i)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
        for i in range(2)
    ]
    results = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err
    return [err for _, err in results]


def test_two_processes_each_write_their_own_seeds(tmp_path, smoke_run):
    out = tmp_path / "multi"
    _two_processes(out)
    for i in range(2):
        meta = json.loads((out / f"process-{i}" / "config.json").read_text())
        assert meta["process"] == {"index": i, "count": 2}
        assert [r["seed"] for r in meta["runs"]] == [i]
        assert {r["seed"] for r in metrics(out / f"process-{i}")} == {i}
    other = metrics(out / "process-1")
    assert [r["run"] for r in other] == [1, 1]  # its index in the whole sweep
    # process 0 trains seed 0 alone on its one device, as `--seeds 0` does in one process: the same
    # program, so the same numbers (to rounding, at most)
    mine = without_times(metrics(out / "process-0"))
    alone = without_times(metrics(smoke_run("l1-mb-trpo")))
    assert [r["run"] for r in mine] == [r["run"] for r in alone] == [0, 0]
    for a, b in zip(mine, alone, strict=True):
        for key, value in b.items():
            if isinstance(value, float):
                assert a[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    assert mine[0]["train_return"] != other[0]["train_return"]
    # the parent folder holds both processes' runs; each policy loads from it (olbo_jax.policy_io)
    from olbo_jax import policy_io

    for seed in (0, 1):
        policy = policy_io.load_policy(out, seed=seed)
        assert (policy.stage, policy.folder.name) == (2, f"process-{seed}")
        assert all(np.isfinite(leaf).all() and np.abs(leaf).sum() > 0
                   for leaf in jax.tree_util.tree_leaves(policy.params))


_CHECKPOINT_ONE_PROCESS = """
import sys
from pathlib import Path

import jax
import numpy as np

from olbo_jax.checkpoint import Checkpointer

port, me, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=me)
state = {"w": np.arange(6, dtype=np.float32).reshape(2, 3) + 10 * me, "stage": np.int32(me + 1)}
ckpt = Checkpointer(out / f"process-{me}" / "checkpoints", keep=2)
ckpt.save(1, state)
ckpt.close()
like = jax.tree_util.tree_map(jax.numpy.asarray, state)  # a train state's arrays, on this process's device
step, back = Checkpointer(out / f"process-{me}" / "checkpoints", keep=2).restore_latest(like)
assert step == 1, step
for key in state:
    np.testing.assert_array_equal(np.asarray(back[key]), state[key])
print("restored", me)
"""


def test_every_process_writes_and_restores_its_own_checkpoint(tmp_path):
    """Under jax.distributed each process checkpoints its runs into its own folder, all its arrays in it
    (orbax writes host arrays only from process 0 unless told this process is the only one)."""
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, "-c", _CHECKPOINT_ONE_PROCESS, port, str(i), str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for i, p in enumerate(procs):
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0 and f"restored {i}" in out, err[-3000:]


def test_distributed_options_are_validated(tmp_path):
    proc = olbo("train", *SMOKE, "--out", str(tmp_path / "r"), "--num-processes", "2")
    assert proc.returncode == 2 and "needs --coordinator" in proc.stderr
    proc = olbo("train", *SMOKE, "--out", str(tmp_path / "r"), "--num-processes", "2", "--coordinator",
                "127.0.0.1:1", "--process-id", "2")
    assert proc.returncode == 2 and "--process-id must be in [0, 2)" in proc.stderr


def test_plot_merges_the_process_folders(tmp_path):
    """Two process folders of one sweep make one curve over both seeds."""
    from olbo_jax import plot, runlog

    for i in range(2):
        d = tmp_path / f"process-{i}"
        d.mkdir()
        runlog.write_json_atomic(d / "config.json", {"config": {"algo": "l1-mb-trpo", "env": "swimmer", "max_kl": [0.01]},
                                                     "sweepable": ["max_kl"]})
        w = runlog.MetricsWriter(d / "metrics.jsonl")
        w.write([{"run": i, "seed": i, "stage": s, "env_steps": 100 * (s + 1), "eval_return": float(i + s), "max_kl": 0.01}
                 for s in range(3)])
        w.close()
    (label, (x, mean, std, n)), = plot.curves([tmp_path / "process-0", tmp_path / "process-1"]).items()
    assert n == 2 and list(x) == [100, 200, 300]
    assert list(mean) == [0.5, 1.5, 2.5] and list(std) == [0.5, 0.5, 0.5]
