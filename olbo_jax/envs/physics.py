"""Physics engines: one MuJoCo model stepped by MJX's JAX implementation, MJX's Warp one, or C MuJoCo.

A task (:mod:`olbo_jax.envs.locomotion`) reads its observation from a :class:`Kinematics` (``qpos``,
``qvel`` and the COM velocities of the bodies it names) and never from an engine's own data, so its
observation and reward are written once for every engine. An engine (:class:`olbo_jax.engines.Engine`)
is ``reset(qpos, qvel) -> (state, kin)`` and ``step(state, ctrl) -> (state, kin)``: ``n_frames`` physics
steps, then the positions and velocities of the new state (rllab called ``forward`` after stepping). Each
is declared once in :mod:`olbo_jax.engines` (its name, availability, class and compiler options), which
also resolves ``auto``.

Unstable physics is seen alike on every engine. C MuJoCo checks ``qpos``, ``qvel`` and ``qacc`` at every
physics step (``mj_checkPos``, ``mj_checkVel``, ``mj_checkAcc``: a NaN, an infinity or a magnitude over
``mjMAXVAL`` = 1e10), and where one fails it raises the world's warning counter (``mjWARN_BADQPOS``,
``BADQVEL``, ``BADQACC``), prints a warning and resets the world to the model's initial state, so that its
reward stays finite. MJX's JAX and Warp implementations check nothing (a NaN runs on). So every engine
reports ``Kinematics.unstable``, 1.0 for a world whose env step met unstable physics (C MuJoCo: a counter
rose in that step; JAX and Warp: the same test applied to the state after the step, which then restarts
from the model's initial state as C MuJoCo's does), and the env passes it on as
``State.metrics["physics_unstable"]``. Training counts those steps per stage (the metric
``physics_unstable``) and treats a stage with any as it treats a NaN (``olbo train --on-nonfinite``).

=======  ==================================================================  ============================
engine   what steps the physics                                              where it is fast
=======  ==================================================================  ============================
jax      MJX's JAX implementation: the whole ``mjx.Data`` is the env state    nowhere (latency-bound)
warp     MJX's Warp implementation (``mjx.put_model(m, impl="warp")``)        CUDA GPUs (needs warp-lang)
mujoco   C MuJoCo (``mujoco.batch.Batch``) on host threads, through           CPUs
         ``jax.pure_callback``
=======  ==================================================================  ============================

``auto`` is ``warp`` where a CUDA device and warp-lang are present, else ``mujoco`` (the registry's
order): C MuJoCo outruns MJX's JAX implementation on every machine measured, a CPU's and a GPU machine's
host threads alike (benchmarks/RESULTS.md).

The ``warp`` and ``mujoco`` engines keep only the integration state (:class:`PhysicsState`) between env
steps, and step every world of a call as one flat batch: :func:`per_world` gives them a batching rule
under which any nesting of ``vmap`` (episodes, then the runs of a sweep) becomes a single call on
``[worlds, ...]`` arrays. Warp's contact and constraint buffers are shared by the whole batch
(``naconmax`` rows for every world together), so they never enter the state, and they are sized from the
model so that no world can overflow them (:func:`contact_bounds`).
"""

from __future__ import annotations

import abc
import contextlib
import functools
import io
import threading
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from olbo_jax import engines
# the registry's names, importable from here as before the registry
from olbo_jax.engines import ENGINES, PhysicsUnavailable, resolve, warp_unavailable  # noqa: F401

# mjx prints "Failed to import warp" to stdout when its optional Warp backend is absent
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

# MuJoCo's bound on a sane qpos, qvel or qacc entry (mjMAXVAL in mjmodel.h), and the warnings its checks raise
MAX_VALUE = 1e10
UNSTABLE_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                       mujoco.mjtWarning.mjWARN_BADQACC)]


class Kinematics(NamedTuple):
    """What a task may observe after a step: ``qpos [nq]``, ``qvel [nv]``, ``com_vel [n_bodies, 3]``, and
    ``unstable []``, 1.0 where the step met unstable physics (the module docstring), else 0.0.

    ``com_vel[i]`` is the world-frame linear velocity of the centre of mass of the task's ``i``-th tracked
    body, ``mujoco.mj_objectVelocity(m, d, mjOBJ_BODY, id, res, 0)[3:]`` (rllab's ``get_body_comvel``).
    """

    qpos: jax.Array
    qvel: jax.Array
    com_vel: jax.Array
    unstable: jax.Array


