"""Checkpoints of the whole train state, through orbax.

Orbax writes each checkpoint into a temporary folder and renames it into place when complete, so a kill
during a save leaves the previous checkpoints intact (we never hand-roll that). What is saved is the full
sweep state: every parameter, optimiser state, normaliser, buffer, RNG key and stage counter, for all runs.
A checkpoint is named by the number of stages completed.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

PyTree = Any


class Checkpointer:
    """Saves at stage boundaries, keeps the last ``keep`` and restores the newest intact one."""

    def __init__(self, directory: Path, *, keep: int):
        self.directory = Path(directory).absolute()
        # With jax.distributed each process checkpoints its own runs into its own folder: orbax must treat
        # this process as the only one (no cross-host barriers, this host writes the metadata).
        me = jax.process_index()
        # ... and orbax refuses process-local jax.Arrays in a multi-process job: save host copies then
        self._host_copies = jax.process_count() > 1
        multiprocessing = ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"olbo-process-{me}"
        )
        # newer orbax refuses create=True together with active_processes: make the folder here
        Path(self.directory).mkdir(parents=True, exist_ok=True)
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=False, enable_async_checkpointing=False,
                multiprocessing_options=multiprocessing,
            ),
        )

    def steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def save(self, stages_done: int, state: PyTree) -> None:
        if self._host_copies:
            state = jax.device_get(state)
        self._manager.save(stages_done, args=ocp.args.StandardSave(state))
        self._manager.wait_until_finished()

    def restore_latest(self, like: PyTree) -> tuple[int, PyTree] | None:
        """``(stages_done, state)`` from the newest checkpoint that restores; ``None`` if none does.

        ``like`` gives the structure, shapes, dtypes and shardings. A damaged checkpoint (a truncated or
        missing file) is reported on stderr and the next older one is tried.
        """
        if self._host_copies:
            abstract = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), like)
        else:
            abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like)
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
            if self._host_copies:
                state = jax.tree_util.tree_map(lambda x, l: jax.device_put(x, l.sharding), state, like)
            return step, state
        return None

    def close(self) -> None:
        self._manager.close()
