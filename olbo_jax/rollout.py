"""Real rollouts (on any physics engine) with Ornstein-Uhlenbeck exploration noise (appendix E.4.1).

``collect`` runs ``N`` episodes of ``T`` steps in parallel, all inside one ``lax.scan`` (no host round
trip per step), and returns a :class:`Transition` pytree with leaves ``[N, T, ...]``; ``collect_groups``
runs several such collections (their own keys, sizes and noise) as one scan.

The OU process. rllab's ``OUStrategy`` takes an Euler step of length 1,
``x <- x + theta (mu - x) + sigma eps``, whose stationary std is ``sigma / sqrt(2 theta - theta^2)``
(0.57 for the paper's theta = 0.15, sigma = 0.3), not the process's ``sigma / sqrt(2 theta)`` (0.55).
We use the exact discretisation of the continuous process over one env step,
``x <- e^-theta x + sigma sqrt((1 - e^-2theta) / (2 theta)) eps``: the same time constant, and the
stationary std the paper's parameters name. Each episode has its own OU state, starting at 0.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

PyTree = Any
# policy_fn(params, obs [N, obs_dim], key) -> action [N, act_dim]
PolicyFn = Callable[[PyTree, jax.Array, jax.Array], jax.Array]


class Transition(NamedTuple):
    """A batch of transitions; leaves ``[..., dim]`` with any leading axes (``[N, T]`` from ``collect``).

    ``done`` is 1.0 at an episode's last step (a time limit: the state after it is not terminal).
    ``unstable`` (real episodes only, ``None`` elsewhere) is 1.0 where the step met unstable physics
    (:mod:`olbo_jax.envs.physics`); :func:`physics_unstable` counts them and :func:`stored` drops the field.
    """

    obs: jax.Array  # [..., obs_dim]
    action: jax.Array  # [..., act_dim], the action executed (policy action + noise, clipped to [-1, 1])
    reward: jax.Array  # [...]
    next_obs: jax.Array  # [..., obs_dim]
    done: jax.Array  # [...]
    unstable: jax.Array | None = None  # [...]


def physics_unstable(transitions: Transition) -> jax.Array:
    """The number of steps of real ``transitions`` that met unstable physics (0 for an env that does not
    report it)."""
    return jnp.zeros(()) if transitions.unstable is None else transitions.unstable.sum()


def stored(transitions: Transition) -> Transition:
    """``transitions`` without the ``unstable`` flags: what the replay buffer and the model see."""
    return transitions._replace(unstable=None)


def flatten(transitions: Transition) -> Transition:
    """``[N, T, ...]`` -> ``[N * T, ...]``, the layout the replay buffer stores."""
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)


def ou_init(num_episodes: int, action_size: int) -> jax.Array:
    """``[N, act_dim]`` zeros: every episode's OU state starts at the mean."""
    return jnp.zeros((num_episodes, action_size))


def ou_step(x: jax.Array, key: jax.Array, theta: jax.Array, sigma: jax.Array) -> jax.Array:
    """One exact unit-time step of ``dx = -theta x dt + sigma dW``; ``x`` is ``[..., act_dim]``.

    Stationary std ``sigma / sqrt(2 theta)``; ``theta`` and ``sigma`` may be traced (swept).
    """
    decay = jnp.exp(-theta)
    scale = sigma * jnp.sqrt((1.0 - jnp.exp(-2.0 * theta)) / (2.0 * theta))
    return decay * x + scale * jax.random.normal(key, x.shape, x.dtype)


def _batched_like(key: jax.Array, tree: PyTree) -> PyTree:
    """``tree`` exactly (each number minus a zero: ``-0.0 - 0.0`` is ``-0.0``; each bool or-ed with False),
    but with every leaf derived from ``key``.

    Why: a sweep vmaps the rollout over runs. A leaf of the scan's initial carry that does not depend on
    the run (the OU state's zeros, the episode step counter, the parts of the JAX engine's ``mjx.Data``
    that ``reset`` leaves alone) is unbatched; it becomes batched after one step, and JAX's scan batching
    rule then batches the whole body again under the new guess (its fixpoint over the carry). With MJX's
    JAX step as the body, that second pass is about a sixth of a collection's tracing (8.2M to 6.8M Python
    calls for the smoke preset's). A leaf derived from the run's key is batched from the start: one pass.
    """
    zero = jax.random.uniform(key) * 0.0
    return jax.tree_util.tree_map(
        lambda x: jnp.logical_or(x, zero != 0) if x.dtype == jnp.bool_ else x - zero.astype(x.dtype), tree
    )