def unstable(*arrays: jax.Array) -> jax.Array:
    """1.0 where any entry of ``arrays`` (one world's) fails MuJoCo's check: NaN, infinite or over
    :data:`MAX_VALUE` in magnitude; else 0.0."""
    bad = [jnp.any(~(jnp.abs(x) <= MAX_VALUE)) for x in arrays]  # NaN compares false
    return jnp.stack(bad).any().astype(jnp.float32)


@struct.dataclass
class PhysicsState:
    """MuJoCo's integration state of one world (``mjSTATE_INTEGRATION`` less what the tasks never set)."""

    qpos: jax.Array  # [nq]
    qvel: jax.Array  # [nv]
    act: jax.Array  # [na]
    qacc_warmstart: jax.Array  # [nv], the constraint solver's warm start
    time: jax.Array  # []


# --- the quantities every engine computes alike ---------------------------------------------------------


def com_velocities(cvel, xipos, subtree_com, bodies: Sequence[int], roots: Sequence[int]):
    """``[..., n_bodies, 3]`` world-frame linear velocities of bodies' centres of mass, from ``cvel
    [..., nbody, 6]``, ``xipos`` and ``subtree_com [..., nbody, 3]`` (numpy or jnp arrays).

    ``cvel[b]`` is body ``b``'s spatial velocity [rot; lin] at the subtree COM of its tree root ``roots``;
    moving the reference point to the body's COM adds ``omega x (xipos - subtree_com)``. The result is
    ``mj_objectVelocity(m, d, mjOBJ_BODY, b, res, 0)[3:]``.
    """
    cross = np.cross if isinstance(cvel, np.ndarray) else jnp.cross
    b, r = list(bodies), list(roots)
    return cvel[..., b, 3:] + cross(cvel[..., b, :3], xipos[..., b, :] - subtree_com[..., r, :])


def _ancestor_dofs(m: mujoco.MjModel, body_ids: Sequence[int]) -> np.ndarray:
    """``[n_bodies, nv]`` 0/1: dof ``j`` moves body ``b`` (its body is ``b`` or an ancestor of ``b``)."""
    mask = np.zeros((len(body_ids), m.nv), np.float32)
    for i, b in enumerate(body_ids):
        chain = set()
        while b > 0:
            chain.add(b)
            b = int(m.body_parentid[b])
        mask[i] = np.isin(m.dof_bodyid, list(chain))
    return mask


def contact_bounds(m: mujoco.MjModel) -> tuple[int, int]:
    """Upper bounds on one world's contacts and constraint rows, from the model alone.

    Contacts: every geom pair of two bodies that the contype/conaffinity filter lets collide (a superset:
    the parent filter is ignored), plus explicit ``<pair>``s, each with the most contacts its geom types
    can make (plane-capsule 2, sphere pairs 1, other primitives 8, meshes and height fields 50, MuJoCo's
    ``mjMAXCONPAIR``). Rows: each contact's (pyramidal ``2 (condim - 1)``, elliptic ``condim``), plus one
    per limited joint and tendon, per dof with friction loss, and the equality constraints' rows.
    """
    g = mujoco.mjtGeom
    plane, sphere, capsule = int(g.mjGEOM_PLANE), int(g.mjGEOM_SPHERE), int(g.mjGEOM_CAPSULE)
    primitive = {plane, sphere, capsule, int(g.mjGEOM_ELLIPSOID), int(g.mjGEOM_CYLINDER), int(g.mjGEOM_BOX)}

    def most(t1: int, t2: int) -> int:
        kinds = {int(t1), int(t2)}
        if not kinds <= primitive:
            return 50
        if sphere in kinds:
            return 1
        if kinds <= {plane, capsule}:
            return 2
        return 8

    def rows(condim: int) -> int:
        return condim if m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else max(1, 2 * (condim - 1))

    pairs = []
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if m.geom_bodyid[i] == m.geom_bodyid[j]:
                continue
            if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i]):
                pairs.append((i, j, max(m.geom_condim[i], m.geom_condim[j])))
    pairs += [(int(m.pair_geom1[p]), int(m.pair_geom2[p]), int(m.pair_dim[p])) for p in range(m.npair)]
    ncon = sum(most(m.geom_type[i], m.geom_type[j]) for i, j, _ in pairs)
    nrows = sum(most(m.geom_type[i], m.geom_type[j]) * rows(int(c)) for i, j, c in pairs)
    eq_rows = {mujoco.mjtEq.mjEQ_CONNECT: 3, mujoco.mjtEq.mjEQ_WELD: 6}
    nrows += int(m.jnt_limited.sum()) + int(m.tendon_limited.sum()) + int((m.dof_frictionloss > 0).sum())
    nrows += int((m.tendon_frictionloss > 0).sum()) + sum(eq_rows.get(int(t), 1) for t in m.eq_type)
    return int(ncon), int(nrows)


