"""Videos of a policy: MuJoCo's renderer, headless, and imageio's writers.

:class:`FrameRenderer` draws a ``mujoco.MjData`` with MuJoCo's own renderer (``mjv_updateScene``,
``mjr_render``, ``mjr_readPixels``) into an offscreen buffer of an OpenGL context that needs no display:
EGL (a GPU's driver, or Mesa's software rasteriser on a CPU), else OSMesa. ``MUJOCO_GL=egl|osmesa|glfw``
picks one. Why not ``mujoco.Renderer``: it takes its context from ``MUJOCO_GL`` as it was when ``mujoco``
was first imported (GLFW, which needs a display, when unset), and this package imports ``mujoco`` long
before a video is asked for; the calls above are the ones ``mujoco.Renderer.render`` makes.

:func:`render_policy` steps the policy's task on C MuJoCo (:class:`olbo_jax.envs.host.HostEnv`, the
episode of ``olbo eval``'s episode ``seed``) with its mean action and writes the frames through imageio:
``.mp4`` with imageio-ffmpeg's bundled ffmpeg (H.264), ``.gif`` with Pillow. The ``render`` extra
installs both.
"""

from __future__ import annotations

import gc
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Iterator

import mujoco
import numpy as np

from olbo_jax import runlog

BACKENDS = ("egl", "osmesa")  # tried in this order where MUJOCO_GL names none
FORMATS = (".mp4", ".gif")
INSTALL_HINT = ("no OpenGL for headless rendering: install EGL (Debian/Ubuntu: apt-get install libegl1 "
                "libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6, then MUJOCO_GL=osmesa)")


class RenderUnavailable(RuntimeError):
    """No OpenGL context can be made here, or a writer is missing; the message says what to install."""


def open_context(width: int, height: int):
    """``(backend, context)``: a current OpenGL context of MuJoCo's ``mujoco.egl`` / ``mujoco.osmesa`` /
    ``mujoco.glfw`` (``MUJOCO_GL`` if it names one, else EGL then OSMesa).

    Raises :class:`RenderUnavailable` (one line: what each backend said, what to install) when none opens.
    """
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    order = (wanted,) if wanted in ("egl", "osmesa", "glfw") else BACKENDS
    failures = []
    # a context whose constructor failed prints a traceback from its __del__ (mujoco.osmesa's does): the
    # failure is reported below instead
    hook, sys.unraisablehook = sys.unraisablehook, lambda unraisable: None
    try:
        for name in order:
            platform = os.environ.get("PYOPENGL_PLATFORM")
            try:
                context = importlib.import_module(f"mujoco.{name}").GLContext(width, height)
                context.make_current()
                return name, context
            except Exception as err:  # a missing library surfaces as ImportError, OSError, AttributeError...
                text = str(err).strip().splitlines()
                failures.append(f"{name}: {text[0][:100] if text else type(err).__name__}")
                # mujoco.egl / mujoco.osmesa set PyOpenGL's platform on import: the next backend sets its own
                if platform is None:
                    os.environ.pop("PYOPENGL_PLATFORM", None)
            gc.collect()
    finally:
        sys.unraisablehook = hook
    raise RenderUnavailable(f"{INSTALL_HINT} ({'; '.join(failures)})")


