"""Robot imagination (paper Sec. IV-A, Alg. 1 line 11): what would a candidate camera see?

The part's CAD model is rendered at the *current estimate* ``T_base_obj`` from a candidate
camera ``T_base_cam`` in an object-only scene (:class:`~activepose_envs.object_scene.ObjectScene`)
with the real camera's intrinsics, the table plane under it (the table top is ``z = 0`` of the
world frame, known from the workcell calibration) and, if configured, the same D435 depth
model as the real sensor.

Only the window of the image that the object-centred crop will cover is rendered (a
sub-window of the full camera, same pixel size, principal point shifted), so twelve
imagined views cost about as much as two full frames on the software renderer. Everything
an estimator or assessor reads (the depth, the mask, the crop) is identical to rendering the
full frame and cutting the window out of it.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from activepose_envs.camera import CameraIntrinsics
from activepose_envs.depth_noise import D435NoiseConfig
from activepose_envs.geometry import invert
from activepose_envs.object_scene import ObjectScene, ObjectSceneConfig
from activepose_envs.perception.crops import CROP_SIZE, object_crop
from activepose_envs.perception.protocol import Observation

CROP_MARGIN = 0.15  # object_crop's default margin: the window must contain the whole crop square


@dataclass
class ImaginedView:
    """One imagined view: the windowed observation, the assessor crop, and how long it took."""

    obs: Observation | None  # None when the estimate projects outside the image
    crop: NDArray[np.uint8] | None  # (224, 224, 3) object-centred RGB crop
    window: tuple[int, int, int, int]  # (u0, v0, width, height) in the full image
    mask_pixels: int
    render_ms: float
    reason: str = ""

    @property
    def visible(self) -> bool:
        return self.obs is not None


@dataclass(frozen=True)
class ImaginationConfig:
    """``noise``: apply the D435 depth model to imagined depth (seeded by the view itself, so
    the same view imagined twice is the same image). ``min_mask_pixels``: fewer visible object
    pixels than this counts as "not visible" (the estimator needs ~20)."""

    noise: bool = True
    noise_config: D435NoiseConfig = field(default_factory=D435NoiseConfig)
    min_mask_pixels: int = 20
    margin: float = CROP_MARGIN


class RobotImagination:
    """Imagined RGB-D + mask views of ``mesh`` at an estimated pose (see the module docstring).

    Args:
        mesh: the part's CAD mesh (metres, part frame).
        intrinsics: the real camera's intrinsics (full image).
        T_base_world: the world (table) frame in the sensing-arm base frame.
    """

    def __init__(self, mesh, intrinsics: CameraIntrinsics, T_base_world: NDArray,
                 config: ImaginationConfig = ImaginationConfig()):
        self.mesh = mesh
        self.intrinsics = intrinsics
        self.T_base_world = np.asarray(T_base_world, dtype=float)
        self.config = config
        self._corners = np.asarray(mesh.bounding_box.vertices, dtype=float)  # (8, 3) part frame
        self._scene = ObjectScene(mesh, ObjectSceneConfig(max_size=(intrinsics.width, intrinsics.height)))

    def window_for(self, T_cam_obj: NDArray) -> tuple[int, int, int, int] | None:
        """The crop square (mask bounding box + margin) clipped to the image, from the projected
        bounding box of the part; ``None`` if the part is behind the camera or off the image."""
        K = self.intrinsics
        p = (T_cam_obj[:3, :3] @ self._corners.T).T + T_cam_obj[:3, 3]
        if np.any(p[:, 2] <= 1e-3):
            return None
        uv = K.project(p)
        u0, v0 = uv.min(axis=0)
        u1, v1 = uv.max(axis=0)
        side = max(u1 - u0, v1 - v0) * (1 + 2 * self.config.margin + 0.1) + 4
        cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
        a0, b0 = int(np.floor(cu - side / 2)), int(np.floor(cv - side / 2))
        a1, b1 = int(np.ceil(cu + side / 2)), int(np.ceil(cv + side / 2))
        a0, b0, a1, b1 = max(0, a0), max(0, b0), min(K.width, a1), min(K.height, b1)
        if a1 - a0 < 2 or b1 - b0 < 2:
            return None
        return a0, b0, a1 - a0, b1 - b0

    def imagine(self, T_base_cam: NDArray, T_base_obj: NDArray) -> ImaginedView:
        """Render the part at ``T_base_obj`` seen from ``T_base_cam`` (both sensing base frame)."""
        t0 = time.perf_counter()
        T_cam_base = invert(T_base_cam)
        T_cam_obj = T_cam_base @ np.asarray(T_base_obj, dtype=float)
        win = self.window_for(T_cam_obj)
        if win is None:
            return ImaginedView(None, None, (0, 0, 0, 0), 0, (time.perf_counter() - t0) * 1e3,
                                "the estimated part is outside the candidate camera's image")
        u0, v0, w, h = win
        K = self.intrinsics
        Kw = CameraIntrinsics(w, h, K.fx, K.fy, K.cx - u0, K.cy - v0)
        rng = None
        noise = None
        if self.config.noise:
            noise = self.config.noise_config
            key = np.round(np.concatenate([T_cam_obj[:3].ravel(), [u0, v0, w, h]]), 6).tobytes()
            rng = np.random.default_rng(int.from_bytes(hashlib.sha1(key).digest()[:8], "little"))
        frame, mask = self._scene.render(T_cam_obj, Kw, T_cam_table=T_cam_base @ self.T_base_world,
                                         noise=noise, rng=rng)
        n = int(mask.sum())
        ms = (time.perf_counter() - t0) * 1e3
        if n < self.config.min_mask_pixels:
            return ImaginedView(None, None, win, n, ms, f"only {n} object pixels would be visible")
        obs = Observation(frame.rgb, frame.depth, mask, Kw)
        crop = object_crop(frame.rgb, mask, CROP_SIZE)
        return ImaginedView(obs, crop, win, n, (time.perf_counter() - t0) * 1e3)

    def depths(self, T_base_cam: NDArray, T_base_obj: NDArray, return_window: bool = False):
        """Noise-free depth images and masks ``(k, h, w)`` of the part at each of the poses
        ``T_base_obj`` ``(k, 4, 4)`` seen from ``T_base_cam``, all in one window (the union of the
        poses' crop squares), so pixel ``(u, v)`` is the same ray in every image: what the twin
        rule compares (:func:`~activepose_envs.resolvability.separable_pairs`). With
        ``return_window`` also the window ``(u0, v0, w, h)`` in the full image (to cut a real
        view's depth to the same pixels). ``None`` when no pose projects into the image."""
        T_cam_base = invert(np.asarray(T_base_cam, dtype=float))
        T_cam_obj = T_cam_base @ np.asarray(T_base_obj, dtype=float)
        wins = [w for w in (self.window_for(T) for T in T_cam_obj) if w is not None]
        if not wins:
            return None
        u0, v0 = min(w[0] for w in wins), min(w[1] for w in wins)
        u1, v1 = max(w[0] + w[2] for w in wins), max(w[1] + w[3] for w in wins)
        K = self.intrinsics
        Kw = CameraIntrinsics(u1 - u0, v1 - v0, K.fx, K.fy, K.cx - u0, K.cy - v0)
        T_cam_table = T_cam_base @ self.T_base_world
        zs, ms = [], []
        for T in T_cam_obj:
            frame, mask = self._scene.render(T, Kw, T_cam_table=T_cam_table, rgb=False)
            zs.append(frame.depth)
            ms.append(mask)
        if return_window:
            return np.stack(zs), np.stack(ms), (u0, v0, u1 - u0, v1 - v0)
        return np.stack(zs), np.stack(ms)

    def close(self) -> None:
        self._scene.close()


__all__ = ["ImaginationConfig", "ImaginedView", "RobotImagination"]
