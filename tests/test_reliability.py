"""Nothing lost on a kill, a damaged checkpoint or bad input; NaNs caught; runs reproducible.

Every run here is the smoke L1-MB-TRPO stage on swimmer (one program, compiled once per session through
the shared compilation cache), driven through the command line as users drive it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import SMOKE, metrics, olbo, without_times

ARGS = (*SMOKE, "--algo", "l1-mb-trpo")
N = 8  # stages: enough that the signals land mid-run (a smoke stage and its checkpoint take a few hundred ms)
STAGES = ("--stages", str(N))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of N stages, the reference every interrupted run must reproduce."""
    out = tmp_path_factory.mktemp("reference") / "run"
    proc = olbo("train", *ARGS, *STAGES, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


def _start(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "olbo_jax", "train", *ARGS, *STAGES, "--out", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _wait_for_lines(out: Path, n: int, proc: subprocess.Popen, timeout: float = 300) -> None:
    path = out / "metrics.jsonl"
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.exists() and path.read_bytes().count(b"\n") >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)
    raise AssertionError("no metrics in time")


def test_same_config_and_seed_give_identical_metrics(reference, tmp_path):
    out = tmp_path / "again"
    assert olbo("train", *ARGS, *STAGES, "--out", str(out)).returncode == 0
    assert without_times(metrics(out)) == without_times(metrics(reference))


def test_sigkill_at_any_moment_then_resume_reproduces_the_run(reference, tmp_path):
    """SIGKILL lands wherever the run is (a stage, a metrics write or a checkpoint save)."""
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_lines(out, 2, proc)
    proc.kill()
    proc.wait()
    resumed = olbo("train", *ARGS, *STAGES, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert without_times(metrics(out)) == without_times(metrics(reference))


def test_sigkill_during_an_asynchronous_save_then_resume_reproduces_the_run(reference, tmp_path):
    """Saves are written in the background while the next stage runs: SIGKILL the moment one is in
    flight (orbax's temporary folder exists), so that it never completes. The resume starts from the
    newest complete checkpoint and reproduces the uninterrupted run to the bit."""
    out = tmp_path / "run"
    proc = _start(out)
    ckpts, caught = out / "checkpoints", None
    while proc.poll() is None and caught is None:
        if ckpts.is_dir():
            caught = next((p.name for p in os.scandir(ckpts) if ".orbax-checkpoint-tmp" in p.name), None)
    proc.kill()
    proc.wait()
    assert caught is not None, "the run ended before a save was seen in flight"
    left = {p.name for p in ckpts.iterdir()}
    complete = sorted(int(n) for n in left if n.isdigit())
    assert caught in left and int(caught.split(".")[0]) not in complete  # killed mid-save: that one never completed
    resumed = olbo("train", *ARGS, *STAGES, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming after stage {complete[-1]}" in resumed.stderr if complete else "resuming" not in resumed.stderr
    assert without_times(metrics(out)) == without_times(metrics(reference))
    # host_times.jsonl: the resumed process's start, a save per stage it ran (each checkpointed), its end
    events = [json.loads(line) for line in (out / "host_times.jsonl").read_text().splitlines()]
    last = max(i for i, r in enumerate(events) if r["event"] == "start")
    start = complete[-1] if complete else 0
    assert events[last]["stages_done"] == start and events[-1]["event"] == "end"
    assert [r["stage"] for r in events[last:] if r["event"] == "save"] == list(range(start + 1, N + 1))


def test_a_partial_save_a_torn_metrics_line_and_a_damaged_checkpoint_are_passed_over(reference, tmp_path):
    """What a kill during the save after stage N leaves (orbax's unfinished temporary folder and half a
    metrics line), on top of a damaged checkpoint N-1 (truncated files): the resume passes over all three,
    goes back to checkpoint N-2 and reproduces the run. One resume for the three, a process less."""
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    shutil.rmtree(out / "checkpoints" / str(N))
    partial = out / "checkpoints" / f"{N}.orbax-checkpoint-tmp-1234"
    shutil.copytree(out / "checkpoints" / str(N - 1), partial)
    for f in partial.rglob("*"):
        if f.is_file():
            f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    for f in (out / "checkpoints" / str(N - 1)).rglob("*"):
        if f.is_file() and f.stat().st_size > 100:
            f.write_bytes(f.read_bytes()[:50])
    lines = (out / "metrics.jsonl").read_bytes().splitlines(keepends=True)
    (out / "metrics.jsonl").write_bytes(b"".join(lines[: N - 1]) + lines[N - 1][:40])  # the last line torn
    proc = olbo("train", *ARGS, *STAGES, "--out", str(out), "--resume")
    assert proc.returncode == 0, proc.stderr
    assert f"checkpoint {N - 1}" in proc.stderr and "damaged" in proc.stderr
    assert f"checkpoint {N} in" not in proc.stderr  # the temporary folder is no checkpoint, not even a damaged one
    assert f"resuming after stage {N - 2}" in proc.stderr
    assert without_times(metrics(out)) == without_times(metrics(reference))


def test_sigterm_saves_at_the_stage_boundary_and_exits_130(reference, tmp_path):
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_lines(out, 1, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "SIGTERM: stopping after this stage" in err
    done = len(metrics(out))
    assert done < N
    assert sorted(int(p.name) for p in (out / "checkpoints").iterdir())[-1] == done
    resumed = olbo("train", *ARGS, *STAGES, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert without_times(metrics(out)) == without_times(metrics(reference))


def test_a_second_sigint_exits_at_once(tmp_path):
    out = tmp_path / "run"
    # long stages (1000 TRPO steps), so that both signals land inside one
    proc = _start(out, "--stages", "1000", "--trpo-iters-per-stage", "1000")
    _wait_for_lines(out, 1, proc)
    proc.send_signal(signal.SIGINT)
    seen = ""
    while "stopping after this stage" not in seen:
        line = proc.stderr.readline()
        assert line, seen
        seen += line
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "second signal, exiting now" in err
    assert len(metrics(out)) < 1000


def test_a_nan_stops_the_run_naming_seed_stage_and_quantity(tmp_path):
    out = tmp_path / "run"
    proc = olbo("train", *ARGS, "--stages", "3", "--model-lr", "1e30", "--out", str(out))
    assert proc.returncode == 3, proc.stderr
    line = [l for l in proc.stderr.splitlines() if "non-finite" in l][0]
    assert "seed 0" in line and "stage 0" in line and "model" in line
    assert not (out / "metrics.jsonl").read_text().strip()  # nothing of the bad stage
    assert "Traceback" not in proc.stderr


def test_mask_carries_on_with_the_healthy_runs(reference, tmp_path):
    bad = tmp_path / "bad"
    proc = olbo("train", *ARGS, "--model-lr", "1e-3", "1e30", "--out", str(bad), "--on-nonfinite", "mask",
                "--stages", "2")
    assert proc.returncode == 0, proc.stderr
    assert "masking that run" in proc.stderr
    rows = metrics(bad)
    assert all(r.get("failed") for r in rows if r["model_lr"] == 1e30)
    healthy = [r for r in rows if r["model_lr"] == 1e-3]
    assert not any(r.get("failed") for r in healthy) and len(healthy) == 2
    # the healthy run is the reference run (same seed and values; a two-run program rounds differently
    # from a one-run one in the last bit, see test_sweep.py): the masked run did not disturb it
    ref = metrics(reference)[:2]
    assert [h["env_steps"] for h in healthy] == [r["env_steps"] for r in ref]
    for key in ("train_return", "model_holdout_loss_before", "model_train_loss"):
        assert healthy[0][key] == pytest.approx(ref[0][key], rel=1e-4), key


def test_an_unwritable_out_is_one_line_and_exit_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = olbo("train", *ARGS, "--out", str(blocker / "run"))
    assert proc.returncode == 2 and "not a folder" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    target = Path("/proc/olbo-cannot-write") if os.geteuid() == 0 else tmp_path / "ro" / "run"
    if os.geteuid() != 0:
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o500)
    proc = olbo("train", *ARGS, "--out", str(target))
    assert proc.returncode == 2, proc.stderr
    assert "cannot write" in proc.stderr or "not writable" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
