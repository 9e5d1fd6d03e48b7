"""The figure of docs/experiments/quickstart.md: the quick start's arms, mean +- std over each arm's seeds.

    python -m experiments.quickstart [--root experiments/results/quickstart/cpu-2026-12-24] [--output PNG]

Left, rllab's initial policy (``--policy-out-scale 1``); right, the output layer started at 0.01 of it
(the ``quick`` preset). One curve per arm and seed triple, from :func:`olbo_jax.plot.curves`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from olbo_jax import plot  # noqa: E402

ROOT = Path("experiments/results/quickstart/cpu-2026-12-24")
PANELS = {
    "rllab's initial policy (--policy-out-scale 1)": {
        "12 stages, seeds 0-2": "hc-quick", "100 stages, seeds 10-12": "hc-s100", "100 stages, seeds 0-2": "hc-s100-seeds0-2"},
    "output layer at 0.01 (the quick preset: 48 stages)": {
        "seeds 10-12": "hc-os01-s48", "seeds 0-2": "hc-os01-s48-seeds0-2", "seeds 20-22": "hc-os01-s48-seeds20-22"},
}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=ROOT)
    p.add_argument("--output", type=Path, default=Path("docs/experiments/quickstart.png"))
    args = p.parse_args(argv)
    fig, axes = plt.subplots(1, len(PANELS), figsize=(11, 4), sharey=True)
    for ax, (title, arms) in zip(axes, PANELS.items()):
        for label, arm in arms.items():
            (x, mean, std, n), = plot.curves([args.root / arm]).values()
            ax.plot(x, mean, label=f"{label} ({n} seeds)")
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("real env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    axes[0].set_ylabel("eval return (100-step episodes)")
    fig.suptitle("L1-MB-TRPO, HalfCheetah, quick preset sizes, 2-core CPU", fontsize=11)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    print(args.output)


if __name__ == "__main__":
    main()
