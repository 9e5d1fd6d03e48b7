"""The pinned-metrics check itself: exact where the machine matches, strict where it does not.

``helpers.assert_pinned`` compares to the bit only where the CPU fingerprint is the pin's; elsewhere each row
must satisfy what any correct run satisfies (``helpers._must_hold``). These tests feed it a pinned row
and perturbations of it, so both paths are seen to pass what they should and to fail what they should.
"""

from __future__ import annotations

import copy
import json
import math

import pytest

import helpers
from helpers import PINNED, PRE_TRAINING_RTOL, _must_hold


def _pinned_rows(name="noisy-halfcheetah-l1-dg"):
    return json.loads((PINNED / f"{name}.json").read_text())["rows"]


def _moved(row, key, factor):
    out = copy.deepcopy(row)
    out[key] = out[key] * factor
    return out


def test_a_pinned_row_holds_against_itself_and_within_the_measured_rounding():
    for row in _pinned_rows():
        _must_hold("pin", row, row)
        stage0 = row["stage"] == 0
        for key in helpers.PRE_TRAINING:
            if stage0 and key in row:
                _must_hold("pin", _moved(row, key, 1 + PRE_TRAINING_RTOL / 4), row)


@pytest.mark.parametrize("key", helpers.PRE_TRAINING)
def test_stage_0_pre_training_quantities_off_by_more_than_the_tolerance_fail(key):
    row = next(r for r in _pinned_rows() if r["stage"] == 0)
    with pytest.raises(AssertionError):
        _must_hold("pin", _moved(row, key, 1 + 10 * PRE_TRAINING_RTOL), row)


def test_later_quantities_may_move_by_amplified_rounding_but_not_break_their_laws():
    later = next(r for r in _pinned_rows() if r["stage"] > 0)
    _must_hold("pin", _moved(later, "eval_return", 3.0), later)  # amplification across CPUs: allowed
    for key, value in [("trpo_kl", later["max_kl"] * 1.5), ("trpo_accepted", 1.5), ("model_train_loss", -1.0),
                       ("eval_return", math.nan), ("physics_unstable", 2.0), ("env_steps", later["env_steps"] + 1),
                       ("max_kl", later["max_kl"] * (1 + 1e-7))]:
        with pytest.raises(AssertionError):
            _must_hold("pin", {**later, key: value}, later)
    with pytest.raises(AssertionError):  # a metric gone or added
        _must_hold("pin", {k: v for k, v in later.items() if k != "trpo_kl"}, later)


def test_exact_bits_are_required_only_where_the_fingerprint_is_the_pin_s(monkeypatch):
    name = "smoke-swimmer-olbo"
    pinned = json.loads((PINNED / f"{name}.json").read_text())
    rows = copy.deepcopy(pinned["rows"])
    last = rows[-1]
    last["eval_return"] = math.nextafter(last["eval_return"], math.inf)  # one ulp
    monkeypatch.setattr(helpers, "cpu_fingerprint", lambda: pinned["fingerprint"])
    with pytest.raises(AssertionError):
        helpers.assert_pinned(name, rows)
    monkeypatch.setattr(helpers, "cpu_fingerprint", lambda: {**pinned["fingerprint"], "vector": ["avx512f"]})
    helpers.assert_pinned(name, rows)


def test_the_fingerprint_names_an_xla_isa_limit(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_cpu_max_isa=avx")
    assert helpers.cpu_fingerprint()["xla_cpu_max_isa"] == "AVX"
    monkeypatch.setenv("XLA_FLAGS", "")
    assert "xla_cpu_max_isa" not in helpers.cpu_fingerprint()


def test_the_fingerprint_names_the_compile_flags_and_bits_pinned_under_other_flags_are_not_compared(monkeypatch):
    """The tests' own compile flags (conftest's ``TEST_XLA_FLAGS``) are in the fingerprint, in any order; a
    pin written under other flags is checked by what must hold, not to the bit."""
    from conftest import TEST_XLA_FLAGS

    monkeypatch.setenv("XLA_FLAGS", " ".join(["--xla_force_host_platform_device_count=4", *reversed(TEST_XLA_FLAGS)]))
    assert helpers.cpu_fingerprint()["xla_flags"] == sorted(TEST_XLA_FLAGS)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    assert "xla_flags" not in helpers.cpu_fingerprint()
    name = "smoke-swimmer-olbo"
    pinned = json.loads((PINNED / f"{name}.json").read_text())
    rows = copy.deepcopy(pinned["rows"])
    rows[-1]["eval_return"] = math.nextafter(rows[-1]["eval_return"], math.inf)
    monkeypatch.setattr(helpers, "cpu_fingerprint", lambda: {**pinned["fingerprint"], "xla_flags": ["--xla_cpu_other"]})
    helpers.assert_pinned(name, rows)
