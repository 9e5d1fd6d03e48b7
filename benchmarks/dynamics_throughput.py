"""Model throughput: imagined model-steps/s and fit steps/s, each against a raw jnp loop of the same shapes.

    python -m benchmarks.dynamics_throughput                 # paper sizes (E.3, E.4.2): GPU
    python -m benchmarks.dynamics_throughput --small         # a CPU-sized run
    python -m benchmarks.dynamics_throughput --small --out DIR   # and the rows into DIR/dynamics_throughput.jsonl

Imagine: ``dynamics.imagine`` (``B`` trajectories of ``T`` steps, all ``E`` members evaluated each step and
one picked per trajectory, a tanh-linear policy, a closed-form reward) against a raw ``lax.scan`` of a plain
einsum MLP doing the same: normalise, all members, gather, denormalise, reward.

Fit: ``dynamics.fit`` (``S`` Adam steps of ``E`` x 512 samples on a full buffer, MSE) against a raw
``lax.scan`` of ``S`` steps of uniform index draws, the same MLP's MSE gradient and a hand-written Adam.
Ours also pays, once per call, for the normaliser, each member's sort of the buffer and two held-out
evaluations; the raw loop pays for none of them.

Both sides run in the same process after a warm-up call that compiles; each time is the median of
``--repeats`` calls ended by ``block_until_ready``. Prints a table; ratio = ours / raw throughput.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import Recorder, device_line, table, time_calls
from olbo_jax import buffer, dynamics
from olbo_jax.rollout import Transition

COLUMNS = (("what", "{what}"), ("unit", "{unit}"), ("raw jnp", "{raw:,.0f}"), ("olbo_jax", "{ours:,.0f}"),
           ("ratio (ours/raw)", lambda r: f"{r['ours'] / r['raw']:.2f}"),
           ("raw ms", lambda r: f"{1e3 * r['t_raw']:.2f}"), ("ours ms", lambda r: f"{1e3 * r['t_ours']:.2f}"))


def _policy(k_mat, obs, key):
    del key
    return jnp.tanh(obs @ k_mat)


def _reward(obs, action, next_obs):
    del obs
    return next_obs[..., 0] - 0.05 * jnp.sum(jnp.square(jnp.clip(action, -1.0, 1.0)), axis=-1)


def _raw_mlp(params, x):
    """All members on ``x [B, in]`` or ``[E, B, in]`` -> ``[E, B, out]``, plain einsums."""
    spec = "bi,eio->ebo" if x.ndim == 2 else "ebi,eio->ebo"
    for i, layer in enumerate(params):
        x = jnp.einsum(spec, x, layer["w"]) + layer["b"][:, None]
        spec = "ebi,eio->ebo"
        if i < len(params) - 1:
            x = jax.nn.relu(x)
    return x


def _raw_imagine(params, nrm, k_mat, start, key, horizon: int):
    batch, ens = start.shape[0], params[0]["w"].shape[0]

    def body(obs, k):
        k_m, k_n = jax.random.split(k)
        act = jnp.tanh(obs @ k_mat)
        x_obs, x_act = (obs - nrm.obs_mean) / nrm.obs_std, (act - nrm.action_mean) / nrm.action_std
        x = jnp.concatenate([x_obs, x_act], -1)
        z = _raw_mlp(params, x)[jax.random.randint(k_m, (batch,), 0, ens), jnp.arange(batch)]
        nxt = obs + nrm.delta_mean + nrm.delta_std * z
        return nxt, _reward(obs, act, nxt)

    return jax.lax.scan(body, start, jax.random.split(key, horizon))[1]


def _raw_fit(params, data, key, steps: int, batch: int, lr: float = 1e-3):
    ens, n = params[0]["w"].shape[0], data.obs.shape[0]

    def loss(p, x, y):
        return jnp.sum(jnp.mean(jnp.sum(jnp.square(_raw_mlp(p, x) - y), -1), -1))

    def body(carry, k):
        p, m, v, t = carry
        idx = jax.random.randint(k, (ens, batch), 0, n)
        x = jnp.concatenate([data.obs[idx], data.action[idx]], -1)
        y = data.next_obs[idx] - data.obs[idx]
        g = jax.grad(loss)(p, x, y)
        t = t + 1
        m = jax.tree_util.tree_map(lambda a, b: 0.9 * a + 0.1 * b, m, g)
        v = jax.tree_util.tree_map(lambda a, b: 0.999 * a + 0.001 * b * b, v, g)
        c1, c2 = 1 - 0.9**t, 1 - 0.999**t
        p = jax.tree_util.tree_map(lambda a, mm, vv: a - lr * (mm / c1) / (jnp.sqrt(vv / c2) + 1e-8), p, m, v)
        return (p, m, v, t), None

    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    (p, _, _, _), _ = jax.lax.scan(body, (params, zeros, zeros, 0.0), jax.random.split(key, steps))
    return p


def _data(key, n: int, obs: int, act: int) -> Transition:
    k1, k2, k3 = jax.random.split(key, 3)
    s = jax.random.normal(k1, (n, obs))
    a = jax.random.uniform(k2, (n, act), minval=-1.0, maxval=1.0)
    nxt = s + 0.1 * jax.random.normal(k3, (n, obs))
    done = (jnp.arange(n) % 200 == 199).astype(jnp.float32)
    return Transition(s, a, jnp.zeros((n,)), nxt, done)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--obs", type=int, default=18)
    p.add_argument("--act", type=int, default=6)
    p.add_argument("--ensemble", type=int, default=5)
    p.add_argument("--hidden", type=int, nargs="+", default=[500, 500])
    p.add_argument("--trajectories", type=int, nargs="+", default=[200, 4000])
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--capacity", type=int, default=5 * 150 * 200, help="buffer slots (E.4.1: 5 stages)")
    p.add_argument("--fit-steps", type=int, default=500, help="gradient steps per timed fit call")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--small", action="store_true", help="CPU sizes: hidden 200, 256 trajectories of 50 steps")
    p.add_argument("--out", type=Path, default=None, help="also append the rows to DIR/dynamics_throughput.jsonl")
    args = p.parse_args(argv)
    if args.small:
        args.hidden, args.trajectories, args.horizon = [200, 200], [256], 50
        args.capacity, args.fit_steps, args.batch, args.repeats = 6000, 50, 256, 3
    print(device_line(), flush=True)
    rec = Recorder(args.out and args.out / "dynamics_throughput.jsonl",
                   echo=lambda r: f"  {r['what']}: raw {1e3 * r['t_raw']:.2f} ms, ours {1e3 * r['t_ours']:.2f} ms")
    config = dynamics.DynamicsConfig(
        obs_size=args.obs, action_size=args.act, ensemble_size=args.ensemble, hidden=tuple(args.hidden),
        batch_size=args.batch,
    )  # fmt: skip
    key = jax.random.PRNGKey(0)
    state = jax.jit(dynamics.init, static_argnums=0)(config, key)
    data = _data(key, args.capacity, args.obs, args.act)
    buf = buffer.add(buffer.init(jax.tree_util.tree_map(lambda x: x[0], data), args.capacity), data)
    nrm = dynamics.normaliser_from_data(data, jnp.ones((args.capacity,), bool))
    k_mat = 0.1 * jax.random.normal(key, (args.obs, args.act))

    ours_im = jax.jit(
        lambda params, nrm, k_mat, start, key: dynamics.imagine(
            params, nrm, _policy, k_mat, _reward, start, key, horizon=args.horizon
        ).reward
    )
    raw_im = jax.jit(lambda *a: _raw_imagine(*a, horizon=args.horizon))
    for b in args.trajectories:
        start = dynamics.sample_start_obs(buf, key, b)
        a = (state.params, nrm, k_mat, start, key)
        t_raw, t_ours = (time_calls(f, *a, repeats=args.repeats).median_s for f in (raw_im, ours_im))
        n = b * args.horizon
        rec.write(dict(what=f"imagine {b} x {args.horizon}", unit="model steps/s", raw=n / t_raw, ours=n / t_ours,
                       t_raw=t_raw, t_ours=t_ours))

    ours_fit = jax.jit(
        lambda s, b, k: dynamics.make_fit(config, args.fit_steps)(s, b, k, dynamics.FitHParams())[0]
    )
    raw_fit = jax.jit(lambda p, d, k: _raw_fit(p, d, k, args.fit_steps, args.batch))
    t_raw = time_calls(raw_fit, state.params, data, key, repeats=args.repeats).median_s
    t_ours = time_calls(ours_fit, state, buf, key, repeats=args.repeats).median_s
    steps = args.fit_steps
    rec.write(dict(what=f"fit {steps} steps, E={args.ensemble} x {args.batch}", unit="grad steps/s", raw=steps / t_raw,
                   ours=steps / t_ours, t_raw=t_raw, t_ours=t_ours))

    hid = "x".join(map(str, args.hidden))
    print(f"\nE={args.ensemble}, [{args.obs}+{args.act}] -> {hid} -> {args.obs}, buffer {args.capacity}")
    print(table(rec.rows, COLUMNS))
    return rec.rows


if __name__ == "__main__":
    main()
