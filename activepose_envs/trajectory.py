"""Trajectory following for both arms.

The Menagerie Panda's actuators are joint-position servos (``ctrl`` = target angle), so
following a trajectory means streaming interpolated joint targets while physics runs.
:class:`JointTrajectory` is a minimum-jerk interpolation between waypoints, time-scaled so
no joint exceeds ``max_velocity``; :func:`follow` executes it in simulation and reports the
tracking error and any contact the moving arm made on the way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import NDArray

from .contacts import contact_arrays, geom_mask

#: Franka Panda joint velocity limits (rad/s), from Franka's datasheet.
PANDA_MAX_VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])


def _min_jerk(s: NDArray | float) -> NDArray | float:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


@dataclass
class JointTrajectory:
    """Piecewise minimum-jerk path through joint waypoints (rest to rest at each waypoint)."""

    waypoints: NDArray[np.float64]  # (K, n)
    durations: NDArray[np.float64]  # (K-1,) seconds

    @classmethod
    def plan(
        cls,
        waypoints: NDArray,
        max_velocity: NDArray | float = 0.5 * PANDA_MAX_VELOCITY,
        min_duration: float = 0.2,
    ) -> "JointTrajectory":
        """Time-scale each segment so the peak joint speed (1.875 x mean for min-jerk) fits."""
        wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
        if wp.shape[0] < 2:
            wp = np.vstack([wp, wp])
        if not np.all(np.isfinite(wp)):
            raise ValueError("trajectory waypoints contain NaN or inf")
        vmax = np.broadcast_to(np.asarray(max_velocity, dtype=float), wp.shape[1:])
        seg = np.abs(np.diff(wp, axis=0))
        durations = np.maximum(min_duration, np.max(1.875 * seg / vmax, axis=1))
        return cls(wp, durations)

    @property
    def duration(self) -> float:
        return float(np.sum(self.durations))

    def __call__(self, t: float) -> NDArray[np.float64]:
        """Joint positions at time ``t`` (clamped to the ends)."""
        if t <= 0:
            return self.waypoints[0].copy()
        ends = np.cumsum(self.durations)
        i = int(np.searchsorted(ends, t))
        if i >= len(self.durations):
            return self.waypoints[-1].copy()
        t0 = ends[i] - self.durations[i]
        s = (t - t0) / self.durations[i]
        return self.waypoints[i] + _min_jerk(s) * (self.waypoints[i + 1] - self.waypoints[i])


@dataclass
class FollowResult:
    final_error: float  # max |q - q_goal| (rad) at the end
    steps: int
    sim_time: float
    contacts: set[tuple[int, int]] = field(default_factory=set)


def follow(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    trajectory: JointTrajectory,
    qpos_adr: NDArray[np.int64],
    act_ids: NDArray[np.int64],
    watch_geoms: set[int] | None = None,
    settle_time: float = 0.4,
) -> FollowResult:
    """Run physics while streaming ``trajectory`` to the arm's position servos.

    ``watch_geoms``: geoms of the moving arm whose contacts with anything else are recorded.
    The other actuators keep their current ``ctrl``.
    """
    dt = model.opt.timestep
    n = int(np.ceil((trajectory.duration + settle_time) / dt))
    contacts: set[tuple[int, int]] = set()
    watch = geom_mask(model, watch_geoms) if watch_geoms else None
    for k in range(n):
        data.ctrl[act_ids] = trajectory((k + 1) * dt)
        mujoco.mj_step(model, data)
        if watch is not None and data.ncon:
            g1, g2, dist = contact_arrays(data)
            hit = (watch[g1] != watch[g2]) & (dist < -1e-3)
            if hit.any():
                contacts.update(zip(g1[hit].tolist(), g2[hit].tolist()))
    err = float(np.max(np.abs(data.qpos[qpos_adr] - trajectory.waypoints[-1])))
    return FollowResult(err, n, n * dt, contacts)
