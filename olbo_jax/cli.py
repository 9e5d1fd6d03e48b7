"""The ``olbo`` command line.

Bad input (an unknown env, a non-positive size, a value of the wrong type) is reported as one line on
stderr with exit status 2, before anything compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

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


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _boolean(text: str) -> bool:
    if text.lower() in ("true", "1", "yes", "on"):
        return True
    if text.lower() in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


# fields with their own options (or none) in ``olbo train``
_EXPLICIT = ("env", "algo", "preset", "seeds", "stages")


def _help(name: str) -> str:
    """A config field's ``--help`` text (:func:`olbo_jax.config.help_text`), escaped for argparse."""
    from olbo_jax import config as cfg

    return cfg.help_text(name).replace("%", "%%")


def _what(name: str) -> str:
    """What a config field is, without its range and defaults, escaped for argparse."""
    from olbo_jax import config as cfg

    return cfg.Config.__dataclass_fields__[name].metadata["help"].replace("%", "%%")


def _add_config_options(parser: argparse.ArgumentParser) -> None:
    """One ``--field-name`` option per :class:`~olbo_jax.config.Config` field, defaulting to the preset's."""
    from olbo_jax import config as cfg
    from olbo_jax.envs import physics

    paper = cfg.Config()
    group = parser.add_argument_group(
        "config overrides",
        f"Every field of the config. Defaults are the {cfg.PRESETS[0]} preset's (appendix E); the "
        f"{' and '.join(cfg.PRESETS[1:])} presets' follow. "
        f"Sweepable hyperparameters ({', '.join(n.replace('_', '-') for n in cfg.SWEEPABLE)}) take several "
        "values: every combination trains with every seed, in one compiled program.",
    )
    for f in dataclasses.fields(cfg.Config):
        if f.name in _EXPLICIT:
            continue
        default = getattr(paper, f.name)
        kwargs: dict = {"default": None, "dest": f.name, "help": _help(f.name)}
        if f.name == "physics":
            kwargs.update(type=str, metavar="{" + ",".join(physics.ENGINES) + "}")
        elif f.name in cfg.SWEEPABLE:
            kwargs.update(type=_number, nargs="+", metavar="X")
        elif f.name == "model_loss":
            kwargs.update(type=str, nargs="+", metavar="NORM")
        elif isinstance(default, bool):  # the bare option is true: --eval-with-collect, --olbo-policy-kl false
            kwargs.update(type=_boolean, nargs="?", const=True, metavar="{true,false}")
        elif isinstance(default, tuple):
            kwargs.update(type=_positive_int, nargs="+", metavar="N")
        elif isinstance(default, int):
            kwargs.update(type=_integer, metavar="N")
        elif isinstance(default, float):
            kwargs.update(type=_number, metavar="X")
        else:
            kwargs.update(type=str)
        group.add_argument("--" + f.name.replace("_", "-"), **kwargs)


