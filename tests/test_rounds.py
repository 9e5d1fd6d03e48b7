"""SLBO's schedule (``--model-policy-rounds``, #85): R rounds of (a model fit, TRPO steps) a stage.

One round is the stage of before, to the bit, against the phases composed by hand from ``dynamics.fit`` and
``policy_phases.imagined_iteration``; R rounds take the stage's TRPO steps and ``R * ceil(S / R)`` model steps
and equal R hand-composed rounds of ``dynamics.fit`` and TRPO iterations on the same key stream (each fit,
then each step, splits the run's key); bad values are one line and exit status 2; MB-TRPO and OLBO runs of
two rounds, with the elites and early-stopped fits beside them, train, stay finite and resume to the uninterrupted run.
"""

import math

import jax
import numpy as np
import pytest

from olbo_jax import config as cfg
from olbo_jax import dynamics
from olbo_jax import phases
from olbo_jax import policy_phases
from olbo_jax import stage
from olbo_jax.train import failures
from olbo_jax.train_state import split

from conftest import compiled_env
from helpers import SMOKE, metrics, olbo, without_times

# smoke: 4 episodes of 20 steps a stage, minibatches of 32, 4 epochs: ceil(4 * 80 / 32) = 10 model steps
SMOKE_FIT_STEPS = 10


def _built(algo: str = "l1-mb-trpo", **overrides):
    """``(config, stage, setup, first run's hparams)`` of the swimmer smoke preset."""
    config = cfg.make_config("swimmer", algo, "smoke", **overrides)
    env = compiled_env("swimmer").env
    hp = jax.tree_util.tree_map(lambda x: x[0], cfg.stack_hparams(cfg.sweep_runs(config)))
    return config, stage.make_stage(config, env), stage.setup(config, env), hp


def _leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def _leaves_close(a, b, rtol=1e-5, atol=1e-6):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


def _fit(s, state, hp, num_steps: int, extra_loss=None):
    """A fit as the run's stream draws it: the key split off the run's, then ``dynamics.fit``."""
    state, key = split(state)
    model, m = dynamics.fit(state.model, state.buffer, key, dynamics.FitHParams(learning_rate=hp.model_lr),
                            config=s.dyn_config, num_steps=num_steps, extra_loss=extra_loss)
    return state.replace(model=model), m


def test_one_round_is_the_stage_of_before_to_the_bit():
    """The default's model phase is E.4.2's whole fit (``dynamics.fit`` called by hand), its policy phase
    the scan of ``trpo_iters_per_stage`` iterations the code before the rounds ran: their states and metrics
    to the bit, no rounds-only metric among them; OLBO's phase 2 is the shared one."""
    config, built, s, hp = _built()
    assert config.model_policy_rounds == 1 and phases.round_fit_steps(s) == s.fit_steps == SMOKE_FIT_STEPS
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(4)), hp)

    fitted, m_model = jax.jit(built.model)(state, hp)
    # hp an argument, as the phases take it: a constant would be folded into other arithmetic
    want, m_fit = jax.jit(lambda st, h: _fit(s, st, h, s.fit_steps))(state, hp)
    _leaves_equal(fitted, want)
    assert float(m_model["model_holdout_loss"]) == float(m_fit["holdout_loss_mean"])

    trained, m = jax.jit(built.policy)(fitted, hp)
    # the phase's body before the rounds, from helpers the rounds left as they were (a scan composed here
    # would be another program, whose fusions XLA may choose differently in the last bits)
    want, m_want = jax.jit(lambda st, h: policy_phases._iterations(
        s, st, h, policy_phases.imagined_iteration, config.trpo_iters_per_stage, True))(fitted, hp)
    _leaves_equal(trained, want)
    assert m.keys() == m_want.keys() and all(float(m[k]) == float(m_want[k]) for k in m)

    assert _built("olbo")[1].model.func is phases.fit_model  # no cond on the stage counter with one round


