"""Trust-region policy optimisation (Schulman et al. 2015) as rllab runs it (appendix E.4.3).

One TRPO step on parameters ``theta`` with surrogate ``L`` (maximised) and mean KL ``D`` from the old
policy:

1. ``g = grad L(theta)``.
2. ``x = (F + damping I)^-1 g`` by conjugate gradient, ``F v`` the Hessian-vector product of ``D`` at
   ``theta`` (the Fisher matrix, as ``D`` has its minimum 0 there), by forward-over-reverse
   differentiation; no dense matrix is formed.
3. The full step ``s = sqrt(2 max_kl / (x^T (F + damping I) x)) x``, on which the quadratic model of ``D``
   equals ``max_kl``.
4. Backtracking: candidates ``theta + ratio^k s``, ``k = 0 .. max_backtracks - 1``; the first with
   ``L > L(theta)`` and ``D <= max_kl`` is taken; if none is, ``theta`` is kept.

Step 4 tries the candidates in order and stops at the first acceptable one (:func:`line_search`, a
``while_loop``); ``trpo(line_search="batched")`` evaluates all of them in one ``vmap`` instead
(:func:`batched_line_search`: no loop, more arithmetic) and takes the same candidate.

The step is generic over pytrees and objectives: :func:`trpo` returns an optax-like ``(init, update)``
pair whose ``update`` takes ``surrogate_fn(params) -> scalar`` and ``kl_fn(params) -> scalar`` closures,
so the same code optimises the Gaussian policy, or the augmented policy ``(policy params, model params)``
of OLBO (appendix E.1). Loop counts (``cg_iters``, ``max_backtracks``) are static; the radius, damping
and backtrack ratio are traced (:class:`TRPOHParams`), so a sweep over them is a ``vmap``.

Block CG (``trpo(block_cg=True)``): ``params`` a tuple (or NamedTuple) of blocks whose KL terms are
independent, so that ``F`` is block-diagonal (OLBO's ``KL(pi) + KL(M)``: the model's KL does not depend on
the policy's parameters), and step 2 solves ``(F_ii + damping I) x_i = g_i`` for each block by its own
``cg_iters`` CG steps, ``F_ii`` the Hessian of ``D`` in block ``i`` alone (so the policy's CG runs none of the
model's passes); steps 3 and 4 are unchanged, on the joint ``D``. Exact CG would give the same ``x``;
truncated, one shared CG fits its Krylov polynomial (the same for every block) to the block of largest
curvature, and a block of small curvature gets hardly more than a scaled gradient.

Conjugate gradient: ``jax.scipy.sparse.linalg.cg``'s iteration (a ``while_loop`` that stops at ``maxiter`` or
``|r|^2 <= atol^2``, on pytrees, under ``jit`` and ``vmap``) with ``maxiter=cg_iters`` and rllab's residual
tolerance ``r.r < 1e-10`` (``atol = 1e-5``), less jax's first product ``A x0`` at ``x0 = 0``
(:func:`conjugate_gradient`). Its products ``F v``
share one forward and backward pass of ``D`` at ``theta`` (:func:`fisher_operator`, ``jax.linearize``): each
is the tangent pass alone, the same arithmetic as a fresh forward-over-reverse product.

GAE (Schulman et al. 2016) is here too, on ``[..., T]`` arrays.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any
ScalarFn = Callable[[PyTree], jax.Array]


# --- advantages -----------------------------------------------------------------------------------
def gae_advantages(
    reward: jax.Array,
    value: jax.Array,
    done: jax.Array,
    *,
    discount: float | jax.Array = 0.99,
    gae_lambda: float | jax.Array = 1.0,
    terminal_value: jax.Array | None = None,
) -> jax.Array:
    """Generalised advantage estimates ``[..., T]`` (GAE, eq. (16) of Schulman et al. 2016).

    ``delta_t = r_t + gamma V_{t+1} - V_t`` and ``A_t = delta_t + gamma lambda A_{t+1}``, with the sum
    cut at every ``done_t = 1``. ``V_{t+1}`` is ``value[t+1]`` inside an episode and
    ``terminal_value[t]`` after its last step. ``terminal_value`` defaults to 0, as rllab: a path's end
    (here a time limit) is treated as terminal, no bootstrap. Pass ``V(next_obs)`` to bootstrap the
    truncation instead.

    Args: ``reward``, ``value``, ``done`` ``[..., T]`` (time last; ``done`` 1.0 at an episode's last step).
    """
    if terminal_value is None:
        terminal_value = jnp.zeros_like(value)
    chex.assert_equal_shape([reward, value, done, terminal_value])
    next_value = jnp.concatenate([value[..., 1:], jnp.zeros_like(value[..., :1])], axis=-1)
    next_value = jnp.where(done > 0, terminal_value, next_value)
    delta = reward + discount * next_value - value
    return _discounted_cumsum(delta, done, discount * gae_lambda)


def discounted_returns(reward: jax.Array, done: jax.Array, *, discount: float | jax.Array = 0.99) -> jax.Array:
    """``R_t = r_t + gamma R_{t+1}``, cut at ``done``; ``[..., T]``. rllab fits its baseline to these."""
    return _discounted_cumsum(reward, done, discount)


def gae_and_returns(reward: jax.Array, value: jax.Array, done: jax.Array, *, discount: float | jax.Array = 0.99,
                    gae_lambda: float | jax.Array = 1.0) -> tuple[jax.Array, jax.Array]:
    """``(gae_advantages(...), discounted_returns(...))`` of the same ``[..., T]`` batch in one reverse scan
    (half the loop trips of the two apart): the two recursions are stacked on a new leading axis, each row
    with its own rate, every element computed as the two apart compute it."""
    next_value = jnp.concatenate([value[..., 1:], jnp.zeros_like(value[..., :1])], axis=-1)
    next_value = jnp.where(done > 0, jnp.zeros_like(value), next_value)
    delta = reward + discount * next_value - value
    rates = jnp.stack([jnp.asarray(discount * gae_lambda, reward.dtype), jnp.asarray(discount, reward.dtype)])
    both = _discounted_cumsum(jnp.stack([delta, reward]), jnp.broadcast_to(done, (2, *done.shape)),
                              rates.reshape((2,) + (1,) * (reward.ndim - 1)))
    return both[0], both[1]


def _discounted_cumsum(x: jax.Array, done: jax.Array, rate: float | jax.Array) -> jax.Array:
    """``y_t = x_t + rate (1 - done_t) y_{t+1}`` over the last axis (a reverse scan)."""

    def step(carry, inputs):
        x_t, done_t = inputs
        y = x_t + rate * (1.0 - done_t) * carry
        return y, y

    xs = (jnp.moveaxis(x, -1, 0), jnp.moveaxis(done.astype(x.dtype), -1, 0))
    _, ys = jax.lax.scan(step, jnp.zeros_like(x[..., 0]), xs, reverse=True)
    return jnp.moveaxis(ys, 0, -1)


def normalise_advantages(advantages: jax.Array, eps: float = 1e-8, weights: jax.Array | None = None) -> jax.Array:
    """``(A - mean A) / (std A + eps)`` over all entries (rllab's ``center_adv=True``).

    ``weights`` (a prefix of ``A``'s shape, e.g. ``[N]`` of trajectories): the weighted mean and standard
    deviation (:func:`weighted_mean`), and 0 where the weight is 0; ``None``: the plain statistics.
    """
    if weights is None:
        return (advantages - advantages.mean()) / (advantages.std() + eps)
    mean = weighted_mean(advantages, weights)
    std = jnp.sqrt(weighted_mean(jnp.square(advantages - mean), weights))
    return jnp.where(broadcast_weights(weights, advantages.shape) > 0, (advantages - mean) / (std + eps), 0.0)


def broadcast_weights(weights: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """``weights`` of a prefix of ``shape`` (``[N]`` against ``[N, T, ...]``) broadcast to ``shape``."""
    return jnp.broadcast_to(weights.reshape(weights.shape + (1,) * (len(shape) - weights.ndim)), shape)


def weighted_mean(x: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """``sum(w x) / sum(w)`` over all entries of ``x``, ``weights`` of a prefix of its shape; an entry of
    weight 0 counts as 0 even if it is not finite. ``None``: ``mean(x)``, the same operation as without."""
    if weights is None:
        return jnp.mean(x)
    w = broadcast_weights(weights, x.shape).astype(x.dtype)
    return jnp.sum(jnp.where(w > 0, x * w, 0.0)) / jnp.sum(w)


# --- the natural-gradient step --------------------------------------------------------------------
@struct.dataclass
class TRPOHParams:
    """Traced TRPO hyperparameters (rllab's defaults); scalars or, under ``vmap``, batched leaves.

    ``max_kl`` is the trust-region radius ("step size" 0.01, E.4.3), ``damping`` rllab's ``reg_coeff``
    added to the Fisher matrix, ``backtrack_ratio`` the line search's shrink factor.
    """

    max_kl: float | jax.Array = 0.01
    damping: float | jax.Array = 1e-5
    backtrack_ratio: float | jax.Array = 0.8


class TRPOState(NamedTuple):
    """``count``: the number of updates taken (accepted or not)."""

    count: jax.Array


class TRPOInfo(NamedTuple):
    """Diagnostics of one update (scalars)."""

    surrogate_before: jax.Array
    surrogate_after: jax.Array  # equals surrogate_before when no candidate was accepted
    kl_after: jax.Array  # 0 when no candidate was accepted
    accepted: jax.Array  # bool
    num_backtracks: jax.Array  # int32: index of the accepted candidate, max_backtracks if none
    grad_norm: jax.Array
    step_size: jax.Array  # the full step's scale sqrt(2 max_kl / x^T F x)


class TRPO(NamedTuple):
    """An optax-like pair: ``init(params) -> TRPOState``;
    ``update(state, params, *, surrogate_fn, kl_fn, hparams) -> (new_params, state, TRPOInfo)``."""

    init: Callable[[PyTree], TRPOState]
    update: Callable[..., tuple[PyTree, TRPOState, TRPOInfo]]


def fisher_vector_product(kl_fn: ScalarFn, params: PyTree, v: PyTree, damping: float | jax.Array = 0.0) -> PyTree:
    """``(H + damping I) v`` with ``H`` the Hessian of ``kl_fn`` at ``params`` (``jvp`` of ``grad``).

    At the old parameters ``H`` is the Fisher matrix of the policy, averaged over the batch's states.
    """
    return fisher_operator(kl_fn, params, damping)(v)


def fisher_operator(kl_fn: ScalarFn, params: PyTree, damping: float | jax.Array = 0.0) -> Callable[[PyTree], PyTree]:
    """``v -> (H + damping I) v``, :func:`fisher_vector_product` with ``kl_fn``'s forward and backward pass at
    ``params`` run once (``jax.linearize`` of ``grad``): each product is then the tangent pass alone, the same
    operations on the same values as a fresh ``jvp``, so CG's ``cg_iters`` products share one primal pass."""
    hvp = jax.linearize(jax.grad(kl_fn), params)[1]
    return lambda v: jax.tree_util.tree_map(lambda h, x: h + damping * x, hvp(v), v)


def natural_gradient(
    surrogate_fn: ScalarFn,
    kl_fn: ScalarFn,
    params: PyTree,
    *,
    damping: float | jax.Array = 1e-5,
    cg_iters: int = 10,
    residual_tol: float = 1e-10,
    block_cg: bool = False,
) -> tuple[PyTree, PyTree]:
    """``(x, g)`` with ``g = grad surrogate_fn(params)`` and ``x ~ (F + damping I)^-1 g`` (``cg_iters`` CG steps).

    CG starts at 0 and stops early when ``r.r < residual_tol`` (rllab's ``cg``). Both are pytrees like
    ``params``. With ``block_cg`` (``params`` a tuple or NamedTuple of blocks, ``F`` block-diagonal over
    them), each block is solved by its own CG on its diagonal block of ``F`` (module docstring).
    """
    return _natural_gradient(surrogate_fn, kl_fn, params, damping, cg_iters, residual_tol, block_cg)[:2]


def _natural_gradient(surrogate_fn, kl_fn, params, damping, cg_iters, residual_tol, block_cg):
    """:func:`natural_gradient`'s ``(x, g)`` and ``v -> (F + damping I) v``, the operator its CG solved with.

    Block CG: block ``i``'s operator is the Hessian of ``kl_fn`` in block ``i`` alone, the others held at
    ``params`` (the product with a tangent that is ``v`` in block ``i`` and 0 elsewhere, restricted to block
    ``i``, without the zero tangents' passes: the policy's block no longer runs the model's). ``F`` being
    block-diagonal, the joint operator is the blocks' side by side.
    """
    g = jax.grad(surrogate_fn)(params)
    solve = functools.partial(conjugate_gradient, maxiter=cg_iters, atol=residual_tol**0.5)
    if not block_cg:
        fisher = fisher_operator(kl_fn, params, damping)
        return solve(fisher, g), g, fisher
    if not isinstance(params, tuple):
        raise TypeError(f"block_cg needs params as a tuple or NamedTuple of blocks, got {type(params).__name__}")
    ops = [fisher_operator(lambda b, i=i: kl_fn(_with_block(params, i, b)), params[i], damping) for i in range(len(params))]
    x = _with_blocks(params, [solve(op, g[i]) for i, op in enumerate(ops)])
    return x, g, lambda v: _with_blocks(params, [op(v[i]) for i, op in enumerate(ops)])


def conjugate_gradient(matvec: Callable[[PyTree], PyTree], b: PyTree, *, maxiter: int, atol: float) -> PyTree:
    """``x ~ A^-1 b`` from ``x = 0``: ``jax.scipy.sparse.linalg.cg(matvec, b, tol=0, atol=atol, maxiter=maxiter)``
    step for step, less its first product ``A 0`` (0: the first residual is ``b`` itself), so ``maxiter``
    iterations cost ``maxiter`` products, not ``maxiter + 1``. Stops when ``r.r <= atol^2``.
    """
    tmap = jax.tree_util.tree_map
    vdot = lambda x, y: sum(jax.tree_util.tree_leaves(tmap(  # noqa: E731  (jax's cg's precision)
        functools.partial(jnp.vdot, precision=jax.lax.Precision.HIGHEST), x, y)))

    def body(carry):
        x, r, gamma, p, k = carry
        ap = matvec(p)
        alpha = gamma / vdot(p, ap)
        x = tmap(lambda u, v: u + alpha * v, x, p)
        r = tmap(lambda u, v: u - alpha * v, r, ap)
        gamma_next = vdot(r, r)
        beta = gamma_next / gamma
        return x, r, gamma_next, tmap(lambda u, v: u + beta * v, r, p), k + 1

    init = (jax.tree_util.tree_map(jnp.zeros_like, b), b, vdot(b, b), b, 0)
    return jax.lax.while_loop(lambda c: (c[2] > atol**2) & (c[4] < maxiter), body, init)[0]


def _with_blocks(like: tuple, blocks: list) -> tuple:
    return type(like)(*blocks) if hasattr(like, "_fields") else type(like)(blocks)


def _with_block(like: tuple, i: int, block) -> tuple:
    return _with_blocks(like, [block if j == i else b for j, b in enumerate(like)])


def line_search(
    surrogate_fn: ScalarFn,
    kl_fn: ScalarFn,
    params: PyTree,
    full_step: PyTree,
    surrogate_before: jax.Array,
    *,
    max_kl: float | jax.Array,
    backtrack_ratio: float | jax.Array,
    max_backtracks: int,
) -> tuple[PyTree, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Picks ``params + ratio^k full_step`` for the least ``k < max_backtracks`` with
    ``surrogate > surrogate_before`` and ``kl <= max_kl`` (both finite); keeps ``params`` if none.

    The candidates are tried in order in a ``while_loop`` that stops at the first acceptable one (rllab's
    backtracking): the full step is usually accepted, so a step evaluates the objectives about once instead
    of ``max_backtracks`` times, which for OLBO's joint step (the objectives run the 1.3M-parameter model)
    was a third of its arithmetic. Under ``vmap`` the loop runs until every run has its candidate.

    Returns ``(new_params, accepted, k, surrogate_after, kl_after)``; ``k = max_backtracks`` if rejected.
    """
    ratios = jnp.asarray(backtrack_ratio) ** jnp.arange(max_backtracks)

    def candidate(k):
        return jax.tree_util.tree_map(lambda p, s: p + ratios[k] * s, params, full_step)

    def untried(carry):
        k, found, _, _ = carry
        return ~found & (k < max_backtracks)

    def attempt(carry):
        k, _, _, _ = carry
        new = candidate(k)
        surrogate, kl = surrogate_fn(new), kl_fn(new)
        ok = _acceptable(surrogate, kl, surrogate_before, max_kl)
        return jnp.where(ok, k, k + 1), ok, surrogate, kl

    zero = jnp.zeros((), jnp.result_type(surrogate_before))
    k, accepted, surrogate, kl = jax.lax.while_loop(untried, attempt, (jnp.int32(0), jnp.array(False), zero, zero))
    new_params = jax.tree_util.tree_map(
        lambda p, c: jnp.where(accepted, c, p), params, candidate(jnp.minimum(k, max_backtracks - 1))
    )
    return new_params, accepted, k.astype(jnp.int32), *_after(accepted, surrogate, kl, surrogate_before)


def _acceptable(surrogate, kl, surrogate_before, max_kl) -> jax.Array:
    """Step 4's test of a candidate: a larger surrogate within the trust region, both finite."""
    return (surrogate > surrogate_before) & (kl <= max_kl) & jnp.isfinite(surrogate) & jnp.isfinite(kl)


def _after(accepted, surrogate, kl, surrogate_before) -> tuple[jax.Array, jax.Array]:
    """The surrogate and KL after the line search: the accepted candidate's, else the old policy's."""
    return jnp.where(accepted, surrogate, surrogate_before), jnp.where(accepted, kl, 0.0)


def batched_line_search(surrogate_fn, kl_fn, params, full_step, surrogate_before, *, max_kl, backtrack_ratio,
                        max_backtracks: int):
    """:func:`line_search`'s choice, with all ``max_backtracks`` candidates evaluated in one ``vmap``: no
    loop (one pass of batched kernels), ``max_backtracks`` times the arithmetic of a full step accepted at
    once. The accepted candidate is the same; its surrogate and KL come from the batched pass, whose
    reductions XLA may order differently (last bits). Same arguments and returns as :func:`line_search`.
    """
    ratios = jnp.asarray(backtrack_ratio) ** jnp.arange(max_backtracks)

    def evaluate(ratio):
        new = jax.tree_util.tree_map(lambda p, s: p + ratio * s, params, full_step)
        return surrogate_fn(new), kl_fn(new)

    surrogates, kls = jax.vmap(evaluate)(ratios)
    ok = _acceptable(surrogates, kls, surrogate_before, max_kl)
    accepted = jnp.any(ok)
    k = jnp.where(accepted, jnp.argmax(ok), max_backtracks).astype(jnp.int32)
    pick = jnp.minimum(k, max_backtracks - 1)
    new_params = jax.tree_util.tree_map(lambda p, s: jnp.where(accepted, p + ratios[pick] * s, p), params, full_step)
    return new_params, accepted, k, *_after(accepted, surrogates[pick], kls[pick], surrogate_before)


LINE_SEARCHES = {"sequential": line_search, "batched": batched_line_search}


def trpo(
    cg_iters: int = 10, max_backtracks: int = 15, residual_tol: float = 1e-10, block_cg: bool = False,
    line_search: str = "sequential",
) -> TRPO:
    """The TRPO step as an optax-like ``(init, update)`` pair; the arguments are static (loop sizes,
    ``block_cg``: one CG per block of a tuple of ``params``, module docstring; ``line_search``: a key of
    :data:`LINE_SEARCHES`, how the candidates of step 4 are evaluated).

    ``update(state, params, *, surrogate_fn, kl_fn, hparams=TRPOHParams())`` takes one natural-gradient
    step of ``params`` (any pytree of float arrays): ``surrogate_fn(params) -> scalar`` is maximised,
    ``kl_fn(params) -> scalar`` is the mean KL from the old policy (closed over, ``stop_gradient``) to
    ``params``, 0 with zero gradient at the ``params`` given.

    >>> p0 = {"w": jnp.zeros(3)}
    >>> surr = lambda p: p["w"] @ jnp.array([1.0, 0.0, 0.0])   # maximised
    >>> kl = lambda p: 0.5 * jnp.sum((p["w"] - p0["w"]) ** 2)   # Fisher = I
    >>> opt = trpo()
    >>> p1, state, info = jax.jit(lambda p: opt.update(opt.init(p), p, surrogate_fn=surr, kl_fn=kl))(p0)
    >>> bool(info.accepted), float(info.kl_after) <= 0.01
    (True, True)

    For a policy, :func:`olbo_jax.policy.trpo_objectives` builds ``surr`` and ``kl`` from a batch.
    """
    if cg_iters <= 0 or max_backtracks <= 0:
        raise ValueError(f"cg_iters and max_backtracks must be positive, got {cg_iters}, {max_backtracks}")
    if line_search not in LINE_SEARCHES:
        raise ValueError(f"line_search must be one of {sorted(LINE_SEARCHES)}, got {line_search!r}")
    search = LINE_SEARCHES[line_search]

    def init(params: PyTree) -> TRPOState:
        del params
        return TRPOState(jnp.zeros((), jnp.int32))

    def update(state, params, *, surrogate_fn, kl_fn, hparams: TRPOHParams = TRPOHParams()):
        return _trpo_update(state, params, surrogate_fn, kl_fn, hparams, cg_iters, max_backtracks, residual_tol,
                            block_cg, search)

    return TRPO(init, update)


def _tree_vdot(a: PyTree, b: PyTree) -> jax.Array:
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _trpo_update(state, params, surrogate_fn, kl_fn, hparams, cg_iters, max_backtracks, residual_tol, block_cg=False,
                 search=line_search):
    surrogate_before = surrogate_fn(params)
    x, g, fisher = _natural_gradient(surrogate_fn, kl_fn, params, hparams.damping, cg_iters, residual_tol, block_cg)
    shs = _tree_vdot(x, fisher(x))
    step_size = jnp.sqrt(2.0 * hparams.max_kl / (shs + 1e-8))
    step_size = jnp.where(jnp.isfinite(step_size), step_size, 1.0)  # rllab's fallback
    full_step = jax.tree_util.tree_map(lambda v: step_size * v, x)
    new_params, accepted, k, surrogate_after, kl_after = search(
        surrogate_fn,
        kl_fn,
        params,
        full_step,
        surrogate_before,
        max_kl=hparams.max_kl,
        backtrack_ratio=hparams.backtrack_ratio,
        max_backtracks=max_backtracks,
    )
    info = TRPOInfo(
        surrogate_before=surrogate_before,
        surrogate_after=surrogate_after,
        kl_after=kl_after,
        accepted=accepted,
        num_backtracks=k,
        grad_norm=jnp.sqrt(_tree_vdot(g, g)),
        step_size=step_size,
    )
    return new_params, TRPOState(state.count + 1), info
