"""OLBO's joint TRPO step : the optimised step against the one it replaced, on one batch.

    python -m benchmarks.joint_step              # HalfCheetah's sizes (E.4): 5 x (23 -> 500 -> 500 -> 17), 4000 samples
    python -m benchmarks.joint_step --small      # a CPU smoke run: hidden 64, 1000 samples
    python -m benchmarks.joint_step --profile    # and a profiler trace of each: kernels and busy time a step
    python -m benchmarks.joint_step --out DIR    # and the rows into DIR/joint_step.jsonl

One synthetic case (an untrained policy and ensemble, identity normalisers, a batch of ``pi~``'s own
rollouts of ``--horizon`` steps from ``N(0, I)`` starts, advantages from a quadratic reward), then, in one
process, for each CG variant (``block``: one CG per block, the default; ``shared``: one CG over ``pi~``):

- ``reference``: the joint step as it was before the optimisation (:func:`reference_step`): every model evaluation ran
  all ``E`` members on the batch and kept each transition's, every Fisher product was a fresh ``jvp`` of
  ``grad``, every KL evaluation recomputed ``pi~_old``'s distributions, the line search evaluated all 15
  candidates;
- ``optimised``: :func:`olbo_jax.augmented.trpo_step`, what the stage runs.

Each is jitted, compiled outside the timing, called ``--repeats`` times; the median ms per step is printed
as one JSON line per (variant, implementation) with the device, the shapes, the largest difference from the
reference's new parameters (and the step's size, for scale), and FLOPs: ``gflop_xla`` is XLA's count of the
compiled step, which counts a while loop's body once, so ``gflop_est`` adds the model CG's other 9 Fisher
products (``gflop_model_product``, :func:`model_product_gflop`). With ``--profile`` each compiled step also runs
``--profile-calls`` times under ``jax.profiler.trace`` and the row adds, a step, the device ops (kernels on a
GPU), their summed time (``busy_ms``), the busy fraction of the traced wall time and the costliest ops
(:func:`benchmarks.stage_profile.summarize`). :func:`reference_step` is also the reference of
``tests/test_olbo.py``'s comparison.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
from jax.scipy.sparse.linalg import cg

from benchmarks.common import Recorder, time_calls
from olbo_jax import augmented as aug
from olbo_jax import dynamics
from olbo_jax import policy as pol
from olbo_jax import trpo as T


def make_case(key, *, obs=17, act=6, ensemble=5, hidden=(500, 500), trajectories=20, horizon=200):
    """``(params, obs_norm, normaliser, batch [N, T, ...], member [N, T], advantages [N, T])``."""
    k_pi, k_model, k_start, k_imagine = jax.random.split(key, 4)
    policy = pol.policy_init(k_pi, obs, act, pol.GaussianMLPPolicy(hidden=(32, 32)))
    dyn = dynamics.DynamicsConfig(obs_size=obs, action_size=act, ensemble_size=ensemble, hidden=tuple(hidden))
    params = aug.AugmentedParams(policy, dynamics.init_params(dyn, k_model), aug.model_log_std_init(obs))
    obs_norm = pol.normaliser_init(obs)
    # small deltas, so that the untrained ReLU ensemble's 200-step rollouts stay bounded (a trained model's
    # deltas are a fraction of the state's scale too)
    normaliser = dynamics.identity_normaliser(obs, act).replace(delta_std=jnp.full((obs,), 0.003))
    start = jax.random.normal(k_start, (trajectories, obs))
    reward = lambda s, a, s1: -jnp.sum(jnp.square(s1 - 0.5), -1) - 0.1 * jnp.sum(jnp.square(a), -1)  # noqa: E731
    batch, member = aug.imagine(params, obs_norm, normaliser, reward, start, k_imagine, horizon=horizon)
    adv = T.normalise_advantages(T.discounted_returns(batch.reward, batch.done))
    return params, obs_norm, normaliser, batch, member, adv


# --- the step before the optimisation, kept as the reference ------------------------------------------------------------
def _reference_objectives(params_old, obs_norm, normaliser, batch, member, adv, model_kl_weight=1.0):
    """The surrogate and KL of ``pi~`` as computed before the optimisation: the model's density of every member, then the
    sampled one's; ``pi~_old``'s distributions recomputed in each KL evaluation."""
    params_old = jax.lax.stop_gradient(params_old)
    o, a, s1 = (x.reshape(-1, x.shape[-1]) for x in (batch.obs, batch.action, batch.next_obs))
    a, k, rows = jnp.clip(a, -1.0, 1.0), member.reshape(-1), jnp.arange(member.size)

    def log_prob(p):
        mean, log_std = pol.policy_dist(p.policy, obs_norm, batch.obs)
        every = dynamics.log_prob(p.model, normaliser, o, a, s1, p.model_log_std)  # [E, B]
        return pol.log_prob(mean, log_std, batch.action) + every[k, rows].reshape(member.shape)

    def dists(p):
        z = dynamics.ensemble_apply(p.model, dynamics.normalise_inputs(normaliser, o, a))[k, rows]
        return pol.policy_dist(p.policy, obs_norm, batch.obs), (z, jnp.broadcast_to(p.model_log_std, z.shape))

    logp_old = log_prob(params_old)

    def surrogate_fn(p):
        return jnp.mean(jnp.exp(log_prob(p) - logp_old) * adv)

    def kl_fn(p):
        ((m0, s0), (z0, l0)), ((m1, s1_), (z1, l1)) = dists(params_old), dists(p)
        return jnp.mean(pol.kl(m0, s0, m1, s1_)) + model_kl_weight * jnp.mean(pol.kl(z0, l0, z1, l1))

    return surrogate_fn, kl_fn


def _reference_fvp(kl_fn, params, v, damping):
    hv = jax.jvp(jax.grad(kl_fn), (params,), (v,))[1]
    return jax.tree_util.tree_map(lambda h, x: h + damping * x, hv, v)


def _reference_line_search(surrogate_fn, kl_fn, params, full_step, surrogate_before, *, max_kl, backtrack_ratio,
                           max_backtracks):
    """The line search as it was before: every one of the ``max_backtracks`` candidates evaluated (vmapped),
    then the first acceptable taken (:func:`olbo_jax.trpo.line_search` now stops at it)."""
    ratios = jnp.asarray(backtrack_ratio) ** jnp.arange(max_backtracks)
    candidates = jax.vmap(lambda r: jax.tree_util.tree_map(lambda p, s: p + r * s, params, full_step))(ratios)
    surrogates, kls = jax.vmap(surrogate_fn)(candidates), jax.vmap(kl_fn)(candidates)
    ok = (surrogates > surrogate_before) & (kls <= max_kl) & jnp.isfinite(surrogates) & jnp.isfinite(kls)
    accepted = jnp.any(ok)
    k = jnp.where(accepted, jnp.argmax(ok), max_backtracks).astype(jnp.int32)
    k_safe = jnp.minimum(k, max_backtracks - 1)
    new = jax.tree_util.tree_map(lambda p, c: jnp.where(accepted, c[k_safe], p), params, candidates)
    return (new, accepted, k, jnp.where(accepted, surrogates[k_safe], surrogate_before),
            jnp.where(accepted, kls[k_safe], 0.0))


def reference_step(params, obs_norm, normaliser, batch, member, adv, *, block_cg=True, cg_iters=10,
                   max_backtracks=15, hparams=T.TRPOHParams(), model_kl_weight=1.0):
    """The joint TRPO step before the optimisation, on ``blocks(params)``: ``(new params, TRPOInfo)``."""
    surrogate, kl = _reference_objectives(params, obs_norm, normaliser, batch, member, adv, model_kl_weight)
    surrogate_fn, kl_fn = (lambda b: surrogate(aug.from_blocks(b))), (lambda b: kl(aug.from_blocks(b)))
    p = aug.blocks(params)
    before = surrogate_fn(p)
    g = jax.grad(surrogate_fn)(p)
    solve = lambda matvec, b: cg(matvec, b, tol=0.0, atol=1e-5, maxiter=cg_iters)[0]  # noqa: E731
    if block_cg:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, p)
        x = tuple(solve(lambda v, i=i: _reference_fvp(kl_fn, p, tuple(v if j == i else z for j, z in enumerate(zeros)),
                                                      hparams.damping)[i], g[i]) for i in range(len(p)))
    else:
        x = solve(lambda v: _reference_fvp(kl_fn, p, v, hparams.damping), g)
    shs = T._tree_vdot(x, _reference_fvp(kl_fn, p, x, hparams.damping))
    step_size = jnp.sqrt(2.0 * hparams.max_kl / (shs + 1e-8))
    step_size = jnp.where(jnp.isfinite(step_size), step_size, 1.0)
    full_step = jax.tree_util.tree_map(lambda v: step_size * v, x)
    new, accepted, k, after, kl_after = _reference_line_search(
        surrogate_fn, kl_fn, p, full_step, before, max_kl=hparams.max_kl, backtrack_ratio=hparams.backtrack_ratio,
        max_backtracks=max_backtracks)
    info = T.TRPOInfo(before, after, kl_after, accepted, k, jnp.sqrt(T._tree_vdot(g, g)), step_size)
    return aug.from_blocks(new), info


def optimised_step(params, obs_norm, normaliser, batch, member, adv, *, block_cg=True, cg_iters=10,
                   max_backtracks=15, hparams=T.TRPOHParams(), model_kl_weight=1.0):
    """The stage's joint step (:func:`olbo_jax.augmented.trpo_step`): ``(new params, TRPOInfo)``."""
    opt = T.trpo(cg_iters=cg_iters, max_backtracks=max_backtracks, block_cg=block_cg)
    new, _, info = aug.trpo_step(opt, opt.init(params), params, obs_norm, normaliser, batch, member, adv,
                                 hparams=hparams, model_kl_weight=model_kl_weight)
    return new, info


