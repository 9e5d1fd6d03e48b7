"""``olbo plot``: learning curves of run folders, mean +- std over seeds against real env steps."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np

from olbo_jax import runlog
from olbo_jax.runlog import RunDirError


def curves(
    run_dirs: Sequence[Path], metric: str = "eval_return"
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """``label -> (env_steps [K], mean [K], std [K], num_seeds)`` of run folders.

    Runs that share algorithm (an ``mb-trpo`` run counts as its loss's baseline), env and every swept or
    non-default hyperparameter (they differ only in the seed) form one curve, across folders too (the ``process-I``
    folders of a multi-host run, or a job's seeds split over several programs); a stage enters a curve only
    when every seed of it has reached that stage. Failed (masked) runs are left out. A seed of one curve in
    two folders (a rerun) is a ``RunDirError``: averaged in, one of its two runs would silently replace
    the other.

    A row's x is ``eval_env_steps`` where it has one (``eval_with_collect``: the steps the evaluated
    policy was trained on, 0 for the first row), else ``env_steps``. A run's line of
    ``final_eval.jsonl`` (the final policy, ``eval_with_collect``) is its last point when its
    ``env_steps`` exceed the x of the run's last row.
    """
    groups: dict[str, dict[int, dict[int, tuple[int, float]]]] = defaultdict(lambda: defaultdict(dict))
    owner: dict[tuple[str, int], Path] = {}  # (label, seed) -> the folder its rows came from
    for run_dir in map(Path, run_dirs):
        config_path = run_dir / runlog.CONFIG_FILE
        if not config_path.exists():
            raise RunDirError(f"{run_dir} holds no run (no {runlog.CONFIG_FILE})")
        meta = runlog.read_config(run_dir)
        config, sweepable = meta["config"], meta.get("sweepable", [])
        shown = _shown_settings(config, sweepable)
        last: dict[tuple[str, int], int] = {}  # (label, seed) -> its last stage in this folder
        for row in runlog.read_metrics(run_dir / runlog.METRICS_FILE):
            if row.get(metric) is None or row.get("failed"):
                continue
            label = _label(row, config, shown)
            if owner.setdefault((label, row["seed"]), run_dir) != run_dir:
                raise RunDirError(f"seed {row['seed']} of {label} is in both {owner[label, row['seed']]} and {run_dir}: "
                                  "a seed run again is another sample, not more of one curve")
            groups[label][row["stage"]][row["seed"]] = (row.get("eval_env_steps", row["env_steps"]), row[metric])
            last[label, row["seed"]] = max(row["stage"], last.get((label, row["seed"]), row["stage"]))
        for row in runlog.read_metrics(run_dir / runlog.FINAL_EVAL_FILE):
            if row.get(metric) is None or row.get("failed"):
                continue
            label = _label(row, config, shown)
            k = last.get((label, row["seed"]))
            if k is not None and row["env_steps"] > groups[label][k][row["seed"]][0]:
                groups[label][k + 1][row["seed"]] = (row["env_steps"], row[metric])
    out = {}
    for label, stages in groups.items():
        seeds = set().union(*(s.keys() for s in stages.values()))
        complete = sorted(k for k, s in stages.items() if set(s) == seeds)
        steps = np.array([np.mean([v[0] for v in stages[k].values()]) for k in complete])
        values = np.array([[v[1] for v in stages[k].values()] for k in complete]).reshape(len(complete), -1)
        out[label] = (steps, values.mean(1), values.std(1), len(seeds))
    return out


# switches a label names against a fixed value, not the default: OLBO's curves with the shared CG (once the
# default; a config.json without the field) stay "olbo", and one CG per block reads "olbo-block-cg"
# whatever the default, so the curves reported before and after keep their names
_SWITCH_REFERENCE = {"olbo_block_cg": False}


def _shown_settings(config: dict, sweepable: Sequence[str]) -> tuple[list[str], list[str]]:
    """What a curve's label names besides algorithm and env: ``(switches, hyperparameters)``.

    The switches are the boolean fields of :class:`olbo_jax.config.Config` turned away from their default
    (``olbo_block_cg``: away from :data:`_SWITCH_REFERENCE`'s value, on OLBO's runs only); the hyperparameters
    are those swept in the run (several values) or set to one value other than the default. So runs of two folders that differ in a fixed setting (``--imagine-obs-bound 10``
    or ``--olbo-block-cg`` in one) are two curves, not one averaged over both.
    """
    from olbo_jax.config import Config

    default = Config()
    reference = {f.name: _SWITCH_REFERENCE.get(f.name, f.default) for f in dataclasses.fields(Config)
                 if isinstance(f.default, bool)}
    if config.get("algo") != "olbo":  # the joint step is OLBO's alone
        del reference["olbo_block_cg"]
    switches = [name for name, ref in reference.items() if config.get(name, ref) != ref]
    hparams = [n for n in sweepable if n in config and (
        len(config[n]) > 1 or tuple(config[n]) != tuple(getattr(default, n, config[n])))]
    return switches, hparams


def _label(row: dict, config: dict, shown: tuple[list[str], list[str]]) -> str:
    """The curve of a run: its algorithm (an mb-trpo run with model loss "l2" is the l2-mb-trpo baseline's),
    env, and the settings :func:`_shown_settings` names (``shown``)."""
    switches, hparams = shown
    hp = ", ".join([n.replace("_", "-") for n in switches] + [f"{n}={row[n]:g}" for n in hparams])
    algo = f"{row['model_loss']}-mb-trpo" if "model_loss" in row else config["algo"]
    return f"{algo} ({config['env']})" + (f" {hp}" if hp else "")


def plot_runs(dirs: Sequence[Path], *, output: Path | None = None, metric: str = "eval_return",
              extra: dict | None = None) -> Path:
    """Draws every curve of ``dirs``, and ``extra``'s (``label -> (x, mean, std, seeds)``, curves from
    elsewhere, e.g. a peer's), in one PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dirs = [Path(d) for d in dirs]
    output = Path(output) if output is not None else dirs[0] / "learning_curve.png"
    fig, ax = plt.subplots(figsize=(7, 4.5))
    drawn = 0
    for label, (x, mean, std, n) in {**curves(dirs, metric), **(extra or {})}.items():
        if len(x) == 0:
            continue
        (line,) = ax.plot(x, mean, label=f"{label}, {n} seed{'s' if n > 1 else ''}")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        drawn += 1
    if drawn == 0:
        plt.close(fig)
        raise RunDirError(f"no {metric} values in {', '.join(map(str, dirs))}")
    ax.set_xlabel("real env steps (exploration episodes collected)")
    ax.set_ylabel(metric.replace("_", " ") + (" (undiscounted, per episode)" if metric.endswith("return") else ""))
    ax.set_title(f"{metric.replace('_', ' ')}: mean and std over seeds")
    ax.grid(alpha=0.3)
    if drawn > 3:  # a long legend inside the axes hides curves (dg-bounded's five did): put it below them
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.0, -0.2))  # below the x label
    else:
        ax.legend(fontsize=8)
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return output
