"""``benchmarks.stage_profile``: a phase's trace read back and reduced to ops, busy time and top ops."""

from __future__ import annotations

import glob
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `benchmarks` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))

from benchmarks import stage_profile  # noqa: E402
from helpers import shared_sweep  # noqa: E402


def test_summary_of_a_trace_counts_the_ops_that_ran(tmp_path):
    f = jax.jit(lambda x: jnp.sort(jnp.tanh(x @ x), axis=0).sum())
    x = jnp.ones((128, 128))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        for _ in range(3):
            f(x).block_until_ready()
    (path,) = glob.glob(f"{tmp_path}/**/*.xplane.pb", recursive=True)
    s = stage_profile.summarize(path)
    assert s["ops"] >= 3 and s["busy_s"] > 0
    assert sum(t["count"] for t in s["top"]) <= s["ops"]
    assert any("sort" in t["op"] for t in s["top"])  # the sort is one of this program's few ops


def test_each_phase_of_a_stage_gets_its_row():
    from olbo_jax import config as cfg

    sweep = shared_sweep(cfg.make_config("swimmer", "l1-mb-trpo", "smoke", seeds=(0,)))
    state, _, _ = sweep.run_stage(sweep.init())
    state, rows = stage_profile.profile_sweep(sweep, state)
    assert [r["phase"] for r in rows] == list(sweep.stage.phase_names)
    for r in rows:
        assert r["wall_s"] > 0 and r["ops"] > 0 and 0 < r["busy_s"]
    assert int(jax.device_get(state.stage[0])) == 2  # the profiled phases ran a real stage
    assert "| collect |" in stage_profile.table(rows)


def test_only_the_named_phases_are_profiled():
    from olbo_jax import config as cfg

    sweep = shared_sweep(cfg.make_config("swimmer", "l1-mb-trpo", "smoke", seeds=(0,)))
    state, _, _ = sweep.run_stage(sweep.init())
    _, rows = stage_profile.profile_sweep(sweep, state, phases=("model", "policy"))
    assert [r["phase"] for r in rows] == ["model", "policy"]
    assert stage_profile.profile_phases("olbo") == ("model", "policy") and stage_profile.profile_phases("l1-mb-trpo") is None