# --- one flat batch of worlds under any vmap -------------------------------------------------------------


def per_world(flat_fn: Callable[..., tuple[jax.Array, ...]]) -> Callable[..., tuple[jax.Array, ...]]:
    """The one-world function of ``flat_fn``, which maps arrays ``[W, ...]`` of ``W`` worlds to arrays
    ``[W, ...]``.

    Called on one world's arrays it calls ``flat_fn`` with ``W = 1``. Under ``vmap``, nested or not, its
    batching rule broadcasts the unbatched arguments and folds every batch axis into the worlds' axis, so
    ``flat_fn`` runs once on all the worlds of the call: the episodes of every run of a sweep.
    """

    @jax.custom_batching.custom_vmap
    def many(*args):
        return tuple(flat_fn(*args))

    @many.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        worlds = args[0].shape[1]  # explicit sizes: a model without activations has [W, 0] arrays
        out = many(*(a.reshape((axis_size * worlds,) + a.shape[2:]) for a in args))
        out = tuple(x.reshape((axis_size, worlds) + x.shape[1:]) for x in out)
        return out, tuple(True for _ in out)

    def one(*args):
        return tuple(x[0] for x in many(*(jnp.asarray(a)[None] for a in args)))

    return one


# --- the engines --------------------------------------------------------------------------------------


