"""What every benchmark here shares: the timer, the JSON-lines recorder of rows and the table printer.

- :func:`time_calls` times a jitted function: its first call (tracing and compiling included), then
  ``repeats`` more, each ended by ``jax.block_until_ready``; :func:`time_command` times a fresh process.
- :class:`Recorder` appends each row to a JSON-lines file the moment it is made (a run stopped by a time
  limit keeps what it measured), echoes it on stdout, and spends a time budget: a row that no longer fits
  is written as ``skipped``, one that raises as ``error``, and neither loses the others.
- :func:`table` prints rows as a markdown table, the form ``benchmarks/RESULTS.md`` quotes.

Timings follow one rule: the baseline runs in the same process, after its own compiling call.
"""

from __future__ import annotations

import json
import math
import os
import resource
import statistics
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax


class Timing(NamedTuple):
    """Wall seconds of a function's calls: ``first_s`` the first (its compile included), ``times`` the later ones."""

    first_s: float
    times: tuple[float, ...]
    out: Any  # the last call's result

    @property
    def median_s(self) -> float:
        return statistics.median(self.times)

    @property
    def best_s(self) -> float:
        return min(self.times)


def time_calls(fn: Callable, *args, repeats: int, chain: bool = False) -> Timing:
    """Calls ``fn(*args)`` ``1 + repeats`` times, each waited for with ``jax.block_until_ready``.

    With ``chain`` each call's result is the next call's only argument: a state that the call donates
    (a ``Sweep`` phase on a GPU) cannot be passed twice.
    """
    times = []
    out = None
    for _ in range(1 + repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        if chain:
            args = (out,)
    return Timing(times[0], tuple(times[1:]), out)


class Ran(NamedTuple):
    """A finished process: its ``returncode``, ``stdout``, ``stderr``, and the seconds it took."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float
    cpu_s: float  # user + system: on a machine shared with other jobs, the steadier of the two


def time_command(command: Sequence[str], *, env: Mapping[str, str] | None = None, timeout: float | None = None) -> Ran:
    """Runs ``command`` in a fresh process (imports and start-up paid as a user pays them) and times it."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(list(command), capture_output=True, text=True, timeout=timeout,
                          env=None if env is None else {**os.environ, **env})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return Ran(proc.returncode, proc.stdout, proc.stderr, wall, cpu)


def device_fields() -> dict[str, str]:
    """The fields that name the device a row was measured on."""
    dev = jax.devices()[0]
    return {"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__}


def device_line() -> str:
    """The device as the first line of a printed table."""
    return f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}"


class Recorder:
    """Rows to a JSON-lines file as they are made, each echoed on stdout, under a time budget.

    ``path``: the file, appended to (a resumed run adds to it), or emptied first with ``fresh``; ``None``
    keeps the rows in :attr:`rows` only. ``head``: the fields every row starts with (often
    :func:`device_fields`); with ``elapsed`` every row also says the seconds since the recorder began
    (``elapsed_s``). ``echo``: how a row is printed, ``None`` not at all. ``budget``: the seconds the whole
    run may take, which :meth:`attempt` checks.
    """

    def __init__(self, path: Path | None = None, *, head: dict | None = None, elapsed: bool = False,
                 echo: Callable[[dict], str] | None = json.dumps, budget: float = math.inf, fresh: bool = False):
        self.path, self.head, self.elapsed, self.echo, self.budget = path, dict(head or {}), elapsed, echo, budget
        self.rows: list[dict] = []
        self.t0 = time.perf_counter()
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            if fresh:
                path.write_text("")

    def seconds(self) -> float:
        """Seconds since the recorder began."""
        return time.perf_counter() - self.t0

    def left(self) -> float:
        """Seconds left of the budget."""
        return self.budget - self.seconds()

    def write(self, row: dict) -> dict:
        """Appends ``row`` (after :attr:`head`) to the file at once and echoes it; returns it as written."""
        row = {**self.head, **({"elapsed_s": round(self.seconds(), 1)} if self.elapsed else {}), **row}
        self.rows.append(row)
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(json.dumps(row) + "\n")
        if self.echo is not None:
            print(self.echo(row), flush=True)
        return row

    def attempt(self, fn: Callable, *args, need: float = 0.0, tag: dict | None = None, **kwargs):
        """``fn(*args, **kwargs)``, or ``None`` after writing a ``skipped`` row (less than ``need`` seconds of
        the budget left) or an ``error`` row (it raised). ``tag``: the fields that name the row either way."""
        tag = tag or {}
        if self.left() < need:
            self.write({**tag, "skipped": f"{self.left():.0f} s left, about {need:.0f} s needed"})
            return None
        try:
            return fn(*args, **kwargs)
        except Exception as err:  # noqa: BLE001 (a benchmark row failing must not lose the others)
            self.write({**tag, "error": f"{type(err).__name__}: {err}"[:800]})
            return None


Cell = str | Callable[[dict], str]


def table(rows: Sequence[Mapping], columns: Sequence[tuple[str, Cell]]) -> str:
    """``rows`` as a markdown table. ``columns``: ``(header, cell)`` pairs, a cell a format string of the
    row's fields (``"{batch:,}"``) or a function of the row."""
    def cell(spec: Cell, row: Mapping) -> str:
        return spec(row) if callable(spec) else spec.format_map(row)

    lines = ["| " + " | ".join(head for head, _ in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(spec, row) for _, spec in columns) + " |" for row in rows]
    return "\n".join(lines)
