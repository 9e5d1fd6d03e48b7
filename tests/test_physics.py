"""The physics engines against C MuJoCo's ``mj_step`` and against each other.

The ``warp`` cases need a CUDA device and warp-lang and skip elsewhere (their outcome on a GPU is in
benchmarks/RESULTS.md); the ``mujoco`` ones and the engine plumbing run everywhere. ``WarpEngine`` with
``impl="jax"`` runs the Warp engine's code (one flat batch of worlds, the COM velocity from ``cdof``) on
MJX's JAX implementation, which is how a CPU checks it.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from olbo_jax import engines, envs, rollout, sweep
from olbo_jax.config import Config, ConfigError, help_text, make_config
from olbo_jax.envs import physics

from conftest import compiled_env
from helpers import olbo

WARP = physics.warp_unavailable()
needs_warp = pytest.mark.skipif(WARP is not None, reason=f"MJX's Warp implementation cannot run here: {WARP}")
ENGINES = ["jax", "mujoco", pytest.param("warp", marks=[needs_warp, pytest.mark.gpu])]


def _rel_err(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(x - ref)) / max(np.max(np.abs(ref)), 1e-6))


def _env(name: str, engine: str):
    """``(env, jitted reset, jitted step)``, built once per test process (conftest's ``compiled_env``)."""
    case = compiled_env(name, engine)
    return case.env, case.reset, case.step


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("name", envs.names())
def test_step_matches_mj_step_along_random_trajectory(name, engine):
    """From the engine's state, ``n_frames`` of ``mujoco.mj_step`` land where one env step lands (1e-4
    relative), and the observed COM velocity and reward are rllab's ``get_body_comvel("torso")[0]``'s."""
    env, reset, step = _env(name, engine)
    m = env.mj_model
    d = mujoco.MjData(m)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    rng = np.random.default_rng(0)
    state = reset(jax.random.PRNGKey(2))
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    for _ in range(25):
        a = rng.uniform(-1, 1, env.action_size).astype(np.float32)
        d.qpos[:] = np.asarray(state.pipeline_state.qpos)
        d.qvel[:] = np.asarray(state.pipeline_state.qvel)
        d.qacc_warmstart[:] = np.asarray(state.pipeline_state.qacc_warmstart)
        d.ctrl[:] = lo + (a + 1) / 2 * (hi - lo)
        for _ in range(env.n_frames):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, torso, vel, 0)
        nxt = step(state, jnp.asarray(a))
        assert _rel_err(nxt.pipeline_state.qpos, d.qpos) < 1e-4
        assert _rel_err(nxt.pipeline_state.qvel, d.qvel) < 1e-4
        assert abs(float(nxt.obs[env.velocity_index]) - vel[3]) < 1e-4 * max(1.0, abs(vel[3]))
        assert float(nxt.reward) == pytest.approx(vel[3] - env.ctrl_cost * float(np.sum(a**2)), rel=1e-4, abs=1e-4)
        state = nxt


@pytest.mark.parametrize("engine", ENGINES[1:])
def test_runs_and_episodes_step_as_one_batch_of_worlds(engine):
    """``vmap`` over runs of a rollout that ``vmap``s over episodes: every world lands where it lands
    stepped alone (to 1e-4: Warp's reductions round differently in batches of other sizes), and the engine
    ran them as one flat batch (one ``mujoco.batch`` of all 6 worlds)."""
    env, _, step = _env("halfcheetah", engine)

    def policy(params, obs, key):
        return jnp.tanh(obs[..., : env.action_size] * params)

    collect = jax.jit(jax.vmap(lambda p, k: rollout.collect(env, policy, p, k, num_episodes=3, episode_length=4)))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    params = jnp.asarray([0.5, -0.5])
    batch = collect(params, keys)
    assert batch.obs.shape == (2, 3, 4, env.observation_size)
    if engine == "mujoco":
        assert 6 in env.engine._batches  # the flat batch of 2 runs x 3 episodes
    # each world stepped alone from the same start, with the same actions
    starts = jax.vmap(lambda k: jax.vmap(env.reset)(jax.random.split(jax.random.split(k)[0], 3)))(keys)
    for r in range(2):
        for e in range(3):
            s = jax.tree_util.tree_map(lambda x: x[r, e], starts)
            for t in range(4):
                s = step(s, batch.action[r, e, t])
                np.testing.assert_allclose(np.asarray(s.obs), np.asarray(batch.next_obs[r, e, t]), rtol=1e-4, atol=1e-4)


