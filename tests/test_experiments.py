"""``experiments``: the job table and its selection (``--jobs`` runs only the named jobs, an unknown one is a usage
error), the runner, and the report's summaries, SAC comparison and claims."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `experiments` is a top-level folder, not part of the installed package
    sys.path.insert(0, str(ROOT))

from experiments import figures, jobs, report, runner  # noqa: E402


def test_jobs_selects_the_named_jobs_in_figure_order(tmp_path, monkeypatch):
    from olbo_jax import train

    trained = []
    monkeypatch.setattr(train, "train", lambda config, out, **kw: trained.append((out.name, config.algo, config.stages)) or 0)
    wanted = ("fig1-halfcheetah-mf-trpo", "fig1-halfcheetah-olbo")
    assert runner.run("figure1", tmp_path, budget=60, fraction=0.125, jobs=wanted) == 0
    # figure order (olbo before mf-trpo), not the order named; 24 stages * 0.125 = 3
    assert trained == [("fig1-halfcheetah-olbo", "olbo", 3), ("fig1-halfcheetah-mf-trpo", "mf-trpo", 3)]


def test_unknown_job_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        figures.main(["figure1", "--jobs", "fig1-halfcheetah-olbo", "fig9-nope"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fig9-nope" in err and "fig1-halfcheetah-olbo" in err.split("(jobs:")[1]


def test_a_final_evaluation_is_the_last_point_and_walls_stay_per_stage(tmp_path):
    """eval_with_collect rows (x = eval_env_steps) plus final_eval.jsonl: worked out by hand below."""
    import json

    from olbo_jax import config as cfg
    from olbo_jax import plot

    config = cfg.make_config("swimmer", "l1-mb-trpo", "smoke", seeds=(0, 1), eval_with_collect=True)
    run_dir = tmp_path / "fig1-swimmer-l1"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"config": config.to_json(), "sweepable": list(cfg.SWEEPABLE)}))
    # seed 0 returns 0, 10, then 40 at the end; seed 1 returns 2, 12, then 44: means 1, 11, 42
    rows = [{**r, "stage": k, "eval_env_steps": 80 * k, "env_steps": 80 * (k + 1), "eval_return": 10.0 * k + 2 * r["seed"],
             "time_stage": 10.0 * (k + 1)} for k in range(2) for r in cfg.sweep_runs(config)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    def final(env_steps):
        lines = [{**r, "stage": 2, "env_steps": env_steps, "eval_return": 40.0 + 4 * r["seed"]} for r in cfg.sweep_runs(config)]
        (run_dir / "final_eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))

    final(160)
    ((x, mean, _, n),) = plot.curves([run_dir]).values()
    assert n == 2 and list(x) == [0, 80, 160] and list(mean) == [1.0, 11.0, 42.0]
    (summary,) = report.job_summaries(run_dir)
    # 2 stages of 10 s and 20 s: walls 10, 30; the final point (reaching swimmer's 30) gets the last stage's
    assert (summary["stages"], summary["env_steps"], summary["wall_s"]) == (2, 160, 30.0)
    assert (summary["steps_to_reach"], summary["wall_to_reach_s"]) == (160, 30.0)
    # a final evaluation no later than the last row (one left from a shorter run) adds no point
    final(80)
    ((x, mean, _, _),) = plot.curves([run_dir]).values()
    assert list(x) == [0, 80] and list(mean) == [1.0, 11.0]


def test_every_job_of_every_figure_is_a_valid_paper_config(tmp_path, monkeypatch):
    """Each job's overrides make a config (a typo or an out-of-range value fails here, not on the GPU), and
    its folder name carries the prefix ``report`` reads."""
    from olbo_jax import train

    trained = []
    monkeypatch.setattr(train, "train", lambda config, out, **kw: trained.append((out.name, config)) or 0)
    for figure, figure_jobs in jobs.FIGURES.items():
        assert runner.run(figure, tmp_path, budget=60, fraction=0.01) == 0
        assert all(name.startswith(jobs.PREFIX[figure]) for name, *_ in figure_jobs)
    configs = dict(trained)
    assert len(configs) == sum(map(len, jobs.FIGURES.values()))
    ablation = configs["abl-halfcheetah-olbo-block-cg"]
    assert ablation.olbo_block_cg and ablation.olbo_model_kl_weight == (1.0, 100.0) and ablation.sweep_size == 4
    five = configs["abl-halfcheetah-olbo-block-cg-5-seeds"]
    assert five.olbo_block_cg and five.olbo_model_kl_weight == (1.0,) and five.sweep_size == 5
    swimmer = configs["abl-swimmer-olbo-block-cg"]
    assert swimmer.env == "swimmer" and swimmer.olbo_block_cg and swimmer.sweep_size == 5
    # the jobs that ran before block CG became the default keep the shared CG they ran with
    assert not any(configs[n].olbo_block_cg for n in ("fig1-halfcheetah-olbo", "fig1-swimmer-olbo", "h1000-olbo"))
    assert configs["h1000-olbo-block-cg"].olbo_block_cg and configs["h1000-olbo-block-cg"].episode_length == 1000
    # the sample-efficiency search: seeds 0-7 only (100-109 are held out), every arm at 1000-step episodes
    # and exactly 200k steps
    search = [configs[name] for name, *_ in jobs.FIGURES["h1000-search"]]
    assert {(c.seeds, c.episode_length, c.eval_with_collect) for c in search} == {(tuple(range(8)), 1000, True)}
    assert {stages * c.episodes_per_stage * c.episode_length for c, (*_, stages, _) in zip(search, jobs.FIGURES["h1000-search"])} == {200_000}
    # olbo-720k: each method's Figure 1 seeds split over three jobs of the paper's 24 stages, none in two
    parts = {name: configs[name] for name, *_ in jobs.FIGURES["olbo-720k"]}
    assert sorted((c.olbo_block_cg, c.seeds) for c in parts.values()) == [
        (False, (0,)), (False, (1, 2)), (False, (3, 4)), (True, (0,)), (True, (1, 2)), (True, (3, 4))]
    assert {(c.algo, c.env, c.stages) for c in parts.values()} == {("olbo", "halfcheetah", 1)}
    assert configs["olbo-720k-halfcheetah-block-cg-seeds-3-4"].sweep_size == 2
    assert configs["olbo-720k-halfcheetah-block-cg-seed-0"].sweep_size == 1
    bound = configs["abl-halfcheetah-l1-obs-bound"]
    assert bound.imagine_obs_bound == (0.0, 10.0) and bound.algo == "l1-mb-trpo" and bound.sweep_size == 6
    dg, mean_term = configs["abl-noisy-l1-dg-bounded"], configs["abl-noisy-l1-dg-bounded-mean-term"]
    assert dg.dg_coef == (0.0, 1e-3) and dg.imagine_obs_bound == (10.0,) and dg.sweep_size == 8
    assert mean_term.dg_max_weight == (0.0,) and mean_term.dg_coef == (1e-3,) and mean_term.sweep_size == 4
    assert {c.stages for c in (dg, mean_term)} == {1} and configs["fig2-noisy-l1-dg"].dg_max_weight == (1.0,)
    # no figure's runs are globbed into another's by its prefix
    names = [name for figure_jobs in jobs.FIGURES.values() for name, *_ in figure_jobs]
    for figure, prefixes in jobs.PREFIX.items():
        assert {n for n in names if n.startswith(prefixes)} == {name for name, *_ in jobs.FIGURES.get(figure, ())}


def test_every_claim_names_curves_that_some_figure_job_draws(tmp_path):
    """A claim's two curve names are those ``report`` gives some job's runs (or Brax SAC's), so a typo in
    :data:`report.CLAIMS` fails here instead of leaving that claim silently untested."""
    root = tmp_path / "runs"
    for figure_jobs in jobs.FIGURES.values():
        for name, env, algo, _, _, overrides in figure_jobs:
            _fake_run(root, name, env, algo, preset="paper", **overrides)
    drawn = {s["curve"] for d in sorted(root.iterdir()) for s in report.job_summaries(d)} | {report.SAC_CURVE}
    named = {curve for _, first, second in report.CLAIMS for curve in (first, second)}
    assert named <= drawn, named - drawn


def _fake_run(root, name, env, algo, returns=(0.0, 1.0), preset="smoke", step=80, seeds=(0, 1), **overrides):
    """A run folder of 2 stages of ``preset`` (``step`` env steps each), every run scoring ``returns[k]`` at
    stage k, or ``returns(k, run)`` where it is a function of the stage and the run's metrics row."""
    import json

    from olbo_jax import config as cfg

    score = returns if callable(returns) else lambda k, r: returns[k]
    if algo == "olbo":  # as the reported OLBO runs (experiments/jobs.py's): the shared CG unless told
        overrides.setdefault("olbo_block_cg", False)
    config = cfg.make_config(env, algo, preset, seeds=seeds, **overrides)
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": config.to_json(), "sweepable": list(cfg.SWEEPABLE)}))
    rows = [{**r, "stage": k, "env_steps": step * (k + 1), "eval_return": score(k, r), "time_stage": 1.0}
            for k in range(2) for r in cfg.sweep_runs(config)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_runs_that_differ_in_a_fixed_setting_are_two_curves(tmp_path):
    """Figure 2's unbounded runs and the bounded ablation's share algo, env and dg_coef; the bound, set to
    one value in one folder, keeps them apart (merged, each curve would average the two). So does a
    variant's switch (OLBO with one CG per block against the paper's OLBO)."""
    from olbo_jax import plot

    _fake_run(tmp_path, "fig2", "noisy-halfcheetah", "l1-mb-trpo", (0.0, 1.0), dg_coef=(1e-3,))
    _fake_run(tmp_path, "bounded", "noisy-halfcheetah", "l1-mb-trpo", (5.0, 7.0), dg_coef=(1e-3,), imagine_obs_bound=(10.0,))
    _fake_run(tmp_path, "mean", "noisy-halfcheetah", "l1-mb-trpo", (2.0, 3.0), dg_coef=(1e-3,), dg_max_weight=(0.0,))
    curves = plot.curves([tmp_path / "fig2", tmp_path / "bounded", tmp_path / "mean"])
    finals = {label: (float(mean[-1]), n) for label, (_, mean, _, n) in curves.items()}
    _fake_run(tmp_path, "olbo", "halfcheetah", "olbo", (4.0, 6.0))
    _fake_run(tmp_path, "block", "halfcheetah", "olbo", (4.0, 9.0), olbo_block_cg=True)
    both = plot.curves([tmp_path / "olbo", tmp_path / "block"])
    assert {label: float(mean[-1]) for label, (_, mean, _, _) in both.items()} == {
        "olbo (halfcheetah)": 6.0, "olbo (halfcheetah) olbo-block-cg": 9.0}
    assert finals == {"l1-mb-trpo (noisy-halfcheetah) dg_coef=0.001": (1.0, 2),
                      "l1-mb-trpo (noisy-halfcheetah) dg_coef=0.001, imagine_obs_bound=10": (7.0, 2),
                      "l1-mb-trpo (noisy-halfcheetah) dg_coef=0.001, dg_max_weight=0": (3.0, 2)}


def test_a_seed_in_two_folders_of_one_curve_is_refused(tmp_path):
    """Folders of one curve with distinct seeds pool (a job split over programs); a seed run again in a second
    folder is another sample of it, which a curve must not silently take in place of the first."""
    from olbo_jax import plot
    from olbo_jax.runlog import RunDirError

    _fake_run(tmp_path, "a", "swimmer", "olbo", (0.0, 1.0), seeds=(0, 1))
    _fake_run(tmp_path, "b", "swimmer", "olbo", (0.0, 4.0), seeds=(2,))
    ((x, mean, _, n),) = plot.curves([tmp_path / "a", tmp_path / "b"]).values()
    assert n == 3 and list(mean) == [0.0, 2.0]
    _fake_run(tmp_path, "again", "swimmer", "olbo", (0.0, 7.0), seeds=(1,))
    with pytest.raises(RunDirError, match="seed 1 of olbo \\(swimmer\\) is in both"):
        plot.curves([tmp_path / "a", tmp_path / "again"])


def test_a_job_split_over_programs_is_one_pooled_row_that_the_claims_read(tmp_path):
    """olbo-720k's three parts of one method (seed 0, seeds 1-2 and 3-4) get their own rows and a pooled 5-seed one,
    worked out by hand: its wall is the parts' stage times summed, and a claim reads it rather than a part
    or figure1's shorter OLBO job."""
    import numpy as np

    root = tmp_path / "runs"
    value = {0: 10.0, 1: 20.0, 2: 30.0, 3: 40.0, 4: 60.0}  # by seed, at the second stage
    parts = (("olbo-720k-halfcheetah-seed-0", (0,)), ("olbo-720k-halfcheetah-seeds-1-2", (1, 2)),
             ("olbo-720k-halfcheetah-seeds-3-4", (3, 4)))
    for name, seeds in parts:
        _fake_run(root, name, "halfcheetah", "olbo", lambda k, r: value[r["seed"]] * k, seeds=seeds, warmup_stages=0)
    _fake_run(root, "fig1-halfcheetah-olbo", "halfcheetah", "olbo", (0.0, 99.0), step=40, seeds=(0, 1, 2, 3, 4), warmup_stages=0)
    _fake_run(root, "fig1-halfcheetah-mb-trpo", "halfcheetah", "mb-trpo", (0.0, 5.0), seeds=(0, 1, 2, 3, 4), model_loss=("l1",))
    summaries = report.write(root, tmp_path / "results")
    rows = {s["job"]: s for s in summaries if s["figure"] == "olbo-720k"}
    pooled = rows["+".join(name for name, _ in parts)]
    assert (pooled["seeds"], pooled["curve"], pooled["env_steps"]) == (5, "olbo", 160)
    assert np.allclose(pooled["final"], (32.0, np.std(list(value.values()))))
    assert pooled["wall_s"] == 6.0  # 2 stages of 1 s in each of the 3 programs
    assert [rows[n]["seeds"] for n in sorted(rows) if "+" not in n] == [1, 2, 2]
    claims = (tmp_path / "results" / "claims.md").read_text()
    assert "| OLBO beats L1-MB-TRPO | halfcheetah, 20-step episodes | 160 | 32.0 +- 17.2 (5) | 5.0 +- 0.0 (5) |" in claims
    csv_rows = (tmp_path / "results" / "olbo-720k.csv").read_text().splitlines()
    assert f"{pooled['job']},olbo (halfcheetah),160,32.0000,{np.std(list(value.values())):.4f},5" in csv_rows


def test_a_claim_reads_the_curve_with_most_seeds_then_the_furthest():
    """A split job whose 2-seed part has run to 720k while its 3-seed part stopped at 300k: the claim reads
    the pooled 5 seeds at 300k, not 2 seeds further on; of curves with equal seeds, the one that goes
    furthest (the 720k pool once both parts are done, over figure1's 180k one). In either order of arrival."""
    import itertools

    import numpy as np

    def curve(job, seeds, last):
        x = np.arange(30_000, last + 1, 30_000)
        return ({"env": "halfcheetah", "episode_length": 100, "curve": "olbo", "job": job, "label": "olbo (halfcheetah)",
                 "warmup_steps": 90_000}, {"olbo (halfcheetah)": (x, x / 1e3, x * 0, seeds)})

    for arrivals, kept in ((("part-3-4", 2, 720_000), ("pooled", 5, 300_000), ("fig1", 5, 180_000)), "pooled"), \
                          ((("fig1", 5, 180_000), ("pooled", 5, 720_000), ("part-0-2", 3, 720_000)), "pooled"), \
                          ((("fig1", 5, 180_000), ("four-seeds", 4, 720_000)), "fig1"):
        for order in itertools.permutations(arrivals):
            pool = {}
            for job, seeds, last in order:
                report.pool_curve(pool, *curve(job, seeds, last))
            assert pool["halfcheetah", 100, "olbo"][0] == kept, order


def test_report_draws_a_figures_reference_runs_in_its_plot_only(tmp_path, monkeypatch):
    """The ablation's plot of each env carries that env's Figure 1 curves; its table and CSV hold its own runs."""
    from olbo_jax import plot

    def fake_run(name, env, algo, **overrides):
        _fake_run(tmp_path / "runs", name, env, algo, **overrides)

    fake_run("abl-halfcheetah-olbo-block-cg", "halfcheetah", "olbo", olbo_block_cg=True, olbo_model_kl_weight=(1.0, 100.0))
    fake_run("fig1-halfcheetah-olbo", "halfcheetah", "olbo")
    fake_run("fig1-swimmer-olbo", "swimmer", "olbo")
    fake_run("abl-swimmer-olbo-block-cg", "swimmer", "olbo", olbo_block_cg=True)
    drawn = {}
    real_plot = plot.plot_runs
    monkeypatch.setattr(plot, "plot_runs", lambda dirs, output, **kw: drawn.setdefault(output.name, [d.name for d in dirs]) and real_plot(dirs, output=output, **kw))
    summaries = report.write(tmp_path / "runs", tmp_path / "results")
    assert drawn["olbo-block-cg-halfcheetah.png"] == ["abl-halfcheetah-olbo-block-cg", "fig1-halfcheetah-olbo"]
    assert drawn["olbo-block-cg-swimmer.png"] == ["abl-swimmer-olbo-block-cg", "fig1-swimmer-olbo"]
    assert drawn["figure1-swimmer.png"] == ["fig1-swimmer-olbo"]
    ablation = [s for s in summaries if s["figure"] == "olbo-block-cg"]
    assert len(ablation) == 3 and {s["job"] for s in ablation} == {"abl-halfcheetah-olbo-block-cg", "abl-swimmer-olbo-block-cg"}
    assert (tmp_path / "results" / "olbo-block-cg-halfcheetah.png").stat().st_size > 0


def test_horizon_comparison_reads_mb_and_sac_at_50k_100k_200k(tmp_path):
    """Made-up curves, worked out by hand: the model-based job's stages end at 25k steps each, SAC's
    evaluations land near, not on, the targets; an unreached target says so."""
    import json

    from olbo_jax import config as cfg

    root = tmp_path / "runs"
    config = cfg.make_config("halfcheetah", "l1-mb-trpo", "smoke", seeds=(0, 1))
    d = root / "h1000-l1-mb-trpo"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": config.to_json(), "sweepable": list(cfg.SWEEPABLE), "device_kind": "cardX"}))
    # 4 stages of 25k steps, 10 s each: returns 10k + 2 seed, so at stage k the mean is 10k + 1, std 1
    rows = [{**r, "stage": k, "env_steps": 25_000 * (k + 1), "eval_return": 10.0 * k + 2 * r["seed"], "time_stage": 10.0}
            for k in range(4) for r in cfg.sweep_runs(config)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    for seed in (0, 1):
        s = root / f"sac-seed{seed}"
        s.mkdir()
        evals = [(0, 0.0), (48_640, 100.0 + seed), (99_200, 200.0 + 3 * seed), (150_000, 300.0)]
        s.joinpath("sac.jsonl").write_text("".join(json.dumps(
            {"env_steps": x, "eval_return": v, "wall_s": 5.0 * i + seed, "card": "cardX", "seed": seed, "concurrent": 2 - seed}) + "\n"
            for i, (x, v) in enumerate(evals)))
    mb, sac = report.horizon_comparison(root)
    assert mb["curve"] == "l1-mb-trpo (halfcheetah)" and mb["seeds"] == 2 and mb["card"] == "cardX"
    at50, at100, at200 = mb["at"]
    assert (at50["env_steps"], at50["return"], at50["wall_s"]) == (50_000, (11.0, 1.0), 20.0)
    assert (at100["env_steps"], at100["return"], at100["wall_s"]) == (100_000, (31.0, 1.0), 40.0)
    assert at200["return"] is None  # its last stage ends at 100k
    assert sac["curve"] == report.SAC_LABEL and sac["seeds"] == 2 and sac["concurrent"] == (1, 2)
    s50, s100, s200 = sac["at"]
    assert (s50["env_steps"], s50["return"], s50["wall_s"]) == (48_640, (100.5, 0.5), 5.5)
    assert (s100["env_steps"], s100["return"], s100["wall_s"]) == (99_200, (201.5, 1.5), 10.5)
    assert s200["return"] is None  # 150k is no evaluation at 200k
    table = report.compare_table([mb, sac])
    assert "100.5 +- 0.5 at 48,640 (6)" in table and "11.0 +- 1.0 (20)" in table and "cardX, 1-2 processes sharing it (by seed) |" in table
    assert table.count("not reached") == 2
    assert "| cardX |" in table  # the model-based job ran alone
    assert "| cardX, 2 processes sharing it |" in report.compare_table([dict(sac, concurrent=(2, 2))])
    # the report draws SAC in the horizon1000 plot and writes the comparison
    summaries = report.write(root, tmp_path / "results")
    assert "brax-sac" in (tmp_path / "results" / "horizon1000.md").read_text()
    # and SAC's row of the table: means 0, 100.5, 201.5, 300 over its 2 seeds, 300 (halfcheetah's stated
    # return) first at 150k, where the wall is (15 + 16) / 2; its rows record no episode length: 1000
    (peer,) = [s for s in summaries if s["job"] == "sac-seed*"]
    assert (peer["seeds"], peer["env_steps"], peer["final"], peer["best"]) == (2, 150_000, (300.0, 0.0), (300.0, 0.0, 150_000))
    assert (peer["steps_to_reach"], peer["wall_to_reach_s"], peer["wall_s"], peer["figure"]) == (150_000, 15.5, 15.5, "horizon1000")
    sac_row = next(r for r in (tmp_path / "results" / "table.md").read_text().splitlines() if "brax-sac" in r)
    assert sac_row.startswith("| halfcheetah, 1000-step episodes | brax-sac (brax's evaluation) | 2 | 150,000 | 300.0 +- 0.0 |")
    assert sac_row.endswith("| cardX, 1-2 processes sharing it (by seed) |")
    assert (tmp_path / "results" / "horizon1000-halfcheetah.png").stat().st_size > 0
    # and SAC's curve into the figure's CSV beside the model-based one: mean and std over its seeds
    csv_rows = (tmp_path / "results" / "horizon1000.csv").read_text().splitlines()
    assert f"sac-seed*,{report.SAC_LABEL},48640,100.5000,0.5000,2" in csv_rows
    assert sum(r.startswith("h1000-l1-mb-trpo,") for r in csv_rows) == 4
    # its table row names the episodes, which are not the paper preset's
    assert config.episode_length != cfg.make_config("halfcheetah", "l1-mb-trpo", "paper").episode_length
    assert f"| halfcheetah, {config.episode_length}-step episodes | l1-mb-trpo |" in (tmp_path / "results" / "table.md").read_text()


def test_claims_are_welch_tests_at_the_last_common_step(tmp_path):
    """Made-up seeds against scipy's Welch test on the raw seeds: L1 against MSE (one program, 30k-step
    stages) at 60k, L1 against MF-TRPO (28k-step stages) where MF-TRPO ends, at 56k against L1's 60k; a
    one-seed curve is untested, and so is OLBO in its L1 warm-up; ``report`` writes the table."""
    import numpy as np
    from scipy import stats

    from olbo_jax import config as cfg

    root = tmp_path / "runs"

    def job(name, algo, step, values, seeds=(0, 1, 2), env="halfcheetah", **overrides):
        _fake_run(root, name, env, algo, values, step=step, seeds=seeds, **overrides)

    l1, mse, mf = [50.0, 58.0, 71.0], [40.0, 41.0, 45.0], [10.0, 30.0, 20.0]  # the last stage's, by seed
    job("fig1-halfcheetah-mb-trpo", "mb-trpo", 30_000, lambda k, r: (l1 if r["model_loss"] == "l1" else mse)[r["seed"]] * k,
        model_loss=("l1", "mse"))
    job("fig1-halfcheetah-mf-trpo", "mf-trpo", 28_000, lambda k, r: mf[r["seed"]] * k)
    # OLBO's 2 stages both its warm-up's; the stages' steps are the smoke preset's own
    olbo = cfg.make_config("swimmer", "olbo", "smoke", warmup_stages=2)
    per_stage = olbo.episodes_per_stage * olbo.episode_length
    job("fig1-swimmer-olbo", "olbo", per_stage, lambda k, r: 5.0 + r["seed"], env="swimmer", warmup_stages=2)
    job("fig1-swimmer-mb-trpo", "mb-trpo", per_stage, lambda k, r: float(r["seed"]), env="swimmer", model_loss=("l1",))
    job("fig2-noisy-l1-dg", "l1-mb-trpo", 30_000, lambda k, r: 1.0 + r["dg_coef"], seeds=(0,), env="noisy-halfcheetah",
        dg_coef=(0.0, 1e-3))
    report.write(root, tmp_path / "results")
    rows = {(r["claim"], r["env"]): r for r in report.claims(_pool(root))}
    vs_mse = rows["L1 loss beats MSE", "halfcheetah"]
    ref = stats.ttest_ind(l1, mse, equal_var=False)
    assert vs_mse["steps"] == (60_000, 60_000) and vs_mse["first"][2] == vs_mse["second"][2] == 3
    assert np.isclose(vs_mse["difference"], np.mean(l1) - np.mean(mse))
    assert np.isclose(vs_mse["standard_errors"], ref.statistic) and np.isclose(vs_mse["p"], ref.pvalue)
    vs_mf = rows["L1-MB-TRPO beats MF-TRPO at equal samples", "halfcheetah"]
    ref = stats.ttest_ind(l1, mf, equal_var=False)
    assert vs_mf["steps"] == (60_000, 56_000) and np.isclose(vs_mf["p"], ref.pvalue)
    one_seed = rows["D^G helps on the noisy env", "noisy-halfcheetah"]
    assert one_seed["p"] is None and one_seed["first"] == (1.001, 0.0, 1) and not one_seed["warmup"]
    warmup = rows["OLBO beats L1-MB-TRPO", "swimmer"]
    assert warmup["steps"] == (2 * per_stage, 2 * per_stage) and warmup["p"] is None and warmup["warmup"]
    assert warmup["first"] == (6.0, np.std([5.0, 6.0, 7.0]), 3)
    assert ("L2 loss beats MSE", "halfcheetah") not in rows  # no l2 curve ran
    table = (tmp_path / "results" / "claims.md").read_text()
    ref = stats.ttest_ind(l1, mse, equal_var=False)  # the smoke preset's 20-step episodes are named
    assert (f"| L1 loss beats MSE | halfcheetah, 20-step episodes | 60,000 | 59.7 +- 8.7 (3) | 42.0 +- 2.2 (3) | 17.7 | "
            f"{ref.statistic:.2f} | {ref.pvalue:.3f} |") in table
    assert "| 60,000 / 56,000 |" in table and "untested (one seed, or no spread)" in table
    assert "untested: OLBO still in its L1 warm-up" in table
    verdict = "holds" if ref.pvalue < 0.05 else "not separated"
    assert table.splitlines()[2].endswith(f"| {verdict} |")


def _pool(root):
    """What ``report`` pools for the claims, from the folders' summaries (one curve per env and name)."""
    from olbo_jax import plot

    pool = {}
    for d in sorted(root.iterdir()):
        for s in report.job_summaries(d):
            report.pool_curve(pool, s, plot.curves([d]))
    return pool


def test_report_reads_jobs_flat_or_by_experiment_and_card_but_not_replications(tmp_path):
    """A job folder directly under --root (where ``run`` writes it) and one at <experiment>/<card>-<date>/
    (the committed layout) are both the figure's; a replication one level deeper is not pooled."""
    _fake_run(tmp_path, "fig1-swimmer-mb-trpo", "swimmer", "mb-trpo", model_loss=("l1",))
    _fake_run(tmp_path / "figure1-swimmer" / "cpu-2026-01-01", "fig1-swimmer-mf-trpo", "swimmer", "mf-trpo")
    _fake_run(tmp_path / "figure1-swimmer" / "replications" / "cpu-2026-01-02", "fig1-swimmer-mf-trpo", "swimmer", "mf-trpo")
    dirs = jobs.figure_dirs(tmp_path, "figure1")
    assert [d.relative_to(tmp_path).as_posix() for d in dirs] == [
        "fig1-swimmer-mb-trpo", "figure1-swimmer/cpu-2026-01-01/fig1-swimmer-mf-trpo"]


def _fake_search_run(root, name, stages, overrides, score, seeds, step=25_000):
    """A search job folder as ``olbo train`` leaves it with ``eval_with_collect``: row k evaluates the policy
    trained on k stages (``eval_env_steps``), ``final_eval.jsonl`` the final policy after ``stages`` stages;
    every run scores ``score(steps, row)``."""
    import json

    from olbo_jax import config as cfg

    config = cfg.make_config("halfcheetah", "l1-mb-trpo", "paper", seeds=seeds, stages=stages, **overrides)
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": config.to_json(), "sweepable": list(cfg.SWEEPABLE)}))
    step = config.episodes_per_stage * config.episode_length
    rows = [{**r, "stage": k, "env_steps": step * (k + 1), "eval_env_steps": step * k,
             "eval_return": score(step * k, r), "time_stage": 1.0} for k in range(stages) for r in cfg.sweep_runs(config)]
    finals = [{**r, "stage": stages, "env_steps": step * stages, "eval_return": score(step * stages, r)}
              for r in cfg.sweep_runs(config)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (d / "final_eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in finals))
    return d


def test_the_search_chooses_at_200k_on_seeds_0_7_only_when_every_setting_finished(tmp_path):
    """``choose`` takes the setting (arm and swept values) with the best mean final return at exactly 200k
    over seeds 0-7, refuses while any setting is unfinished or lost a seed, and writes the choice that the
    held-out jobs read: the paper preset and the chosen setting on seeds 100-109, under one protocol."""
    import json

    from experiments import sample_efficiency as se
    from olbo_jax import config as cfg

    root = tmp_path / "runs"
    best = "h1000s-r1-b40k-i300-val"
    for name, _, _, seeds, stages, overrides in jobs.FIGURES["h1000-search"]:
        assert seeds == tuple(range(8))
        # every run scores its seed times the steps (in 1000s); the best arm's fraction-0.7 runs 100 more
        _fake_search_run(root, name, stages, overrides, seeds=seeds,
                         score=lambda t, r, name=name: t / 1000 * (1.0 + r["seed"]) + 100.0 * (
                             name == best and r.get("trpo_validation_fraction") == 0.7))
    rows = se.arm_rows(root)
    # one row per arm and combination of its swept values (a tuple of several values is a traced sweep)
    settings = sum(math.prod(len(v) for v in o.values() if isinstance(v, tuple)) for _, _, o in jobs.SEARCH_ARMS)
    assert settings == 4 + 2 + 2 + 2 + 2 + 2 + 2 + 4 + 2 and len(rows) == settings and all(r["finished"] for r in rows)
    choice = se.choose(root)
    assert (choice["job"], choice["overrides"]["trpo_validation_fraction"]) == (best, [0.7])
    assert choice["overrides"]["trpo_iters_per_stage"] == 300 and choice["search"]["seeds"] == list(range(8))
    assert choice["search"]["mean"] == pytest.approx(200.0 * (1.0 + 3.5) + 100.0)  # seeds 0-7 at 200k steps
    # the held-out jobs read the committed choice: the paper preset, then the choice, both on seeds 100-109
    choice_file = tmp_path / "choice.json"
    choice_file.write_text(json.dumps(choice))
    (paper, env, algo, seeds, stages, protocol), chosen = jobs.heldout_jobs(choice_file)
    assert paper == "h1000h-paper" and seeds == chosen[3] == tuple(range(100, 110))
    made = cfg.make_config(env, algo, "paper", seeds=seeds, stages=chosen[4], **chosen[5])
    base = cfg.make_config(env, algo, "paper", seeds=seeds, stages=stages, **protocol)
    assert (made.trpo_validation_fraction, made.trpo_iters_per_stage, made.gae_lambda) == ((0.7,), 300, (0.95,))
    assert (base.trpo_validate_every, base.trpo_iters_per_stage, base.gae_lambda) == (0, 100, (1.0,))
    assert made.eval_with_collect and base.eval_with_collect and made.episode_length == base.episode_length == 1000
    assert jobs.heldout_jobs(tmp_path / "absent.json") == [jobs.heldout_jobs(choice_file)[0]]
    # every setting in the report's table, the best first
    table = se.search_table(rows).splitlines()[2:]
    assert len(table) == len(rows) and table[0].startswith("| r1-b40k-i300-val | trpo_validation_fraction=0.7 |")
    # a setting that lost a seed (a failed run) or stopped short is not comparable: no choice is made
    failed = root / best / "final_eval.jsonl"
    lines = failed.read_text().splitlines()
    failed.write_text("\n".join([json.dumps({**json.loads(lines[0]), "failed": True}), *lines[1:]]) + "\n")
    with pytest.raises(SystemExit, match="not every setting has finished"):
        se.choose(root)


def test_the_committed_search_report_is_what_its_command_writes(tmp_path):
    """``python -m experiments.sample_efficiency report`` over the committed runs writes the committed
    ``sample-efficiency.md`` byte for byte, with every committed search setting in it, and draws each arm's
    settings as their own curves (an arm's static sizes are not in a curve's label); the general report
    (``experiments.figures report``) leaves the search's folders to it."""
    from experiments import report as figures_report
    from experiments import sample_efficiency as se

    root = Path(__file__).resolve().parents[1] / "experiments" / "results"
    text = se.report(root, tmp_path)
    assert text == (root / "sample-efficiency.md").read_text()
    rows = se.arm_rows(root)
    assert rows and len(text.splitlines()) >= 4 + len(rows)
    assert len(se.search_curves(root)) == len(rows) and (tmp_path / "sample-efficiency-search-halfcheetah.png").exists()
    assert {"h1000-search", "h1000-heldout"} <= set(jobs.OWN_REPORT)
    summaries = figures_report.write(root, tmp_path / "general")
    assert not any(s["job"].startswith("h1000s-") for s in summaries)
