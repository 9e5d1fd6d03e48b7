"""Checkpoints of the whole train state, through orbax, saved asynchronously.

Orbax writes each checkpoint into a temporary folder and renames it into place when complete, so a kill
during a save leaves the previous checkpoints intact (we never hand-roll that). What is saved is the full
sweep state: every parameter, optimiser state, normaliser, buffer, RNG key and stage counter, for all runs.
A checkpoint is named by the number of stages completed.

Saves are asynchronous (orbax's ``enable_async_checkpointing``): :meth:`Checkpointer.save` copies the state
to host memory (``jax.device_get``, waited for) and hands the copy to orbax, whose background thread writes
it while the next stage runs. The copy is taken first because the stage programs donate the state's device
buffers on a GPU (:class:`olbo_jax.sweep.Sweep`): what orbax writes must not be a buffer the next stage
may overwrite, and an orbax version that moves some arrays to the host in its background thread would
read freed buffers. A save waits for the one before it to finish, so at most one is in flight, and
:meth:`close` (every exit of the host loop, a signal's or a non-finite stop's included) waits for the last.
A kill before a save completes leaves only its temporary folder, which a restore passes over: the newest
complete checkpoint is the one a resume starts from.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

PyTree = Any


class Checkpointer:
    """Saves at stage boundaries (in the background), keeps the last ``keep`` and restores the newest intact
    one. ``asynchronous=False`` makes each :meth:`save` return only when its checkpoint is complete."""

    def __init__(self, directory: Path, *, keep: int, asynchronous: bool = True):
        self.directory = Path(directory).absolute()
        self.asynchronous = asynchronous
        # With jax.distributed each process checkpoints its own runs into its own folder: orbax must treat
        # this process as the only one (no cross-host barriers, this host writes the metadata).
        me = jax.process_index()
        multiprocessing = ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"olbo-process-{me}"
        )
        # newer orbax refuses create=True together with active_processes: make the folder here
        Path(self.directory).mkdir(parents=True, exist_ok=True)
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=False, enable_async_checkpointing=asynchronous,
                multiprocessing_options=multiprocessing,
            ),
        )

    def steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def save(self, stages_done: int, state: PyTree) -> float:
        """Starts saving ``state`` as checkpoint ``stages_done``; returns the seconds it held the caller (the
        wait for the previous save, the copy to the host, orbax's start; with ``asynchronous=False`` the
        whole write). Host copies also serve a multi-process job: orbax refuses process-local jax.Arrays there.
        """
        t0 = time.perf_counter()
        host = jax.device_get(state)
        self._manager.save(stages_done, args=ocp.args.StandardSave(host))
        if not self.asynchronous:
            self._manager.wait_until_finished()
        return time.perf_counter() - t0

    def wait(self) -> float:
        """Waits until the save in flight (if any) is complete; returns the seconds waited."""
        t0 = time.perf_counter()
        self._manager.wait_until_finished()
        return time.perf_counter() - t0

    def restore_latest(self, like: PyTree) -> tuple[int, PyTree] | None:
        """``(stages_done, state)`` from the newest checkpoint that restores; ``None`` if none does.

        ``like`` gives the structure, shapes, dtypes and shardings. A damaged checkpoint (a truncated or
        missing file) is reported on stderr and the next older one is tried. The arrays are read into host
        memory, then placed as ``like`` says.
        """
        self.wait()
        abstract = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), like)
        for step in reversed(self.steps()):
            try:
                state = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
            except Exception as err:  # orbax raises many types for damaged files
                first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                print(
                    f"olbo: checkpoint {step} in {self.directory} is damaged ({first[:200]}); trying an older one",
                    file=sys.stderr,
                )
                continue
            return step, jax.tree_util.tree_map(lambda x, l: jax.device_put(x, l.sharding), state, like)
        return None

    def close(self) -> float:
        """Waits for the save in flight, then releases orbax's threads; returns the seconds waited."""
        t0 = time.perf_counter()
        self._manager.close()
        return time.perf_counter() - t0