class FrameRenderer:
    """``render(data) -> [height, width, 3]`` uint8 frames of ``model``, seen from its camera ``camera``
    (the tasks' ``track``, which follows the centre of mass) or, where it has none, a free camera.

    Shadows and reflections are off unless ``shadows``: on a CPU's software rasteriser (Mesa's llvmpipe)
    they take three quarters of a frame's time (benchmarks/RESULTS.md, Videos).
    """

    def __init__(self, model: mujoco.MjModel, width: int = 480, height: int = 360, *, camera: str = "track",
                 shadows: bool = False):
        limit = (model.vis.global_.offwidth, model.vis.global_.offheight)
        if not (0 < width <= limit[0] and 0 < height <= limit[1]):
            raise ValueError(f"frame size {width}x{height} outside the model's offscreen buffer, at most "
                             f"{limit[0]}x{limit[1]}")
        self.backend, self._context = open_context(width, height)
        self.model, self.width, self.height = model, int(width), int(height)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self._scene.flags[flag] = bool(shadows)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id >= 0:
            self._camera.type, self._camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cam_id
        else:
            mujoco.mjv_defaultFreeCamera(model, self._camera)
        self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """One frame of ``data`` (forwarded: body poses and cameras of its ``qpos``)."""
        if self._mjr is None:
            raise RuntimeError("render after close")
        self._context.make_current()
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        pixels = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(pixels, None, self._rect, self._mjr)
        return np.flipud(pixels)  # OpenGL's rows run bottom to top

    def close(self) -> None:
        if self._mjr is not None:
            self._context.make_current()
            self._mjr.free()
            self._mjr = None
            self._context.free()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def policy_frames(policy, *, seconds: float = 10.0, seed: int = 0, width: int = 480,
                  height: int = 360) -> Iterator[np.ndarray]:
    """The frames of ``policy`` (:class:`olbo_jax.policy_io.Policy`) acting with its mean action from the
    start state of episode ``seed``: the start, then one frame per env step, ``seconds / dt`` steps."""
    import jax

    from olbo_jax.envs.host import HostEnv

    env = HostEnv(policy.env)
    act = jax.jit(policy.act)
    steps = max(1, round(seconds / env.dt))
    obs = env.reset(seed)
    with FrameRenderer(env.env.mj_model, width, height) as renderer:
        yield renderer.render(env.mj_data())
        for _ in range(steps):
            obs, _ = env.step(np.asarray(act(obs)))
            yield renderer.render(env.mj_data())


def check_output(path: Path, *, overwrite: bool = False) -> Path:
    """Raises :class:`olbo_jax.runlog.RunDirError` unless ``path`` is a new ``.mp4`` or ``.gif`` in a
    writable folder (or ``overwrite``), and :class:`RenderUnavailable` when its writer is not installed."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise runlog.RunDirError(f"{path}: the video must end in {' or '.join(FORMATS)}")
    runlog.check_new_file(path, overwrite=overwrite)
    needed = ["imageio"] + (["imageio_ffmpeg"] if path.suffix.lower() == ".mp4" else ["PIL"])
    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise RenderUnavailable(f"writing {path.suffix} needs {', '.join(missing)}: pip install \"olbo_jax[render]\"")
    return path


def write_video(path: Path, frames, fps: float) -> Path:
    """Writes ``frames`` (``[H, W, 3]`` uint8 arrays) to ``path`` (``.mp4`` or ``.gif``) at ``fps``,
    atomically (:func:`olbo_jax.runlog.atomic_path`)."""
    import warnings

    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() == ".mp4":  # macro_block_size 1: any frame size, not only multiples of 16
        kwargs = dict(format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=1)
    else:
        kwargs = dict(format="GIF-PIL", duration=1000.0 / fps, loop=0)
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with subprocess, which JAX's fork hook warns about (an exec follows)
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        with runlog.atomic_path(path) as tmp, imageio.get_writer(tmp, **kwargs) as writer:
            for frame in frames:
                writer.append_data(frame)
    return path


def render_policy(policy, output: Path, *, seconds: float = 10.0, seed: int = 0, width: int = 480,
                  height: int = 360, overwrite: bool = False) -> Path:
    """A ``seconds``-long video of ``policy``'s mean action (:func:`policy_frames`) at the task's rate
    (``1 / dt`` frames a second: 20 on HalfCheetah, 25 on Swimmer), written to ``output``."""
    from olbo_jax.envs.host import HostEnv

    output = check_output(output, overwrite=overwrite)
    fps = 1.0 / HostEnv(policy.env).dt
    return write_video(output, policy_frames(policy, seconds=seconds, seed=seed, width=width, height=height), fps)
