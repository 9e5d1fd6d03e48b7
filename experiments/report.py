"""The experiments' report: each job's curves summarised, the Brax SAC peer beside the 1000-step jobs, and
the paper's claims tested.

``python -m experiments.figures report`` (:func:`write`) writes the plots, the curves as CSV,
``table.md``, ``claims.md`` (each of the paper's claims, :data:`CLAIMS`, as a Welch test of its two curves at
the last step both reached, :func:`welch`), ``horizon1000.md`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from experiments.jobs import H1000, OWN_REPORT, PREFIX, REFERENCE, figure_dirs, job_dirs

# the "stated return" of the steps-to-reach column, per env (about half the paper's best curves reach)
REACH = {"halfcheetah": 300.0, "swimmer": 30.0, "noisy-halfcheetah": 200.0}


def job_walls(run_dir: Path) -> np.ndarray:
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
    walls = job_walls(run_dir)
    return [_summary(run_dir.name, meta["config"], job_card(meta), label, curve, walls)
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
        walls = [job_walls(d) for d in dirs]
        k = min(map(len, walls))
        metas = [runlog.read_config(d) for d in dirs]
        card = " + ".join(dict.fromkeys(map(job_card, metas)))
        out.append((_summary("+".join(d.name for d in dirs), metas[0]["config"], card, label, curve,
                             np.sum([w[:k] for w in walls], axis=0)), {label: curve}))
    return out


def job_card(meta: dict) -> str:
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
SAC_EPISODE_LENGTH = H1000["episode_length"]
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
        walls = job_walls(run_dir)
        card = runlog.read_config(run_dir).get("device_kind", "?")
        for label, (x, mean, std, n) in plot.curves([run_dir]).items():
            out.append(compare(label, x, mean, std, n, walls[: len(x)], card, (1, 1)))
    runs = _sac_runs(root)
    if runs:
        sac = sac_curve(root, runs)
        x, mean, std, n = sac[SAC_LABEL]
        out.append(compare(SAC_LABEL, x, mean, std, n, sac[SAC_LABEL + " wall"][1], runs[0][0].get("card", "?"),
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


def compare(label, x, mean, std, n, walls, card, concurrent) -> dict:
    at = []
    for target in COMPARE_AT:
        i = int(np.argmin(np.abs(np.asarray(x) - target))) if len(x) else None
        ok = i is not None and abs(x[i] - target) <= 0.1 * target  # no evaluation near it: not reached yet
        at.append({"target": target, "env_steps": int(x[i]) if ok else None, "return": (float(mean[i]), float(std[i])) if ok else None,
                   "wall_s": float(walls[i]) if ok and i < len(walls) else None})
    return {"curve": label, "seeds": n, "card": card, "concurrent": concurrent, "at": at}


def compare_table(rows: list[dict]) -> str:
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
# should beat the second. :func:`write` tests each where both curves ran on one env at one episode length.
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


def welch(a: tuple[float, float, int], b: tuple[float, float, int]) -> tuple[float, float] | None:
    """Welch's t-test (unequal variances) of two curves' points, each ``(mean, std, seeds)`` with the std
    over seeds at ``ddof=0`` (as :func:`olbo_jax.plot.curves` gives it): ``(t, two-sided p)``, or ``None``
    where a curve has one seed or neither has any spread. ``t`` is the difference in standard errors of it.

    scipy's test (jax installs scipy) from the means and the sample stds (``std * sqrt(n / (n - 1))``).
    """
    from scipy import stats

    (ma, sa, na), (mb, sb, nb) = a, b
    if min(na, nb) < 2 or sa + sb == 0:
        return None
    t, p = stats.ttest_ind_from_stats(ma, sa * math.sqrt(na / (na - 1)), na, mb, sb * math.sqrt(nb / (nb - 1)), nb,
                                      equal_var=False)
    return float(t), float(p)


def claims(pool: dict[tuple[str, int, str], tuple]) -> list[dict]:
    """Each of :data:`CLAIMS` wherever both its curves are in ``pool``, tested by :func:`welch`.

    ``pool``: ``(env, episode_length, curve name) -> (job, env_steps [K], mean [K], std [K], seeds,
    warm-up steps)``, the std over seeds with ``ddof=0`` (as :func:`olbo_jax.plot.curves` gives it); a
    claim read where either curve is still in OLBO's L1 warm-up (:func:`_warmup_steps`) is left untested.
    Both curves are read at the last step both reached (each at its point nearest it, within
    :data:`CLAIM_STEP_TOLERANCE` of it). Seeds are not paired: a seed's runs in two programs share nothing
    but the seed, and in one program (the three losses) they share the first stage's exploration, a
    positive correlation that an unpaired test leaves out, so it errs towards "not separated".
    A row's ``p`` is two-sided; ``None`` where a curve has one seed or neither has any spread.
    """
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
            tested = None if warmup else welch((ma, sa, na), (mb, sb, nb))
            t, p = tested or (None, None)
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


def write(root: Path, results: Path) -> list[dict]:
    """Plots (one per figure and env), curves as CSV, ``table.md``, ``claims.md`` (:func:`claims`) and
    ``summary.json`` under ``results``."""
    from olbo_jax import plot, runlog

    results.mkdir(parents=True, exist_ok=True)
    table = ["| env | algo | seeds | env steps | final return | best return (at steps) | steps to reach (wall) | wall s | card |",
             "|---|---|---|---|---|---|---|---|---|"]
    summaries = []
    pool: dict[tuple[str, int, str], tuple] = {}  # every curve, for the claims (pool_curve: the most seeds, then the furthest, wins)
    for figure in PREFIX:
        if figure in OWN_REPORT:
            continue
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
    horizon = horizon_comparison(root)
    if horizon:
        (results / "horizon1000.md").write_text(compare_table(horizon))
        print(compare_table(horizon))
    (results / "table.md").write_text("\n".join(table) + "\n")
    (results / "claims.md").write_text(_claims_table(claims(pool)))
    (results / "summary.json").write_text(json.dumps(summaries, indent=1) + "\n")
    print("\n".join(table))
    return summaries