def collect(
    env,
    policy_fn: PolicyFn,
    params: PyTree,
    key: jax.Array,
    *,
    num_episodes: int,
    episode_length: int | None = None,
    ou_theta: float | jax.Array = 0.15,
    ou_sigma: float | jax.Array = 0.3,
) -> Transition:
    """``num_episodes`` real episodes of ``episode_length`` steps (default ``env.episode_length``).

    The executed action is ``clip(policy_fn(params, obs, k) + ou, -1, 1)``; pass ``ou_sigma=0`` for none.
    Sizes are static (jit with ``static_argnames=("env", "policy_fn", "num_episodes",
    "episode_length")``); ``params``, ``ou_theta`` and ``ou_sigma`` are traced.

    Returns: :class:`Transition` with leaves ``[N, T, ...]``.
    """
    (batch,) = collect_groups(
        env, policy_fn, params, (key,), num_episodes=(num_episodes,), episode_length=episode_length,
        ou_theta=ou_theta, ou_sigma=(ou_sigma,),
    )
    return batch


def collect_groups(
    env,
    policy_fn: PolicyFn,
    params: PyTree,
    keys: Sequence[jax.Array],
    *,
    num_episodes: Sequence[int],
    episode_length: int | None = None,
    ou_theta: float | jax.Array = 0.15,
    ou_sigma: Sequence[float | jax.Array],
) -> tuple[Transition, ...]:
    """Groups of episodes in one scan: group ``g`` is ``collect(..., keys[g], num_episodes=num_episodes[g],
    ou_sigma=ou_sigma[g])``, the same draws, so the same episodes (up to the rounding of a larger batch).

    On a GPU one scan of ``sum(num_episodes)`` episodes costs about what a scan of one group does (the
    physics is latency-bound, benchmarks/RESULTS.md), so the stage's exploration and evaluation episodes share one
    (``Config.eval_with_collect``). Each group's policy is called on its own ``[N_g, obs_dim]`` slice with
    its own key, so a stochastic ``policy_fn`` draws what it draws alone.

    Returns: one :class:`Transition` per group, leaves ``[N_g, T, ...]``.
    """
    if not len(keys) == len(num_episodes) == len(ou_sigma) > 0:
        raise ValueError(f"one key, episode count and ou_sigma per group, got {len(keys)}, {len(num_episodes)}, {len(ou_sigma)}")
    if min(num_episodes) <= 0:
        raise ValueError(f"num_episodes must be positive, got {tuple(num_episodes)}")
    horizon = env.episode_length if episode_length is None else int(episode_length)
    if horizon <= 0:
        raise ValueError(f"episode_length must be positive, got {horizon}")
    bounds = [(sum(num_episodes[:g]), sum(num_episodes[: g + 1])) for g in range(len(num_episodes))]
    starts, step_keys = [], []
    for key, n in zip(keys, num_episodes):
        key_reset, key_scan = jax.random.split(key)
        starts.append(jax.vmap(env.reset)(jax.random.split(key_reset, n)))
        step_keys.append(jax.random.split(key_scan, horizon))
    state = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *starts)
    # the carry's leaves tied to the key, so that a sweep's vmap batches the scan's body once
    state, noise = _batched_like(keys[0], (state, ou_init(bounds[-1][1], env.action_size)))

    def step(carry, ks):  # ks [G, 2]: each group's key of this step
        state, noise = carry
        noises, actions = [], []
        for g, (lo, hi) in enumerate(bounds):
            k_pi, k_ou = jax.random.split(ks[g])
            x = ou_step(noise[lo:hi], k_ou, ou_theta, ou_sigma[g])
            noises.append(x)
            actions.append(jnp.clip(policy_fn(params, state.obs[lo:hi], k_pi) + x, -1.0, 1.0))
        noise, action = jnp.concatenate(noises), jnp.concatenate(actions)
        nxt = jax.vmap(env.step)(state, action)
        # done marks the horizon given here, which may be shorter than the env's own
        done = (nxt.info["steps"] >= horizon).astype(jnp.float32)
        bad = nxt.metrics.get("physics_unstable", jnp.zeros_like(done))
        return (nxt, noise), Transition(state.obs, action, nxt.reward, nxt.obs, done, bad)

    _, traj = jax.lax.scan(step, (state, noise), jnp.stack(step_keys, axis=1))
    traj = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), traj)  # [T, N] -> [N, T]
    return tuple(jax.tree_util.tree_map(lambda x, lo=lo, hi=hi: x[lo:hi], traj) for lo, hi in bounds)


def episode_returns(transitions: Transition) -> jax.Array:
    """``[N]`` undiscounted returns of ``[N, T]`` transitions."""
    return transitions.reward.sum(axis=-1)
