"""Sample efficiency at 1000-step episodes: a search on seeds 0-7, its choice reported on seeds 100-109.

    python -m experiments.figures h1000-search --root R --budget 540        # every arm, seeds 0-7
    python -m experiments.sample_efficiency choose --root R                 # writes the committed choice file
    python -m experiments.figures h1000-heldout --root R --budget 540       # paper preset and choice, seeds 100-109
    python -m experiments.sample_efficiency report --root R --results DIR   # every arm's row, the held-out test

The search's arms are :data:`experiments.jobs.SEARCH_ROUNDS`: each arm is one program that trains the seeds
:data:`~experiments.jobs.SEARCH_SEEDS` times the values it sweeps (traced hyperparameters), so an arm has one
*setting* per combination of its swept values. Selection without fooling ourselves:

* :func:`choose` compares settings only at exactly :data:`TARGET_STEPS` real steps (the final policy's
  evaluation, ``final_eval.jsonl``), and only once every arm under the root has finished every stage with
  every seed: a setting cut short, or one that lost a seed to unstable training, is not comparable and the
  choice refuses to be made (a failed seed counts as not finished, not as a low score). An arm run again to
  the end replaces its cut-short folder, which moves to ``<experiment>/replications/<card>-<date>/`` (kept,
  never read by the choice or the tables: another sample, not more of one);
* it writes the chosen setting, with its static and swept values, to the committed
  :data:`~experiments.jobs.CHOICE_FILE`, which the held-out jobs read (``h1000-heldout``), so the held-out
  job needs nothing a search job left on its machine;
* the held-out jobs run the choice and the paper preset on :data:`~experiments.jobs.HELDOUT_SEEDS`, which no
  arm saw, under one protocol (:data:`~experiments.jobs.HELDOUT`), and :func:`report` tests the choice
  against the paper preset there (Welch); every setting of the search goes into the report, not only the
  winner, with its mean at 50k, 100k and 200k steps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments import jobs, report as figures_report

TARGET_STEPS = 200_000
AT = (50_000, 100_000, TARGET_STEPS)
ARMS = {f"h1000s-{arm}": (arm, stages, overrides) for arm, stages, overrides in jobs.SEARCH_ARMS}


def setting_rows(run_dir: Path) -> list[dict]:
    """One row per setting (combination of swept values) of a job folder: each seed's evaluation return at
    :data:`AT` steps (``None`` where not reached), the seeds that finished at :data:`TARGET_STEPS`, and the
    job's wall seconds; ``finished``: every seed of the config has its final evaluation at TARGET_STEPS."""
    from olbo_jax import runlog

    meta = runlog.read_config(run_dir)
    config = meta["config"]
    swept = [n for n in meta.get("sweepable", []) if isinstance(config.get(n), list) and len(config[n]) > 1]
    metrics = runlog.read_metrics(run_dir / runlog.METRICS_FILE)
    finals = runlog.read_metrics(run_dir / runlog.FINAL_EVAL_FILE)
    groups: dict[tuple, dict[int, dict[int, float]]] = {}
    failed = {(tuple(r[n] for n in swept), r["seed"]) for r in metrics + finals if r.get("failed")}
    for r in metrics + finals:
        key = tuple(r[n] for n in swept)
        if (key, r["seed"]) in failed or r.get("eval_return") is None:
            continue
        steps = r["env_steps"] if r in finals else r.get("eval_env_steps", r["env_steps"])
        groups.setdefault(key, {}).setdefault(r["seed"], {})[int(steps)] = float(r["eval_return"])
    walls = figures_report.job_walls(run_dir) if metrics else np.zeros(0)
    stages_done = len(walls)
    out = []
    for key, seeds in sorted(groups.items()):
        at = {t: [seeds[s][t] for s in sorted(seeds) if t in seeds[s]] for t in AT}
        finals_ok = len(at[TARGET_STEPS]) == len(config["seeds"])
        out.append({"job": run_dir.name, "arm": ARMS.get(run_dir.name, (run_dir.name,))[0],
                    "setting": dict(zip(swept, key)), "seeds": len(config["seeds"]), "at": at,
                    "stages": config["stages"], "stages_done": stages_done,
                    "finished": finals_ok and stages_done == config["stages"],
                    "wall_s": float(walls[-1]) if stages_done else None, "card": figures_report.job_card(meta)})
    return out


def arm_rows(root: Path) -> list[dict]:
    """:func:`setting_rows` of every search job folder under ``root``."""
    return [row for d in jobs.figure_dirs(root, "h1000-search") if (d / "metrics.jsonl").exists()
            for row in setting_rows(d)]


def choose(root: Path) -> dict:
    """The search's setting with the highest mean return at :data:`TARGET_STEPS` over its seeds, once every
    setting under ``root`` has finished (:func:`setting_rows`); ``SystemExit`` naming the unfinished ones
    otherwise. Returns what :data:`experiments.jobs.CHOICE_FILE` holds."""
    rows = arm_rows(root)
    if not rows:
        raise SystemExit(f"experiments: no search job under {root}")
    if unfinished := [f"{r['job']} {r['setting']}" for r in rows if not r["finished"]]:
        raise SystemExit(f"experiments: not every setting has finished at {TARGET_STEPS:,} steps with every seed: "
                         + "; ".join(unfinished))
    best = max(rows, key=lambda r: np.mean(r["at"][TARGET_STEPS]))
    arm, stages, overrides = ARMS[best["job"]]
    fixed = {**overrides, **{name: [value] for name, value in best["setting"].items()}}
    returns = best["at"][TARGET_STEPS]
    return {"arm": arm, "job": best["job"], "stages": stages, "overrides": fixed,
            "search": {"seeds": list(jobs.SEARCH_SEEDS), "returns": returns, "mean": float(np.mean(returns)),
                       "std": float(np.std(returns)), "settings_compared": len(rows)}}


