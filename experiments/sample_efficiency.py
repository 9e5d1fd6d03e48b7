"""Sample efficiency at 1000-step episodes: a search on seeds 0-4, the chosen arm reported on seeds 100-104.

    python -m experiments.figures h1000-search --root R --budget 540           # every arm, seeds 0-4
    python -m experiments.sample_efficiency choose --root R                    # the arm and lambda chosen
    python -m experiments.sample_efficiency heldout --root R --budget 540      # it and the paper preset, seeds 100-104
    python -m experiments.sample_efficiency report --root R --results DIR      # every arm's row, the held-out rows

The search's arms are :data:`experiments.jobs.SEARCH_ARMS`, each one program of seeds 0-4 times GAE's
lambda in (0.95, 1.0). :func:`choose` takes, of every (arm, lambda) curve, the one with the highest mean
evaluation return at its last point (200k real steps); nothing of seeds 100-104 enters the choice.
:func:`heldout` then trains that arm at that lambda on :data:`HELDOUT_SEEDS`, alone on the device first (its
wall time is the method's), then the paper preset at 1000-step episodes (``horizon1000``'s L1-MB-TRPO job) on
the same seeds, and writes the choice beside them (``h1000h-choice.json``), so the held-out comparison is
between equal seeds. ``report`` writes ``sample-efficiency.md``: every arm's row (the search's whole table,
not only the chosen arm's), the held-out rows with their wall times, the Welch test of the chosen arm
against the paper preset on the held-out seeds, and the held-out curves beside Brax SAC's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments import jobs, report as figures_report, runner

HELDOUT_SEEDS = (100, 101, 102, 103, 104)
CHOICE_FILE = "h1000h-choice.json"
ARMS = {f"h1000s-{arm}": (arm, stages, overrides) for arm, stages, overrides in jobs.SEARCH_ARMS}


def arm_rows(root: Path) -> list[dict]:
    """One row per (arm, lambda) curve of the search under ``root``: its settings, the return (mean, std over
    seeds) at :data:`experiments.report.COMPARE_AT` and at its last point, and the job's wall seconds."""
    from olbo_jax import plot, runlog

    rows = []
    for run_dir in jobs.figure_dirs(root, "h1000-search"):
        if run_dir.name not in ARMS or not (run_dir / "metrics.jsonl").exists():
            continue
        arm, stages, overrides = ARMS[run_dir.name]
        meta = runlog.read_config(run_dir)
        walls = figures_report.job_walls(run_dir)
        for label, (x, mean, std, n) in plot.curves([run_dir]).items():
            if not len(x):
                continue
            lam = float(label.split("gae_lambda=")[1].split(",")[0]) if "gae_lambda=" in label else 1.0
            compare = figures_report.compare(label, x, mean, std, n, walls[: len(x)], figures_report.job_card(meta), (1, 1))
            rows.append({"job": run_dir.name, "arm": arm, "overrides": overrides, "gae_lambda": lam, "seeds": n,
                         "stages": stages, "stages_done": len(walls), "env_steps": int(x[-1]),
                         "final": (float(mean[-1]), float(std[-1])), "at": compare["at"],
                         "wall_s": float(walls[-1]), "card": figures_report.job_card(meta), "path": str(run_dir)})
    return rows


def choose(root: Path) -> dict:
    """The search's row (:func:`arm_rows`) with the highest final mean return, of the arms that reached 200k."""
    rows = [r for r in arm_rows(root) if r["env_steps"] >= 0.9 * figures_report.COMPARE_AT[-1]]
    if not rows:
        raise SystemExit(f"experiments: no arm of h1000-search under {root} has reached {figures_report.COMPARE_AT[-1]:,} steps")
    return max(rows, key=lambda r: r["final"][0])


def heldout_jobs(choice: dict) -> list[tuple[str, int, dict]]:
    """``(job, stages, overrides)`` of the held-out runs: the chosen arm at its lambda, then the paper preset."""
    arm, stages, overrides = ARMS[choice["job"]]
    chosen = {**jobs.H1000, "eval_with_collect": True, **overrides, "gae_lambda": (choice["gae_lambda"],)}
    return [(f"h1000h-{arm}-lambda{choice['gae_lambda']:g}", stages, chosen), ("h1000h-paper", 8, dict(jobs.H1000))]


