"""``experiments.figures``' job selection: ``--jobs`` runs only the named jobs, an unknown one is a usage error."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `experiments` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))

from experiments import figures  # noqa: E402


def test_jobs_selects_the_named_jobs_in_figure_order(tmp_path, monkeypatch):
    from olbo_jax import train

    trained = []
    monkeypatch.setattr(train, "train", lambda config, out, **kw: trained.append((out.name, config.algo, config.stages)) or 0)
    wanted = ("fig1-halfcheetah-mf-trpo", "fig1-halfcheetah-olbo")
    assert figures.run("figure1", tmp_path, budget=60, fraction=0.125, jobs=wanted) == 0
    # figure order (olbo before mf-trpo), not the order named; 24 stages * 0.125 = 3
    assert trained == [("fig1-halfcheetah-olbo", "olbo", 3), ("fig1-halfcheetah-mf-trpo", "mf-trpo", 3)]


def test_unknown_job_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        figures.main(["figure1", "--jobs", "fig1-halfcheetah-olbo", "fig9-nope"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fig9-nope" in err and "fig1-halfcheetah-olbo" in err.split("(jobs:")[1]
