"""A trained policy out of a run folder: load it, evaluate it, export it as plain arrays.

``load_policy(run_dir, seed=0)`` is the policy of one run of a sweep (chosen by its seed and, where the
sweep varies them, its hyperparameters) at the newest intact checkpoint, or after a given number of
stages. Only the policy, its observation normaliser and the stage counters are read from the checkpoint
(:func:`olbo_jax.checkpoint.restore_entries`): no buffer, no model, no env, nothing compiled, and no
physics engine, so a run trained with Warp on a GPU loads on a CPU without warp-lang. Every algorithm keeps
its policy in the same place of its state (:class:`olbo_jax.train_state.TrainState`'s ``policy`` and
``obs_norm``; OLBO's ``pi~`` adds the model to it, which the policy does not need).

``evaluate`` runs the protocol of training's evaluation phase (:func:`olbo_jax.phases.evaluate`): the mean
action, clipped to [-1, 1], on fresh episodes of the run's episode length, no exploration noise. Episode
``i`` starts from ``env.reset(PRNGKey(episode_seed + i))``, so the episodes are named by integer seeds, the
seeds :mod:`olbo_jax.gym`'s ``reset(seed=...)`` takes. Training's own evaluation draws its start states
from the run's key inside the stage, which the checkpoint does not keep, so a rerun of it is not possible
from the policy alone.

``export_arrays`` / ``export_npz``: the weights and the normaliser as numpy arrays, with the forward pass
docs/usage.md gives in a few lines of numpy ("Taking a policy away").
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from olbo_jax import checkpoint, runlog
from olbo_jax import policy as pol
from olbo_jax.config import SWEEPABLE, Config
from olbo_jax.runlog import RunDirError

# what a run's policy needs of its saved state (olbo_jax.train_state.TrainState's field names)
_ENTRIES = ("policy", "obs_norm", "stage", "env_steps")
# what selects a run of a sweep, besides its seed
SELECTORS = ("run", "seed", "model_loss", *SWEEPABLE)


@dataclasses.dataclass(frozen=True)
class Policy:
    """The Gaussian policy of one run at one checkpoint, and where it came from.

    ``act`` is a pure function of ``obs`` (``jax.jit(policy.act)`` compiles it); ``params`` and
    ``obs_norm`` are one run's (no ``[R]`` axis).

    Attributes:
      params: the MLP's layers and log-std (:class:`olbo_jax.policy.PolicyParams`).
      obs_norm: the observation normaliser it reads (:class:`olbo_jax.policy.ObsNormaliser`).
      config: the run's config, as ``config.json`` has it (``config.physics`` is the engine it trained on).
      run: the run's entry of the sweep: ``run`` (its index), ``seed`` and each sweepable hyperparameter.
      stage: stages done at the checkpoint (``checkpoints/<stage>/``).
      env_steps: real env steps the policy was trained on.
      folder: the folder the checkpoint is in (``DIR``, or ``DIR/process-I`` for a multi-process run).
    """

    params: pol.PolicyParams
    obs_norm: pol.ObsNormaliser
    config: Config
    run: dict[str, Any]
    stage: int
    env_steps: int
    folder: Path

    @property
    def env(self) -> str:
        """The task's name in :func:`olbo_jax.envs.make` (``halfcheetah``...)."""
        return self.config.env

    @property
    def seed(self) -> int:
        return int(self.run["seed"])

    def act(self, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """``obs [..., obs_dim] -> action [..., act_dim]``: the mean action, or with ``key`` a sample of the
        Gaussian. Not clipped: the envs clip to [-1, 1] (as training's rollouts)."""
        if key is None:
            return pol.mean_action(self.params, self.obs_norm, obs)
        return pol.sample(self.params, self.obs_norm, obs, key)


# --- finding runs ---------------------------------------------------------------------------------------


def run_folders(run_dir: Path) -> list[Path]:
    """The folders of a run: ``[DIR]``, or ``DIR/process-I`` of each process of a multi-process run.

    Raises :class:`RunDirError` where there is no run.
    """
    run_dir = Path(run_dir)
    if (run_dir / runlog.CONFIG_FILE).is_file():
        return [run_dir]
    parts = [p for p in run_dir.glob("process-*")
             if p.name.removeprefix("process-").isdigit() and (p / runlog.CONFIG_FILE).is_file()]
    parts.sort(key=lambda p: int(p.name.removeprefix("process-")))
    if not parts:
        what = "does not exist" if not run_dir.exists() else f"holds no run (no {runlog.CONFIG_FILE})"
        raise RunDirError(f"{run_dir} {what}")
    return parts


def _read_meta(folder: Path) -> tuple[Config, list[dict[str, Any]]]:
    try:
        meta = runlog.read_config(folder)
        return Config.from_json(meta["config"]), list(meta["runs"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RunDirError(f"cannot read {folder / runlog.CONFIG_FILE} ({err})") from None


def _matches(run: dict[str, Any], wanted: dict[str, Any]) -> bool:
    for name, value in wanted.items():
        have = run.get(name)
        if isinstance(have, float) and isinstance(value, (int, float)):
            if not math.isclose(have, value, rel_tol=1e-9, abs_tol=0.0):
                return False
        elif have != value:
            return False
    return True


def varied(runs: Sequence[dict[str, Any]]) -> list[str]:
    """The selectors (:data:`SELECTORS` less ``run``) whose values differ between ``runs``; always ``seed``."""
    return ["seed"] + [k for k in SELECTORS[2:] if len({repr(r.get(k)) for r in runs}) > 1]


def describe(run: dict[str, Any], keys: Sequence[str]) -> str:
    """``seed=1,model_lr=0.001``: a run's ``keys``, as the TensorBoard logs name runs."""
    return ",".join(f"{k}={run[k]}" for k in keys if k in run)


def _listed(runs: Sequence[dict[str, Any]]) -> str:
    keys = varied(runs)
    return "; ".join(describe(r, keys) for r in runs[:8]) + ("; ..." if len(runs) > 8 else "")


def load_policies(run_dir: Path, *, stage: int | None = None, **select: Any) -> list[Policy]:
    """The policies of every run of ``run_dir`` that ``select`` names (``seed=0``, ``model_lr=1e-3``,
    ``model_loss="l1"``...; nothing: every run), in run order.

    ``stage``: the checkpoint after that many stages; ``None``: each folder's newest intact one. Raises
    :class:`RunDirError` (one line) for a folder without a run, a selector no run has, or a missing stage.
    """
    unknown = sorted(set(select) - set(SELECTORS))
    if unknown:
        raise RunDirError(f"unknown run selector(s) {', '.join(unknown)}; runs are chosen by {', '.join(SELECTORS)}")
    wanted = {k: v for k, v in select.items() if v is not None}
    policies, every = [], []
    for folder in run_folders(run_dir):
        config, runs = _read_meta(folder)
        every += runs
        chosen = [(i, r) for i, r in enumerate(runs) if _matches(r, wanted)]
        if not chosen:
            continue
        try:
            done, saved = checkpoint.restore_entries(folder / runlog.CHECKPOINT_DIR, _ENTRIES, step=stage)
        except FileNotFoundError as err:
            raise RunDirError(str(err).splitlines()[0]) from None
        for i, run in chosen:
            one = jax.tree_util.tree_map(lambda x: x[i], saved)
            params = pol.PolicyParams(tuple((w, b) for w, b in one["policy"]["layers"]), one["policy"]["log_std"])
            norm = pol.ObsNormaliser(one["obs_norm"]["mean"], one["obs_norm"]["std"], one["obs_norm"]["count"])
            policies.append(Policy(params, norm, config, dict(run), int(done), int(one["env_steps"]), folder))
    if not policies:
        raise RunDirError(f"no run of {run_dir} has {describe(wanted, list(wanted))}; its runs: {_listed(every)}")
    return policies


def load_policy(run_dir: Path, *, seed: int | None = None, stage: int | None = None, **select: Any) -> Policy:
    """The policy of the one run of ``run_dir`` with ``seed`` (and the hyperparameters in ``select``,
    where the sweep varies them), at the newest intact checkpoint or after ``stage`` stages.

    ``load_policy("runs/quickstart", seed=0).act(obs)`` is the mean action. Raises :class:`RunDirError`
    when the selection names no run or several (the message lists them).
    """
    found = load_policies(run_dir, stage=stage, seed=seed, **select)
    if len(found) > 1:
        raise RunDirError(f"{len(found)} runs of {run_dir} match; choose one by seed or hyperparameters: "
                          f"{_listed([p.run for p in found])}")
    return found[0]


# --- evaluating -----------------------------------------------------------------------------------------


def eval_physics(config: Config, physics: str | None = None) -> str:
    """The engine an evaluation runs on: ``physics`` if given, else the one the run trained on where it can
    run here, else C MuJoCo (a Warp run on a machine without a CUDA GPU or warp-lang).

    Raises :class:`olbo_jax.envs.PhysicsUnavailable` for a ``physics`` that cannot run here.
    """
    from olbo_jax import envs  # here, not above: loading a policy needs no env (brax and MJX import in ~2 s)

    if physics is not None:
        return envs.physics.resolve(physics)
    try:
        return envs.physics.resolve(config.physics)
    except envs.PhysicsUnavailable:
        return "mujoco"


def make_env(config: Config, physics: str | None = None):
    """The run's task at its episode length, on :func:`eval_physics`' engine."""
    from olbo_jax import envs

    return envs.make(config.env, episode_length=config.episode_length, physics=eval_physics(config, physics))


@functools.partial(jax.jit, static_argnames=("env", "steps"))
def _mean_action_returns(params, norm, keys, *, env, steps: int):
    """``[N]`` returns of ``steps``-step episodes of the clipped mean action from ``vmap(env.reset)(keys)``."""
    states = jax.vmap(env.reset)(keys)

    def step(state, _):
        action = jnp.clip(pol.mean_action(params, norm, state.obs), -1.0, 1.0)
        state = jax.vmap(env.step)(state, action)
        return state, state.reward

    _, rewards = jax.lax.scan(step, states, None, length=steps)
    return rewards.sum(0)


def episode_keys(episode_seed: int, episodes: int) -> jax.Array:
    """``[episodes, 2]``: ``PRNGKey(episode_seed + i)``, the reset key of episode ``i``."""
    return jnp.stack([jax.random.PRNGKey(episode_seed + i) for i in range(episodes)])


def evaluate(policy: Policy, *, episodes: int | None = None, episode_seed: int = 0, env=None) -> np.ndarray:
    """``[episodes]`` returns of the mean action on fresh episodes (default: the run's ``eval_episodes``).

    ``env`` (default :func:`make_env`'s) may be given to share one env, and its compiled rollout, between
    the policies of a sweep. Episode ``i`` starts from ``env.reset(PRNGKey(episode_seed + i))`` and lasts
    the run's ``episode_length``.
    """
    env = make_env(policy.config) if env is None else env
    n = policy.config.eval_episodes if episodes is None else int(episodes)
    if n <= 0:
        raise ValueError(f"episodes must be positive, got {n}")
    returns = _mean_action_returns(policy.params, policy.obs_norm, episode_keys(episode_seed, n), env=env,
                                   steps=policy.config.episode_length)
    return np.asarray(returns)


# --- exporting ------------------------------------------------------------------------------------------


def export_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """The policy as plain arrays: ``obs_mean``, ``obs_std`` ``[obs_dim]``; ``w0, b0, ..., w{L-1}, b{L-1}``
    (``w`` ``[in, out]``; tanh after every layer but the last); ``log_std`` ``[act_dim]``; ``num_layers``
    ``L``; and what it is: ``env``, ``algo``, ``seed``, ``stage``, ``env_steps`` (0-d arrays).

    The mean action is ``h = (obs - obs_mean) / obs_std``, then ``h = tanh(h @ w_i + b_i)`` for each layer
    but the last, then ``h @ w_{L-1} + b_{L-1}`` (docs/usage.md has it in numpy).
    """
    arrays: dict[str, np.ndarray] = {
        "obs_mean": np.asarray(policy.obs_norm.mean, np.float32),
        "obs_std": np.asarray(policy.obs_norm.std, np.float32),
    }
    for i, (w, b) in enumerate(policy.params.layers):
        arrays[f"w{i}"], arrays[f"b{i}"] = np.asarray(w, np.float32), np.asarray(b, np.float32)
    arrays["log_std"] = np.asarray(np.maximum(policy.params.log_std, pol.MIN_LOG_STD), np.float32)
    arrays["num_layers"] = np.asarray(len(policy.params.layers))
    for name, value in (("env", policy.env), ("algo", policy.config.algo), ("seed", policy.seed),
                        ("stage", policy.stage), ("env_steps", policy.env_steps)):
        arrays[name] = np.asarray(value)
    return arrays


def export_npz(policy: Policy, path: Path, *, overwrite: bool = False) -> Path:
    """Writes :func:`export_arrays` to ``path`` (``np.load`` reads it without pickle), atomically; an
    existing ``path`` is kept unless ``overwrite`` (:func:`olbo_jax.runlog.check_new_file`)."""
    path = Path(path)
    runlog.check_new_file(path, overwrite=overwrite)
    buffer = io.BytesIO()
    np.savez(buffer, **export_arrays(policy))
    runlog.write_atomic(path, buffer.getvalue())
    return path

