"""Compile time of each phase program of one stage, without running it.

    python -m benchmarks.compile_phases --env halfcheetah --algo l1-mb-trpo [--eval-with-collect]

Lowers and compiles the four vmapped phase programs of a fresh paper-preset ``Sweep`` (one seed) one by
one and prints the seconds each takes: which program the stage's compile time goes to, on any backend
(a CPU answers it too: no stage runs). JAX's persistent compilation cache is off for the process, so every
program compiles cold.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import Recorder, time_calls


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--algo", default="l1-mb-trpo")
    p.add_argument("--preset", default="paper")
    p.add_argument("--eval-with-collect", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="also append the row to DIR/compile_phases.jsonl")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    from olbo_jax import config as cfg
    from olbo_jax.sweep import Sweep

    config = cfg.make_config(args.env, args.algo, args.preset, seeds=(0,), stages=2,
                             eval_with_collect=args.eval_with_collect)
    sweep = Sweep(config)
    state = sweep.init()
    row = {"env": args.env, "algo": args.algo, "preset": args.preset, "eval_with_collect": args.eval_with_collect,
           "device": jax.devices()[0].device_kind}

    def lower_and_compile(name: str):
        return sweep.program(name).lower(state, sweep.hparams, jnp.int32(0)).compile()

    for name in sweep.stage.phase_names:
        row[f"compile_{name}_s"] = round(time_calls(lower_and_compile, name, repeats=0).first_s, 1)
    row["compile_s"] = round(sum(v for k, v in row.items() if k.startswith("compile_") and k != "compile_s"), 1)
    return Recorder(args.out and args.out / "compile_phases.jsonl").write(row)


if __name__ == "__main__":
    main()
