"""What agrees with what: one smoke sweep trained in several layouts and on several engines, compared.

    python -m benchmarks.agreement --out /tmp/agreement                 # swimmer, L1-MB-TRPO, seeds 0-3
    python -m benchmarks.agreement --out /tmp/agreement --env halfcheetah --stages 3

Trains, each in its own process through the command line: the sweep of seeds 0-3 on one CPU device
(``sweep``); the same sweep sharded one run per device over 4 host devices
(``--xla_force_host_platform_device_count=4``, ``sharded``); each seed alone (``alone``); the same command
twice (``again``); the sweep on MJX's JAX engine (``jax``) and, with ``--isa``, the sweep with XLA limited
to another instruction set (``--xla_cpu_max_isa``: what another CPU does). Every layout is compared with
``sweep`` run by run: the largest relative difference of stage 0's pre-training quantities (what precedes
training's amplification of rounding: the initial policy's data and the first model fit), of stage 0's
other floats, and of the last stage's floats, and whether the rows are bit-identical. docs/usage.md
("What agrees with what") quotes the table this prints.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

from benchmarks.common import table

PRE_TRAINING = ("train_return", "model_holdout_loss_before", "model_train_loss", "model_holdout_loss")
_SEEDS = ("0", "1", "2", "3")
COLUMNS = (("layout", "{layout}"), ("bit-identical", "{bit_identical}"), ("counters equal", "{counters_equal}"),
           ("stage 0 pre-training", "{pre_training:.1e}"), ("stage 0 other floats", "{stage0_other:.1e}"),
           ("last stage", "{last_stage:.1e}"))


def _train(out: Path, args: list[str], env: dict | None = None) -> list[dict]:
    if not (out / "metrics.jsonl").exists():
        proc = subprocess.run([sys.executable, "-m", "olbo_jax", "train", *args, "--no-progress", "--out", str(out)],
                              env={**os.environ, **(env or {})}, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(f"agreement: {out.name} failed: {proc.stderr.strip().splitlines()[-1:]}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]


def _rel(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), 1e-6)


def compare(rows: list[dict], ref: list[dict]) -> dict:
    """Largest relative differences of ``rows`` against ``ref`` (matched by seed and stage)."""
    by_key = {(r["seed"], r["stage"]): r for r in ref}
    last = max(r["stage"] for r in ref)
    out = {"pre_training": 0.0, "stage0_other": 0.0, "last_stage": 0.0, "bit_identical": True, "counters_equal": True}
    for row in rows:
        want = by_key[row["seed"], row["stage"]]
        for key, value in want.items():
            got = row[key]
            if key == "run":  # a run alone is run 0 of its own sweep
                continue
            if not isinstance(value, float):
                out["counters_equal"] &= got == value
                continue
            d = _rel(got, value)
            out["bit_identical"] &= d == 0.0
            if row["stage"] == 0:
                group = "pre_training" if key in PRE_TRAINING else "stage0_other"
                out[group] = max(out[group], d)
            if row["stage"] == last:
                out["last_stage"] = max(out["last_stage"], d)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--env", default="swimmer")
    p.add_argument("--algo", default="l1-mb-trpo")
    p.add_argument("--stages", type=int, default=2)
    p.add_argument("--isa", nargs="*", default=[], help="XLA CPU instruction sets to compare too (AVX, SSE4_2)")
    p.add_argument("--no-jax", action="store_true", help="skip MJX's JAX engine (a minute of compiling)")
    a = p.parse_args(argv)
    base = ["--env", a.env, "--algo", a.algo, "--preset", "smoke", "--stages", str(a.stages), "--physics", "mujoco"]
    a.out.mkdir(parents=True, exist_ok=True)
    ref = _train(a.out / "sweep", [*base, "--seeds", *_SEEDS])
    layouts = {
        "again": _train(a.out / "again", [*base, "--seeds", *_SEEDS]),
        "sharded": _train(a.out / "sharded", [*base, "--seeds", *_SEEDS],
                          {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}),
        "alone": [r for s in _SEEDS for r in _train(a.out / f"alone-{s}", [*base, "--seeds", s])],
    }
    for isa in a.isa:
        layouts[f"isa-{isa}"] = _train(a.out / f"isa-{isa}", [*base, "--seeds", *_SEEDS],
                                       {"XLA_FLAGS": f"--xla_cpu_max_isa={isa}"})
    if not a.no_jax:
        layouts["jax"] = _train(a.out / "jax", [*base[:-1], "jax", "--seeds", *_SEEDS])
    print(f"{a.env} {a.algo} smoke, {a.stages} stages, seeds 0-3, each against the sweep on one CPU device (mujoco)")
    results = {name: compare(rows, ref) for name, rows in layouts.items()}
    print(table([{"layout": name, **c} for name, c in results.items()], COLUMNS))
    (a.out / "agreement.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
