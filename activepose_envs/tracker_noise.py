"""The fast tracker's per-frame pose noise (tracking envs and the peg-in-hole trackers)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import axis_angle_to_matrix, make_pose


@dataclass(frozen=True)
class TrackerNoise:
    """Per-frame noise of the fast tracker, fitted to our estimator's ``track()`` error.

    ``trans_m``: per-axis 1-sigma translation noise; the rotation noise is an angle of
    ``rot_deg * |N(0, 1)|`` about a random axis. Fitted (robustly, to the median errors) by
    ``python -m benchmarks.tracker_noise --episodes 2 --steps 80`` (benchmarks/results/
    tracker_noise.md: 0.06 mm median translation and 0.42 deg median rotation error over
    1,984 valid frames of the four parts and four scenarios). Simulation is optimistic: the
    CAD model is exact and the depth model has no bias.
    """

    trans_m: float = 3.9e-5
    rot_deg: float = 0.62

    def perturb(self, T: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
        """``T`` with one frame's noise: a rotation of ``rot_deg * |N(0, 1)|`` about a random
        axis (applied in the part's frame) and per-axis ``N(0, trans_m)`` translation."""
        dR = axis_angle_to_matrix(rng.normal(size=3), np.radians(self.rot_deg) * abs(rng.normal()))
        return make_pose(T[:3, :3] @ dR, T[:3, 3] + rng.normal(0, self.trans_m, 3))


__all__ = ["TrackerNoise"]