STEPS = {"reference": reference_step, "optimised": optimised_step}


def _gflop(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return (cost[0] if isinstance(cost, (list, tuple)) else cost).get("flops", float("nan")) / 1e9


def model_product_gflop(case) -> dict[str, float]:
    """XLA's FLOPs of one Fisher product of the model block, per implementation: the reference's fresh
    ``jvp`` of ``grad`` (its primal pass included), the optimised one's tangent pass alone (two products
    less one, after one ``linearize``). XLA counts a while loop's body once, so a step's count leaves out
    ``cg_iters - 1`` of these."""
    params, obs_norm, normaliser, batch, member, adv = case

    def reference(p, v):
        kl = _reference_objectives(p, obs_norm, normaliser, batch, member, adv)[1]
        return _reference_fvp(lambda m: kl(aug.from_blocks((p.policy, m))), aug.blocks(p)[1], v, 1e-5)

    def optimised(p, v, n):
        kl = aug.trpo_objectives(p, obs_norm, normaliser, batch, member, adv)[1]
        op = T.fisher_operator(lambda m: kl(aug.from_blocks((p.policy, m))), aug.blocks(p)[1], 1e-5)
        for _ in range(n):
            v = op(v)
        return v

    v = aug.blocks(params)[1]
    twice, once = (_gflop(lambda p, v, n=n: optimised(p, v, n), params, v) for n in (2, 1))
    return {"reference": _gflop(reference, params, v), "optimised": twice - once}


def profile_step(compiled, case, calls: int = 3) -> dict:
    """A profiler trace of ``calls`` calls of a compiled step: per step, its ops, busy ms, busy fraction, top ops."""
    import glob
    import tempfile

    from benchmarks.stage_profile import summarize

    jax.block_until_ready(compiled(*case))
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir):
            t = time_calls(compiled, *case, repeats=calls - 1)
        wall = t.first_s + sum(t.times)
        (path,) = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
        summary = summarize(path, top=5)
    return {"ops_per_step": round(summary["ops"] / calls), "busy_ms": round(1e3 * summary["busy_s"] / calls, 3),
            "busy_fraction": round(summary["busy_s"] / wall, 3),
            "top": [dict(t, ms=round(t["ms"] / calls, 3), count=round(t["count"] / calls)) for t in summary["top"]]}


