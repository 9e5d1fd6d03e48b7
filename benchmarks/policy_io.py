"""How long a user waits for a trained policy: ``load_policy`` in a fresh process, and a 10-second video.

    python -m benchmarks.policy_io --out DIR [--run RUN_DIR]

Without ``--run`` it writes ``DIR/paper-halfcheetah``: a paper-preset L1-MB-TRPO HalfCheetah run folder of
3 seeds whose checkpoint is the sweep's initial state, saved by the trainer's own checkpointer (the arrays
and sizes of a trained run's checkpoint: the full buffer, the ensemble, the Adam state; only their values
are untrained). Each timing is a fresh ``python -c`` process, wall time from its start, imports included,
as a user's script pays them:

* load: ``olbo_jax.load_policy(RUN, seed=0)``;
* render: ``olbo render RUN --seed 0 --output DIR/cheetah.mp4`` (10 s of simulated time, 200 frames at
  480 x 360) as the command line runs it.

One JSON line per timing (wall and CPU seconds, the 1-minute load average) goes to ``DIR/policy_io.jsonl``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from benchmarks.common import Recorder, time_command


def paper_run(folder: Path) -> Path:
    """A paper-preset run folder whose checkpoint after '1' stage is the initial state (see above)."""
    from olbo_jax import config, runlog, train
    from olbo_jax.checkpoint import Checkpointer
    from olbo_jax.config import SWEEPABLE
    from olbo_jax.sweep import Sweep

    if (folder / runlog.CONFIG_FILE).exists():
        return folder
    cfg = config.make_config("halfcheetah", "l1-mb-trpo", "paper", seeds=(0, 1, 2), physics="mujoco")
    sweep = Sweep(cfg)
    folder.mkdir(parents=True)
    runlog.write_json_atomic(folder / runlog.CONFIG_FILE,
                             {"config": cfg.to_json(), "versions": train.versions(), "host": train.host(),
                              "runs": sweep.runs, "sweepable": list(SWEEPABLE)})
    ckpt = Checkpointer(folder / runlog.CHECKPOINT_DIR, keep=cfg.keep_checkpoints)
    ckpt.save(1, sweep.init())
    ckpt.close()
    return folder


def timed(command: list[str]) -> dict[str, float]:
    """Wall and CPU seconds (user + system) of ``command`` in a fresh process, and the load average after it."""
    ran = time_command(command)
    if ran.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{ran.stderr}")
    return {"wall_s": ran.wall_s, "cpu_s": ran.cpu_s, "load_average": os.getloadavg()[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--run", type=Path, default=None, help="a run folder (default: a paper-preset one, written)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    run = args.run or paper_run(args.out / "paper-halfcheetah")
    from olbo_jax import runlog

    size = sum(p.stat().st_size for p in (run / runlog.CHECKPOINT_DIR).rglob("*") if p.is_file())
    rec = Recorder(args.out / "policy_io.jsonl")
    load = [sys.executable, "-c", f"import olbo_jax; olbo_jax.load_policy({str(run)!r}, seed=0)"]
    for _ in range(args.repeats):
        rec.write({"what": "load_policy", "run": str(run), "checkpoint_bytes": size, **timed(load)})
    video = args.out / "cheetah.mp4"
    for _ in range(args.repeats):
        video.unlink(missing_ok=True)
        rec.write({"what": "olbo render 10 s", "run": str(run),
                   **timed([sys.executable, "-m", "olbo_jax", "render", str(run), "--seed", "0", "--output", str(video)])})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
