"""Peer baseline: Brax's own SAC trainer (``brax.training.agents.sac.train``) on our MJX HalfCheetah.

    python -m benchmarks.brax_sac --out runs/brax_sac                 # 200k env steps, 20 evaluations
    python -m benchmarks.brax_sac --out runs/brax_sac --seed 1 --num-timesteps 400000
    python -m benchmarks.brax_sac --out /tmp/brax_sac_small --small   # CPU-sized smoke run (< 1 min)
    python -m benchmarks.brax_sac --out runs/brax_sac --num-evals 11 --stop-after 46000  # to the 50k point only

Writes ``OUT/sac.jsonl``, one JSON line per evaluation (``env_steps``; ``eval_return``, brax's mean
undiscounted return of one episode on each of 128 eval envs, stochastic policy as brax's default;
``wall_s`` since the run began, before the env is built, so compilation is included; ``card``, the JAX
device kind; ``seed``; ``concurrent``, how many processes shared the device, ``--concurrent``, so that
a wall time measured beside others is not read as one run's alone; ``episode_length``), and prints a
table at the end.

Hyperparameters. Brax's training colab publishes SAC configs for Hopper and Walker2d only (its
HalfCheetah entry is PPO). We take the SAC Hopper shape (learning rate 6e-4, 128 envs, batch 512, 64
gradient updates per actor step, replay 2^20 with 8192 prefill steps, observation normalisation, 20
evaluations) with the usual HalfCheetah choices discount 0.99 and reward scaling 1. With 200k env steps,
20 evaluations land at 0, 18304, 28416, ..., 48640, ..., 99200, ..., 200320 env steps: 50k, 100k and 200k
are hit within 3%, 1% and 0.2%.

Time limit. Our env counts its own steps in ``state.info["steps"]`` and sets ``done`` at its last step;
brax's ``EpisodeWrapper`` keeps its counter under the same key and also truncates. Left alone, both would
add 1 per step (episodes end after half their length), and brax would see our time-limit ``done`` as a
real termination (``truncation`` 0), so SAC would stop bootstrapping at the time limit. ``_BraxTimeLimit``
hands the time limit to brax alone: our counter never reaches brax's key, our ``done`` is dropped
(HalfCheetah never terminates, our ``done`` is only ever the time limit), and ``EpisodeWrapper``
truncates at ``episode_length`` with ``truncation`` 1, which brax's SAC bootstraps through.
"""

from __future__ import annotations

import argparse
import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Recorder, table


def _device_put_replicated(x, devices):
    """Each leaf stacked along a new leading axis, one slice per device (what ``pmap`` expects)."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


# Brax 0.14.2's trainers (sac/ppo/apg train.py, training/pmap.py) still call jax.device_put_replicated,
# which current JAX removed; without it SAC fails while building its training state. This is the only
# removed JAX API they reach (jax.pmap, jax.tree_util.tree_map and jax.tree.map all still exist). Kept here,
# in the benchmark, never in olbo_jax.
if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = _device_put_replicated

# olbo_jax.envs first: it imports brax and mjx with mjx's "Failed to import warp" stdout line silenced
from olbo_jax import envs  # noqa: E402

from brax.envs.base import State, Wrapper  # noqa: E402
from brax.training.agents.sac import networks as sac_networks  # noqa: E402
from brax.training.agents.sac import train as sac  # noqa: E402


def _unpmap_plain(tree):
    """Device 0's slice of each pmapped leaf as a plain, uncommitted array (the policy params: small)."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x.addressable_shards[0].data)[0]), tree)


# Brax's evaluator is one jit whose (donated) eval state starts uncommitted and mesh-free, from a jitted
# reset, then takes the placement of the params it is run with. Brax slices the params out of pmap's
# outputs (sac._unpmap), and under current JAX those slices are committed and keep pmap's mesh axis in
# their type: the eval program compiled again at the 2nd and 3rd evaluation (each compile counted
# in wall_s). Plain uncommitted params make one compile serve every eval.
sac._unpmap = _unpmap_plain

FULL = dict(
    num_timesteps=200_000, episode_length=1000, num_evals=20, action_repeat=1, max_devices_per_host=1,
    discounting=0.99, reward_scaling=1.0,  # the usual HalfCheetah choices; the rest is SAC Hopper's shape
    learning_rate=6e-4, num_envs=128, num_eval_envs=128, batch_size=512, grad_updates_per_step=64,
    max_replay_size=1_048_576, min_replay_size=8192, normalize_observations=True, hidden_layer_sizes=(256, 256),
)

# a CPU-sized run, nearly all of it compiling MJX inside brax's programs (reset, eval unroll, training epoch);
# min_replay_size 0 leaves the prefill scan empty, which saves compiling MJX once more
SMALL = dict(
    FULL, num_timesteps=512, episode_length=50, num_evals=3, num_envs=8, num_eval_envs=4, batch_size=32,
    grad_updates_per_step=2, max_replay_size=1024, min_replay_size=0, hidden_layer_sizes=(32, 32),
)