def _max_abs_diff(a, b) -> float:
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="CPU sizes: hidden 64 64, 5 trajectories of 200")
    parser.add_argument("--hidden", type=int, nargs="+", default=None)
    parser.add_argument("--trajectories", type=int, default=None)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--variants", nargs="+", default=["block", "shared"], choices=["block", "shared"])
    parser.add_argument("--profile", action="store_true", help="also trace each step with jax.profiler")
    parser.add_argument("--no-flops", action="store_true",
                        help="skip XLA's FLOP counts (the same on any machine; they cost compiles)")
    parser.add_argument("--profile-calls", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="also append the rows to DIR/joint_step.jsonl")
    args = parser.parse_args(argv)
    hidden = tuple(args.hidden or ((64, 64) if args.small else (500, 500)))
    trajectories = args.trajectories or (5 if args.small else 20)
    repeats = args.repeats or (3 if args.small else 20)
    case = make_case(jax.random.PRNGKey(0), hidden=hidden, trajectories=trajectories, horizon=args.horizon)
    shapes = {"obs": 17, "act": 6, "ensemble": 5, "hidden": list(hidden), "batch": trajectories * args.horizon,
              "cg_iters": 10, "max_backtracks": 15}
    rec = Recorder(args.out and args.out / "joint_step.jsonl", head={"device": jax.devices()[0].device_kind})
    nan = {"reference": float("nan"), "optimised": float("nan")}
    # either variant has one model-sized CG (block's policy CG is tiny)
    product = nan if args.no_flops else model_product_gflop(case)
    for variant in args.variants:
        results = {}
        for name, step in STEPS.items():
            fn = jax.jit(lambda *c, step=step: step(*c, block_cg=variant == "block"))
            compiled = fn.lower(*case).compile()
            counted = float("nan") if args.no_flops else _gflop(fn, *case)
            timing = time_calls(compiled, *case, repeats=repeats)
            new, info = results[name] = timing.out
            profile = {"profile": profile_step(compiled, case, args.profile_calls)} if args.profile else {}
            rec.write({"variant": variant, "step": name, "ms": round(1e3 * timing.median_s, 3),
                       "gflop_xla": round(counted, 3), "gflop_model_product": round(product[name], 3),
                       # the model's CG loop body (one product) counted once of its 10 trips
                       "gflop_est": round(counted + 9 * product[name], 3),
                       "accepted": bool(info.accepted), "max_abs_step": _max_abs_diff(new, case[0]),
                       "max_abs_diff_vs_reference": _max_abs_diff(new, results["reference"][0]),
                       "repeats": repeats, **shapes, **profile})


if __name__ == "__main__":
    main()