def _build_parser() -> argparse.ArgumentParser:
    from olbo_jax import envs

    parser = _Parser(prog="olbo", description="OLBO and model-based RL baselines in JAX, on MuJoCo physics.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_train_command(sub)
    plot = sub.add_parser("plot", help="PNG learning curves of run folders: mean +- std over seeds against env steps")
    plot.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    plot.add_argument("--output", type=Path, default=None, help="the PNG (default: DIR/learning_curve.png of the first DIR)")
    plot.add_argument("--metric", default="eval_return", help="the metric on the y axis (default: eval_return)")
    _add_rollout_command(sub)
    _add_policy_commands(sub, envs.ENGINES)
    return parser


def _add_train_command(sub) -> None:
    """``olbo train``: the sweep's config (``--env``, ``--algo``, ``--preset``, one option per other config
    field), the run folder, how to run it, and jax.distributed's processes."""
    from olbo_jax import config as cfg
    from olbo_jax import envs

    train = sub.add_parser(
        "train",
        help="train a sweep (seeds x hyperparameters) of one algorithm on one env",
        description="Train; writes config.json, metrics.jsonl and checkpoints/ in --out. Exit status: 0 done, "
        "2 bad input (nothing written), 3 non-finite values or unstable physics (the last good checkpoint "
        "kept), 4 a write error, "
        "130 stopped by SIGINT/SIGTERM at a stage boundary (checkpoint saved; --resume continues).",
    )
    paper = cfg.Config()
    train.add_argument("--env", default=paper.env,
                       help=f"{_what('env')}: one of {', '.join(envs.names())} (default: {paper.env})")
    train.add_argument("--algo", default=paper.algo,
                       help=f"{_what('algo')}: one of {', '.join(cfg.ALGOS)} (default: {paper.algo})")
    about = "; ".join(f"{name}: {text}" for name, text in cfg.PRESET_ABOUT.items())
    train.add_argument("--preset", default=paper.preset,
                       help=f"{_what('preset')}: one of {', '.join(cfg.PRESETS)} (default: {paper.preset}); {about}")
    train.add_argument("--seeds", type=_integer, nargs="+", default=list(paper.seeds), metavar="S", help=_help("seeds"))
    train.add_argument("--stages", type=_positive_int, default=None, metavar="N", help=_help("stages"))
    train.add_argument("--out", required=True, type=Path, metavar="DIR", help="the run folder")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    train.add_argument("--fused", action="store_true",
                       help="run each stage as one program (no per-phase wall times in the metrics)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar or lines on stderr")
    train.add_argument("--tensorboard", action="store_true",
                       help="also write every metric of every run as TensorBoard scalars in DIR/tensorboard/, "
                       "one folder per seed and hyperparameters (needs the tensorboard extra)")
    train.add_argument("--on-nonfinite", choices=("stop", "mask"), default="stop",
                       help="a NaN or Inf in a run, or its physics diverging in a real episode: stop everything (exit 3, "
                       "default) or mask that run and carry on")
    train.add_argument("--compile-cache", default=None, metavar="DIR|off",
                       help="JAX's persistent compilation cache (default: $JAX_COMPILATION_CACHE_DIR, else "
                       "$XDG_CACHE_HOME/olbo-jax/xla): a rerun of the same shapes skips most compiling; off: none")
    dist = train.add_argument_group(
        "many hosts (jax.distributed; off by default)",
        "With --num-processes > 1 each process calls jax.distributed.initialize, trains every N-th run of the "
        "sweep on its local devices and writes DIR/process-I/.",
    )
    dist.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address")
    dist.add_argument("--num-processes", type=_positive_int, default=1, metavar="N")
    dist.add_argument("--process-id", type=_integer, default=0, metavar="I")
    _add_config_options(train)


def _add_rollout_command(sub) -> None:
    """``olbo rollout``: vectorised real rollouts of random-init policies (no training)."""
    from olbo_jax import envs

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
    demo.add_argument("--physics", default="auto", metavar="{" + ",".join(envs.ENGINES) + "}",
                      help=_what("physics"))  # the formatter adds the default


def _select_options(parser: argparse.ArgumentParser, *, many: bool) -> None:
    """``DIR``, ``--seed``, ``--run``, ``--stage``: which run's policy, at which checkpoint."""
    which = "the runs of that seed (default: every run)" if many else "the run of that seed (needed where DIR holds several)"
    parser.add_argument("dir", type=Path, metavar="DIR", help="a run folder of olbo train (or its multi-process parent)")
    parser.add_argument("--seed", type=_integer, default=None, metavar="S", help=which)
    parser.add_argument("--run", type=_integer, default=None, metavar="I",
                        help="the run of that index in the sweep (metrics.jsonl's run): chooses among hyperparameters")
    parser.add_argument("--stage", type=_integer, default=None, metavar="K",
                        help="the checkpoint after K stages (default: the newest intact one)")


def _policy_command(sub, name: str, summary: str, description: str, *, many: bool):
    """A subcommand on a trained policy: its parser, with the options that choose the run(s)."""
    parser = sub.add_parser(name, help=summary, description=description)
    _select_options(parser, many=many)
    return parser


def _add_policy_commands(sub, engines) -> None:
    ev = _policy_command(
        sub, "eval", "the return of a trained policy's mean action on fresh episodes, per run",
        "Evaluates the mean action (no exploration noise) of each chosen run's policy on fresh "
        "episodes of its task at its episode length: episode i starts from env.reset(PRNGKey(episode_seed + i)), "
        "as gymnasium's reset(seed=episode_seed + i) of olbo_jax.gym. Prints a table, or JSON lines with --json.",
        many=True,
    )
    ev.add_argument("--episodes", type=_positive_int, default=None, metavar="N",
                    help="episodes per run (default: the run's eval_episodes)")
    ev.add_argument("--episode-seed", type=_integer, default=0, metavar="E", help="the first episode's seed (default: 0)")
    ev.add_argument("--physics", default=None, metavar="{" + ",".join(engines) + "}",
                    help="the engine (default: the run's, or C MuJoCo where that cannot run here)")
    ev.add_argument("--json", action="store_true", help="one JSON object per run on stdout instead of the table")
    video = _policy_command(
        sub, "render", "a video (.mp4 or .gif) of a trained policy's mean action, rendered headless",
        "Steps the policy's task on C MuJoCo from the start state of episode --episode-seed and "
        "renders each env step with MuJoCo's renderer (EGL, else OSMesa; MUJOCO_GL picks one). Needs the "
        "render extra (pip install \"olbo_jax[render]\").",
        many=False,
    )
    video.add_argument("--output", required=True, type=Path, metavar="FILE", help="the video: .mp4 or .gif")
    video.add_argument("--seconds", type=_number, default=10.0, metavar="T", help="simulated seconds (default: 10)")
    video.add_argument("--episode-seed", type=_integer, default=0, metavar="E", help="the start state's seed (default: 0)")
    video.add_argument("--width", type=_positive_int, default=480, metavar="W", help="pixels (default: 480)")
    video.add_argument("--height", type=_positive_int, default=360, metavar="H", help="pixels (default: 360)")
    video.add_argument("--force", action="store_true", help="replace --output if it exists")
    export = _policy_command(
        sub, "export", "a trained policy's weights and observation normaliser as plain numpy arrays (.npz)",
        "Writes the policy as arrays (obs_mean, obs_std, w0, b0, ..., log_std, num_layers; "
        "docs/usage.md gives the numpy forward pass).",
        many=False,
    )
    export.add_argument("--output", required=True, type=Path, metavar="FILE", help="the .npz file")
    export.add_argument("--force", action="store_true", help="replace --output if it exists")


def _cmd_eval(args) -> int:
    import json

    import numpy as np

    from olbo_jax import envs, policy_io

    policies = policy_io.load_policies(args.dir, stage=args.stage, seed=args.seed, run=args.run)
    try:
        env_of = {}
        rows = []
        for p in policies:
            key = (p.env, p.config.episode_length, policy_io.eval_physics(p.config, args.physics))
            if key not in env_of:
                env_of[key] = policy_io.make_env(p.config, args.physics)
            returns = policy_io.evaluate(p, episodes=args.episodes, episode_seed=args.episode_seed, env=env_of[key])
            rows.append({**p.run, "stage": p.stage, "env_steps": p.env_steps, "physics": key[2],
                         "episodes": len(returns), "episode_seed": args.episode_seed,
                         "eval_return": float(returns.mean()), "eval_return_std": float(returns.std()),
                         "returns": [float(r) for r in returns]})
    except envs.PhysicsUnavailable as err:
        raise UsageError(f"olbo eval: {err}") from None
    if args.json:
        for row in rows:
            print(json.dumps(row, sort_keys=True))
        return 0
    keys = policy_io.varied([p.run for p in policies])
    head = ["run", *keys, "stage", "env_steps", "physics", "episodes", "return"]
    table = [[str(r["run"]), *(str(r[k]) for k in keys), str(r["stage"]), f"{r['env_steps']:,}", r["physics"],
              str(r["episodes"]), f"{r['eval_return']:.2f} +- {r['eval_return_std']:.2f}"] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *table)]
    for line in [head, *table]:
        print("  ".join(x.rjust(w) for x, w in zip(line, widths)))
    if len(rows) > 1:
        means = np.array([r["eval_return"] for r in rows])
        print(f"over the {len(rows)} runs: {means.mean():.2f} +- {means.std():.2f}")
    return 0