def heldout(root: Path, budget: float, paper: bool = True) -> int:
    """Trains :func:`heldout_jobs` of the choice under ``root`` on :data:`HELDOUT_SEEDS`, resuming, until ``budget`` s;
    without ``paper``, the chosen arm alone."""
    from olbo_jax import config as cfg

    choice_path = root / CHOICE_FILE
    if choice_path.exists():  # a resumed call keeps the first call's choice
        choice = json.loads(choice_path.read_text())
    else:
        choice = choose(root)
        root.mkdir(parents=True, exist_ok=True)
        choice_path.write_text(json.dumps({k: v for k, v in choice.items() if k != "path"}, indent=1) + "\n")
    print(f"experiments: chosen {choice['job']} at gae_lambda {choice['gae_lambda']:g}: "
          f"{choice['final'][0]:.1f} +- {choice['final'][1]:.1f} on seeds 0-4", file=sys.stderr)
    return runner.train_jobs(
        [(name, cfg.make_config("halfcheetah", "l1-mb-trpo", "paper", seeds=HELDOUT_SEEDS, stages=stages, **overrides))
         for name, stages, overrides in heldout_jobs(choice)[: None if paper else 1]], root, budget)


def _cells(at: list[dict]) -> str:
    cells = []
    for a in at:
        cells.append("not reached" if a["return"] is None else
                     f"{a['return'][0]:.1f} +- {a['return'][1]:.1f} ({a['wall_s']:.0f})")
    return " | ".join(cells)


def search_table(rows: list[dict]) -> str:
    """Every arm of the search, best final return first."""
    head = ("| arm | lambda | seeds | " + " | ".join(f"return at {t // 1000}k (wall s)" for t in figures_report.COMPARE_AT)
            + " | stages | job wall s | card |")
    lines = [head, "|" + "---|" * (6 + len(figures_report.COMPARE_AT))]
    for r in sorted(rows, key=lambda r: -r["final"][0]):
        lines.append(f"| {r['arm']} | {r['gae_lambda']:g} | {r['seeds']} | {_cells(r['at'])} | "
                     f"{r['stages_done']}/{r['stages']} | {r['wall_s']:.0f} | {r['card']} |")
    return "\n".join(lines) + "\n"


def heldout_rows(root: Path) -> list[dict]:
    """The held-out jobs' curves under ``root`` as :func:`experiments.report.compare` rows, then Brax SAC's."""
    from olbo_jax import plot, runlog

    out = []
    for run_dir in jobs.figure_dirs(root, "h1000-heldout"):
        if not (run_dir / "metrics.jsonl").exists():
            continue
        walls = figures_report.job_walls(run_dir)
        card = figures_report.job_card(runlog.read_config(run_dir))
        for label, (x, mean, std, n) in plot.curves([run_dir]).items():
            out.append(dict(figures_report.compare(f"{run_dir.name}: {label}", x, mean, std, n, walls[: len(x)], card, (1, 1)),
                            final=(float(mean[-1]), float(std[-1]), n, int(x[-1]))))
    return out


def report(root: Path, results: Path) -> str:
    """``sample-efficiency.md`` (the search's table, the held-out table, the chosen-vs-paper test) and the
    held-out figure under ``results``."""
    from olbo_jax import plot

    results.mkdir(parents=True, exist_ok=True)
    text = ["## Search (seeds 0-4)", "", search_table(arm_rows(root))]
    held = heldout_rows(root)
    if held:
        text += ["## Held out (seeds 100-104)", "", figures_report.compare_table(held)]
        if len(held) >= 2:
            (a, b) = held[0], held[1]
            tested = figures_report.welch(a["final"][:3], b["final"][:3])
            p = None if tested is None else tested[1]
            text.append(f"{a['curve']} vs {b['curve']} at {a['final'][3]:,} / {b['final'][3]:,} steps: difference "
                        f"{a['final'][0] - b['final'][0]:.1f}, Welch p = {'-' if p is None else f'{p:.3f}'}\n")
        dirs = [d for d in jobs.figure_dirs(root, "h1000-heldout") if (d / "metrics.jsonl").exists()]
        sac = {k: v for k, v in figures_report.sac_curve(root).items() if k == figures_report.SAC_LABEL}
        plot.plot_runs(dirs, output=results / "sample-efficiency-halfcheetah.png", extra=sac)
    body = "\n".join(text)
    (results / "sample-efficiency.md").write_text(body)
    return body


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["choose", "heldout", "report"])
    p.add_argument("--root", type=Path, default=Path("experiments/runs"))
    p.add_argument("--results", type=Path, default=Path("experiments/results"))
    p.add_argument("--budget", type=float, default=540.0, help="seconds; stops at a stage boundary after it")
    p.add_argument("--no-paper", action="store_true", help="heldout: the chosen arm alone, not the paper preset after it")
    args = p.parse_args(argv)
    if args.what == "choose":
        choice = choose(args.root)
        print(json.dumps({k: v for k, v in choice.items() if k != "path"}))
        return 0
    if args.what == "heldout":
        return heldout(args.root, args.budget, paper=not args.no_paper)
    print(report(args.root, args.results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
