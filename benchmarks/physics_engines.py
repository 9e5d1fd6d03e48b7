"""The physics engines side by side, in one process: floor, rollout, stage by phase, compile.

    python -m benchmarks.physics_engines --out DIR                  # one GPU: every engine that runs there
    python -m benchmarks.physics_engines --small --out DIR          # a CPU-sized smoke

For each engine of the registry (:mod:`olbo_jax.engines`) that runs on this machine (``jax``, ``warp`` where a
CUDA device and warp-lang are present, ``mujoco``), on brax's ``half_cheetah.xml``:

* ``floor``: the engine alone, a jitted ``lax.scan`` of 200 env steps of ``vmap(engine.step)`` under a
  linear tanh policy, at each batch ``--batches`` (160: one HalfCheetah stage's 150 + 10 episodes);
* ``rollout``: :func:`olbo_jax.rollout.collect_groups` of a stage's 150 exploration and 10 evaluation
  episodes through the env, against the floor at 160;
* ``stage``: a paper-preset stage per phase of each of ``--algos`` (L1-MB-TRPO by default) on each of
  ``--envs`` (HalfCheetah and Swimmer), first (compile + run) and steady; the first's excess over the
  steady one is the compile time. OLBO's rows start at the joint phase (``warmup_stages=0``): both timed
  stages are joint stages, 80 rounds of 40 model steps and 10 joint TRPO steps.

Rows go to ``DIR/physics_engines.jsonl`` as they finish (JSON lines, each with its engine and device).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Recorder, device_fields, time_calls
from olbo_jax import engines, envs, rollout
from olbo_jax.sweep import compiler_options


def available() -> list[str]:
    """The engines that run here, in the registry's order (``auto``'s: the fast ones first)."""
    return [name for name in engines.names() if engines.get(name).unavailable() is None]


def _timed(run, *args) -> dict:
    """A row's timing: the first call (compile included) and the best of 3 later calls, each waited for."""
    t = time_calls(run, *args, repeats=3)
    return {"first_s": round(t.first_s, 2), "run_s": round(t.best_s, 4)}


def floor(engine: str, batch: int, steps: int) -> dict:
    """The engine's own ``vmap(step)`` in a closed-loop scan: what a rollout of ``batch`` episodes costs
    at least."""
    env = envs.make("halfcheetah", physics=engine)
    eng, m = env.engine, env.mj_model
    weights = jnp.asarray(0.3 * np.random.default_rng(0).standard_normal((m.nq - 1 + m.nv, m.nu)), jnp.float32)
    qpos = m.qpos0[None] + 0.01 * np.random.default_rng(1).standard_normal((batch, m.nq))
    state, _ = jax.jit(jax.vmap(eng.reset))(jnp.asarray(qpos, jnp.float32), jnp.zeros((batch, m.nv)))

    def body(s, _):
        ctrl = jnp.tanh(jnp.concatenate([s.qpos[:, 1:], s.qvel], -1) @ weights)
        s, kin = jax.vmap(eng.step)(s, ctrl)
        return s, kin.com_vel[:, 0, 0]

    run = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps), compiler_options=compiler_options(env))
    return _per_env_step(dict(kind="floor", engine=engine, batch=batch, steps=steps, **_timed(run, state)))


def rollout_row(engine: str, episodes: tuple[int, int], steps: int) -> dict:
    """A stage's exploration and evaluation episodes through the env, as :mod:`olbo_jax.stage` runs them."""
    env = envs.make("halfcheetah", physics=engine, episode_length=steps)

    def policy(params, obs, key):
        return jnp.tanh(obs[..., : env.action_size] * params)

    run = jax.jit(lambda p, k: rollout.collect_groups(
        env, policy, p, (k, jax.random.fold_in(k, 1)), num_episodes=episodes, ou_sigma=(0.3, 0.0)),
        compiler_options=compiler_options(env))
    timing = _timed(run, jnp.float32(0.5), jax.random.PRNGKey(0))
    return _per_env_step(dict(kind="rollout", engine=engine, batch=sum(episodes), steps=steps, **timing))


def _per_env_step(row: dict) -> dict:
    """``row`` with its best call's milliseconds per env step and env steps per second."""
    best, steps = row["run_s"], row["steps"]
    return dict(row, ms_per_env_step=round(1e3 * best / steps, 3), env_steps_per_s=round(row["batch"] * steps / best))


def stage_row(engine: str, env: str, preset: str, seeds: int = 1, algo: str = "l1-mb-trpo", **overrides) -> dict:
    """First and steady ``algo`` stage of ``seeds`` vmapped runs, per phase (``time_*`` seconds); OLBO's
    are joint stages (``warmup_stages=0``)."""
    from benchmarks.stage_profile import time_stages

    t = time_stages(env, algo, preset, seeds, physics=engine, **overrides)
    return dict(kind="stage", engine=engine, env=env, algo=algo, preset=preset, seeds=seeds,
                first={k: round(v, 3) for k, v in t.first.items()}, steady={k: round(v, 3) for k, v in t.steady.items()},
                compile_s=round(t.compile_s, 2), eval_return=t.eval_returns())


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--small", action="store_true", help="CPU-sized: small batches and the smoke preset")
    p.add_argument("--engines", nargs="+", default=None, help="default: every engine that runs here")
    p.add_argument("--batches", nargs="+", type=int, default=None, help="floor batches (default 160 1024)")
    p.add_argument("--kinds", nargs="+", default=["floor", "rollout", "stage"])
    p.add_argument("--algos", nargs="+", default=["l1-mb-trpo"], help="the stage rows' algorithms")
    p.add_argument("--envs", nargs="+", default=["halfcheetah", "swimmer"], help="the stage rows' envs")
    args = p.parse_args(argv)
    engines = args.engines or available()
    batches = args.batches or ([16] if args.small else [160, 1024])
    steps = 20 if args.small else 200
    rec = Recorder(args.out / "physics_engines.jsonl", head=device_fields())
    jobs = []
    for engine in engines:
        if "floor" in args.kinds:
            jobs += [(floor, engine, b, steps) for b in batches]
        if "rollout" in args.kinds:
            jobs.append((rollout_row, engine, (4, 2) if args.small else (150, 10), steps))
        if "stage" in args.kinds:
            preset = "smoke" if args.small else "paper"
            jobs += [(stage_row, engine, env, preset, 1, algo) for algo in args.algos for env in args.envs]
    for fn, *a in jobs:  # one engine or kind failing must not lose the others
        row = rec.attempt(fn, *a, tag=dict(kind=fn.__name__, engine=a[0], args=repr(a[1:])))
        if row is not None:
            rec.write(row)
    return rec.rows


if __name__ == "__main__":
    main()