def _cell(values: list[float], n: int) -> str:
    if not values:
        return "not reached"
    seeds = "" if len(values) == n else f" ({len(values)} seeds)"
    return f"{np.mean(values):,.0f} +- {np.std(values):,.0f}{seeds}"


def _setting(setting: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in setting.items()) or "-"


def search_table(rows: list[dict]) -> str:
    """Every setting of the search, best mean at 200k first (unfinished ones last)."""
    head = "| arm | setting | " + " | ".join(f"at {t // 1000}k" for t in AT) + " | stages | job wall s | card |"
    lines = [head, "|" + "---|" * (5 + len(AT))]
    key = lambda r: (not r["finished"], -np.mean(r["at"][TARGET_STEPS]) if r["at"][TARGET_STEPS] else 0.0)  # noqa: E731
    for r in sorted(rows, key=key):
        wall = "-" if r["wall_s"] is None else f"{r['wall_s']:.0f}"
        lines.append(f"| {r['arm']} | {_setting(r['setting'])} | " + " | ".join(_cell(r["at"][t], r["seeds"]) for t in AT)
                     + f" | {r['stages_done']}/{r['stages']} | {wall} | {r['card']} |")
    return "\n".join(lines) + "\n"


def heldout_rows(root: Path) -> list[dict]:
    """:func:`setting_rows` of the held-out job folders under ``root`` (one setting each)."""
    return [row for d in jobs.figure_dirs(root, "h1000-heldout") if (d / "metrics.jsonl").exists()
            for row in setting_rows(d)]


def heldout_test(rows: list[dict]) -> str:
    """The choice against the paper preset on the held-out seeds at each of :data:`AT`: Welch's test."""
    by_job = {r["job"]: r for r in rows}
    paper = by_job.get("h1000h-paper")
    chosen = [r for r in rows if r["job"] != "h1000h-paper"]
    if paper is None or not chosen:
        return ""
    lines = ["| at | choice | paper preset | difference | Welch p |", "|---|---|---|---|---|"]
    for t in AT:
        a, b = chosen[0]["at"][t], paper["at"][t]
        tested = figures_report.welch((np.mean(a), np.std(a), len(a)), (np.mean(b), np.std(b), len(b))) if a and b else None
        p = "-" if tested is None else f"{tested[1]:.3g}"
        diff = f"{np.mean(a) - np.mean(b):,.0f}" if a and b else "-"
        lines.append(f"| {t // 1000}k | {_cell(a, chosen[0]['seeds'])} | {_cell(b, paper['seeds'])} | {diff} | {p} |")
    return "\n".join(lines) + "\n"


def search_curves(root: Path) -> dict:
    """``label -> (x, mean, std, seeds)`` of every search setting, its label led by its arm: an arm's static
    sizes (batch, steps, stage length) are not among the swept values a curve's label names, so two arms'
    settings would otherwise share a label (:func:`olbo_jax.plot.curves`)."""
    from olbo_jax import plot

    out = {}
    for d in jobs.figure_dirs(root, "h1000-search"):
        if (d / "metrics.jsonl").exists():
            arm = ARMS.get(d.name, (d.name,))[0]
            for label, curve in plot.curves([d]).items():
                setting = label.split(") ", 1)[1] if ") " in label else label
                out[f"{arm}: {setting}"] = curve
    return out


def report(root: Path, results: Path) -> str:
    """``sample-efficiency.md`` (the search's table, the held-out table and test), the search's figure and
    the held-out figure beside Brax SAC's under ``results``."""
    from olbo_jax import plot

    results.mkdir(parents=True, exist_ok=True)
    text = [f"## Search (seeds {jobs.SEARCH_SEEDS[0]}-{jobs.SEARCH_SEEDS[-1]})", "", search_table(arm_rows(root))]
    if curves := search_curves(root):
        plot.plot_runs([], output=results / "sample-efficiency-search-halfcheetah.png", extra=curves)
    held = heldout_rows(root)
    if held:
        text += [f"## Held out (seeds {jobs.HELDOUT_SEEDS[0]}-{jobs.HELDOUT_SEEDS[-1]})", "", search_table(held),
                 heldout_test(held)]
        dirs = [d for d in jobs.figure_dirs(root, "h1000-heldout") if (d / "metrics.jsonl").exists()]
        sac = {k: v for k, v in figures_report.sac_curve(root).items() if k == figures_report.SAC_LABEL}
        plot.plot_runs(dirs, output=results / "sample-efficiency-halfcheetah.png", extra=sac)
    body = "\n".join(text)
    (results / "sample-efficiency.md").write_text(body)
    return body


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["choose", "report"])
    p.add_argument("--root", type=Path, default=Path("experiments/runs"))
    p.add_argument("--results", type=Path, default=Path("experiments/results"))
    p.add_argument("--choice-file", type=Path, default=jobs.CHOICE_FILE, help="choose: where the choice is written")
    args = p.parse_args(argv)
    if args.what == "choose":
        choice = choose(args.root)
        args.choice_file.write_text(json.dumps(choice, indent=1) + "\n")
        print(f"experiments: chose {choice['job']} {choice['overrides']}: {choice['search']['mean']:.1f} +- "
              f"{choice['search']['std']:.1f} at {TARGET_STEPS:,} steps -> {args.choice_file}", file=sys.stderr)
        return 0
    print(report(args.root, args.results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