class _BraxTimeLimit(Wrapper):
    """Our env with its own time limit removed, so brax's ``EpisodeWrapper`` alone ends episodes.

    Our ``step`` reads and writes ``info["steps"]``; brax keeps its episode counter there too. The inner
    step sees a private zero counter, brax's counter comes back untouched, and our ``done`` (a time limit
    only) is dropped.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return state.replace(info={k: v for k, v in state.info.items() if k != "steps"})

    def step(self, state: State, action: jax.Array) -> State:
        info = {**state.info, "steps": jnp.zeros((), jnp.int32)}
        nstate = self.env.step(state.replace(info=info), action)
        info = {k: v for k, v in nstate.info.items() if k != "steps"}
        if "steps" in state.info:
            info["steps"] = state.info["steps"]
        return nstate.replace(info=info, done=jnp.zeros_like(nstate.done))


def make_env(episode_length: int) -> _BraxTimeLimit:
    """Our MJX HalfCheetah, ready for ``brax.envs.training.wrap``."""
    return _BraxTimeLimit(envs.make("halfcheetah", episode_length=episode_length))


def eval_points(cfg: dict) -> list[int]:
    """The env steps at which brax's SAC evaluates (its own arithmetic, for the docs and checks)."""
    prefill = -(-cfg["min_replay_size"] // cfg["num_envs"]) * cfg["num_envs"]
    epochs = max(cfg["num_evals"] - 1, 1)
    per_epoch = math.ceil((cfg["num_timesteps"] - prefill) / (epochs * cfg["num_envs"])) * cfg["num_envs"]
    return [0] + [prefill + k * per_epoch for k in range(1, epochs + 1)]


def train(cfg: dict, seed: int, on_eval) -> None:
    """Runs brax's SAC with ``cfg``; ``on_eval(env_steps, metrics)`` after every evaluation."""
    kwargs = {k: v for k, v in cfg.items() if k != "hidden_layer_sizes"}
    network_factory = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=cfg["hidden_layer_sizes"])
    sac.train(
        environment=make_env(cfg["episode_length"]),  # brax evaluates on the same env, wrapped anew
        seed=seed,
        network_factory=network_factory,
        progress_fn=on_eval,
        **kwargs,
    )


class _Stop(Exception):
    """Raised from brax's ``progress_fn`` to end its training loop after the evaluation ``--stop-after`` names."""


def run(out: Path, cfg: dict, seed: int, concurrent: int = 1, stop_after: int | None = None) -> list[dict]:
    """Trains, appending one row per evaluation to ``out/sac.jsonl`` as it comes; returns the rows.

    ``stop_after``: end right after the first evaluation at or past that many env steps. Brax's SAC does not
    resume from a checkpoint, so a run that must fit a time limit stops at the last
    evaluation it is wanted for, instead of training on to the limit and dying mid-epoch. Brax offers no
    stop hook; its ``progress_fn`` is called on the host between epochs, so an exception raised there ends
    the loop with every row already written.
    """
    card = jax.devices()[0].device_kind
    rec = Recorder(out / "sac.jsonl", fresh=True, echo=lambda r: (
        f"  env_steps {r['env_steps']:>8d}  eval_return {r['eval_return']:9.2f}  {r['wall_s']:8.1f} s"))

    def on_eval(env_steps, metrics):
        row = rec.write(dict(env_steps=int(env_steps), eval_return=float(metrics["eval/episode_reward"]),
                             wall_s=round(rec.seconds(), 3), card=card, seed=seed, concurrent=concurrent,
                             episode_length=cfg["episode_length"]))
        if stop_after is not None and row["env_steps"] >= stop_after:
            raise _Stop

    try:
        train(cfg, seed, on_eval)
    except _Stop:
        print(f"  stopped after the evaluation at {rec.rows[-1]['env_steps']} env steps (--stop-after {stop_after})", flush=True)
    return rec.rows


def print_table(rows: list[dict]) -> None:
    print("\n" + table(rows, (("env_steps", "{env_steps}"), ("eval_return", "{eval_return:.1f}"), ("wall_s", "{wall_s:.1f}"))))


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for sac.jsonl")
    p.add_argument("--num-timesteps", type=int, default=None, help=f"env steps (default {FULL['num_timesteps']})")
    p.add_argument("--num-evals", type=int, default=None, metavar="N",
                   help=f"evaluations, the first at step 0 (default {FULL['num_evals']}); each is a 1000-step unroll, "
                        "on a GPU about as long as a tenth of training, so fewer leave more of a time-limited run to training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--concurrent", type=int, default=1, metavar="N",
                   help="how many processes share the device, this one included (recorded in each row, for reading wall_s)")
    p.add_argument("--stop-after", type=int, default=None, metavar="STEPS",
                   help="end right after the first evaluation at or past STEPS env steps (a run does not resume)")
    p.add_argument("--small", action="store_true", help="CPU-sized: 512 env steps, 8 envs, episodes of 50")
    args = p.parse_args(argv)
    if args.concurrent < 1:
        p.error(f"--concurrent must be at least 1, got {args.concurrent}")
    if args.num_evals is not None and args.num_evals < 2:
        p.error(f"--num-evals must be at least 2, got {args.num_evals}")
    if args.stop_after is not None and args.stop_after < 0:
        p.error(f"--stop-after must be at least 0, got {args.stop_after}")
    cfg = dict(SMALL if args.small else FULL)
    if args.num_timesteps is not None:
        cfg["num_timesteps"] = args.num_timesteps
    if args.num_evals is not None:
        cfg["num_evals"] = args.num_evals
    card = jax.devices()[0].device_kind
    print(f"brax SAC on olbo_jax halfcheetah: {card} ({jax.default_backend()}), jax {jax.__version__}, seed {args.seed}")
    print(f"expected evaluations at env steps {eval_points(cfg)}", flush=True)
    rows = run(args.out, cfg, args.seed, concurrent=args.concurrent, stop_after=args.stop_after)
    print_table(rows)
    return rows


if __name__ == "__main__":
    main()
