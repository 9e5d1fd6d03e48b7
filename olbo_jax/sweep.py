"""Seeds x hyperparameters in one compiled program, sharded over the visible devices.

A sweep of ``R`` runs (:func:`olbo_jax.config.sweep_runs`) is the stage's per-run functions under
``jax.vmap``: every leaf of the state has a leading ``[R]`` axis, and the traced hyperparameters
(:class:`olbo_jax.config.HParams`) are ``[R]`` vectors, so changing a learning rate or a KL radius never
recompiles. Each run's PRNG key is ``PRNGKey(seed)``: seed 1 inside a sweep draws exactly the numbers of
seed 1 alone.

With several devices the run axis is sharded over a 1-D ``jax.sharding.Mesh`` named ``"runs"`` (the
largest device count that divides ``R``); XLA then runs each device's runs on that device with no
communication, since runs never interact.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from olbo_jax import engines, envs, train_state
from olbo_jax.config import Config, HParams, stack_hparams, sweep_runs
from olbo_jax.stage import Stage, TrainState, make_stage


def make_env(config: Config):
    """The env of ``config`` with its episode length and physics engine."""
    return envs.make(config.env, episode_length=config.episode_length, physics=config.physics)


def compiler_options(env) -> dict[str, Any] | None:
    """XLA options for programs that step ``env``: its physics engine's (:mod:`olbo_jax.engines`; Warp's
    run its kernels as CUDA graphs of any size), ``None`` for an env without one."""
    return engines.compiler_options(getattr(env, "physics", None))


def devices_for(num_runs: int, devices: Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices the sweep shards over: the most of ``devices`` (default all) whose count divides ``R``."""
    devices = list(jax.devices() if devices is None else devices)
    n = max(d for d in range(1, len(devices) + 1) if num_runs % d == 0)
    return devices[:n]


def _wait(tree, poll: float = 0.002) -> None:
    """``block_until_ready`` that returns to Python every ``poll`` seconds, so that a signal handler (a
    Ctrl-C during a long phase) runs at once instead of when the device finishes."""
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if isinstance(x, jax.Array)]
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll)


def process_runs(runs: list[dict], process_index: int, process_count: int) -> list[dict]:
    """The runs process ``process_index`` of ``process_count`` trains: every ``process_count``-th one.

    Runs never interact, so with ``jax.distributed`` each host trains its own share on its local devices,
    and writes its own metrics and checkpoints; nothing crosses hosts during training.
    """
    if not 0 <= process_index < process_count:
        raise ValueError(f"process index {process_index} out of range for {process_count} processes")
    return runs[process_index::process_count]