def _cmd_render(args) -> int:
    from olbo_jax import policy_io, render

    try:
        render.check_output(args.output, overwrite=args.force)
        if args.seconds <= 0:
            raise UsageError(f"olbo render: --seconds must be positive, got {args.seconds}")
        policy = policy_io.load_policy(args.dir, seed=args.seed, run=args.run, stage=args.stage)
        path = render.render_policy(policy, args.output, seconds=args.seconds, seed=args.episode_seed,
                                    width=args.width, height=args.height, overwrite=args.force)
    except (render.RenderUnavailable, ValueError) as err:
        raise UsageError(f"olbo render: {err}") from None
    print(path)
    return 0


def _cmd_export(args) -> int:
    from olbo_jax import policy_io, runlog

    runlog.check_new_file(args.output, overwrite=args.force)
    policy = policy_io.load_policy(args.dir, seed=args.seed, run=args.run, stage=args.stage)
    print(policy_io.export_npz(policy, args.output, overwrite=args.force))
    return 0


def _cmd_rollout(args) -> int:
    import jax
    import jax.numpy as jnp

    from olbo_jax import envs, rollout

    def zero_policy(params, obs, key):
        return jnp.zeros(obs.shape[:-1] + (params,))

    for name in args.env:
        try:
            env = envs.make(name, episode_length=args.steps, physics=args.physics)
        except envs.PhysicsUnavailable as err:
            raise UsageError(f"olbo rollout: {err}") from None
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
            f"{name:18s} {env.physics:6s} obs {env.observation_size:2d} act {env.action_size}  "
            f"return {float(ret.mean()):8.3f} +- {float(ret.std()):6.3f}  "
            f"{steps / run_s:9.0f} env steps/s  (first call incl. compile {compile_s:.1f} s)",
            flush=True,
        )
    return 0