def test_flat_engine_code_matches_the_jax_engine_on_mjx():
    """The Warp engine's own code (flat batch, state kept as qpos/qvel/act/warm start, COM velocity summed
    from ``cdof``) on MJX's JAX implementation gives the JAX engine's observations."""
    ref, _, ref_step = _env("swimmer", "jax")
    flat = physics.WarpEngine(ref.mj_model, n_frames=ref.n_frames, bodies=ref.engine.bodies, impl="jax")
    qpos = jnp.asarray(ref.mj_model.qpos0 + 0.1 * np.random.default_rng(0).standard_normal((3, ref.mj_model.nq)), jnp.float32)
    qvel = jnp.asarray(np.random.default_rng(1).standard_normal((3, ref.mj_model.nv)), jnp.float32)
    ctrl = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (3, ref.mj_model.nu)), jnp.float32)
    s_ref, k_ref = jax.jit(jax.vmap(ref.engine.reset))(qpos, qvel)
    s_flat, k_flat = jax.jit(jax.vmap(flat.reset))(qpos, qvel)
    np.testing.assert_allclose(np.asarray(k_flat.com_vel), np.asarray(k_ref.com_vel), rtol=1e-5, atol=1e-6)
    step = jax.jit(jax.vmap(flat.step))
    s_ref, k_ref = jax.jit(jax.vmap(ref.engine.step))(s_ref, ctrl)
    s_flat, k_flat = step(s_flat, ctrl)
    for a, b in zip(k_flat, k_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_mujoco_engine_agrees_with_the_jax_engine_on_the_same_transitions():
    """One env step from the same states and actions: C MuJoCo and MJX's JAX implementation agree to the
    accuracy the JAX engine has against ``mj_step`` (its own test: 1e-4)."""
    jx, jreset, jstep = _env("halfcheetah", "jax")
    mj, _, mstep = _env("halfcheetah", "mujoco")
    state = jreset(jax.random.PRNGKey(3))
    rng = np.random.default_rng(4)
    for _ in range(10):
        a = jnp.asarray(rng.uniform(-1, 1, jx.action_size), jnp.float32)
        ps = state.pipeline_state
        zero = jnp.zeros_like
        mstate = state.replace(pipeline_state=physics.PhysicsState(ps.qpos, ps.qvel, ps.act, zero(ps.qvel), ps.time))
        nj, nm = jstep(state, a), mstep(mstate, a)
        assert _rel_err(nm.obs, nj.obs) < 1e-4
        assert float(nm.reward) == pytest.approx(float(nj.reward), rel=1e-4, abs=1e-4)
        state = nj


def test_contact_bounds_hold_along_random_trajectories():
    """Warp's buffers are sized by ``contact_bounds``: C MuJoCo never finds more contacts or rows."""
    m = envs.load_brax_model("half_cheetah.xml")
    ncon, nefc = physics.contact_bounds(m)
    assert (ncon, nefc) == (10, 46)  # 5 capsules collide with the plane, 2 contacts of 4 rows each; 6 limits
    assert physics.contact_bounds(envs.load_brax_model("swimmer.xml")) == (0, 2)  # nothing collides
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    worst = (0, 0)
    for _ in range(20):
        mujoco.mj_resetData(m, d)
        d.qpos[1] = -0.3  # dropped into the floor
        for _ in range(100):
            d.ctrl[:] = rng.uniform(-1, 1, m.nu)
            mujoco.mj_step(m, d)
            worst = max(worst[0], d.ncon), max(worst[1], d.nefc)
    assert 0 < worst[0] <= ncon and worst[1] <= nefc


def test_auto_resolves_to_an_engine_that_runs_here():
    assert physics.resolve("auto") == ("warp" if WARP is None else "mujoco")
    assert physics.resolve("jax") == "jax" and physics.resolve("mujoco") == "mujoco"
    with pytest.raises(physics.PhysicsUnavailable, match="unknown engine 'bullet'"):
        physics.resolve("bullet")
    config = make_config("swimmer", "l1-mb-trpo", "smoke")
    assert config.physics == physics.resolve("auto")  # config.json names the engine that ran
    assert make_config("swimmer", "l1-mb-trpo", "smoke", physics="jax").physics == "jax"
    # a run folder from before the choice existed ran MJX's JAX engine, and resumes on it
    saved = config.to_json()
    del saved["physics"]
    assert Config.from_json(saved).physics == "jax"


def test_the_registry_is_the_one_list_of_engines():
    """``--physics``'s choices, ``auto``'s pick, the help and the compiler options are read off
    :mod:`olbo_jax.engines`, and every registered engine has its cases in this file."""
    assert physics.ENGINES == envs.ENGINES == ("auto", *engines.names())
    assert {p if isinstance(p, str) else p.values[0] for p in ENGINES} == set(engines.names())
    assert all(f"{name} (" in help_text("physics") for name in physics.ENGINES)
    assert physics.resolve("auto") == next(n for n in engines.names() if engines.get(n).unavailable() is None)
    assert physics.warp_unavailable is engines.get("warp").unavailable
    assert sweep.compiler_options(type("Env", (), {"physics": "warp"})()) == {"xla_gpu_graph_min_graph_size": 1}
    assert sweep.compiler_options(type("Env", (), {"physics": "mujoco"})()) is None
    assert sweep.compiler_options(object()) is None  # an env without an engine (tests' PointMass)
    env, _, _ = _env("swimmer", "mujoco")
    assert type(env.engine) is physics.MujocoEngine and env.physics == "mujoco"
    with pytest.raises(physics.PhysicsUnavailable, match="resolve it first"):
        physics.make_engine("auto", env.mj_model, n_frames=1, bodies=[])  # resolved before, never here


@pytest.mark.skipif(WARP is None, reason="Warp runs here")
def test_warp_where_it_cannot_run_is_one_line_and_exit_2(tmp_path):
    with pytest.raises(ConfigError, match="warp cannot run here"):
        make_config("swimmer", "l1-mb-trpo", "smoke", physics="warp")
    for bad in ("warp", "bullet"):
        out = tmp_path / bad
        res = olbo("train", "--env", "swimmer", "--preset", "smoke", "--physics", bad, "--out", str(out), timeout=120)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "physics" in res.stderr, res.stderr
        assert not out.exists()  # nothing written
    res = olbo("rollout", "--env", "swimmer", "--physics", "warp", timeout=120)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


# --- unstable physics: seen alike on every engine ----------------------------------------------------------


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("bad", [np.nan, 1e30])
def test_unstable_physics_is_flagged_and_restarts_the_world_on_every_engine(engine, bad):
    """A step from a state with a NaN or a huge velocity: every engine flags it (C MuJoCo through its
    ``mjWARN_BADQVEL`` counter, JAX and Warp through the same check of the new state), and the world
    restarts from the model's initial pose, so the observation and reward stay finite; the next step is
    sound again."""
    env, reset, step = _env("halfcheetah", engine)
    state = reset(jax.random.PRNGKey(0))
    action = jnp.zeros((env.action_size,))
    assert float(state.metrics["physics_unstable"]) == 0.0
    assert float(step(state, action).metrics["physics_unstable"]) == 0.0
    ps = state.pipeline_state
    broken = state.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[0].set(bad)))
    nxt = step(broken, action)
    assert float(nxt.metrics["physics_unstable"]) == 1.0
    assert np.isfinite(np.asarray(nxt.obs)).all() and np.isfinite(float(nxt.reward))
    # at rest at qpos0, give or take the few substeps C MuJoCo takes after its reset (it resets at the first)
    np.testing.assert_allclose(np.asarray(nxt.pipeline_state.qpos), env.mj_model.qpos0, atol=0.05)
    assert float(step(nxt, action).metrics["physics_unstable"]) == 0.0


