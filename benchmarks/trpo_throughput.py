"""TRPO iterations/s at batch 4000 on a halfcheetah-sized policy (obs 18, act 6, two tanh layers of 32).

    python -m benchmarks.trpo_throughput                 # GPU sizes: 1, 8, 64 parallel TRPO runs
    python -m benchmarks.trpo_throughput --small         # a CPU-sized run
    python -m benchmarks.trpo_throughput --small --out DIR   # and the rows into DIR/trpo_throughput.jsonl

Synthetic data, no env: ``[20, 200]`` observations ``N(0, 1)``, actions sampled from the policy and clipped,
rewards ``N(0, 1)``. Two programs, each jitted and ``vmap``-ed over ``S`` independent runs (seeds and KL
radii from 0.005 to 0.02, as a sweep would):

- ``update``: one TRPO step (10 CG iterations, 15 line-search candidates) on given advantages;
- ``learner``: MF-TRPO's learner side, baseline prediction, GAE, the TRPO step, the normaliser update and
  the baseline refit (everything of ``policy_phases.real_iteration`` but the env rollout).

The data are made beforehand and not timed. Timed after a compiling warm-up call; the median of
``repeats`` calls. Prints a table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import Recorder, device_line, table, time_calls
from olbo_jax import policy as pol
from olbo_jax import trpo as T

OBS, ACT, N, H = 18, 6, 20, 200  # 20 episodes of 200 steps = 4000 samples (E.4.3)


def _data(key):
    k_p, k_o, k_a, k_r = jax.random.split(key, 4)
    params = pol.policy_init(k_p, OBS, ACT)
    norm = pol.normaliser_init(OBS)
    obs = jax.random.normal(k_o, (N, H, OBS))
    action = jnp.clip(pol.sample(params, norm, obs, k_a), -1.0, 1.0)
    reward = jax.random.normal(k_r, (N, H))
    return params, norm, obs, action, reward


def _update(data, max_kl):
    params, norm, obs, action, reward = data
    adv = T.normalise_advantages(reward)
    surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv)
    opt = T.trpo()
    new, _, info = opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=T.TRPOHParams(max_kl))
    return new, info.kl_after


def _learner(data, max_kl):
    params, norm, obs, action, reward = data
    done = jnp.zeros((N, H)).at[:, -1].set(1.0)
    coeffs = pol.baseline_init(OBS)
    values = pol.baseline_predict(coeffs, pol.baseline_features((obs - norm.mean) / norm.std))
    adv = T.normalise_advantages(T.gae_advantages(reward, values, done))
    surr, kl_fn = pol.trpo_objectives(params, norm, obs, action, adv)
    opt = T.trpo()
    new, _, info = opt.update(opt.init(params), params, surrogate_fn=surr, kl_fn=kl_fn, hparams=T.TRPOHParams(max_kl))
    norm2 = pol.normaliser_update(norm, obs)
    new = pol.rebase_normaliser(new, norm, norm2)
    feats = pol.baseline_features((obs - norm2.mean) / norm2.std)
    coeffs = pol.baseline_fit(feats, T.discounted_returns(reward, done))
    return new, coeffs, info.kl_after


COLUMNS = (("program", "{program}"), ("S parallel runs", "{parallel}"), ("batch", lambda r: f"{N * H}"),
           ("compile+first call s", "{compile_s:.1f}"), ("ms per call", "{ms:.1f}"),
           ("TRPO iterations/s (all runs)", "{its:.1f}"))


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parallel", nargs="+", type=int, default=[1, 8, 64], help="vmapped TRPO runs S")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--small", action="store_true", help="CPU sizes: S = 1, 4; 3 repeats")
    p.add_argument("--out", type=Path, default=None, help="also append the rows to DIR/trpo_throughput.jsonl")
    args = p.parse_args(argv)
    if args.small:
        args.parallel, args.repeats = [1, 4], 3
    print(device_line(), flush=True)
    rec = Recorder(args.out and args.out / "trpo_throughput.jsonl",
                   echo=lambda r: f"  {r['program']} S={r['parallel']}: {r['ms']:.1f} ms/call, {r['its']:.1f} TRPO it/s")
    for name, fn in [("update", _update), ("learner", _learner)]:
        run = jax.jit(jax.vmap(fn))
        for s in args.parallel:
            data = jax.jit(jax.vmap(_data))(jax.random.split(jax.random.PRNGKey(0), s))
            radii = jnp.linspace(0.005, 0.02, s)
            t = time_calls(run, data, radii, repeats=args.repeats)
            rec.write(dict(program=name, parallel=s, compile_s=t.first_s, ms=1e3 * t.median_s, its=s / t.median_s))
    print("\n" + table(rec.rows, COLUMNS))
    return rec.rows


if __name__ == "__main__":
    main()
