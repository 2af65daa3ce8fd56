"""Offscreen video of one docking episode from its qpos sequence (SPEC.md §9).

    frames(env, qpos_seq) -> (N, H, W, 3) uint8
    render_episode(env, qpos_seq, "episode.mp4") -> path written (".gif" when no ffmpeg)

Kinematics come from `mujoco.mj_forward` on CPU, so rendering never touches MJX.

GL: MuJoCo fixes its GL backend when `mujoco` is first imported, from MUJOCO_GL, and dockjax
imports mujoco long before anyone renders; so instead of relying on that choice we probe a
backend here (MUJOCO_GL if set, else EGL, then OSMesa) and hand its context to the Renderer.
Debian packages: `libegl1` (EGL), `libosmesa6` (OSMesa).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import importlib
import os
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

# B approaches A along +y from -y. An azimuth of 30 degrees looks mostly across that axis
# from behind B's side, so the gap between probe and barrel shows in profile while B stays
# in front of A; 2.3 m keeps a 1.5 m start separation in frame.
DEFAULT_AZIMUTH = 30.0
DEFAULT_ELEVATION = -12.0
DEFAULT_DISTANCE = 2.3

_HEADLESS = ("egl", "osmesa")


class RenderUnavailable(RuntimeError):
    """No offscreen OpenGL context could be made; the message says what was tried."""


def _candidates() -> tuple[str, ...]:
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    return (chosen,) if chosen else _HEADLESS


def _context_class(backend: str):
    # PyOpenGL binds one platform per process; mujoco.egl / mujoco.osmesa raise ImportError
    # when another was bound first, which we report as that backend being unavailable.
    if backend not in _HEADLESS + ("glfw",):
        raise RenderUnavailable(f"MUJOCO_GL={backend!r} is not an offscreen backend dockjax can use")
    return importlib.import_module(f"mujoco.{backend}").GLContext


@functools.cache
def gl_backend() -> tuple[str, Any]:
    """The first backend that can make a context: (name, GLContext class). Cached: probing
    costs a context, and the answer cannot change within a process."""
    errors = []
    for backend in _candidates():
        try:
            cls = _context_class(backend)
            ctx = cls(8, 8)
            ctx.make_current()
            ctx.free()
            return backend, cls
        except Exception as e:  # noqa: BLE001 - any failure means "try the next backend"
            errors.append(f"{backend}: {type(e).__name__}: {e}")
    raise RenderUnavailable(
        "no offscreen OpenGL context could be created ("
        + "; ".join(errors)
        + "). Install libegl1 (EGL) or libosmesa6 (OSMesa), or set MUJOCO_GL."
    )


@contextlib.contextmanager
def _renderer(model: mujoco.MjModel, width: int, height: int):
    _, cls = gl_backend()
    gl_module = importlib.import_module("mujoco.rendering.classic.gl_context")
    # The Renderer builds whatever context mujoco picked at import (GLFW when MUJOCO_GL was
    # unset, which fails headless); point it at the probed class for its construction only.
    saved = getattr(gl_module, "GLContext", None)
    gl_module.GLContext = cls
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    finally:
        gl_module.GLContext = saved
    try:
        yield renderer
    finally:
        renderer.close()


def _model_of(env_or_model) -> mujoco.MjModel:
    return env_or_model if isinstance(env_or_model, mujoco.MjModel) else env_or_model.mj_model


def _sized_model(model: mujoco.MjModel, width: int, height: int) -> mujoco.MjModel:
    # The offscreen buffer caps the image size; enlarge it on a copy, never on the env's model.
    vis = model.vis.global_
    if width <= vis.offwidth and height <= vis.offheight:
        return model
    model = copy.deepcopy(model)
    model.vis.global_.offwidth = max(width, vis.offwidth)
    model.vis.global_.offheight = max(height, vis.offheight)
    return model


def default_stride(env, fps: int) -> int:
    """Control steps per frame so that the video plays in real time."""
    dt = float(getattr(env, "dt", 0.005))
    return max(1, int(round(1.0 / (fps * dt))))


def camera(qpos: np.ndarray, azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION,
           distance: float = DEFAULT_DISTANCE) -> mujoco.MjvCamera:
    """A free camera aimed midway between A (qpos[0:3]) and B (qpos[7:10])."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = 0.5 * (qpos[0:3] + qpos[7:10])
    cam.azimuth, cam.elevation, cam.distance = azimuth, elevation, distance
    return cam


def frames(
    env,
    qpos_seq: np.ndarray,
    width: int = 640,
    height: int = 480,
    stride: int = 1,
    azimuth: float = DEFAULT_AZIMUTH,
    elevation: float = DEFAULT_ELEVATION,
    distance: float = DEFAULT_DISTANCE,
) -> np.ndarray:
    """Render every `stride`-th row of `qpos_seq` (T, nq): (N, height, width, 3) uint8.

    `env` is a DockingEnv or an MjModel. The camera follows the midpoint of the pair so
    both stay in frame wherever B starts; raises RenderUnavailable without a GL context.
    """
    model = _model_of(env)
    qpos_seq = np.asarray(qpos_seq, np.float64)
    if qpos_seq.ndim != 2 or qpos_seq.shape[1] != model.nq:
        raise ValueError(f"qpos_seq must be (T, {model.nq}); got {qpos_seq.shape}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1; got {stride}")
    model = _sized_model(model, width, height)
    data = mujoco.MjData(model)
    out = []
    with _renderer(model, width, height) as renderer:
        for qpos in qpos_seq[::stride]:
            data.qpos[:] = qpos
            data.qvel[:] = 0.0
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera(qpos, azimuth, elevation, distance))
            out.append(renderer.render().copy())  # render() reuses its buffer
    return np.stack(out).astype(np.uint8)


def _ffmpeg_writer():
    """imageio's ffmpeg writer when both imageio and its ffmpeg binary are present."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 - missing package or binary: fall back to GIF
        return None
    return imageio


def write_video(images: np.ndarray, path: str | os.PathLike, fps: int = 30) -> str:
    """MP4 through imageio-ffmpeg when available, else an animated GIF through Pillow (the
    suffix becomes .gif). Returns the path actually written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio = _ffmpeg_writer() if path.suffix.lower() != ".gif" else None
    if imageio is not None:
        path = path.with_suffix(".mp4")
        # yuv420p needs even sizes and is what players expect; macro_block_size=1 keeps ours.
        imageio.mimwrite(path, list(images), fps=fps, codec="libx264", macro_block_size=1,
                         ffmpeg_params=["-pix_fmt", "yuv420p"])
        return str(path)
    from PIL import Image

    path = path.with_suffix(".gif")
    pil = [Image.fromarray(f) for f in images]
    pil[0].save(path, save_all=True, append_images=pil[1:], loop=0,
                duration=max(1, int(round(1000 / fps))), optimize=False)
    return str(path)


def render_episode(
    env,
    qpos_seq: np.ndarray,
    path: str | os.PathLike,
    fps: int = 30,
    width: int = 640,
    height: int = 480,
    stride: int | None = None,
    **camera_kw,
) -> str:
    """Render an episode's qpos (T, 14) to a video; `stride` defaults to real time at `fps`.
    Returns the path written (.mp4, or .gif without ffmpeg)."""
    stride = default_stride(env, fps) if stride is None else stride
    images = frames(env, qpos_seq, width=width, height=height, stride=stride, **camera_kw)
    return write_video(images, path, fps=fps)