class _Exploding(envs.Swimmer):
    """Swimmer whose motors are a billion times stronger: its first pushed step fails MuJoCo's checks."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.mj_model.actuator_gear[:, 0] *= 1e9


def test_a_run_whose_physics_explodes_stops_or_is_masked_like_a_nan(tmp_path, capsys):
    """Unstable physics in real episodes counts into ``physics_unstable`` and fails the run as a NaN does:
    exit 3 naming seed, stage and physics with nothing of the bad stage written, or ``mask``."""
    from olbo_jax import train

    envs.register("exploding-swimmer", _Exploding, overwrite=True)
    config = make_config("exploding-swimmer", "l1-mb-trpo", "smoke", seeds=(0,), stages=1, physics="mujoco")
    assert train.train(config, tmp_path / "stop", progress=False) == train.EXIT_NONFINITE
    line = [l for l in capsys.readouterr().err.splitlines() if "unstable" in l][0]
    assert "seed 0" in line and "stage 0" in line and "physics" in line, line
    assert not (tmp_path / "stop" / "metrics.jsonl").read_text().strip()
    assert train.train(config, tmp_path / "mask", progress=False, on_nonfinite="mask") == train.EXIT_OK
    (row,) = [json.loads(l) for l in (tmp_path / "mask" / "metrics.jsonl").read_text().splitlines()]
    assert row["failed"] and row["physics_unstable"] > 0


def test_the_gymnasium_env_flags_unstable_physics_as_the_engines_do():
    """The Python loop of olbo_jax.gym (C MuJoCo's mj_step on one MjData) sees the failure the engines see:
    ``info["physics_unstable"]``, the world restarted at rest, a finite observation, then sound steps."""
    import gymnasium

    import olbo_jax.gym  # noqa: F401  (registers the ids)

    gym_env = gymnasium.make("olbo_jax/HalfCheetah-v0")
    gym_env.reset(seed=0)
    action = np.zeros(gym_env.action_space.shape, np.float32)
    assert gym_env.step(action)[4]["physics_unstable"] is False
    task = gym_env.unwrapped.task
    task._data.qvel[0] = 1e30
    obs, reward, *_, info = gym_env.step(action)
    assert info["physics_unstable"] is True and np.isfinite(obs).all() and np.isfinite(reward)
    np.testing.assert_allclose(task._data.qpos, task.env.mj_model.qpos0, atol=0.05)
    assert gym_env.step(action)[4]["physics_unstable"] is False