class Sweep:
    """The compiled, vmapped, sharded stage of one config.

    Attributes:
      runs: one dict per run (``run``, ``seed``, each sweepable hyperparameter).
      hparams: ``[R]``-stacked :class:`HParams`, placed on the devices.
      devices: the devices in use.
    """

    def __init__(
        self,
        config: Config,
        *,
        devices: Sequence[jax.Device] | None = None,
        env=None,
        process_index: int = 0,
        process_count: int = 1,
    ):
        self.config = config
        self.env = make_env(config) if env is None else env
        self.stage: Stage = make_stage(config, self.env)
        self.runs = process_runs(sweep_runs(config), process_index, process_count)
        if not self.runs:
            raise ValueError(f"process {process_index} of {process_count} has no run: a sweep of "
                             f"{config.sweep_size} run(s) needs at most that many processes")
        self.devices = devices_for(len(self.runs), jax.local_devices() if devices is None else devices)
        self.mesh = Mesh(np.asarray(self.devices), ("runs",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("runs"))
        self.hparams: HParams = jax.device_put(stack_hparams(self.runs), self.sharding)
        # donation lets XLA update the buffer in place; the CPU backend ignores it with a warning
        donate = (0,) if self.devices[0].platform != "cpu" else ()
        s, rep = self.sharding, NamedSharding(self.mesh, PartitionSpec())
        opts = compiler_options(self.env)
        self._init = jax.jit(jax.vmap(self.stage.init), out_shardings=s)
        # every phase and the fused step take the stage counter unbatched (in_axes None): every run of a
        # sweep is at the same stage, so OLBO's warm-up/joint ``lax.cond`` stays a branch under vmap
        # (olbo.policy_phase); the other phases ignore it
        st = self.stage
        self._programs = {
            name: jax.jit(jax.vmap(st.phase(name), in_axes=(0, 0, None)), in_shardings=(s, s, rep),
                          out_shardings=(s, s), donate_argnums=donate, compiler_options=opts)
            for name in (*st.phase_names, "step")
        }

    @property
    def num_runs(self) -> int:
        return len(self.runs)

    def keys(self) -> jax.Array:
        """``[R, 2]``: ``PRNGKey(seed)`` of each run."""
        return jax.device_put(np.stack([np.asarray(jax.random.PRNGKey(r["seed"])) for r in self.runs]), self.sharding)

    def init(self) -> TrainState:
        """The ``[R]`` initial state."""
        return self._init(self.keys())

    def abstract_state(self) -> Any:
        """Shapes, dtypes and shardings of the state, without computing it (for restoring checkpoints)."""
        shapes = jax.eval_shape(jax.vmap(self.stage.init), self.keys())
        return jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.sharding), shapes
        )

    def program(self, name: str):
        """The jitted, vmapped program of phase ``name`` (or ``"step"``, the whole stage), called as
        ``program(state, hparams, stage)``: to ``.lower(...).compile()`` it alone (benchmarks)."""
        return self._programs[name]

    def run_phase(self, name: str, state: TrainState, stage) -> tuple[TrainState, dict[str, jax.Array]]:
        """Phase ``name`` (one of ``stage.phase_names``, or ``"step"``: all four) for every run, waited for.

        ``stage`` is the runs' shared stage counter (``state.stage[0]``); metrics stay on the device.
        """
        state, metrics = self._programs[name](state, self.hparams, stage)
        _wait(state)
        return state, metrics

    def final_eval(self, state: TrainState, *, fused: bool = False) -> dict[str, np.ndarray]:
        """``eval_with_collect``: ``eval_return`` and ``eval_env_steps`` ``[R]`` (host) of ``state``'s policy.

        Runs a program the stages already compiled on ``state`` and keeps only the metrics of its
        evaluation episodes: the collection phase, or with ``fused`` the whole stage (whose evaluation
        episodes run first, on the policy given; that costs a stage's time). The state it returns is
        dropped, and on a GPU ``state`` is donated to it: save ``state`` before, and use it no more.
        """
        if not self.config.eval_with_collect:
            raise ValueError("final_eval needs eval_with_collect: without it each stage evaluates its own policy")
        _, metrics = self.run_phase("step" if fused else "collect", state, jax.device_get(state.stage[0]))
        return jax.device_get({k: metrics[k] for k in ("eval_return", "eval_env_steps")})

    def run_stage(self, state: TrainState, *, fused: bool = False) -> tuple[TrainState, dict[str, np.ndarray], dict[str, float]]:
        """One stage for every run: ``(state, metrics [R] on the host, wall seconds per phase)``.

        By default the four phases run as four programs, each timed to completion, so the metrics carry
        the wall time of each phase; ``fused=True`` runs :attr:`Stage.step`, the whole stage as one
        program, and reports only its total.
        """
        times: dict[str, float] = {}
        metrics: dict[str, Any] = {}
        t_stage = time.perf_counter()
        # the shared stage counter (runs start and stop together); one scalar read, before any work
        stage = jax.device_get(state.stage[0])
        for name in ("step",) if fused else self.stage.phase_names:
            t0 = time.perf_counter()
            state, m = self.run_phase(name, state, stage)
            if not fused:
                times[f"time_{name}"] = time.perf_counter() - t0
            train_state.merge(metrics, m)
        times["time_stage"] = time.perf_counter() - t_stage
        return state, jax.device_get(metrics), times
