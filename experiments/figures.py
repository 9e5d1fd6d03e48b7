"""Figures 1 and 2 of the paper, and the 1000-step HalfCheetah comparison, as resumable jobs.

    python -m experiments.figures figure1 --root experiments/runs --budget 540
    python -m experiments.figures figure1 --root experiments/runs --budget 540   # continues
    python -m experiments.figures report --root experiments/runs                 # plots, CSV, table

Each job is one ``olbo train`` sweep (the seeds of one method, or part of them where a method's seeds are
split over jobs, or of the three MB-TRPO baselines, or of Figure 2's two curves, vmapped in one program) in
its own folder under ``--root``. A call works through the jobs in order, resuming each from its checkpoint,
and stops at a stage boundary once ``--budget`` seconds have passed, so a figure can be built from calls
of bounded length. ``report`` writes the plots, the curves as CSV, ``table.md`` and ``claims.md`` (each of
the paper's claims, :data:`CLAIMS`, as a Welch test of its two curves at the last step both reached) into
``--results``. The committed runs are laid out as ``experiments/results/<experiment>/<card>-<date>/<job>``
(docs/experiments/README.md); ``report --root experiments/results`` reads them.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

MB_LOSSES = ("l1", "l2", "mse")
# the paper preset at 1000-step episodes (horizon1000's jobs): imagined rollouts stay 200 steps (E.4.3)
H1000 = {"episode_length": 1000, "episodes_per_stage": 25, "imagine_horizon": 200}
# the sample-efficiency search's arms (h1000-search): (name, stages to 200k, overrides of H1000). The levers
# that set no shape cost nothing to add to one program; these set shapes, one program each: imagined samples
# a TRPO step (4k: the paper's; 40k: 200 imagined trajectories), TRPO steps a stage, real episodes a stage
# (10: stages of 10k steps, the buffer kept at 120k transitions), the policy's width
SEARCH_ARMS = (
    ("base", 8, {}),
    ("batch40k", 8, {"trpo_batch_size": 40_000}),
    ("batch40k-iters300", 8, {"trpo_batch_size": 40_000, "trpo_iters_per_stage": 300}),
    ("batch40k-stages10k", 20, {"trpo_batch_size": 40_000, "episodes_per_stage": 10, "buffer_stages": 12}),
    ("batch40k-iters300-policy64", 8, {"trpo_batch_size": 40_000, "trpo_iters_per_stage": 300, "policy_hidden": (64, 64)}),
)
# (job name, env, algo, seeds, stages, overrides); seeds: a count (seeds 0 ... n-1) or the seeds themselves,
# a tuple, for a job split over programs (olbo-720k). Stages reach the paper's x-axis: HalfCheetah 150
# episodes x 200 steps = 3e4 per stage, to ~7e5 (24 stages); Swimmer 60 x 200 = 1.2e4, to ~1.6e5 (14).
# The three MB-TRPO baselines are one mb-trpo job (their 15 runs in one program, sharing the latency-bound
# physics), Figure 2's two curves one dg_coef sweep (0 is L1-MB-TRPO itself).
FIGURES = {
    "figure1": [job for env, stages in (("halfcheetah", 24), ("swimmer", 14)) for job in (
        (f"fig1-{env}-mb-trpo", env, "mb-trpo", 5, stages, {"model_loss": MB_LOSSES}),
        (f"fig1-{env}-olbo", env, "olbo", 5, stages, {"olbo_block_cg": False}),
        (f"fig1-{env}-mf-trpo", env, "mf-trpo", 5, stages, {}),
    )],
    "figure2": [("fig2-noisy-l1-dg", "noisy-halfcheetah", "l1-mb-trpo", 4, 47, {"dg_coef": (0.0, 1e-3)})],
    # 25 episodes of 1000 steps a stage (the paper's HalfCheetah stage is 30k steps), so that the stages end
    # at 50k, 100k and 200k steps, where the comparison with Brax SAC is read; 8 stages reach 200k. OLBO
    # twice: with its default joint step (one CG per block) and with the shared CG (the default before)
    "horizon1000": [(f"h1000-{algo}{suffix}", "halfcheetah", algo, 4, 8, {**H1000, **extra})
                    for algo, suffix, extra in (("l1-mb-trpo", "", {}), ("olbo", "-block-cg", {}),
                                                ("olbo", "", {"olbo_block_cg": False}))],
    # not a figure of the paper: OLBO's joint step with one CG per block (policy, model) instead of one shared
    # CG, at model-KL weights 1 (the paper's joint KL) and 100, 2 seeds each, 3 joint stages after the 3
    # warm-up ones (docs/experiments/olbo-block-cg.md); the second job is the same at Figure 1's size, 5 seeds
    # at W = 1; the third asks the same on Swimmer
    "olbo-block-cg": [("abl-halfcheetah-olbo-block-cg", "halfcheetah", "olbo", 2, 6,
                       {"olbo_block_cg": True, "olbo_model_kl_weight": (1.0, 100.0)}),
                      ("abl-halfcheetah-olbo-block-cg-5-seeds", "halfcheetah", "olbo", 5, 24, {"olbo_block_cg": True}),
                      ("abl-swimmer-olbo-block-cg", "swimmer", "olbo", 5, 14, {"olbo_block_cg": True})],
    # not a figure of the paper either: L1-MB-TRPO with imagined states unbounded (the paper's, its own
    # control here) and bounded at 10 stds of the data (--imagine-obs-bound); a few imagined trajectories of
    # some seeds reach 2,000 stds (docs/experiments/obs-bound.md). 3 seeds each, 6 stages
    "obs-bound": [("abl-halfcheetah-l1-obs-bound", "halfcheetah", "l1-mb-trpo", 3, 6, {"imagine_obs_bound": (0.0, 10.0)})],
    # Figure 2 again with imagined states bounded at 10 stds: unbounded, a few critics are frozen fitted on
    # states 1e6 stds out (TD loss 1e7-1e15), so figure2 does not say whether D^G helps with a sane critic
    # (docs/experiments/dg-bounded.md). The second job keeps D^G's mean term alone (the max term is 98 % of it)
    "dg-bounded": [
        ("abl-noisy-l1-dg-bounded", "noisy-halfcheetah", "l1-mb-trpo", 4, 47,
         {"dg_coef": (0.0, 1e-3), "imagine_obs_bound": (10.0,)}),
        ("abl-noisy-l1-dg-bounded-mean-term", "noisy-halfcheetah", "l1-mb-trpo", 4, 47,
         {"dg_coef": (1e-3,), "dg_max_weight": (0.0,), "imagine_obs_bound": (10.0,)}),
    ],
    # OLBO on HalfCheetah over the paper's whole 24 stages (7.2e5 steps; figure1's OLBO job ran 6), with the
    # paper's shared CG and with one CG per block. Each method's 5 seeds are split over jobs of 1 and 2 seeds,
    # each short enough for a GPU call of bounded length (a job resumes only where its checkpoint is);
    # report pools a method's parts into one 5-seed curve: distinct seeds of one config, each an independent
    # draw whichever program or machine ran it
    "olbo-720k": [(f"olbo-720k-halfcheetah{variant}-" + (f"seeds-{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else f"seed-{seeds[0]}"),
                   "halfcheetah", "olbo", seeds, 24, overrides)
                  for variant, overrides in (("", {"olbo_block_cg": False}), ("-block-cg", {"olbo_block_cg": True}))
                  for seeds in ((0,), (1, 2), (3, 4))],
    # not a figure of the paper: the search of a sample-efficient L1-MB-TRPO at 1000-step episodes
    # (experiments/sample_efficiency.py). Seeds 0-4 only: the chosen
    # arm is reported on seeds 100-104, which no arm saw. Each arm is one program that also sweeps GAE's
    # lambda (0.95, the usual choice at long horizons, and the paper's 1.0); the evaluation runs in the
    # collection scan (eval_with_collect), one 1000-step scan a stage fewer
    "h1000-search": [(f"h1000s-{arm}", "halfcheetah", "l1-mb-trpo", 5, stages,
                      {**H1000, "eval_with_collect": True, "gae_lambda": (0.95, 1.0), **overrides})
                     for arm, stages, overrides in SEARCH_ARMS],
}
# a figure's run folders are those under --root named with one of its prefixes (job_dirs)
PREFIX = {"figure1": ("fig1-",), "figure2": ("fig2-",), "horizon1000": ("h1000-",),
          "olbo-block-cg": ("abl-halfcheetah-olbo-block-cg", "abl-swimmer-olbo-block-cg"),
          "obs-bound": ("abl-halfcheetah-l1-obs-bound",), "dg-bounded": ("abl-noisy-l1-dg-bounded",),
          "olbo-720k": ("olbo-720k-",), "h1000-search": ("h1000s-",), "h1000-heldout": ("h1000h-",)}
# runs of other figures drawn in a figure's plots as its reference (the ablations against the paper's
# figures; a curve's label names its non-default settings, so the two never merge). Not figure1's OLBO in
# olbo-720k's: its seeds are the same curve's, run again (plot.curves refuses a seed in two folders)
REFERENCE = {"olbo-block-cg": ("fig1-halfcheetah-mb-trpo", "fig1-halfcheetah-olbo", "fig1-swimmer-mb-trpo", "fig1-swimmer-olbo"),
             "dg-bounded": ("fig2-noisy-l1-dg",), "olbo-720k": ("fig1-halfcheetah-mb-trpo", "fig1-halfcheetah-mf-trpo")}


def job_dirs(root: Path, prefix: str) -> list[Path]:
    """The job folders named ``prefix*`` directly under ``root`` (where ``run`` writes them) or at
    ``root/<experiment>/<card>-<date>/`` (the committed results' layout), sorted by name."""
    return sorted({*root.glob(f"{prefix}*"), *root.glob(f"*/*/{prefix}*")}, key=lambda d: (d.name, d))


def figure_dirs(root: Path, figure: str) -> list[Path]:
    """The run folders under ``root`` named with one of ``figure``'s prefixes (:data:`PREFIX`), sorted."""
    return sorted({d for p in PREFIX[figure] for d in job_dirs(root, p)}, key=lambda d: (d.name, d))


def run(figure: str, root: Path, budget: float, fraction: float = 1.0, jobs: tuple[str, ...] = ()) -> int:
    """Trains ``figure``'s jobs (those named in ``jobs``, or all) in order, each to
    ``ceil(fraction * stages)`` stages, until ``budget`` s.

    A ``fraction`` below 1 takes every job part of the way first (breadth first over calls: 0.25, then
    0.5, ... then 1), so that a figure cut short by the device budget still has every method on it.
    """
    from olbo_jax import config as cfg

    jobs_to_run = []
    for name, env, algo, seeds, stages, overrides in FIGURES[figure]:
        if jobs and name not in jobs:
            continue
        stages = min(stages, max(1, math.ceil(fraction * stages)))
        seeds = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
        jobs_to_run.append((name, cfg.make_config(env, algo, "paper", seeds=seeds, stages=stages, **overrides)))
    return train_jobs(jobs_to_run, root, budget)


def train_jobs(jobs: list[tuple[str, object]], root: Path, budget: float) -> int:
    """Trains each ``(name, config)`` into ``root/name`` in order, resuming a folder's run from its checkpoint
    and skipping one that has all its stages, until ``budget`` seconds have passed (then at a stage boundary:
    exit status 130, as an interrupted ``olbo train``); the first failing job's status otherwise."""
    from olbo_jax import runlog, train

    deadline = time.monotonic() + budget
    for name, config in jobs:
        out = root / name
        done = len(runlog.read_metrics(out / runlog.METRICS_FILE)) // config.sweep_size if out.exists() else 0
        if done >= config.stages:
            continue
        if time.monotonic() > deadline:
            print(f"experiments: budget spent before {name}", file=sys.stderr)
            return 130
        status = train.train(config, out, resume=runlog.holds_run(out), progress=sys.stderr.isatty(), deadline=deadline)
        if status != 0:
            return status
    return 0


# the "stated return" of the steps-to-reach column, per env (about half the paper's best curves reach)
REACH = {"halfcheetah": 300.0, "swimmer": 30.0, "noisy-halfcheetah": 200.0}


def _job_walls(run_dir: Path) -> np.ndarray:
    """A job's wall seconds at the end of each stage ``[K]``: its first run's stage times summed (every run
    of a job shares one program, so one run's times are the job's; the first stage's compile included)."""
    from olbo_jax import runlog

    rows = runlog.read_metrics(run_dir / runlog.METRICS_FILE)
    first = min(r["run"] for r in rows)
    return np.cumsum([r["time_stage"] for r in sorted(rows, key=lambda r: r["stage"]) if r["run"] == first])


def job_summaries(run_dir: Path, curves: dict | None = None) -> list[dict]:
    """Per curve of a job: final and best mean return (+- std over seeds), steps and wall seconds to reach
    :data:`REACH`.

    ``wall_s`` sums the stages' wall times of one run (every run of a job shares one program), the first
    stage's compile included, to the end of the stage whose row holds the point. With ``eval_with_collect`` a
    curve's last point can be the final policy's (``final_eval.jsonl``), measured after the last stage:
    it gets the last stage's wall time, and ``stages`` counts stages, not points.
    """
    from olbo_jax import plot, runlog

    meta = runlog.read_config(run_dir)
    walls = _job_walls(run_dir)
    return [_summary(run_dir.name, meta["config"], _job_card(meta), label, curve, walls)
            for label, curve in (plot.curves([run_dir]) if curves is None else curves).items() if len(curve[0])]


def pooled_summaries(run_dirs: list[Path], curves: dict[Path, dict]) -> list[tuple[dict, dict]]:
    """A curve whose seeds are split over several jobs of ``run_dirs`` (olbo-720k's parts): its pooled
    curve (:func:`olbo_jax.plot.curves` of the parts, over the stages every seed has reached) as a
    :func:`job_summaries` row, with that curve as ``{label: curve}``.

    Its ``job`` names the parts (``a+b``), its ``wall_s`` is their stage times summed (the device seconds
    the curve took, in separate programs), its ``card`` each part's.
    ``curves``: each folder's own :func:`olbo_jax.plot.curves`.
    """
    from olbo_jax import plot, runlog

    parts: dict[str, list[Path]] = {}
    for d in run_dirs:
        for label in curves[d]:
            parts.setdefault(label, []).append(d)
    out = []
    for label, dirs in parts.items():
        if len(dirs) < 2:
            continue
        curve = plot.curves(dirs)[label]
        if not len(curve[0]):
            continue
        walls = [_job_walls(d) for d in dirs]
        k = min(map(len, walls))
        metas = [runlog.read_config(d) for d in dirs]
        card = " + ".join(dict.fromkeys(map(_job_card, metas)))
        out.append((_summary("+".join(d.name for d in dirs), metas[0]["config"], card, label, curve,
                             np.sum([w[:k] for w in walls], axis=0)), {label: curve}))
    return out


def _job_card(meta: dict) -> str:
    return meta.get("device_kind", meta.get("devices", ["?"])[0])


def _summary(job: str, config: dict, card: str, label: str, curve: tuple, walls: np.ndarray) -> dict:
    """One table row: ``curve`` (``(x, mean, std, seeds)``) of ``label`` in ``job``, its wall seconds ``walls``."""
    env = config["env"]
    x, mean, std, n = curve
    return {
        "job": job, "env": env, "algo": label.split(" (")[0], "label": label, "seeds": n,
        "episode_length": config["episode_length"], "warmup_steps": _warmup_steps(config),
        "curve": _curve_name(label, env), "card": card,
        **_curve_summary(x, mean, std, walls, REACH.get(env, float("inf"))),
    }


def _warmup_steps(config: dict) -> int:
    """The real env steps of an OLBO run's L1-MB-TRPO warm-up stages (0 for the other algorithms): up to
    there its curve is L1-MB-TRPO's, so no claim about OLBO is read there."""
    if config["algo"] != "olbo":
        return 0
    return config["warmup_stages"] * config["episodes_per_stage"] * config["episode_length"]


def _curve_name(label: str, env: str) -> str:
    """A curve's name in the tables: its label without the env, i.e. the algorithm and its swept or
    non-default settings (``"l1-mb-trpo dg_coef=0.001"``)."""
    return label.replace(f" ({env})", "", 1)


def _curve_summary(x, mean, std, walls, reach: float) -> dict:
    """One curve's last point, final and best mean return (+- std), and the steps and wall seconds to reach
    ``reach``. ``x, mean, std``: ``[K]``; ``walls``: the wall seconds at each point ``[<= K]`` (a final
    evaluation after the last stage gets the last stage's)."""
    hit = np.flatnonzero(mean >= reach)
    best = int(np.argmax(mean))
    return {
        "env_steps": int(x[-1]), "stages": min(len(x), len(walls)),
        "final": (float(mean[-1]), float(std[-1])),
        "best": (float(mean[best]), float(std[best]), int(x[best])),
        "reach": reach, "steps_to_reach": int(x[hit[0]]) if len(hit) else None,
        "wall_to_reach_s": float(walls[min(hit[0], len(walls) - 1)]) if len(hit) else None,
        "wall_s": float(walls[min(len(x), len(walls)) - 1]),
    }


# the peer of the horizon1000 figure: benchmarks/brax_sac.py's runs, one folder per seed under --root
SAC_PREFIX = "sac-seed"
SAC_LABEL = "brax-sac (halfcheetah)"
SAC_CURVE = "brax-sac (brax's evaluation)"  # its name in the tables: its returns are not ours (its own evaluation)
SAC_ENV = "halfcheetah"
# the episodes of SAC's rows that do not record theirs (files written by older versions): the horizon1000
# jobs', which benchmarks/brax_sac.py's FULL config matches
SAC_EPISODE_LENGTH = FIGURES["horizon1000"][0][5]["episode_length"]
# where the horizon1000 comparison is read: return and wall time at these real env steps
COMPARE_AT = (50_000, 100_000, 200_000)


def _sac_runs(root: Path) -> list[list[dict]]:
    """The rows of each ``sac-seed*/sac.jsonl`` under ``root`` that has any, one list per seed."""
    runs = []
    for path in sorted(d / "sac.jsonl" for d in job_dirs(root, SAC_PREFIX) if (d / "sac.jsonl").exists()):
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if rows:
            runs.append(rows)
    return runs


def sac_curve(root: Path, runs: list[list[dict]] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """``{SAC_LABEL: (env_steps [K], mean [K], std [K], seeds)}`` of the ``sac-seed*/sac.jsonl`` under
    ``root`` (empty without them), over the evaluations every seed has reached; plus, under
    ``SAC_LABEL + " wall"``, each evaluation's wall seconds (mean over seeds) in the mean's place.
    ``runs``: :func:`_sac_runs` of ``root``, where the caller has read them already."""
    runs = _sac_runs(root) if runs is None else runs
    if not runs:
        return {}
    k = min(map(len, runs))
    steps = np.array([np.mean([r[i]["env_steps"] for r in runs]) for i in range(k)])
    ret = np.array([[r[i]["eval_return"] for r in runs] for i in range(k)])
    wall = np.array([[r[i]["wall_s"] for r in runs] for i in range(k)])
    return {SAC_LABEL: (steps, ret.mean(1), ret.std(1), len(runs)),
            SAC_LABEL + " wall": (steps, wall.mean(1), wall.std(1), len(runs))}


def horizon_comparison(root: Path) -> list[dict]:
    """Per curve of the horizon1000 jobs and Brax SAC: the return (mean, std over seeds) and wall seconds at
    the evaluation nearest each of :data:`COMPARE_AT` steps, with that evaluation's steps.

    A model-based job's wall time is its first run's stage times summed to that stage (the whole job,
    compile included: its runs share one program); SAC's is ``wall_s`` of that evaluation, mean over
    seeds, from before its env is built. ``concurrent`` is the fewest and most processes that shared the
    device, over the seeds (``(1, 1)``: each ran alone).
    """
    from olbo_jax import plot, runlog

    out = []
    for run_dir in figure_dirs(root, "horizon1000"):
        if not (run_dir / "metrics.jsonl").exists():
            continue
        walls = _job_walls(run_dir)
        card = runlog.read_config(run_dir).get("device_kind", "?")
        for label, (x, mean, std, n) in plot.curves([run_dir]).items():
            out.append(_compare(label, x, mean, std, n, walls[: len(x)], card, (1, 1)))
    runs = _sac_runs(root)
    if runs:
        sac = sac_curve(root, runs)
        x, mean, std, n = sac[SAC_LABEL]
        out.append(_compare(SAC_LABEL, x, mean, std, n, sac[SAC_LABEL + " wall"][1], runs[0][0].get("card", "?"),
                            _sac_concurrent(runs)))
    return out


def _sac_concurrent(runs: list[list[dict]]) -> tuple[int, int]:
    """The fewest and most processes that shared the device, over SAC's rows."""
    shared = [r.get("concurrent", 1) for rows in runs for r in rows]
    return min(shared), max(shared)


def sac_summary(root: Path) -> list[dict]:
    """Brax SAC's table row under ``root`` (none without ``sac-seed*`` runs), as :func:`job_summaries`'
    rows: over the evaluations every seed has reached, the wall seconds each evaluation's mean over seeds;
    its card says how many processes shared it."""
    runs = _sac_runs(root)
    if not runs:
        return []
    sac = sac_curve(root, runs)
    x, mean, std, n = sac[SAC_LABEL]
    return [{
        "job": f"{SAC_PREFIX}*", "env": SAC_ENV, "algo": SAC_LABEL.split(" (")[0], "label": SAC_LABEL, "seeds": n,
        "episode_length": runs[0][0].get("episode_length", SAC_EPISODE_LENGTH), "warmup_steps": 0,
        "curve": SAC_CURVE,
        "card": _card(runs[0][0].get("card", "?"), _sac_concurrent(runs)),
        **_curve_summary(x, mean, std, sac[SAC_LABEL + " wall"][1], REACH[SAC_ENV]),
    }]


def _card(card: str, concurrent: tuple[int, int]) -> str:
    """``card``, and how many processes shared it where more than one did."""
    few, most = concurrent
    if most > 1:
        card += f", {most} processes sharing it" if few == most else f", {few}-{most} processes sharing it (by seed)"
    return card


def _compare(label, x, mean, std, n, walls, card, concurrent) -> dict:
    at = []
    for target in COMPARE_AT:
        i = int(np.argmin(np.abs(np.asarray(x) - target))) if len(x) else None
        ok = i is not None and abs(x[i] - target) <= 0.1 * target  # no evaluation near it: not reached yet
        at.append({"target": target, "env_steps": int(x[i]) if ok else None, "return": (float(mean[i]), float(std[i])) if ok else None,
                   "wall_s": float(walls[i]) if ok and i < len(walls) else None})
    return {"curve": label, "seeds": n, "card": card, "concurrent": concurrent, "at": at}


def _compare_table(rows: list[dict]) -> str:
    head = "| method | seeds | " + " | ".join(f"return at {t // 1000}k (wall s)" for t in COMPARE_AT) + " | card |"
    lines = [head, "|" + "---|" * (3 + len(COMPARE_AT))]
    for r in rows:
        cells = []
        for a in r["at"]:
            if a["return"] is None:
                cells.append("not reached")
                continue
            steps = "" if a["env_steps"] == a["target"] else f" at {a['env_steps']:,}"
            cells.append(f"{a['return'][0]:.1f} +- {a['return'][1]:.1f}{steps} ({a['wall_s']:.0f})")
        lines.append(f"| {r['curve']} | {r['seeds']} | " + " | ".join(cells) + f" | {_card(r['card'], r['concurrent'])} |")
    return "\n".join(lines) + "\n"


def _env_label(env: str, episode_length: int) -> str:
    """A table's env cell; one whose episodes are not the paper preset's (200 steps) says so: horizon1000's
    are 1000."""
    from olbo_jax import config

    paper = config.preset_values("paper", env).get("episode_length", config.Config.episode_length)
    return env if episode_length == paper else f"{env}, {episode_length}-step episodes"


def _row(j: dict) -> str:
    def pm(v):
        return f"{v[0]:.1f} +- {v[1]:.1f}" if v else "-"

    reach = f"{j['steps_to_reach']:,} ({j['wall_to_reach_s']:.0f} s)" if j["steps_to_reach"] is not None else "not reached"
    best = f"{pm(j['best'])} at {j['best'][2]:,}" if j["best"] else "-"
    return (f"| {_env_label(j['env'], j['episode_length'])} | {j['curve']} | {j['seeds']} | {j['env_steps']:,} | {pm(j['final'])} | {best} | "
            f"{j['reach']:g}: {reach} | {j['wall_s']:.0f} | {j['card']} |")


# The paper's claims (and the peer's question), each as a pair of curves named as in the table: the first
# should beat the second. ``report`` tests each where both curves ran on one env at one episode length.
CLAIMS = (
    ("L1 loss beats MSE", "l1-mb-trpo", "mse-mb-trpo"),
    ("L2 loss beats MSE", "l2-mb-trpo", "mse-mb-trpo"),
    ("OLBO beats L1-MB-TRPO", "olbo", "l1-mb-trpo"),
    ("OLBO, one CG per block, beats L1-MB-TRPO", "olbo olbo-block-cg", "l1-mb-trpo"),
    ("L1-MB-TRPO beats MF-TRPO at equal samples", "l1-mb-trpo", "mf-trpo"),
    ("OLBO beats MF-TRPO at equal samples", "olbo", "mf-trpo"),
    ("D^G helps on the noisy env", "l1-mb-trpo dg_coef=0.001", "l1-mb-trpo dg_coef=0"),
    # the dg-bounded ablation: the same claim with imagined states bounded at 10 stds, so D^G's critic is
    # fitted on states near the data (docs/experiments/figure2.md: unbounded, some of the critics diverge)
    ("D^G helps, imagined states bounded", "l1-mb-trpo dg_coef=0.001, imagine_obs_bound=10",
     "l1-mb-trpo dg_coef=0, imagine_obs_bound=10"),
    # its second job: D^G's mean term alone (the max term is 98 % of the full D^G), against the same control
    # of the first job's program (two programs: their seeds' runs are not paired)
    ("D^G's mean term alone helps, imagined states bounded",
     "l1-mb-trpo dg_coef=0.001, dg_max_weight=0, imagine_obs_bound=10", "l1-mb-trpo dg_coef=0, imagine_obs_bound=10"),
    ("L1-MB-TRPO beats Brax SAC", "l1-mb-trpo", SAC_CURVE),
)
# a claim's two curves are read at the last step both reached; a curve's point nearest it, within this part
# of it, stands for it (MF-TRPO's stages are 28k steps, the model-based ones 30k)
CLAIM_STEP_TOLERANCE = 0.1


def pool_curve(pool: dict, summary: dict, job_curves: dict) -> None:
    """Adds a table row's curve (``summary``, of :func:`job_summaries`, :func:`pooled_summaries` or
    :func:`sac_summary`; its job's ``curves``) to :func:`claims`' ``pool``, where no curve of that env,
    episode length and name with as many seeds reaching as far is in it: a claim reads the curve with the
    most seeds (a split job's pooled curve over its parts, not one part that has run further), then the one
    that goes furthest (olbo-720k's OLBO over figure1's 6 stages, once all its seeds have)."""
    key = (summary["env"], summary["episode_length"], summary["curve"])
    entry = (summary["job"], *job_curves[summary["label"]], summary["warmup_steps"])
    rank = lambda e: (e[4], e[1][-1])  # noqa: E731 (seeds, last env step) of a (job, x, mean, std, seeds, warm-up)
    if key not in pool or rank(entry) > rank(pool[key]):
        pool[key] = entry


def claims(pool: dict[tuple[str, int, str], tuple]) -> list[dict]:
    """Each of :data:`CLAIMS` wherever both its curves are in ``pool``, tested by Welch's t-test.

    ``pool``: ``(env, episode_length, curve name) -> (job, env_steps [K], mean [K], std [K], seeds,
    warm-up steps)``, the std over seeds with ``ddof=0`` (as :func:`olbo_jax.plot.curves` gives it); a
    claim read where either curve is still in OLBO's L1 warm-up (:func:`_warmup_steps`) is left untested. Both curves are read at the
    last step both reached (each at its point nearest it, within :data:`CLAIM_STEP_TOLERANCE` of it).
    Welch's test (unequal variances, the sample stds) from those means and stds: scipy's, which jax
    installs. Seeds are not paired: a seed's runs in two programs share nothing but the seed, and in one
    program (the three losses) they share the first stage's exploration, a positive correlation that an
    unpaired test leaves out, so it errs towards "not separated".
    A row's ``p`` is two-sided; ``None`` where a curve has one seed or neither has any spread.
    """
    from scipy import stats

    out = []
    for claim, first, second in CLAIMS:
        for env, length in [(env, length) for env, length, name in pool if name == first]:
            a, b = pool[env, length, first], pool.get((env, length, second))
            if b is None:
                continue
            at = min(a[1][-1], b[1][-1])
            (ia, ib) = (int(np.argmin(np.abs(c[1] - at))) for c in (a, b))
            if max(abs(a[1][ia] - at), abs(b[1][ib] - at)) > CLAIM_STEP_TOLERANCE * at:
                continue
            (ma, sa, na), (mb, sb, nb) = ((float(c[2][i]), float(c[3][i]), c[4]) for c, i in ((a, ia), (b, ib)))
            warmup = bool(a[1][ia] <= a[5] or b[1][ib] <= b[5])
            t = p = None
            if min(na, nb) > 1 and sa + sb > 0 and not warmup:
                # the sample stds from the population ones (std * sqrt(n / (n - 1))); t is the difference in
                # standard errors of it
                t, p = map(float, stats.ttest_ind_from_stats(ma, sa * math.sqrt(na / (na - 1)), na,
                                                             mb, sb * math.sqrt(nb / (nb - 1)), nb, equal_var=False))
            out.append({"claim": claim, "env": env, "episode_length": length, "jobs": (a[0], b[0]),
                        "steps": (int(a[1][ia]), int(b[1][ib])), "first": (ma, sa, na), "second": (mb, sb, nb),
                        "difference": ma - mb, "standard_errors": t, "p": p, "warmup": warmup})
    return out


def _claims_table(rows: list[dict]) -> str:
    """:func:`claims`' rows as markdown; a claim holds where its difference is positive at p < 0.05."""
    lines = ["| claim | env | at steps | first | second | difference | standard errors (Welch) | p (two-sided) | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        env = _env_label(r["env"], r["episode_length"])
        steps = f"{r['steps'][0]:,}" if r["steps"][0] == r["steps"][1] else f"{r['steps'][0]:,} / {r['steps'][1]:,}"
        first, second = (f"{m:.1f} +- {s:.1f} ({n})" for m, s, n in (r["first"], r["second"]))
        if r["p"] is None:
            se, p = "-", "-"
            verdict = "untested: OLBO still in its L1 warm-up" if r["warmup"] else "untested (one seed, or no spread)"
        else:
            se, p = f"{r['standard_errors']:.2f}", f"{r['p']:.3f}"
            verdict = "not separated" if r["p"] >= 0.05 else "holds" if r["difference"] > 0 else "reversed"
        lines.append(f"| {r['claim']} | {env} | {steps} | {first} | {second} | {r['difference']:.1f} | {se} | {p} | {verdict} |")
    return "\n".join(lines) + "\n"


def report(root: Path, results: Path) -> list[dict]:
    """Plots (one per figure and env), curves as CSV, ``table.md``, ``claims.md`` (:func:`claims`) and
    ``summary.json`` under ``results``."""
    from olbo_jax import plot, runlog

    results.mkdir(parents=True, exist_ok=True)
    table = ["| env | algo | seeds | env steps | final return | best return (at steps) | steps to reach (wall) | wall s | card |",
             "|---|---|---|---|---|---|---|---|---|"]
    summaries = []
    pool: dict[tuple[str, int, str], tuple] = {}  # every curve, for the claims (pool_curve: the most seeds, then the furthest, wins)
    for figure in PREFIX:
        curves = {d: plot.curves([d]) for d in figure_dirs(root, figure) if (d / "metrics.jsonl").exists()}
        dirs = [d for d, c in curves.items() if any(len(x) for x, *_ in c.values())]
        if not dirs:
            continue
        by_env: dict[str, list[Path]] = {}
        for d in dirs:
            by_env.setdefault(runlog.read_config(d)["config"]["env"], []).append(d)
        refs = {d: runlog.read_config(d)["config"]["env"]
                for r in REFERENCE.get(figure, ()) for d in job_dirs(root, r)
                if d.name == r and (d / "metrics.jsonl").exists()}
        extra = {k: v for k, v in sac_curve(root).items() if k == SAC_LABEL} if figure == "horizon1000" else {}
        pooled = pooled_summaries(dirs, curves)
        for env, env_dirs in by_env.items():
            env_refs = [r for r, ref_env in refs.items() if ref_env == env]
            plot.plot_runs(env_dirs + env_refs, output=results / f"{figure}-{env}.png", extra=extra)
        with open(results / f"{figure}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["job", "curve", "env_steps", "mean_eval_return", "std_eval_return", "seeds"])
            # each job's curves, then a split job's pooled ones, then the peer's (its seeds' folders as the job)
            for job, job_curves in [*((d.name, curves[d]) for d in dirs), *((s["job"], c) for s, c in pooled),
                                    (f"{SAC_PREFIX}*", extra)]:
                for label, (x, mean, std, n) in job_curves.items():
                    for xi, mi, si in zip(x, mean, std):
                        w.writerow([job, label, int(xi), f"{mi:.4f}", f"{si:.4f}", n])
        peer = [(s, extra) for s in sac_summary(root)] if figure == "horizon1000" else []
        for summary, job_curves in [(s, curves[d]) for d in dirs for s in job_summaries(d, curves[d])] + pooled + peer:
            summaries.append(dict(summary, figure=figure))
            table.append(_row(summaries[-1]))
            pool_curve(pool, summary, job_curves)
    compare = horizon_comparison(root)
    if compare:
        (results / "horizon1000.md").write_text(_compare_table(compare))
        print(_compare_table(compare))
    (results / "table.md").write_text("\n".join(table) + "\n")
    (results / "claims.md").write_text(_claims_table(claims(pool)))
    (results / "summary.json").write_text(json.dumps(summaries, indent=1) + "\n")
    print("\n".join(table))
    return summaries


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=[*FIGURES, "report"])
    p.add_argument("--root", type=Path, default=Path("experiments/runs"))
    p.add_argument("--results", type=Path, default=Path("experiments/results"))
    p.add_argument("--budget", type=float, default=540.0, help="seconds; stops at a stage boundary after it")
    p.add_argument("--fraction", type=float, default=1.0, help="train each job to this part of its stages")
    p.add_argument("--jobs", nargs="+", default=(), metavar="NAME", help="only these jobs of the figure")
    args = p.parse_args(argv)
    if args.what == "report":
        report(args.root, args.results)
        return 0
    names = {job[0] for job in FIGURES[args.what]}
    if unknown := sorted(set(args.jobs) - names):
        p.exit(2, f"experiments: unknown job {', '.join(unknown)} of {args.what} (jobs: {', '.join(sorted(names))})\n")
    return run(args.what, args.root, args.budget, args.fraction, tuple(args.jobs))


if __name__ == "__main__":
    raise SystemExit(main())
