"""``placement="random"`` (paper: Random Placement)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import axis_angle_to_matrix, make_pose
from ..objects import StablePoses
from .base import PlacementContext, PlacementSample


@dataclass(frozen=True)
class RandomPlacement:
    """Paper's Random Placement: uniform position and yaw, a stable resting orientation."""

    elevation_deg: tuple[float, float] = (40.0, 80.0)
    azimuth_deg: tuple[float, float] = (120.0, 240.0)  # about the object, 180 = towards the robots
    standoff: tuple[float, float] = (0.32, 0.45)

    def __call__(self, env: PlacementContext, rng: np.random.Generator) -> PlacementSample:
        stable: StablePoses = env.stable_poses
        i = int(rng.choice(len(stable.probs), p=stable.probs))
        T_rest = stable.transforms[i]
        yaw = rng.uniform(-np.pi, np.pi)
        x0, x1, y0, y1 = env.workcell.config.workspace
        T = make_pose(axis_angle_to_matrix([0, 0, 1], yaw)) @ T_rest
        T[:3, 3] += [rng.uniform(x0, x1), rng.uniform(y0, y1), 0.0]
        el = np.radians(rng.uniform(*self.elevation_deg))
        az = np.radians(rng.uniform(*self.azimuth_deg))
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return PlacementSample(T, d, float(rng.uniform(*self.standoff)), rest_index=i)


__all__ = ["RandomPlacement"]
