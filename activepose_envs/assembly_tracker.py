"""The fast pose tracker of the peg-in-hole env, handed over from an estimate.

It is the tracking envs' fast tracker (true pose + :class:`~activepose_envs.envs.tracking.
TrackerNoise`, valid only while enough of the body is visible from the tracking camera,
:mod:`activepose_envs.visibility`) with one addition that matters for assembly: a tracker
is *local*. It starts from the pose that active estimation handed over and converges to
the nearest pose that explains the data, which for a nearly symmetric part is the
symmetric twin's pose closest to the hand-over, not necessarily the true one. So:

* the hand-over error ``E = inv(T_true) @ T_est`` (object frame) is split into the
  nearest twin symmetry ``S`` (``Part.symmetry_transforms()``) and a residual;
* a hand-over within the convergence basin (``basin_trans``, ``basin_rot_deg``) of the
  true pose converges to it (the part's real features pull it there); otherwise, if the
  residual from the nearest twin symmetry ``S`` is within the basin, the tracker reports
  ``T_true @ S`` (+ noise) for the rest of the episode: a 180-degree roll of the D-peg
  stays 180 degrees wrong;
* a residual outside the basin never locks: the tracker stays invalid (pose-loss).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from .camera import CameraIntrinsics
from .geometry import invert, make_pose, rotation_angle
from .tracker_noise import TrackerNoise
from .visibility import VisibilityModel


@dataclass(frozen=True)
class BasinConfig:
    """How far from a twin-symmetric pose a hand-over may be and still converge."""

    basin_trans: float = 0.015  # m
    basin_rot_deg: float = 20.0


@dataclass(frozen=True)
class TrackResult:
    pose: NDArray[np.float64]  # T_world_obj as tracked (last valid pose while invalid)
    valid: bool
    visible_fraction: float
    in_fov: bool


def nearest_symmetry(E: NDArray, symmetries: NDArray) -> tuple[NDArray, float, float]:
    """The symmetry ``S`` closest to the object-frame error ``E`` and the residual
    ``inv(S) @ E`` as (translation m, rotation deg)."""
    best = (symmetries[0], np.inf, np.inf)
    for S in symmetries:
        R = invert(S) @ E
        t, r = float(np.linalg.norm(R[:3, 3])), float(np.degrees(rotation_angle(R[:3, :3])))
        if r + 1e3 * t < best[2] + 1e3 * best[1]:
            best = (S, t, r)
    return best


class HandoverTracker:
    """Fast tracker of one body, initialised from an estimate (see the module docstring)."""

    def __init__(self, model: mujoco.MjModel, visibility: VisibilityModel, symmetries: NDArray,
                 noise: TrackerNoise | None, min_visible_fraction: float, basin: BasinConfig = BasinConfig()):
        self.model = model
        self.visibility = visibility
        self.symmetries = np.asarray(symmetries, dtype=float)
        self.noise = noise
        self.min_visible_fraction = float(min_visible_fraction)
        self.basin = basin
        self.offset = np.eye(4)
        self.locked = False
        self.last = np.eye(4)
        self.ever_valid = False

    def handover(self, T_world_est: NDArray, T_world_true: NDArray) -> dict:
        """Start from an estimate; returns what the tracker converged to (for the record)."""
        E = invert(T_world_true) @ np.asarray(T_world_est, dtype=float)
        # Within the basin of the true pose the part's real features pull it to the truth;
        # otherwise it settles at the nearest twin-symmetric pose (if that is close enough).
        S, t, r = nearest_symmetry(E, self.symmetries[:1])
        if not (t <= self.basin.basin_trans and r <= self.basin.basin_rot_deg):
            S, t, r = nearest_symmetry(E, self.symmetries)
        self.locked = t <= self.basin.basin_trans and r <= self.basin.basin_rot_deg
        self.offset = S if self.locked else E
        self.last = np.asarray(T_world_est, dtype=float).copy()
        self.ever_valid = False
        return {"locked": bool(self.locked), "offset_rot_deg": float(np.degrees(rotation_angle(S[:3, :3]))),
                "residual_mm": t * 1e3, "residual_deg": r}

    def track(self, data: mujoco.MjData, T_world_cam: NDArray, K: CameraIntrinsics,
              rng: np.random.Generator) -> TrackResult:
        vis = self.visibility.compute(data, T_world_cam, K)
        valid = self.locked and vis.in_fov and vis.visible_fraction >= self.min_visible_fraction
        if valid:
            b = self.visibility.body
            T = make_pose(data.xmat[b].reshape(3, 3), data.xpos[b]) @ self.offset
            if self.noise is not None:
                T = self.noise.perturb(T, rng)
            self.last = T
            self.ever_valid = True
        return TrackResult(self.last.copy(), bool(valid), float(vis.visible_fraction), bool(vis.in_fov))


__all__ = ["BasinConfig", "HandoverTracker", "TrackResult", "nearest_symmetry"]
