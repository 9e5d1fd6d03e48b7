"""Real-env steps/s: our vectorised rollout against a raw ``jax.vmap(mjx.step)`` loop of the same model.

    python -m benchmarks.rollout_throughput --env halfcheetah --batch 1024 4096 16384 65536
    python -m benchmarks.rollout_throughput --small        # a CPU-sized run
    python -m benchmarks.rollout_throughput --small --out DIR   # and the rows into DIR/rollout_throughput.jsonl

Both sides run ``steps`` env steps of ``n_frames`` physics steps each inside one ``lax.scan``, in the same
process, after a warm-up call that compiles. The raw loop is the floor: ``vmap(mjx.step)`` on random
controls, no policy, no observation, no reward. Ours adds the policy (a linear map), OU noise, the
observation (with the post-step COM velocity), the reward and the stored transitions. Prints a table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import Recorder, device_line, table, time_calls
from olbo_jax import envs, rollout
from olbo_jax.envs.physics import mjx

# the table of the rows, also the suite's (benchmarks.throughput)
COLUMNS = (("env", "{env}"), ("batch", "{batch}"), ("raw vmap(mjx.step) env steps/s", "{raw_sps:,.0f}"),
           ("olbo_jax rollout env steps/s", "{ours_sps:,.0f}"), ("ratio", "{ratio:.2f}"))


def raw_loop(env, batch: int, steps: int):
    """A jitted ``key -> [steps, batch]`` scan of raw ``vmap(mjx.step)`` on random controls: the floor."""
    m = env.engine.mjx_model  # the JAX engine's (benchmarks.physics_engines compares the engines)

    @jax.jit
    def run(key):
        d0 = jax.vmap(lambda _: mjx.make_data(m))(jnp.arange(batch))
        lo, hi = env._ctrl_lo, env._ctrl_hi

        def body(d, k):
            ctrl = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
            d = d.replace(ctrl=ctrl)
            d = jax.lax.fori_loop(0, env.n_frames, lambda _, x: jax.vmap(mjx.step, (None, 0))(m, x), d)
            return d, d.qpos[:, 0]

        return jax.lax.scan(body, d0, jax.random.split(key, steps))[1]

    return run


def _ours(env, batch: int, steps: int):
    def linear(params, obs, key):
        return jnp.tanh(obs @ params)

    params = jnp.zeros((env.observation_size, env.action_size))

    @jax.jit
    def run(key):
        return rollout.collect(env, linear, params, key, num_episodes=batch, episode_length=steps).reward

    return run


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", nargs="+", default=["halfcheetah", "swimmer"])
    p.add_argument("--batch", nargs="+", type=int, default=[1024, 4096, 16384, 65536])
    p.add_argument("--steps", type=int, default=50, help="env steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--small", action="store_true", help="CPU sizes: batch 64 256, 10 steps, one env")
    p.add_argument("--out", type=Path, default=None, help="also append the rows to DIR/rollout_throughput.jsonl")
    args = p.parse_args(argv)
    if args.small:
        args.env, args.batch, args.steps, args.repeats = ["swimmer"], [64, 256], 10, 2
    print(device_line(), flush=True)
    rec = Recorder(args.out and args.out / "rollout_throughput.jsonl",
                   echo=lambda r: f"  {r['env']} batch {r['batch']}: raw {r['raw_sps']:,.0f}/s ours {r['ours_sps']:,.0f}/s")
    for name in args.env:
        env = envs.make(name, episode_length=args.steps, physics="jax")
        for batch in args.batch:
            key = jax.random.PRNGKey(0)
            raw = time_calls(raw_loop(env, batch, args.steps), key, repeats=args.repeats).median_s
            ours = time_calls(_ours(env, batch, args.steps), key, repeats=args.repeats).median_s
            n = batch * args.steps
            rec.write(dict(env=name, batch=batch, raw_sps=n / raw, ours_sps=n / ours, ratio=raw / ours))
    print("\n" + table(rec.rows, COLUMNS))
    return rec.rows


if __name__ == "__main__":
    main()
