"""Checkpoints of the whole train state, through orbax, saved asynchronously.

Orbax writes each checkpoint into a temporary folder and renames it into place when complete, so a kill
during a save leaves the previous checkpoints intact (we never hand-roll that). What is saved is the full
sweep state: every parameter, optimiser state, normaliser, buffer, RNG key and stage counter, for all runs.
A checkpoint is named by the number of stages completed. :func:`restore_entries` reads a part of one (the
policy alone, :mod:`olbo_jax.policy_io`) without the rest.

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

import contextlib
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp
from absl import logging as absl_logging

PyTree = Any


class Checkpointer:
    """Saves at stage boundaries (in the background), keeps the last ``keep`` and restores the newest intact
    one. ``asynchronous=False`` makes each :meth:`save` return only when its checkpoint is complete."""

    def __init__(self, directory: Path, *, keep: int, asynchronous: bool = True):
        self.directory = Path(directory).absolute()
        self.asynchronous = asynchronous
        # With jax.distributed each process checkpoints its own runs into its own folder: orbax must treat
        # this process as the only one (no cross-host barriers, this host writes the metadata and the arrays).
        if jax.process_count() > 1:
            _orbax_sees_one_process()
        multiprocessing = ocp.options.MultiprocessingOptions(
            primary_host=0, active_processes={0}, barrier_sync_key_prefix=f"olbo-process-{jax.process_index()}"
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
        restored = _newest_that_restores(
            self.directory, self.steps(), lambda step: self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        )
        if restored is None:
            return None
        step, state = restored
        return step, jax.tree_util.tree_map(lambda x, l: jax.device_put(x, l.sharding), state, like)

    def close(self) -> float:
        """Waits for the save in flight, then releases orbax's threads; returns the seconds waited."""
        t0 = time.perf_counter()
        self._manager.close()
        return time.perf_counter() - t0


def _orbax_sees_one_process() -> None:
    """Makes orbax, in this process, see itself as process 0 of a job in which it is the only active one.

    The runs of a multi-process sweep never interact (:func:`olbo_jax.sweep.process_runs`): each process
    saves its own state into its own folder, so orbax's multi-host protocol (barriers, one primary host)
    has nothing to coordinate. Its ``MultiprocessingOptions`` make a process other than 0 the primary host
    of its folder, but orbax 0.11-0.12's numpy, scalar and string handlers write only where
    ``multihost.process_index() == 0``: a process other than 0 wrote checkpoints whose metadata named
    arrays it never wrote, which neither resumed nor loaded. Orbax reads the process index through that one
    function, so answering 0 there (with ``active_processes={0}``, which skips every barrier) makes each
    process write its whole checkpoint, as a single-process job does. Host arrays only: orbax's
    ``jax.Array`` handler refuses process-local arrays in a multi-process job, which is why
    :meth:`Checkpointer.save` hands it host copies.
    """
    from orbax.checkpoint._src.multihost import multihost

    multihost.process_index = lambda: 0


def _newest_that_restores(directory: Path, steps: Sequence[int], restore: Callable[[int], PyTree]):
    """``(step, restore(step))`` for the newest of ``steps`` that restores, or ``None``. A damaged checkpoint
    (a truncated or missing file) is reported on stderr and the next older one is tried."""
    for step in sorted(steps, reverse=True):
        try:
            return step, restore(step)
        except Exception as err:  # orbax raises many types for damaged files
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            print(f"olbo: checkpoint {step} in {directory} is damaged ({first[:200]}); trying an older one",
                  file=sys.stderr)
    return None


@contextlib.contextmanager
def _absl_quiet():
    """absl's (orbax's) log at errors only, for the block."""
    before = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        yield
    finally:
        absl_logging.set_verbosity(before)


def restore_entries(directory: Path, names: Sequence[str], *, step: int | None = None) -> tuple[int, dict[str, PyTree]]:
    """``(stages_done, {name: entry})``: the top-level entries ``names`` of the saved state (``"policy"``,
    ``"obs_norm"``...) in the newest intact checkpoint of ``directory``, or in checkpoint ``step``.

    Orbax's partial restore reads those arrays alone (a paper-preset checkpoint's policy is a few thousand
    of its millions of numbers: no buffer, no model) into host numpy arrays, as dicts and lists named as
    saved. No sharding is asked for, so a checkpoint written on any device (a GPU's) restores on a CPU, and
    no structure is needed beforehand: the checkpoint's metadata gives it. Nothing is written.

    Raises ``FileNotFoundError`` when no checkpoint restores, or ``step`` is not one of them.
    """
    directory = Path(directory).absolute()
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory} holds no checkpoints")
    with _absl_quiet():  # a read-only manager warns, on stderr, that it is read-only and will not save
        manager = ocp.CheckpointManager(
            directory, item_handlers=ocp.PyTreeCheckpointHandler(),
            options=ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False),
        )
    try:
        steps = sorted(manager.all_steps())
        if step is not None and step not in steps:
            listed = ", ".join(map(str, steps)) or "none"
            raise FileNotFoundError(f"{directory} has no checkpoint after {step} stages (checkpoints: {listed})")

        def restore(s: int):
            tree = manager.item_metadata(s).tree
            missing = [n for n in names if n not in tree]
            if missing:
                raise KeyError(f"the saved state has no {', '.join(missing)}")
            wanted = {n: tree[n] for n in names}
            item = jax.tree_util.tree_map(lambda m: np.zeros(m.shape, m.dtype), wanted)
            as_numpy = jax.tree_util.tree_map(lambda m: ocp.RestoreArgs(restore_type=np.ndarray), wanted)
            return manager.restore(s, args=ocp.args.PyTreeRestore(item=item, restore_args=as_numpy, partial_restore=True))

        restored = _newest_that_restores(directory, steps if step is None else [step], restore)
        if restored is None:
            raise FileNotFoundError(f"no checkpoint in {directory} restores" if step is None else
                                    f"checkpoint {step} in {directory} does not restore")
        return restored
    finally:
        manager.close()