@pytest.mark.parametrize("rounds, iters, overrides", [
    # 3 rounds of ceil(10 / 3) = 4 model steps (12 in all, not 10) and 1 TRPO step; D^G's term active from
    # stage 0 (a fit of a round that dropped it fails); 2 rounds of 5 are the same code with an even split
    (3, 3, {"dg_coef": (1e-3,), "dg_critic_stages": 0}),
])
def test_rounds_are_hand_composed_fits_and_trpo_steps(rounds, iters, overrides):
    """The model and policy phases of R rounds take ``R * ceil(10 / R)`` model steps (R fits) and ``iters``
    TRPO steps, and end where R hand-composed rounds of (``dynamics.fit`` of ``ceil(10 / R)`` steps with
    D^G's term where on, ``iters / R`` iterations) end, drawing the same keys; the metrics are the last fit's
    and the means over every round's steps."""
    config, built, s, hp = _built(trpo_iters_per_stage=iters, model_policy_rounds=rounds, **overrides)
    per_round = math.ceil(SMOKE_FIT_STEPS / rounds)
    assert phases.round_fit_steps(s) == per_round and config.trpo_iters_per_round == iters // rounds
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(4)), hp)
    fitted, m_model = jax.jit(built.model)(state, hp)
    trained, m = jax.jit(built.policy)(fitted, hp)

    assert int(trained.model.opt_state.count - state.model.opt_state.count) == rounds * per_round
    assert int(trained.model.num_fits - state.model.num_fits) == rounds
    assert int(trained.trpo_state.count - state.trpo_state.count) == iters

    def reference(st, hp, dg: bool):
        fits, kls = [], []
        for r in range(rounds):
            st, fit = _fit(s, st, hp, per_round, phases.dg_extra_loss(s, st, hp) if dg else None)
            fits.append(fit)
            for _ in range(iters // rounds):
                st, it = policy_phases.imagined_iteration(s, st, hp)
                kls.append(it["kl"])
        return st, fits, kls

    want, fits, kls = jax.jit(reference, static_argnums=2)(state, hp, s.use_dg)
    np.testing.assert_array_equal(trained.key, want.key)  # the same stream of splits
    _leaves_close(trained.model.params, want.model.params)
    _leaves_close(trained.policy, want.policy)
    np.testing.assert_allclose(m_model["model_holdout_loss"], fits[0]["holdout_loss_mean"], rtol=1e-6)
    np.testing.assert_allclose(m["model_holdout_loss_last_round"], fits[-1]["holdout_loss_mean"], rtol=1e-5)
    np.testing.assert_allclose(m["model_train_loss_last_round"], fits[-1]["train_loss_mean"], rtol=1e-5)
    np.testing.assert_allclose(m["trpo_kl"], np.mean(kls), rtol=1e-4, atol=1e-8)
    if s.use_dg:  # the term moves the model: the first round's fit without it lands elsewhere, so a phase
        # that dropped the term would fail the comparison above (one fit each, not a second reference)
        first = jax.jit(lambda st, hp, dg: _fit(s, st, hp, per_round, phases.dg_extra_loss(s, st, hp) if dg else None)[0],
                        static_argnums=2)
        with_term, without = first(state, hp, True), first(state, hp, False)
        pairs = zip(jax.tree_util.tree_leaves(with_term.model.params), jax.tree_util.tree_leaves(without.model.params))
        assert not all(np.allclose(x, y, rtol=1e-3, atol=1e-5) for x, y in pairs)


def test_a_step_limit_and_the_validation_act_within_each_round():
    """``--trpo-step-limit 1`` of 2 rounds of 2 steps applies 1 step a round (2 of 4), the step limit's
    bound is a round's steps; a validation that never stops (fraction 0) takes every round's steps."""
    _, built, _, hp = _built(trpo_iters_per_stage=4, model_policy_rounds=2, trpo_step_limit=1,
                             trpo_validate_every=1, trpo_validation_fraction=0.0)
    state, _ = jax.jit(built.collect)(built.init(jax.random.PRNGKey(4)), hp)
    state, _ = jax.jit(built.model)(state, hp)
    trained, m = jax.jit(built.policy)(state, hp)
    assert int(trained.trpo_state.count - state.trpo_state.count) == 2
    assert float(m["trpo_steps_taken"]) == pytest.approx(0.5)
    with pytest.raises(cfg.ConfigError, match=r"trpo-step-limit: at most trpo-iters-per-stage / model-policy-rounds \(2\)"):
        cfg.make_config("swimmer", "l1-mb-trpo", "smoke", trpo_iters_per_stage=4, model_policy_rounds=2,
                        trpo_step_limit=3)


@pytest.mark.parametrize("args, message", [
    (("--model-policy-rounds", "2"), "model-policy-rounds: must divide trpo-iters-per-stage (3)"),  # smoke: 3 steps
    (("--model-policy-rounds", "0"), "model-policy-rounds: must be positive"),
    (("--algo", "mf-trpo", "--model-policy-rounds", "3"), "model-policy-rounds: mf-trpo has no model"),
    (("--trpo-iters-per-stage", "4", "--model-policy-rounds", "2", "--trpo-step-limit", "3"),
     "trpo-step-limit: at most trpo-iters-per-stage / model-policy-rounds (2)"),
])
def test_bad_rounds_are_one_line_and_exit_2(tmp_path, capsys, args, message):
    from olbo_jax import cli

    out = tmp_path / "run"
    code = cli.main(["train", "--env", "swimmer", "--preset", "smoke", "--algo", "l1-mb-trpo", "--out", str(out),
                     *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_mf_trpo_s_refusal_exits_2_from_the_shell(tmp_path):
    out = tmp_path / "run"
    proc = olbo("train", *SMOKE, "--algo", "mf-trpo", "--model-policy-rounds", "3", "--out", str(out), process=True)
    assert proc.returncode == 2, proc.stderr
    assert "model-policy-rounds: mf-trpo has no model" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not out.exists()


def test_a_run_of_two_rounds_with_the_model_levers_trains_and_resumes(tmp_path):
    """Two rounds with the model levers of #85 beside them (2 elites of 3, each fit stopped early, the
    patience traced over 0 and 5: two runs of one program): every row finite, each round ranking its elites
    and stopping its fits; smoke OLBO warms up at stage 0 (two rounds) and is joint at stage 1 (no rounds:
    their metrics 0, its rollouts in the elites); a run of 1 stage resumed to 2 is the uninterrupted run.
    OLBO's stage 0 is L1-MB-TRPO's, rounds and all."""
    args = (*SMOKE, "--algo", "olbo", "--seeds", "0", "--trpo-iters-per-stage", "4", "--model-policy-rounds", "2",
            "--ensemble-size", "3", "--model-elites", "2", "--model-eval-every", "2", "--model-patience", "0", "5")
    full, part = tmp_path / "full", tmp_path / "part"
    proc = olbo("train", *args, "--out", str(full))
    assert proc.returncode == 0, proc.stderr
    rows = metrics(full)
    assert sorted((r["stage"], r["model_patience"]) for r in rows) == [(0, 0.0), (0, 5.0), (1, 0.0), (1, 5.0)]
    for row in rows:
        assert not failures(row), row
        assert all(math.isfinite(v) for v in row.values() if isinstance(v, float)), row
        assert 0.0 < row["model_steps_taken"] <= 1.0
        assert row["model_elite_holdout_loss"] <= row["model_holdout_loss"] * (1 + 1e-6)  # the best 2 of 3
        assert row["olbo_joint"] == float(row["stage"] == 1)
        assert (row["model_holdout_loss_last_round"] > 0) == (row["olbo_joint"] == 0.0), row
    assert olbo("train", *args, "--stages", "1", "--out", str(part)).returncode == 0
    proc = olbo("train", *args, "--stages", "2", "--out", str(part), "--resume")
    assert proc.returncode == 0, proc.stderr
    assert "resuming after stage 1" in proc.stderr
    assert without_times(metrics(part)) == without_times(rows)
