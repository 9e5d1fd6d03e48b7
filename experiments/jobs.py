"""The experiments' job table: what each figure trains, and where its run folders are.

Each job is one ``olbo train`` sweep (the seeds of one method, or part of them where a method's seeds are
split over jobs, or of the three MB-TRPO baselines, or of Figure 2's two curves, vmapped in one program) in
its own folder under a root, named after the job. :mod:`experiments.runner` trains them,
:mod:`experiments.report` reads them back; ``python -m experiments.figures`` is the command line of both.
"""

from __future__ import annotations

import math
from pathlib import Path

MB_LOSSES = ("l1", "l2", "mse")
# the paper preset at 1000-step episodes (horizon1000's jobs): imagined rollouts stay 200 steps (E.4.3)
H1000 = {"episode_length": 1000, "episodes_per_stage": 25, "imagine_horizon": 200}
# the sample-efficiency search (experiments/sample_efficiency.py): rounds of arms, each arm one program of
# the search seeds x its swept values; (name, stages to exactly 200k, overrides of H1000). A tuple of several
# values is a traced sweep inside the arm's program; a static field (a shape or a loop count) takes its own
# arm. Round r1 has the levers that existed before the search: GAE's lambda, imagined states bounded at 10
# stds, 10x the imagined samples a TRPO step (200 trajectories), 3x the TRPO steps, ME-TRPO's validation
# (fraction 0 never stops: the same program without it), stages of 10k real steps with all data kept
SEARCH_SEEDS = tuple(range(8))
HELDOUT_SEEDS = tuple(range(100, 110))
_VALIDATED = {"trpo_batch_size": 40_000, "trpo_validate_every": 10, "trpo_validation_fraction": (0.0, 0.7)}
_SHORT = {"episodes_per_stage": 10, "buffer_stages": 20, "trpo_batch_size": 40_000, "value_fn": "mlp",
          "gae_lambda": (0.95,)}
SEARCH_ROUNDS = {
    "r1": (
        ("base", 8, {"gae_lambda": (0.95, 1.0), "imagine_obs_bound": (0.0, 10.0)}),
        ("b40k-val", 8, {**_VALIDATED, "gae_lambda": (0.95,)}),
        ("b40k-i300-val", 8, {**_VALIDATED, "trpo_iters_per_stage": 300, "gae_lambda": (0.95,)}),
        ("s10k-b40k-val", 20, {**_VALIDATED, "episodes_per_stage": 10, "buffer_stages": 20, "gae_lambda": (0.95,)}),
    ),
    # r2: the learned value function (an MLP critic bootstrapped at the imagined horizon, SLBO's) against the
    # linear baseline at 10x the imagined samples, each with and without SLBO's entropy bonus; GAE lambda 0.95
    "r2": tuple((f"b40k-{value}", 8, {"trpo_batch_size": 40_000, "value_fn": value, "gae_lambda": (0.95,),
                                      "entropy_coef": (0.0, 0.005)}) for value in ("mlp", "linear")),
    # r3: the model's quality and SLBO's schedule at r1's shorter stages (10k real steps, all data kept), with
    # the MLP critic: without the levers; 7 members, each fit stopped early on its held-out loss (checked
    # every 50 of a stage's 782 steps, MBPO's patience of 5), imagining in the 5 best-validating or in all 7
    # (the number of elites is traced); the stage as 5 rounds of (a fifth of the fit, 20 TRPO steps)
    "r3": (
        ("s10k-mlp", 20, {**_SHORT, "entropy_coef": (0.0, 0.005)}),
        ("s10k-mlp-e7-es", 20, {**_SHORT, "ensemble_size": 7, "model_eval_every": 50, "model_patience": (5.0,),
                                "model_elites": (0.0, 5.0), "entropy_coef": (0.0, 0.005)}),
        ("s10k-mlp-rounds5", 20, {**_SHORT, "model_policy_rounds": 5, "entropy_coef": (0.0, 0.005)}),
    ),
}
SEARCH_ARMS = tuple((f"{rnd}-{arm}", stages, overrides) for rnd, arms in SEARCH_ROUNDS.items()
                    for arm, stages, overrides in arms)
# the held-out protocol, the same for every held-out job: seeds 100-109, 200k steps, the evaluation inside
# the collection scan (10 episodes of the mean action), the final policy's in final_eval.jsonl
HELDOUT = {**H1000, "eval_with_collect": True}
# the search's choice, committed, so that the held-out job needs nothing a search job left on its machine
CHOICE_FILE = Path(__file__).with_name("sample_efficiency_choice.json")


def heldout_jobs(choice_file: Path = CHOICE_FILE) -> list[tuple]:
    """The held-out jobs: the paper preset at 1000-step episodes, then (once ``choice_file`` exists) the
    search's choice, both on :data:`HELDOUT_SEEDS` under :data:`HELDOUT`'s protocol."""
    import json

    out = [("h1000h-paper", "halfcheetah", "l1-mb-trpo", HELDOUT_SEEDS, 8, dict(HELDOUT))]
    if choice_file.exists():
        choice = json.loads(choice_file.read_text())
        out.append((f"h1000h-{choice['arm']}", "halfcheetah", "l1-mb-trpo", HELDOUT_SEEDS, choice["stages"],
                    {**HELDOUT, **choice["overrides"]}))
    return out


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
    # (experiments/sample_efficiency.py), on seeds 0-7 only; the chosen setting and the paper preset are
    # then run on seeds 100-109, which no arm saw (h1000-heldout). The evaluation runs in the collection
    # scan (eval_with_collect), one 1000-step scan a stage fewer
    "h1000-search": [(f"h1000s-{arm}", "halfcheetah", "l1-mb-trpo", SEARCH_SEEDS, stages, {**HELDOUT, **overrides})
                     for arm, stages, overrides in SEARCH_ARMS],
    "h1000-heldout": heldout_jobs(),
}
# a figure's run folders are those under --root named with one of its prefixes (job_dirs)
PREFIX = {"figure1": ("fig1-",), "figure2": ("fig2-",), "horizon1000": ("h1000-",),
          "olbo-block-cg": ("abl-halfcheetah-olbo-block-cg", "abl-swimmer-olbo-block-cg"),
          "obs-bound": ("abl-halfcheetah-l1-obs-bound",), "dg-bounded": ("abl-noisy-l1-dg-bounded",),
          "olbo-720k": ("olbo-720k-",), "h1000-search": ("h1000s-",), "h1000-heldout": ("h1000h-",)}
# figures that experiments.sample_efficiency reports (its table of every setting, its figures and held-out
# test), not experiments.report: a search arm's static sizes are not in a curve's label, so two arms'
# settings would share one curve of a figure drawn from their folders
OWN_REPORT = ("h1000-search", "h1000-heldout")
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



def job_configs(figure: str | None, fraction: float = 1.0, jobs: tuple[str, ...] = ()) -> list[tuple[str, object]]:
    """``(job name, paper-preset config)`` of ``figure``'s jobs (of every figure's, with ``figure`` None; those
    named in ``jobs``, or all) in table order, each to ``ceil(fraction * stages)`` stages."""
    from olbo_jax import config as cfg

    out = []
    table = FIGURES[figure] if figure is not None else [job for figure_jobs in FIGURES.values() for job in figure_jobs]
    for name, env, algo, seeds, stages, overrides in table:
        if jobs and name not in jobs:
            continue
        stages = min(stages, max(1, math.ceil(fraction * stages)))
        seeds = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
        out.append((name, cfg.make_config(env, algo, "paper", seeds=seeds, stages=stages, **overrides)))
    return out
