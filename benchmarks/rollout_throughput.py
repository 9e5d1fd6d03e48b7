"""Real-env steps/s: our vectorised rollout against a raw ``jax.vmap(mjx.step)`` loop of the same model.

    python -m benchmarks.rollout_throughput --env halfcheetah --batch 1024 4096 16384 65536
    python -m benchmarks.rollout_throughput --small        # a CPU-sized run

Both sides run ``steps`` env steps of ``n_frames`` physics steps each inside one ``lax.scan``, in the same
process, after a warm-up call that compiles. The raw loop is the floor: ``vmap(mjx.step)`` on random
controls, no policy, no observation, no reward. Ours adds the policy (a linear map), OU noise, the
observation (with the post-step COM velocity), the reward and the stored transitions. Prints a table.
"""

from __future__ import annotations

import argparse

import jax

from benchmarks.timing import median_time
import jax.numpy as jnp

from olbo_jax import envs, rollout
from olbo_jax.envs.physics import mjx


_time = median_time


def _raw_loop(env, batch: int, steps: int):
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
    args = p.parse_args(argv)
    if args.small:
        args.env, args.batch, args.steps, args.repeats = ["swimmer"], [64, 256], 10, 2
    rows = []
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    for name in args.env:
        env = envs.make(name, episode_length=args.steps, physics="jax")
        for batch in args.batch:
            key = jax.random.PRNGKey(0)
            raw = _time(_raw_loop(env, batch, args.steps), key, repeats=args.repeats)
            ours = _time(_ours(env, batch, args.steps), key, repeats=args.repeats)
            n = batch * args.steps
            row = dict(env=name, batch=batch, raw_sps=n / raw, ours_sps=n / ours, ratio=raw / ours)
            rows.append(row)
            print(f"  {name} batch {batch}: raw {n / raw:,.0f}/s ours {n / ours:,.0f}/s", flush=True)
    print("\n| env | batch | raw vmap(mjx.step) env steps/s | olbo_jax rollout env steps/s | ratio |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['batch']} | {r['raw_sps']:,.0f} | {r['ours_sps']:,.0f} | {r['ratio']:.2f} |")
    return rows


if __name__ == "__main__":
    main()
