"""The ``olbo`` command line.

Bad input (an unknown env, a non-positive size, a value of the wrong type) is reported as one line on
stderr with exit status 2, before anything compiles.
"""

from __future__ import annotations

import argparse
import sys
import time

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse prints usage + message; we want exactly one line
        raise UsageError(f"{self.prog}: {message}")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _build_parser() -> argparse.ArgumentParser:
    from olbo_jax import envs

    parser = _Parser(prog="olbo", description="OLBO and model-based RL baselines in JAX on MuJoCo MJX.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    demo = sub.add_parser(
        "rollout",
        help="vectorised real rollouts of random-init policies; prints returns and env steps/s",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    demo.add_argument("--env", nargs="+", default=envs.names(), choices=envs.names(), metavar="ENV",
                      help=f"one or more of {', '.join(envs.names())}")
    demo.add_argument("--episodes", type=_positive_int, default=16, help="parallel episodes")
    demo.add_argument("--steps", type=_positive_int, default=50, help="steps per episode")
    demo.add_argument("--seed", type=int, default=0)
    return parser


def _cmd_rollout(args) -> int:
    import jax
    import jax.numpy as jnp

    from olbo_jax import envs, rollout

    def zero_policy(params, obs, key):
        return jnp.zeros(obs.shape[:-1] + (params,))

    for name in args.env:
        env = envs.make(name, episode_length=args.steps)
        run = jax.jit(
            lambda key, env=env: rollout.collect(
                env, zero_policy, env.action_size, key, num_episodes=args.episodes
            )
        )
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(args.seed)))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr = jax.block_until_ready(run(jax.random.PRNGKey(args.seed + 1)))
        run_s = time.perf_counter() - t0
        ret = rollout.episode_returns(tr)
        steps = args.episodes * args.steps
        print(
            f"{name:18s} obs {env.observation_size:2d} act {env.action_size}  "
            f"return {float(ret.mean()):8.3f} +- {float(ret.std()):6.3f}  "
            f"{steps / run_s:9.0f} env steps/s  (first call incl. compile {compile_s:.1f} s)",
            flush=True,
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
        if args.command == "rollout":
            return _cmd_rollout(args)
    except UsageError as err:
        print(str(err).splitlines()[0], file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("olbo: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
