"""Noise injection while recording demonstrations (DART, Laskey et al., CoRL 2017).

A scripted expert that keeps the part exactly centred produces demonstrations in which the
part is *always* on the optical axis at the standoff: a policy cloned from them has never seen
a part off-centre, so its first small error takes it out of the training distribution and it
drifts until the part is lost (measured: the tracker trained on clean demonstrations drifts
~1 cm per step in the image plane and loses the part within ~10 steps of a linear motion).

DART fixes this at recording time: the *executed* flange target is the expert's target
disturbed by a smooth random offset, while the *recorded* ``action`` stays the expert's own
target at the visited state, so the dataset shows states off the expert's path labelled with
how the expert corrects them.

The offset is an Ornstein-Uhlenbeck process in the flange frame (a rotation vector and a
translation), stationary standard deviations ``rot_deg`` / ``pos_m`` per axis and correlation
time ``tau_s``: a slowly wandering aim error, like a human operator's, rather than white jitter
that the arm's velocity limits would filter out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9, vec9_to_pose


@dataclass(frozen=True)
class PerturbationConfig:
    """Stationary 1-sigma per axis of the executed offset, and its correlation time."""

    rot_deg: float = 4.0
    pos_m: float = 0.015
    tau_s: float = 0.8
    dt_s: float = 1.0 / TrackingConfig.control_hz  # the tracking envs' control period

    def __post_init__(self) -> None:
        for name in ("rot_deg", "pos_m"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite value >= 0, got {v}")
        if not (self.tau_s > 0 and self.dt_s > 0):
            raise ValueError(f"tau_s and dt_s must be > 0 seconds, got tau_s={self.tau_s}, dt_s={self.dt_s}")

    @property
    def enabled(self) -> bool:
        return self.rot_deg > 0 or self.pos_m > 0


class ActionPerturbation:
    """Executed-target disturbance for one episode (``reset`` at the start of each).

    ``executed(action)`` returns the 9-vector target to send to the env: ``action`` (a flange
    pose, xyz + R6D, in the sensing base frame) composed with the current offset in its own
    frame, ``T_action @ T_offset``.
    """

    def __init__(self, config: PerturbationConfig = PerturbationConfig(), seed: int | None = None):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.a = math.exp(-config.dt_s / config.tau_s)
        self._w = np.zeros(3)  # rad
        self._p = np.zeros(3)  # m

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: a fresh offset drawn from the stationary distribution."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        c = self.config
        self._w = self.rng.normal(0.0, math.radians(c.rot_deg), 3)
        self._p = self.rng.normal(0.0, c.pos_m, 3)

    def _advance(self) -> None:
        c, a = self.config, self.a
        s = math.sqrt(1.0 - a * a)
        self._w = a * self._w + s * self.rng.normal(0.0, math.radians(c.rot_deg), 3)
        self._p = a * self._p + s * self.rng.normal(0.0, c.pos_m, 3)

    @property
    def offset(self) -> NDArray[np.float64]:
        """The current offset ``T_offset`` (4x4, flange frame)."""
        return make_pose(axis_angle_to_matrix(self._w, float(np.linalg.norm(self._w))), self._p)

    def executed(self, action: NDArray) -> NDArray[np.float64]:
        """The disturbed target for this step (the offset then moves on by one period)."""
        T = vec9_to_pose(np.asarray(action, dtype=float))
        out = pose_to_vec9(T @ self.offset)
        self._advance()
        return out


__all__ = ["ActionPerturbation", "PerturbationConfig"]
