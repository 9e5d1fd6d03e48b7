"""``benchmarks.common``: the timer every benchmark uses, the JSON-lines recorder of rows and the table printer."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `benchmarks` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))

from benchmarks.common import Recorder, table, time_calls  # noqa: E402


def test_time_calls_makes_one_first_call_and_repeats_more():
    calls = []
    t = time_calls(lambda x: calls.append(x) or x + 1, 1, repeats=3)
    assert calls == [1, 1, 1, 1] and len(t.times) == 3 and t.out == 2
    assert t.best_s <= t.median_s and t.first_s > 0


def test_a_chained_call_gets_the_state_the_previous_one_returned():
    # a donated state cannot be passed twice: 0 -> 1 -> 2 -> 3 over the first call and two repeats
    t = time_calls(lambda s: s + 1, jnp.int32(0), repeats=2, chain=True)
    assert int(t.out) == 3


def test_rows_are_in_the_file_as_they_are_written(tmp_path, capsys):
    path = tmp_path / "out" / "rows.jsonl"
    rec = Recorder(path, head={"device": "cardX"}, echo=lambda r: f"row {r['n']}")
    rec.write({"n": 1})
    assert json.loads(path.read_text()) == {"device": "cardX", "n": 1}  # before the run ends
    rec.write({"n": 2})
    assert [json.loads(line)["n"] for line in path.read_text().splitlines()] == [1, 2] == [r["n"] for r in rec.rows]
    assert capsys.readouterr().out == "row 1\nrow 2\n"
    Recorder(path, echo=None).write({"n": 3})  # a resumed run appends
    Recorder(path, echo=None, fresh=True).write({"n": 4})  # a fresh one starts the file again
    assert [json.loads(line)["n"] for line in path.read_text().splitlines()] == [4]


def test_a_row_that_does_not_fit_or_fails_loses_no_other(tmp_path):
    rec = Recorder(tmp_path / "rows.jsonl", echo=None, budget=100.0)
    assert rec.attempt(lambda: {"n": 1}, need=10.0) == {"n": 1}
    assert rec.attempt(lambda: {"n": 2}, need=1e9, tag={"kind": "big"}) is None
    assert rec.attempt(lambda: 1 / 0, tag={"kind": "broken"}) is None
    big, broken = rec.rows
    assert big["kind"] == "big" and "about 1000000000 s needed" in big["skipped"]
    assert broken == {"kind": "broken", "error": "ZeroDivisionError: division by zero"}


def test_table_cells_are_format_strings_or_functions():
    rows = [{"env": "swimmer", "sps": 12345.6}, {"env": "halfcheetah", "sps": 7.0}]
    text = table(rows, (("env", "{env}"), ("steps/s", "{sps:,.0f}"), ("len", lambda r: str(len(r["env"])))))
    assert text.splitlines() == ["| env | steps/s | len |", "|---|---|---|", "| swimmer | 12,346 | 7 |",
                                 "| halfcheetah | 7 | 11 |"]
