"""Offscreen rendering: RGB (uint8), depth (float32 metres, 0 = no return) and masks.

The OpenGL backend is chosen automatically the first time this module is imported, unless
the user set ``MUJOCO_GL``: EGL first (GPU or Mesa llvmpipe), then OSMesa. MuJoCo reads
``MUJOCO_GL`` when it is imported, so import :mod:`activepose_envs` (or this module) before
``mujoco`` or set the variable yourself.

One :class:`Renderer` serves several cameras and resolutions. Colour and depth come from a
single pass (one ``mjr_render`` + one ``mjr_readPixels``); a segmentation pass is added only
when a mask or segmentation is requested, and it also yields depth.
"""

from __future__ import annotations

import ctypes.util
import os
from dataclasses import dataclass

#: System packages that provide each backend (Debian/Ubuntu names).
BACKEND_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 (or the NVIDIA driver's EGL)",
    "osmesa": "libosmesa6",
}


class RenderingUnavailableError(RuntimeError):
    """No offscreen OpenGL backend could be initialised."""


def _library_present(name: str) -> bool:
    return ctypes.util.find_library(name) is not None


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` if unset (egl, then osmesa) and return the backend in use."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen.lower()
    for backend, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if _library_present(lib):
            os.environ["MUJOCO_GL"] = backend
            if backend == "egl":
                os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
            return backend
    # Nothing found: leave EGL selected so the error below names its packages.
    os.environ["MUJOCO_GL"] = "egl"
    return "egl"


GL_BACKEND = select_gl_backend()

import mujoco  # noqa: E402  (after MUJOCO_GL is set)
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from .camera import CameraIntrinsics, camera_intrinsics, mujoco_camera_fields  # noqa: E402


@dataclass(frozen=True)
class RenderOptions:
    """Quality switches. Shadows and MSAA dominate software-rendering cost: off by default."""

    shadows: bool = False
    reflections: bool = False
    skybox: bool = False


@dataclass
class Frame:
    """One rendered view. Missing modalities are ``None``."""

    rgb: NDArray[np.uint8] | None = None  # (H, W, 3)
    depth: NDArray[np.float32] | None = None  # (H, W) metres along the optical axis, 0 = none
    segmentation: NDArray[np.int32] | None = None  # (H, W) geom id, -1 = background


def _make_gl_context(width: int, height: int):
    backend = os.environ.get("MUJOCO_GL", GL_BACKEND).lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend == "glfw":
            from mujoco.glfw import GLContext
        else:
            raise RenderingUnavailableError(
                f"MUJOCO_GL={backend!r} is not supported offscreen; use egl or osmesa"
            )
        ctx = GLContext(width, height)
        ctx.make_current()
        return ctx
    except RenderingUnavailableError:
        raise
    except Exception as e:  # the backends raise a variety of errors
        pkg = BACKEND_PACKAGES.get(backend, "an OpenGL driver")
        raise RenderingUnavailableError(
            f"Cannot create an offscreen OpenGL context with MUJOCO_GL={backend} ({type(e).__name__}: {e}). "
            f"Install the system packages {pkg}, e.g. `sudo apt-get install {pkg.split(' (')[0]}`, "
            "or set MUJOCO_GL=osmesa (needs libosmesa6)."
        ) from e


class Renderer:
    """Offscreen renderer for a compiled model.

    ``render(data, camera, width, height, rgb=True, depth=True, segmentation=False)`` renders
    a named or indexed camera at any resolution up to the model's offscreen buffer
    (``<visual><global offwidth offheight>``); ``intrinsics=`` renders it with given pinhole
    intrinsics instead of the camera's own frustum sampled at that size.
    """

    def __init__(self, model: mujoco.MjModel, options: RenderOptions = RenderOptions(), max_geom: int = 2000):
        self.model = model
        self.options = options
        self._max_w = int(model.vis.global_.offwidth)
        self._max_h = int(model.vis.global_.offheight)
        self._gl = _make_gl_context(self._max_w, self._max_h)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = options.shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = options.reflections
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = options.skybox
        self._base_flags = flags.copy()
        extent = model.stat.extent
        self._znear = np.float32(model.vis.map.znear * extent)
        self._zfar = np.float32(model.vis.map.zfar * extent)
        self._closed = False

    # ------------------------------------------------------------------ scene control
    def set_geom_group_visible(self, group: int, visible: bool) -> None:
        """Show or hide a geom group (MuJoCo's 0..5) in subsequent renders."""
        self._opt.geomgroup[group] = 1 if visible else 0

    def _camera_id(self, camera: int | str) -> int:
        if isinstance(camera, str):
            cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cid < 0:
                raise ValueError(f"camera {camera!r} does not exist in the model")
            return cid
        if not 0 <= camera < self.model.ncam:
            raise ValueError(f"camera id {camera} out of range [0, {self.model.ncam})")
        return int(camera)

    # ------------------------------------------------------------------ rendering
    def render(
        self,
        data: mujoco.MjData,
        camera: int | str,
        width: int,
        height: int,
        *,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = False,
        intrinsics: CameraIntrinsics | None = None,
    ) -> Frame:
        """Render one camera. Depth is z along the optical axis in metres (0 where nothing).

        ``intrinsics`` (of a ``width x height`` image): render the camera's pose with these
        pinhole intrinsics (e.g. :func:`activepose_envs.camera.d435_intrinsics` of a 16:9
        mode from a camera modelled at 640x480). Without it, or when they equal the camera's
        own at this size, the camera's frustum is used as it is in the model.
        """
        if self._closed:
            raise RuntimeError("render() called after close()")
        if width > self._max_w or height > self._max_h or width < 1 or height < 1:
            raise ValueError(
                f"image size {width}x{height} must be within the offscreen buffer {self._max_w}x{self._max_h} "
                "(the model's <visual><global offwidth/offheight>; build the model with a larger buffer)"
            )
        if intrinsics is not None and (intrinsics.width, intrinsics.height) != (width, height):
            raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} images, "
                             f"not the requested {width}x{height}")
        self._gl.make_current()
        cid = self._camera_id(camera)
        self._cam.fixedcamid = cid
        self._update_scene(data, cid, width, height, intrinsics)
        rect = mujoco.MjrRect(0, 0, width, height)
        out = Frame()
        depth_raw = np.empty((height, width), dtype=np.float32) if depth else None
        if rgb:
            buf = np.empty((height, width, 3), dtype=np.uint8)
            mujoco.mjr_render(rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(buf, depth_raw if (depth and not segmentation) else None, rect, self._ctx)
            out.rgb = np.ascontiguousarray(buf[::-1])
        if segmentation or (depth and not rgb):
            seg_rgb = np.empty((height, width, 3), dtype=np.uint8)
            flags = self._scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            try:
                mujoco.mjr_render(rect, self._scene, self._ctx)
                mujoco.mjr_readPixels(seg_rgb if segmentation else None, depth_raw, rect, self._ctx)
            finally:
                np.copyto(flags, self._base_flags)
            if segmentation:
                out.segmentation = self._decode_segmentation(seg_rgb[::-1])
        if depth:
            out.depth = self._linearise(depth_raw[::-1])
        return out

    def _update_scene(self, data: mujoco.MjData, cid: int, width: int, height: int,
                      intrinsics: CameraIntrinsics | None) -> None:
        m = self.model
        own = intrinsics is None or camera_intrinsics(m, cid, width, height).matches(intrinsics)
        if own:
            mujoco.mjv_updateScene(m, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            return
        # The frustum is read from the model while the scene is updated: swap the camera's
        # sensor and intrinsics for the requested ones, then restore them.
        saved = (m.cam_sensorsize[cid].copy(), m.cam_intrinsic[cid].copy())
        try:
            m.cam_sensorsize[cid], m.cam_intrinsic[cid] = mujoco_camera_fields(intrinsics)
            mujoco.mjv_updateScene(m, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        finally:
            m.cam_sensorsize[cid], m.cam_intrinsic[cid] = saved

    def _linearise(self, zbuf: NDArray[np.float32]) -> NDArray[np.float32]:
        # Reverse-Z perspective (mjDEPTH_ZEROFAR): z_ndc = 0 at the far plane.
        zn, zf = self._znear, self._zfar
        c = np.float32(-0.5) * (-(zf + zn) / (zf - zn)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * zf * zn) / (zf - zn))
        z64 = zbuf.astype(np.float64)
        lin = d / (z64 + c)
        lin[zbuf <= 0.0] = 0.0  # background: no return
        lin[lin >= zf * 0.999] = 0.0
        return np.ascontiguousarray(lin, dtype=np.float32)

    def _decode_segmentation(self, seg_rgb: NDArray[np.uint8]) -> NDArray[np.int32]:
        ids = seg_rgb[..., 0].astype(np.int32) | (seg_rgb[..., 1].astype(np.int32) << 8) | (
            seg_rgb[..., 2].astype(np.int32) << 16
        )
        n = self._scene.ngeom
        lut = np.full(n + 1, -1, dtype=np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(ids, 0, n)]

    def close(self) -> None:
        """Free the GL context. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._gl.make_current()
            self._ctx.free()
        finally:
            self._gl.free()

    def __del__(self):  # pragma: no cover - best effort at interpreter shutdown
        try:
            self.close()
        except Exception:
            pass


def mask_from_segmentation(segmentation: NDArray[np.int32], geom_ids: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Boolean mask of pixels that show any of ``geom_ids``."""
    return np.isin(segmentation, geom_ids)
