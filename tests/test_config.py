"""The config's single declaration of each field: what SWEEPABLE, HParams, the presets, validation and
``--help`` read off it."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys

import jax.numpy as jnp
import pytest

from olbo_jax import cli, envs
from olbo_jax import config as cfg

FIELDS = {f.name: f for f in dataclasses.fields(cfg.Config)}


def test_the_sweepable_fields_are_the_tuples_of_numbers_and_hparams_leaves_in_their_order():
    numbers = tuple(n for n, f in FIELDS.items() if f.type == "tuple[float, ...]")
    assert cfg.SWEEPABLE == numbers
    assert tuple(f.name for f in dataclasses.fields(cfg.HParams)) == (*cfg.SWEEPABLE, "model_loss")
    config = cfg.make_config("swimmer", "mb-trpo", "smoke", physics="jax", model_loss=("l1", "mse"),
                             max_kl=(0.01, 0.02))
    hp = cfg.stack_hparams(cfg.sweep_runs(config))
    assert [getattr(hp, n).dtype for n in cfg.SWEEPABLE] == [jnp.float32] * len(cfg.SWEEPABLE)
    assert hp.model_loss.dtype == jnp.int32
    # runs: losses slowest, then max_kl, seeds fastest (one seed): l1 0.01, l1 0.02, mse 0.01, mse 0.02
    assert hp.model_loss.tolist() == [cfg.MODEL_LOSSES.index("l1")] * 2 + [cfg.MODEL_LOSSES.index("mse")] * 2
    assert hp.max_kl.tolist() == pytest.approx([0.01, 0.02, 0.01, 0.02])


def test_a_preset_sets_the_values_its_fields_declare_for_the_env():
    assert cfg.preset_values("paper", "swimmer") == {"episodes_per_stage": 60}  # E.4.1
    assert cfg.preset_values("paper", "halfcheetah") == {}  # the defaults are the paper's
    smoke = cfg.preset_values("smoke", "swimmer")
    assert smoke["episodes_per_stage"] == 4 and smoke["stages"] == 2 and smoke["model_hidden"] == (32, 32)
    for preset in cfg.PRESETS:
        for name, value in cfg.preset_values(preset, "halfcheetah").items():
            assert value != FIELDS[name].default, (preset, name)
    with pytest.raises(cfg.ConfigError, match="unknown preset 'nope'; known presets: paper, quick, smoke"):
        cfg.preset_values("nope", "swimmer")


def test_a_field_declaring_an_unknown_preset_fails_where_it_is_declared():
    with pytest.raises(TypeError, match="unknown preset.*smoek"):
        cfg._field(1, "a size", smoek=2)


def test_every_env_a_preset_names_is_registered():
    named = {env for f in FIELDS.values() for v in f.metadata["presets"].values() if isinstance(v, cfg.PerEnv)
             for env in v.envs}
    assert named and named <= set(envs.names())


def _outside(r: cfg.Range, integer: bool):
    for v in (-1, 0, 2, 1.5, math.nan):
        if not (integer and not float(v).is_integer()) and not r.ok(v):
            return int(v) if integer else float(v)
    raise AssertionError(f"no value outside {r.text}")


@pytest.mark.parametrize("name", [n for n, f in FIELDS.items() if f.metadata["range"] is not None])
def test_every_declared_range_is_enforced_and_named(name):
    r = FIELDS[name].metadata["range"]
    bad = _outside(r, FIELDS[name].type == "int")
    with pytest.raises(cfg.ConfigError, match=re.escape(f"{name.replace('_', '-')}: must be {r.text}, got")):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", physics="jax", **{name: bad})


def test_help_gives_each_option_what_it_is_its_range_its_default_and_the_presets_values():
    assert cfg.help_text("episodes_per_stage") == (
        "real exploration episodes a stage collects (E.4.1); must be positive; default: 150 (swimmer: 60); "
        "quick: 10; smoke: 4")
    assert cfg.help_text("max_kl") == "TRPO's step size: the KL of one step (E.4.3); must be > 0; default: 0.01"
    train = next(a for a in cli._build_parser()._actions if a.dest == "command").choices["train"]
    options = {a.dest: a for a in train._actions}
    for name, f in FIELDS.items():
        text = options[name].help
        assert text.startswith(f.metadata["help"].replace("%", "%%")) or name in ("env", "algo", "preset"), name
        if name not in ("env", "algo", "preset"):
            assert "default: " in text, name
        if f.metadata["range"] is not None:
            assert f"must be {f.metadata['range'].text}" in text, name
    assert "docs/usage.md" in options["olbo_block_cg"].help  # where the measured reason for the default is


def test_help_quotes_no_measured_result():
    """Returns, p-values, shares and run times age in ``--help``; they live in docs/ (docs/usage.md, the
    experiment reports) and benchmarks/RESULTS.md. A mean +- std, a p-value, a percentage or a duration is
    one."""
    result = re.compile(r"\d\s*\+-\s*\d|\bp = 0\.\d|\d\s*%|\b(seconds|minutes|hours)\b")
    texts = {name: cfg.help_text(name) for name in FIELDS} | {f"preset {p}": a for p, a in cfg.PRESET_ABOUT.items()}
    assert not {name: text for name, text in texts.items() if result.search(text)}


def test_config_imports_no_module_above_it():
    """config imports only downward: the registries of algorithms and engines, and the dynamics package,
    whose loss table names the model losses, with the buffer and transitions it computes on; no module that
    imports config, and no env (make_config's env registry is imported when called)."""
    code = "import sys, olbo_jax.config; print(sorted(m for m in sys.modules if m.startswith('olbo_jax')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    dynamics = [f"olbo_jax.dynamics{m}" for m in ("", ".fitting", ".imagination", ".loss", ".model")]
    below = ["olbo_jax.algorithms", "olbo_jax.buffer", *dynamics, "olbo_jax.engines", "olbo_jax.rollout"]
    assert out.strip() == str(sorted(["olbo_jax", "olbo_jax.config", *below]))