def compile_cache_dir(option: str | None, environ=os.environ) -> str | None:
    """The persistent compilation cache ``olbo train`` uses: ``--compile-cache``, else JAX's own
    ``JAX_COMPILATION_CACHE_DIR``, else ``$XDG_CACHE_HOME/olbo-jax/xla`` (``~/.cache`` by default); ``off``:
    none. A rerun of the same shapes then skips most compiling (benchmarks/RESULTS.md, Compile time).
    """
    if option is not None:
        return None if option == "off" else option
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return environ["JAX_COMPILATION_CACHE_DIR"]
    return os.path.join(environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "olbo-jax", "xla")


def _cmd_train(args) -> int:
    if args.tensorboard:
        from olbo_jax import tblog

        try:
            tblog.require()
        except tblog.MissingExtra as err:
            raise UsageError(f"olbo train: {err}") from None
    import jax

    cache = compile_cache_dir(args.compile_cache)
    # an unusable folder only costs the cache: JAX warns and compiles as usual
    jax.config.update("jax_compilation_cache_dir", cache)
    if args.num_processes > 1:
        if args.coordinator is None:
            raise UsageError("olbo train: --num-processes > 1 needs --coordinator HOST:PORT")
        if not 0 <= args.process_id < args.num_processes:
            raise UsageError(f"olbo train: --process-id must be in [0, {args.num_processes}), got {args.process_id}")
        # before anything touches a JAX backend (importing MJX does)
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
        jax.devices()  # every process builds its backend now, together, not whenever its first program runs
        # arrays made without a device (MJX's model, constants) go to this process's own first device
        jax.config.update("jax_default_device", jax.local_devices()[0])
    from olbo_jax import config as cfg
    from olbo_jax import train

    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(cfg.Config) if f.name not in _EXPLICIT}
    overrides["seeds"] = args.seeds
    overrides["stages"] = args.stages
    config = cfg.make_config(args.env, args.algo, args.preset, **overrides)

    return train.train(config, args.out, resume=args.resume, progress=not args.no_progress, fused=args.fused,
                       on_nonfinite=args.on_nonfinite, tensorboard=args.tensorboard)


def _cmd_plot(args) -> int:
    from olbo_jax import plot

    path = plot.plot_runs(args.dirs, output=args.output, metric=args.metric)
    print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    from olbo_jax.config import ConfigError
    from olbo_jax.runlog import RunDirError

    try:
        args = _build_parser().parse_args(argv)
        if args.command == "rollout":
            return _cmd_rollout(args)
        if args.command == "train":
            return _cmd_train(args)
        if args.command == "plot":
            return _cmd_plot(args)
        if args.command in ("eval", "render", "export"):
            return {"eval": _cmd_eval, "render": _cmd_render, "export": _cmd_export}[args.command](args)
    except UsageError as err:
        print(str(err).splitlines()[0], file=sys.stderr)
        return EXIT_USAGE
    except (ConfigError, RunDirError) as err:
        print(f"olbo: {str(err).splitlines()[0]}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("olbo: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
