"""The endoscope view: an offscreen render of the MuJoCo scene from one of its cameras, as JPEG.

MuJoCo renders through an OpenGL context; without a GPU that is Mesa's software rasteriser
(llvmpipe) behind EGL, or OSMesa. The context is made here, from ``mujoco.egl`` or ``mujoco.osmesa``,
rather than by ``mujoco.Renderer``: that one takes its platform from ``MUJOCO_GL`` once, when
``mujoco`` is first imported, so it would depend on which module of the process imported mujoco
first. The context is made by the first frame (in the follower's camera thread, never in the 1 kHz
loop), and each frame makes it current and releases it, since a context can be current in one
thread at a time: so frames, and ``close``, may come from any thread, one at a time.

What a frame of the PSM scene costs in software GL, 320×240, one rasteriser thread (CPU time):
~55 ms with MuJoCo's default 4096² shadow map, ~17 ms with its default 4× multisampling, ~5 ms
with neither, so both are off. llvmpipe is held to one thread (``LP_NUM_THREADS``, unless set):
by default it spreads a frame over every core, and on two cores that takes the one the 1 kHz
loop needs.
"""

from __future__ import annotations

import copy
import ctypes.util
import importlib
import io
import logging
import os
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from PIL import Image

# PyOpenGL says at INFO, on every start, that its optional C speed-ups are not installed
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)

# MUJOCO_GL picks a platform explicitly; otherwise the first whose library is installed
_GL_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}


class CameraError(RuntimeError):
    """No offscreen OpenGL on this machine, or a camera the model does not have."""


@dataclass(frozen=True)
class CameraSnapshot:
    """What the camera needs of the simulation, copied (cheaply) under the runner's lock."""

    qpos: np.ndarray
    mocap_pos: np.ndarray
    geom_rgba: np.ndarray  # the backend recolours the target geoms as the task goes on

    @classmethod
    def of(cls, data: mujoco.MjData, geom_rgba: np.ndarray) -> CameraSnapshot:
        return cls(qpos=data.qpos.copy(), mocap_pos=data.mocap_pos.copy(), geom_rgba=geom_rgba.copy())


def gl_platform() -> str:
    """The offscreen GL platform to use: ``MUJOCO_GL`` if it names one, else EGL, else OSMesa."""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested in _GL_LIBRARIES:
        return requested
    for platform, library in _GL_LIBRARIES.items():
        if ctypes.util.find_library(library):
            return platform
    raise CameraError(
        "no offscreen OpenGL: neither libEGL nor libOSMesa is installed; run scripts/setup.sh "
        "(as root it installs libegl1 and libegl-mesa0) or turn the camera off with -o camera_hz=0"
    )


class OffscreenCamera:
    """Renders ``model``'s camera ``camera`` into JPEG images of ``width_px`` × ``height_px``."""

    def __init__(
        self, model: mujoco.MjModel, *, camera: str, width_px: int, height_px: int, jpeg_quality: int
    ) -> None:
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            raise CameraError(f"the model has no camera {camera!r}")
        self.name = camera
        self.width_px = width_px
        self.height_px = height_px
        self.jpeg_quality = jpeg_quality
        # a copy, so that the render settings below never touch the physics model
        self._model = copy.copy(model)
        self._model.vis.global_.offwidth = max(width_px, self._model.vis.global_.offwidth)
        self._model.vis.global_.offheight = max(height_px, self._model.vis.global_.offheight)
        self._model.vis.quality.offsamples = 0
        self._data = mujoco.MjData(self._model)
        self._scene = mujoco.MjvScene(self._model, maxgeom=1000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._viewport = mujoco.MjrRect(0, 0, width_px, height_px)
        self._pixels = np.empty((height_px, width_px, 3), dtype=np.uint8)
        self._gl: Any = None
        self._context: mujoco.MjrContext | None = None

    def render_rgb(self, snapshot: CameraSnapshot) -> np.ndarray:
        """The image (height × width × 3, top row first); valid until the next call."""
        if self._gl is None:
            self._make_context()
        self._data.qpos[:] = snapshot.qpos
        self._data.mocap_pos[:] = snapshot.mocap_pos
        self._model.geom_rgba[:] = snapshot.geom_rgba
        mujoco.mj_forward(self._model, self._data)
        mujoco.mjv_updateScene(
            self._model,
            self._data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        with self._gl.as_current():
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
            mujoco.mjr_render(self._viewport, self._scene, self._context)
            mujoco.mjr_readPixels(self._pixels, None, self._viewport, self._context)
        return self._pixels[::-1]  # OpenGL's first row is the bottom one

    def render_jpeg(self, snapshot: CameraSnapshot) -> bytes:
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(self.render_rgb(snapshot))).save(
            buffer, format="JPEG", quality=self.jpeg_quality
        )
        return buffer.getvalue()

    def close(self) -> None:
        if self._gl is not None:
            if self._context is not None:
                with self._gl.as_current():
                    self._context.free()
            self._gl.free()
        self._gl = self._context = None

    def _make_context(self) -> None:
        platform = gl_platform()
        os.environ.setdefault("LP_NUM_THREADS", "1")  # read by Mesa when the first context is made
        try:
            module = importlib.import_module(f"mujoco.{platform}")
            self._gl = module.GLContext(self.width_px, self.height_px)
            with self._gl.as_current():
                self._context = mujoco.MjrContext(self._model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except Exception as exc:  # missing libraries, no device, a driver error: all mean no camera
            self.close()
            raise CameraError(
                f"cannot create an offscreen OpenGL context ({platform}): {exc}; "
                "set MUJOCO_GL=egl or osmesa, or turn the camera off with -o camera_hz=0"
            ) from None
