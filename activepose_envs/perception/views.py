"""Synthetic labelled views of a part for calibration, tests and benchmarks.

:class:`ViewSampler` puts the part on a table in one of its stable resting poses
(trimesh's quasi-static stable poses, drawn by probability) with a random yaw, and
places a camera on the upper hemisphere around it (area-uniform elevation in
``elevation_deg``, uniform azimuth, standoff in ``standoff_m``, a random roll about the
optical axis and a small random offset of the look-at point so the part is not always
centred).  Each view is rendered with :class:`~activepose_envs.object_scene.ObjectScene`
(with the D435 depth model unless ``noise=None``) and, where the part has a twin,
labelled **feature visible** when the noise-free depth renders of part and twin at the
same pose differ by more than ``FEATURE_DEPTH_TOL`` (2 mm) on at least
``FEATURE_MIN_FRACTION`` (1 %) of the part's mask and at least ``FEATURE_MIN_PIXELS``
(10) pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..camera import D435_COLOR_640x480, CameraIntrinsics
from ..depth_noise import D435NoiseConfig, apply_d435_noise
from ..geometry import axis_angle_to_matrix, invert, look_at, make_pose
from ..object_scene import ObjectScene
from ..objects import Part
from ..objects import StablePoses
from .protocol import Observation

FEATURE_DEPTH_TOL = 0.002  # m
FEATURE_MIN_FRACTION = 0.01
FEATURE_MIN_PIXELS = 10


@dataclass
class SyntheticView:
    """A rendered view with its ground truth.

    Attributes:
        obs: the observation (noisy depth unless the sampler has ``noise=None``).
        T_cam_obj: the true pose.
        feature_visible: the twin rule of the module docstring; ``None`` without a twin.
        feature_pixels: pixels where part and twin depth differ by > 2 mm (0 without twin).
        mask_pixels: object pixels in the view.
        view_dir_rest: unit vector from the part to the camera in the part's *resting*
            frame (world axes with the yaw removed), for hemisphere plots.
        stable_index: which stable pose the part rests in.
        standoff: camera distance to the part's centre (m).
        T_cam_table: the table-top frame in the camera frame (``None``: rendered without a
            table), kept so that :meth:`ViewSampler.redraw_noise` can render the same view again.
    """

    obs: Observation
    T_cam_obj: NDArray[np.float64]
    feature_visible: bool | None
    feature_pixels: int
    mask_pixels: int
    view_dir_rest: NDArray[np.float64]
    stable_index: int
    standoff: float
    T_cam_table: NDArray[np.float64] | None = None


class ViewSampler:
    """Draw labelled random views of ``part`` (see the module docstring).

    Use as a context manager or call :meth:`close` to free the renderers.
    """

    def __init__(
        self,
        part: Part,
        intrinsics: CameraIntrinsics = D435_COLOR_640x480,
        *,
        standoff_m: tuple[float, float] = (0.3, 0.5),
        elevation_deg: tuple[float, float] = (10.0, 85.0),
        target_jitter_m: float = 0.015,
        noise: D435NoiseConfig | None = D435NoiseConfig(),
        max_stable_poses: int = 6,
    ) -> None:
        self.part = part
        self.intrinsics = intrinsics
        self.standoff_m = standoff_m
        self.elevation_deg = elevation_deg
        self.target_jitter_m = float(target_jitter_m)
        self.noise = noise
        self.stable = StablePoses.of(part.mesh, max_poses=max_stable_poses)
        size = (max(640, intrinsics.width), max(480, intrinsics.height))
        from ..object_scene import ObjectSceneConfig

        self._scene = ObjectScene(part.mesh, ObjectSceneConfig(max_size=size))
        self._twin = ObjectScene(part.twin, ObjectSceneConfig(max_size=size)) if part.twin is not None else None

    def __enter__(self) -> "ViewSampler":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._scene.close()
        if self._twin is not None:
            self._twin.close()

    def sample(self, rng: np.random.Generator) -> SyntheticView:
        """One random view (resting pose, yaw, camera direction, standoff, roll, aim offset)."""
        i = int(rng.choice(len(self.stable.probs), p=self.stable.probs))
        yaw = float(np.degrees(rng.uniform(-np.pi, np.pi)))
        s0, s1 = np.sin(np.radians(self.elevation_deg))
        el = float(np.degrees(np.arcsin(rng.uniform(s0, s1))))
        az = float(np.degrees(rng.uniform(-np.pi, np.pi)))
        standoff = float(rng.uniform(*self.standoff_m))
        offset = rng.uniform(-1.0, 1.0, 3) * self.target_jitter_m
        roll = float(np.degrees(rng.uniform(-np.pi, np.pi)))
        return self.at(i, yaw, el, az, standoff, rng, roll_deg=roll, aim_offset=offset)

    def at(self, stable_index: int, yaw_deg: float, elevation_deg: float, azimuth_deg: float, standoff: float,
           rng: np.random.Generator | None = None, *, roll_deg: float = 0.0,
           aim_offset: NDArray | tuple[float, float, float] = (0.0, 0.0, 0.0)) -> SyntheticView:
        """The view of the part resting in ``stable_index`` (rotated by ``yaw_deg`` about the
        table normal) from a camera at ``elevation_deg`` / ``azimuth_deg`` (world frame,
        degrees) and ``standoff`` metres, aimed at the part centre + ``aim_offset`` and
        rolled by ``roll_deg`` about its optical axis.  ``rng`` drives the depth noise."""
        T_world_obj = make_pose(axis_angle_to_matrix([0, 0, 1], np.radians(yaw_deg))) @ \
            self.stable.transforms[stable_index]
        el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        centre = T_world_obj[:3, 3]
        T_world_cam = look_at(centre + standoff * d, centre + np.asarray(aim_offset, dtype=float))
        T_world_cam[:3, :3] = T_world_cam[:3, :3] @ axis_angle_to_matrix([0, 0, 1], np.radians(roll_deg))
        view = self.render(invert(T_world_cam) @ T_world_obj, invert(T_world_cam), rng)
        view.view_dir_rest = axis_angle_to_matrix([0, 0, 1], -np.radians(yaw_deg)) @ d
        view.stable_index = int(stable_index)
        view.standoff = float(standoff)
        return view

    def redraw_noise(self, view: SyntheticView, rng: np.random.Generator) -> SyntheticView:
        """The same view (pose, table, camera) with a fresh draw of the depth noise.

        Colour, mask and the noise-free geometry are identical to ``view``'s; only the D435
        depth noise differs.  Used to measure how much an estimate (and its entropy) depends
        on the sensor-noise realisation rather than on what the view shows.  Raises
        ``ValueError`` for a sampler without a noise model (every draw would be identical).
        """
        if self.noise is None:
            raise ValueError("redraw_noise needs a sampler with a depth-noise model (noise=None was given)")
        out = self.render(view.T_cam_obj, view.T_cam_table, rng)
        out.view_dir_rest = view.view_dir_rest.copy()
        out.stable_index = view.stable_index
        out.standoff = view.standoff
        return out

    def render(self, T_cam_obj: NDArray, T_cam_table: NDArray | None, rng: np.random.Generator | None = None
               ) -> SyntheticView:
        """Render the part at ``T_cam_obj`` on the table ``T_cam_table`` (z-up table-top frame)."""
        K = self.intrinsics
        table_given = T_cam_table is not None
        if T_cam_table is None:
            T_cam_table = make_pose(translation=[0.0, 0.0, 1e3])  # far below: effectively no table
        frame, mask = self._scene.render(T_cam_obj, K, T_cam_table=T_cam_table, rgb=True)
        depth_clean = frame.depth.astype(np.float32)
        depth = depth_clean
        if self.noise is not None:
            if rng is None:
                raise ValueError("a noisy view needs an rng")
            depth = apply_d435_noise(depth_clean, K.fx, rng, self.noise)
        feature_visible: bool | None = None
        feature_px = 0
        if self._twin is not None:
            tf, tmask = self._twin.render(T_cam_obj, K, T_cam_table=T_cam_table, rgb=False)
            diff = np.abs(depth_clean - tf.depth) > FEATURE_DEPTH_TOL
            feature_px = int((diff & (mask | tmask)).sum())
            feature_visible = bool(feature_px >= max(FEATURE_MIN_FRACTION * mask.sum(), FEATURE_MIN_PIXELS))
        obs = Observation(frame.rgb, depth, mask, K)
        return SyntheticView(obs, np.asarray(T_cam_obj, dtype=float), feature_visible, feature_px,
                             int(mask.sum()), np.zeros(3), -1, float(np.linalg.norm(T_cam_obj[:3, 3])),
                             np.asarray(T_cam_table, dtype=float).copy() if table_given else None)


__all__ = ["FEATURE_DEPTH_TOL", "FEATURE_MIN_FRACTION", "FEATURE_MIN_PIXELS", "SyntheticView", "ViewSampler"]
