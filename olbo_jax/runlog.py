"""What a run writes in its folder: ``config.json``, ``metrics.jsonl`` and, with ``eval_with_collect``,
``final_eval.jsonl``.

* ``config.json`` is written once, atomically (a temporary file renamed over), before anything compiles.
* ``metrics.jsonl`` holds one JSON object per run (seed x hyperparameters) per stage. Each line is written
  whole with one ``write`` and flushed; a reader (and ``--resume``) ignores a partial last line, which only
  a kill in the middle of that write can leave.
* ``final_eval.jsonl`` (``eval_with_collect`` only) holds one object per run: the run's identifying keys
  (``run``, ``seed``, the hyperparameters), ``stage`` (stages done), ``env_steps`` and the final policy's
  ``eval_return``. It is rewritten whole, atomically, each time training ends normally.
* ``host_times.jsonl`` holds the host's side of each process that trained in the folder, appended as it
  goes: a ``start`` line (seconds from the process's start to its imports done, the sweep built, the
  state initialised or restored), a ``save`` line per checkpoint (the seconds it held the loop) and an
  ``end`` line (the wait for the last save, the process's age at the end). The stages' own wall times are
  the ``time_*`` fields of ``metrics.jsonl``; together they split a run's wall time.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
FINAL_EVAL_FILE = "final_eval.jsonl"
CHECKPOINT_DIR = "checkpoints"
HOST_TIMES_FILE = "host_times.jsonl"


class RunDirError(Exception):
    """A folder that cannot hold this run (exists without --resume, unwritable, nothing to resume...)."""


def holds_run(out: Path) -> bool:
    """Whether ``out`` already holds a run's files."""
    return any((out / name).exists() for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_DIR))


def read_config(out: Path) -> dict[str, Any]:
    """The parsed ``config.json`` of the run in ``out``: ``config``, ``versions``, ``host``, ``devices``..."""
    return json.loads((out / CONFIG_FILE).read_text())


def check_writable(out: Path) -> None:
    """Raises :class:`RunDirError` unless ``out`` exists (or can be made) and takes a file; writes nothing."""
    probe_parent = out
    while not probe_parent.exists():
        probe_parent = probe_parent.parent
    if not probe_parent.is_dir():
        raise RunDirError(f"--out {out}: {probe_parent} is not a folder")
    if not os.access(probe_parent, os.W_OK | os.X_OK):
        raise RunDirError(f"--out {out}: {probe_parent} is not writable")


def write_atomic(path: Path, payload: bytes) -> None:
    """Writes ``payload`` to ``path`` via a temporary file in the same folder, fsync and a rename: a
    reader sees the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def check_new_file(path: Path, *, overwrite: bool = False) -> None:
    """Raises :class:`RunDirError` unless ``path`` can take a new file: its folder exists and is writable,
    and ``path`` is not there already (unless ``overwrite``). Writes nothing."""
    path = Path(path)
    if path.is_dir():
        raise RunDirError(f"{path} is a folder")
    if path.exists() and not overwrite:
        raise RunDirError(f"{path} exists; pass --force to replace it")
    folder = path.parent
    if not folder.is_dir():
        raise RunDirError(f"{path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RunDirError(f"{path}: the folder {folder} is not writable")


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` with its suffix, for a writer that takes a file name: renamed onto
    ``path`` when the block ends, removed if it raises. A reader sees the old file or the new one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: Any) -> None:
    """Writes ``data`` as JSON to ``path`` atomically (:func:`write_atomic`)."""
    write_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def _jsonl(rows: Iterable[dict[str, Any]]) -> bytes:
    """One JSON line per row, keys sorted, non-finite floats as null."""
    return b"".join((json.dumps(_clean(r), sort_keys=True) + "\n").encode() for r in rows)


def write_jsonl_atomic(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    """Writes ``rows`` as JSON lines to ``path`` atomically (:func:`write_atomic`)."""
    write_atomic(path, _jsonl(rows))


def _clean(value: Any) -> Any:
    """JSON-safe: non-finite floats become null (JSON has no NaN), numpy scalars become Python ones."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The complete lines of a metrics file (a partial last line, from a kill mid-write, is skipped)."""
    if not path.exists():
        return []
    rows = []
    with open(path, "rb") as f:
        data = f.read()
    for line in data.split(b"\n"):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # only a torn last line can fail to parse
    return rows


def process_start() -> float:
    """The Unix time this process started (Linux: ``/proc/self/stat``), so that start-up counts the
    interpreter and its imports; elsewhere the time this module was imported."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22: start time in clock ticks after boot
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return time.time() - uptime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return _IMPORTED


_IMPORTED = time.time()


class MetricsWriter:
    """Appends whole JSON lines (``metrics.jsonl``'s rows, ``host_times.jsonl``'s), flushed and fsynced."""

    def __init__(self, path: Path):
        self.path = path
        self._file = open(path, "ab")

    def write(self, rows: Iterable[dict[str, Any]]) -> None:
        """Appends the rows; on a write error (a full disk) cuts the file back to its last whole line."""
        payload = _jsonl(rows)
        end = self._file.tell()
        try:
            self._file.write(payload)
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError:
            try:
                self._file.truncate(end)
            except OSError:
                pass  # the reader skips a torn last line anyway
            raise

    def close(self) -> None:
        self._file.close()


def truncate_metrics(path: Path, keep_stages_below: int) -> None:
    """Rewrites ``metrics.jsonl`` keeping the complete lines of stages ``< keep_stages_below``.

    A resume continues from a checkpoint, which may be older than the last metrics written; the lines of
    the stages it repeats are dropped so that each (run, stage) appears once.
    """
    write_jsonl_atomic(path, [r for r in read_metrics(path) if r.get("stage", -1) < keep_stages_below])
