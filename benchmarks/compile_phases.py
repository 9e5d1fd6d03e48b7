"""Compile time of each phase program of one stage, without running it.

    python -m benchmarks.compile_phases --env halfcheetah --algo l1-mb-trpo [--eval-with-collect]

Lowers and compiles the four vmapped phase programs of a fresh paper-preset ``Sweep`` (one seed) one by
one and prints the seconds each takes: which program the stage's compile time goes to, on any backend
(a CPU answers it too: no stage runs). JAX's persistent compilation cache is off for the process, so every
program compiles cold.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--algo", default="l1-mb-trpo")
    p.add_argument("--preset", default="paper")
    p.add_argument("--eval-with-collect", action="store_true")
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
    for name in sweep.stage.phase_names:
        t0 = time.perf_counter()
        sweep.program(name).lower(state, sweep.hparams, jnp.int32(0)).compile()
        row[f"compile_{name}_s"] = round(time.perf_counter() - t0, 1)
    row["compile_s"] = round(sum(v for k, v in row.items() if k.startswith("compile_") and k != "compile_s"), 1)
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
