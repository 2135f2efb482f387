"""Resting orientations of a part on a plane (trimesh's quasi-static stable poses)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray


@dataclass
class StablePoses:
    """Resting orientations of a part on a plane: ``transforms`` (S,4,4) and ``probs`` (S,)."""

    transforms: NDArray[np.float64]
    probs: NDArray[np.float64]

    @classmethod
    def of(cls, mesh: trimesh.Trimesh, max_poses: int = 12) -> "StablePoses":
        """Stable poses of ``mesh`` (resting on its convex hull), most probable first."""
        hull = mesh.convex_hull
        T, p = trimesh.poses.compute_stable_poses(hull, center_mass=mesh.center_mass, n_samples=1)
        order = np.argsort(-p)[:max_poses]
        T, p = np.asarray(T)[order], np.asarray(p)[order]
        p = p / p.sum()
        # compute_stable_poses puts the lowest point on z = 0; keep that and centre x, y.
        T = T.copy()
        T[:, :2, 3] = 0.0
        return cls(T, p)

    def lying(self, max_axis_tilt_deg: float = 20.0) -> list[int]:
        """The resting poses in which the part's z axis lies within ``max_axis_tilt_deg`` of the
        table (e.g. a peg a top-down grasp can pick), most probable first."""
        s = np.sin(np.radians(max_axis_tilt_deg))
        return [i for i, T in enumerate(self.transforms) if abs(T[2, 2]) < s]


__all__ = ["StablePoses"]