def _smooth(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MJX's kinematics, COM positions and COM velocities of ``d``'s ``qpos, qvel``."""
    return mjx.com_vel(m, mjx.com_pos(m, mjx.kinematics(m, d)))


class JaxEngine:
    """MJX's JAX implementation; the env state is the whole ``mjx.Data`` (as brax's MJX pipeline keeps it)."""

    def __init__(self, m: mujoco.MjModel, *, n_frames: int, bodies: Sequence[int]):
        # this process's first device: under jax.distributed, MJX's default (global device 0) may belong
        # to another host
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(m, device=device)
        self.n_frames = n_frames
        self.bodies = [int(b) for b in bodies]
        self._roots = [int(m.body_rootid[b]) for b in self.bodies]
        self._data0 = mjx.make_data(self.mjx_model, device=device)
        # a physics substep and the smooth stages, each jitted on its own so that JAX traces MJX's code once
        # per engine, not once per program that steps it (each rollout's collect, a test's reference): it
        # was most of the 2-3 s a collect took to trace on a CPU. XLA inlines the calls, so the compiled
        # program is the one the code would make inline.
        self._substep = jax.jit(functools.partial(mjx.step, self.mjx_model))
        self._smooth = jax.jit(functools.partial(_smooth, self.mjx_model))

    def _refresh(self, d: mjx.Data, bad: jax.Array) -> tuple[mjx.Data, Kinematics]:
        """Positions and COM velocities of the current ``qpos, qvel``.

        After ``mjx.step`` the kinematic quantities still belong to the start of the last substep (as after
        ``mj_step`` on the CPU). Only the three cheap smooth stages run here, not collision or the solver.
        """
        d = self._smooth(d)
        com_vel = com_velocities(d.cvel, d.xipos, d.subtree_com, self.bodies, self._roots)
        return d, Kinematics(d.qpos, d.qvel, com_vel, bad)

    def reset(self, qpos: jax.Array, qvel: jax.Array) -> tuple[mjx.Data, Kinematics]:
        return self._refresh(self._data0.replace(qpos=qpos, qvel=qvel), jnp.zeros((), jnp.float32))

    def step(self, d: mjx.Data, ctrl: jax.Array) -> tuple[mjx.Data, Kinematics]:
        d = jax.lax.fori_loop(0, self.n_frames, lambda _, x: self._substep(x), d.replace(ctrl=ctrl))
        bad = unstable(d.qpos, d.qvel, d.qacc)
        # an unstable world restarts from the model's initial state, as C MuJoCo's does
        d = jax.tree_util.tree_map(lambda a, b: jnp.where(bad > 0, a, b), self._data0.replace(ctrl=ctrl), d)
        return self._refresh(d, bad)


class _FlatEngine(abc.ABC):
    """An engine that steps a flat batch of worlds from their :class:`PhysicsState` (:func:`per_world`).

    Subclasses define ``_flat(nstep, qpos, qvel, act, warm, time, ctrl) -> (qpos, qvel, act, warm, time,
    com_vel, unstable)`` on ``[W, ...]`` arrays; ``nstep`` 0 only computes the kinematics of the given state.
    """

    def __init__(self, m: mujoco.MjModel, *, n_frames: int, bodies: Sequence[int]):
        self.mj_model = m
        self.n_frames = n_frames
        self.bodies = [int(b) for b in bodies]
        self._roots = [int(m.body_rootid[b]) for b in self.bodies]
        self._step = per_world(functools.partial(self._flat, n_frames))
        self._kinematics = per_world(functools.partial(self._flat, 0))

    @abc.abstractmethod
    def _flat(self, nstep: int, qpos, qvel, act, warm, time, ctrl) -> tuple[jax.Array, ...]:
        """The engine's step of ``W`` worlds (``[W, ...]`` arrays in, the same out, plus ``com_vel`` and
        ``unstable``)."""

    def _split(self, out: tuple[jax.Array, ...]) -> tuple[PhysicsState, Kinematics]:
        qpos, qvel, act, warm, time, com_vel, bad = out
        return PhysicsState(qpos, qvel, act, warm, time), Kinematics(qpos, qvel, com_vel, bad)

    def reset(self, qpos: jax.Array, qvel: jax.Array) -> tuple[PhysicsState, Kinematics]:
        m = self.mj_model
        f32 = functools.partial(jnp.zeros, dtype=jnp.float32)
        return self._split(self._kinematics(
            jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32), f32((m.na,)), f32((m.nv,)), f32(()),
            f32((m.nu,)),
        ))

    def step(self, s: PhysicsState, ctrl: jax.Array) -> tuple[PhysicsState, Kinematics]:
        return self._split(self._step(s.qpos, s.qvel, s.act, s.qacc_warmstart, s.time, jnp.asarray(ctrl, jnp.float32)))


class WarpEngine(_FlatEngine):
    """MJX's Warp implementation, all worlds of a call in one batch (``impl="jax"`` runs the same code on
    MJX's JAX implementation, which is how a CPU tests it).

    Warp's solver prints "solver iterations limit reached" whenever it uses all of ``opt.iterations``
    (HalfCheetah's 4, as C MuJoCo does silently): its overflow warnings are switched off, and its contact
    and constraint buffers are sized by :func:`contact_bounds`, so that none can overflow.
    """

    def __init__(self, m: mujoco.MjModel, *, n_frames: int, bodies: Sequence[int], impl: str = "warp"):
        super().__init__(m, n_frames=n_frames, bodies=bodies)
        self.impl = impl
        if impl == "warp":
            import warp

            # no line per kernel module that Warp compiles or loads (info level), warnings still shown
            warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
        device = jax.local_devices()[0]
        mx = mjx.put_model(m, impl=impl, device=device)
        if impl == "warp":  # no print at every step that uses the solver's last iteration
            mx = mx.replace(opt=mx.opt.replace(_impl=mx.opt._impl.replace(warn_overflow=0)))
        self.mjx_model = mx
        self._device = device
        self._ncon, self._nefc = contact_bounds(m)
        self._data: dict[int, mjx.Data] = {}
        self._mask = jnp.asarray(_ancestor_dofs(m, self.bodies))

    def data(self, worlds: int) -> mjx.Data:
        """One world's ``mjx.Data`` for a batch of ``worlds`` (Warp's contact buffers hold all of theirs)."""
        if worlds not in self._data:
            kw = dict(naconmax=max(1, worlds * self._ncon), njmax=max(1, self._nefc)) if self.impl == "warp" else {}
            with jax.ensure_compile_time_eval():  # concrete arrays, even when first asked for inside a trace
                self._data[worlds] = mjx.make_data(self.mj_model, impl=self.impl, device=self._device, **kw)
        return self._data[worlds]

    def _flat(self, nstep, qpos, qvel, act, warm, time, ctrl):
        m, d0 = self.mjx_model, self.data(qpos.shape[0])

        def world(qpos, qvel, act, warm, time, ctrl):
            d = d0.replace(qpos=qpos, qvel=qvel, act=act, qacc_warmstart=warm, time=time, ctrl=ctrl)
            if self.impl == "warp":  # a few FFI calls, unrolled (Warp captures them in one CUDA graph)
                for _ in range(nstep):
                    d = mjx.step(m, d)
            else:  # MJX's JAX step traced once, not nstep times
                d = jax.lax.fori_loop(0, nstep, lambda _, x: mjx.step(m, x), d)
            bad = unstable(d.qpos, d.qvel, d.qacc) if nstep else jnp.zeros((), jnp.float32)
            if nstep:  # an unstable world restarts from the model's initial state, as C MuJoCo's does
                d = d.replace(**{f: jnp.where(bad > 0, getattr(d0, f), getattr(d, f))
                                 for f in ("qpos", "qvel", "act", "qacc_warmstart", "time")})
            d = mjx.com_pos(m, mjx.kinematics(m, d))
            # Warp has no com_vel: each tracked body's cvel is the sum of cdof_j qvel_j over the dofs that
            # move it (all at the root's subtree COM), written into a full [nbody, 6] so that the tracked
            # bodies keep their ids
            cvel = jnp.zeros((m.nbody, 6)).at[jnp.asarray(self.bodies)].set(
                (self._mask[:, :, None] * (d.qvel[:, None] * d.cdof)).sum(1))  # a sum, not a TF32 matmul
            com_vel = com_velocities(cvel, d.xipos, d.subtree_com, self.bodies, self._roots)
            return d.qpos, d.qvel, d.act, d.qacc_warmstart, d.time, com_vel, bad

        return jax.vmap(world)(qpos, qvel, act, warm, time, ctrl)


class MujocoEngine(_FlatEngine):
    """C MuJoCo: ``mujoco.batch.Batch`` steps the worlds on host threads, inside the jitted program.

    A ``jax.pure_callback`` (stateless: state and controls in, next state out) loads each world's state
    into the batch, runs ``n_frames`` ``mj_step`` and the position and velocity stages of the new state,
    and copies the state and the tracked bodies' COM velocities back, in float64 inside and float32 in JAX.
    One batch of each size is kept per process (its calls are serialised). A world is ``unstable`` when its
    ``mjWARN_BADQPOS``, ``BADQVEL`` or ``BADQACC`` counter rose during the call; MuJoCo has reset that
    world already (and printed its warning).
    """

    def __init__(self, m: mujoco.MjModel, *, n_frames: int, bodies: Sequence[int], nthread: int = 0):
        super().__init__(m, n_frames=n_frames, bodies=bodies)
        self.nthread = nthread
        self._batches: dict[int, Any] = {}
        self._lock = threading.Lock()

    def _batch(self, worlds: int):
        from mujoco import batch as mjbatch

        if worlds not in self._batches:
            b = mjbatch.Batch(self.mj_model, nsim=worlds, nthread=self.nthread)
            # a derived field is copied out only after calls made once it is bound: bind them all first
            for field in ("qpos", "qvel", "act", "qacc_warmstart", "time", "ctrl", "cvel", "xipos", "subtree_com"):
                b.bind(field)
            self._batches[worlds] = b
        return self._batches[worlds]

    def _host(self, nstep: int, qpos, qvel, act, warm, time, ctrl):
        worlds = qpos.shape[0]
        with self._lock:
            b = self._batch(worlds)
            for field, value in (("qpos", qpos), ("qvel", qvel), ("act", act), ("qacc_warmstart", warm),
                                 ("time", time), ("ctrl", ctrl)):
                if value.size:
                    b.bind(field)[:] = np.asarray(value, np.float64).reshape(b.bind(field).shape)
            # each world's counters [W, mjNWARNING, (lastinfo, number)], zeroed: MuJoCo's reset of an unstable
            # world zeroes them and then counts that one warning, so a count does not accumulate
            b.warning[:] = 0
            if nstep:
                b.step(nstep=nstep, stage=mujoco.mjtStage.mjSTAGE_VEL)
            else:
                b.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
            com_vel = com_velocities(b.bind("cvel"), b.bind("xipos"), b.bind("subtree_com"), self.bodies, self._roots)
            out = [np.array(b.bind(f), np.float32).reshape(x.shape) for f, x in
                   (("qpos", qpos), ("qvel", qvel), ("act", act), ("qacc_warmstart", warm), ("time", time))]
            bad = (b.warning[:, UNSTABLE_WARNINGS, 1] > 0).any(axis=1).astype(np.float32)
        return (*out, com_vel.astype(np.float32), bad)

    def _flat(self, nstep, qpos, qvel, act, warm, time, ctrl):
        shapes = tuple(jax.ShapeDtypeStruct(x.shape, jnp.float32) for x in (qpos, qvel, act, warm, time))
        shapes += (jax.ShapeDtypeStruct((qpos.shape[0], len(self.bodies), 3), jnp.float32),
                   jax.ShapeDtypeStruct((qpos.shape[0],), jnp.float32))
        return jax.pure_callback(functools.partial(self._host, nstep), shapes, qpos, qvel, act, warm, time, ctrl)


def make_engine(name: str, m: mujoco.MjModel, *, n_frames: int, bodies: Sequence[int]) -> engines.Engine:
    """The engine ``name`` (as :func:`resolve` returns it: no ``auto``) for model ``m``, tracking ``bodies``'
    COM velocity."""
    return engines.get(name).build(m, n_frames=n_frames, bodies=bodies)
