"""Offscreen videos of a rollout: the robot plus a translucent ghost of the reference, to mp4.

Headless OpenGL: EGL (works here, Mesa's EGL) or OSMesa, chosen by `MUJOCO_GL` (egl | osmesa) or tried in
that order. The GL context is created directly (mujoco.egl / mujoco.osmesa), so rendering works whatever
`MUJOCO_GL` was when mujoco was first imported. Without a working backend `render_rollout` raises
`RenderingUnavailable` naming what was tried and how to fix it. mp4 encoding by imageio-ffmpeg (libx264).
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

import mujoco
import numpy as np

from eval.observe import FRAME

GHOST_RGBA = (0.25, 0.6, 1.0, 0.3)


class RenderingUnavailable(RuntimeError):
    """No headless OpenGL backend could be started."""


def _context(backend: str, width: int, height: int) -> Any:
    if backend == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        from mujoco.osmesa import GLContext
    else:
        raise ValueError(f"unknown GL backend {backend!r} (egl | osmesa)")
    ctx = GLContext(width, height)
    ctx.make_current()
    return ctx


def open_context(width: int, height: int, backend: str | None = None) -> tuple[Any, str]:
    """(GL context made current, backend name); raises RenderingUnavailable when none works."""
    env = os.environ.get("MUJOCO_GL", "").lower()
    tried = [backend] if backend else ([env] if env in ("egl", "osmesa") else ["egl", "osmesa"])
    errors = []
    for b in tried:
        try:
            return _context(b, width, height), b
        except Exception as e:  # noqa: BLE001 - any failure means this backend is unusable here
            errors.append(f"{b}: {type(e).__name__}: {e}")
    raise RenderingUnavailable(
        "offscreen rendering needs a headless OpenGL backend; tried " + "; ".join(errors)
        + ". Install Mesa's EGL (libegl1) or OSMesa (libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa.")


class OffscreenRenderer:
    """A minimal offscreen renderer (scene + tracking camera + pixel readback) with a ghost overlay."""

    def __init__(self, model: mujoco.MjModel, width: int = 480, height: int = 360,
                 backend: str | None = None):
        width = min(width, model.vis.global_.offwidth)
        height = min(height, model.vis.global_.offheight)
        self.model, self.width, self.height = model, width, height
        self.ctx, self.backend = open_context(width, height, backend)
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.scene = mujoco.MjvScene(model, maxgeom=4000)
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[3] = 1  # the collision primitives complete the sparse visual geoms (arms, head)
        self.pert = mujoco.MjvPerturb()
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.cam.trackbodyid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
        self.cam.distance, self.cam.elevation, self.cam.azimuth = 3.2, -15.0, 135.0
        self.viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), np.uint8)

    def render(self, data: mujoco.MjData, ghost: mujoco.MjData | None = None,
               ghost_rgba: tuple[float, ...] = GHOST_RGBA) -> np.ndarray:
        mujoco.mjv_updateScene(self.model, data, self.opt, self.pert, self.cam, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        if ghost is not None:
            n0 = self.scene.ngeom
            mujoco.mjv_addGeoms(self.model, ghost, self.opt, self.pert, mujoco.mjtCatBit.mjCAT_DYNAMIC,
                                self.scene)
            for i in range(n0, self.scene.ngeom):
                self.scene.geoms[i].rgba[:] = ghost_rgba
        mujoco.mjr_render(self.viewport, self.scene, self.con)
        mujoco.mjr_readPixels(self._rgb, None, self.viewport, self.con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        self.con.free()
        self.ctx.free()


def render_rollout(model: mujoco.MjModel, qpos: np.ndarray, clip: Any, path: str | pathlib.Path,
                   width: int = 480, height: int = 360, backend: str | None = None) -> pathlib.Path:
    """Write an mp4 of a rollout (`qpos` (T, nq), one row per control step) with the clip's reference as
    a translucent ghost, at the clip's frame rate."""
    import warnings

    import imageio.v2 as imageio

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ref_qpos = FRAME.unpack(clip.frames)["qpos"]
    r = OffscreenRenderer(model, width, height, backend)
    d, g = mujoco.MjData(model), mujoco.MjData(model)
    try:
        with warnings.catch_warnings():
            # imageio-ffmpeg starts ffmpeg with fork+exec; JAX's warning about fork does not apply to exec
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            with imageio.get_writer(path, fps=clip.fps, codec="libx264", macro_block_size=8,
                                    ffmpeg_log_level="error") as w:
                for t in range(len(qpos)):
                    d.qpos[:] = qpos[t]
                    g.qpos[:] = ref_qpos[min(t, len(ref_qpos) - 1)]
                    mujoco.mj_kinematics(model, d)
                    mujoco.mj_kinematics(model, g)
                    w.append_data(r.render(d, g))
    finally:
        r.close()
    return path
