"""Figures 1 and 2 of the paper, and the 1000-step HalfCheetah comparison, as resumable jobs.

    python -m experiments.figures figure1 --root experiments/runs --budget 540
    python -m experiments.figures figure1 --root experiments/runs --budget 540   # continues
    python -m experiments.figures report --root experiments/runs                 # plots, CSV, table

The command line of the experiments: :mod:`experiments.jobs` is the job table (each job one ``olbo train``
sweep in its own folder under ``--root``), :mod:`experiments.runner` trains a figure's jobs in order,
resuming each from its checkpoint and stopping at a stage boundary once ``--budget`` seconds have passed
(so a figure can be built from calls of bounded length), and :mod:`experiments.report` writes the plots,
the curves as CSV, ``table.md`` and ``claims.md`` (each of the paper's claims as a Welch test of its two
curves at the last step both reached) into ``--results``. The committed runs are laid out as
``experiments/results/<experiment>/<card>-<date>/<job>`` (docs/experiments/README.md); ``report --root
experiments/results`` reads them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments import jobs, report, runner


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=[*jobs.FIGURES, "jobs", "report"],
                   help="a figure's jobs; jobs: the jobs named by --jobs, of any figure, in that order; report")
    p.add_argument("--root", type=Path, default=Path("experiments/runs"))
    p.add_argument("--results", type=Path, default=Path("experiments/results"))
    p.add_argument("--budget", type=float, default=540.0, help="seconds; stops at a stage boundary after it")
    p.add_argument("--fraction", type=float, default=1.0, help="train each job to this part of its stages")
    p.add_argument("--jobs", nargs="+", default=(), metavar="NAME", help="only these jobs of the figure")
    args = p.parse_args(argv)
    if args.what == "report":
        report.write(args.root, args.results)
        return 0
    figure = None if args.what == "jobs" else args.what
    names = {job[0] for figure_jobs in ([jobs.FIGURES[figure]] if figure else jobs.FIGURES.values()) for job in figure_jobs}
    if unknown := sorted(set(args.jobs) - names):
        p.exit(2, f"experiments: unknown job {', '.join(unknown)} of {args.what} (jobs: {', '.join(sorted(names))})\n")
    if figure is None and not args.jobs:
        p.exit(2, "experiments: jobs needs --jobs NAME...\n")
    return runner.run(figure, args.root, args.budget, args.fraction, tuple(args.jobs))


if __name__ == "__main__":
    raise SystemExit(main())
