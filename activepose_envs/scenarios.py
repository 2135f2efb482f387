"""Object motions of the four tracking scenarios (paper Sec. V-B), randomised by a seed.

Each scenario is a function of time ``T_world_obj(t)`` over the episode (``N`` control
steps at ``control_hz``), sampled at the control rate into ``(N + 1, 4, 4)`` poses. The
manipulation arm carries the object along it (its TCP follows ``T_world_obj @ T_obj_tcp``),
so every pose must be reachable: positions stay inside ``MotionBounds`` and orientations
within a cone of the grasp's upright.

1. ``linear``: long-range motion from A to a random B (0.30–0.45 m apart), smooth
   (minimum-jerk) with a short hold at each end.
2. ``circular``: a circle about a fixed point on the table while the object turns about
   the vertical, so the camera sees it from very different sides.
3. ``occlusion``: a steady traverse; an occluder (handled by the env) crosses the line of
   sight mid-way for at most 1 s.
4. ``random``: random 3D waypoints and tilts joined by minimum-jerk segments of random
   duration — smooth (C2 inside segments), with sharp turns and speed changes at
   unpredictable times.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from .geometry import axis_angle_to_matrix, make_pose, rotation_log

SCENARIOS = ("linear", "circular", "occlusion", "random")


@dataclass(frozen=True)
class MotionBounds:
    """Where the carried object may go (world frame, metres) and how far it may tilt."""

    x: tuple[float, float] = (-0.15, 0.25)
    y: tuple[float, float] = (-0.25, 0.15)
    z: tuple[float, float] = (0.08, 0.30)
    max_tilt_deg: float = 35.0


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _uniform(rng: np.random.Generator, b: tuple[float, float], margin: float = 0.0) -> float:
    return float(rng.uniform(b[0] + margin, b[1] - margin))


def _random_point(rng, bounds: MotionBounds, margin: float = 0.02) -> NDArray:
    return np.array([_uniform(rng, bounds.x, margin), _uniform(rng, bounds.y, margin), _uniform(rng, bounds.z, margin)])


def _tilt(rng, max_deg: float) -> NDArray:
    axis = np.r_[rng.normal(size=2), 0.0]
    return axis_angle_to_matrix(axis, np.radians(rng.uniform(0, max_deg)))


def linear(rng: np.random.Generator, times: NDArray, bounds: MotionBounds) -> NDArray:
    T_end = times[-1]
    lo = np.array([bounds.x[0], bounds.y[0], bounds.z[0]]) + 0.02
    hi = np.array([bounds.x[1], bounds.y[1], bounds.z[1]]) - 0.02
    for _ in range(1000):
        a = _random_point(rng, bounds)
        ang = rng.uniform(-np.pi, np.pi)
        length = rng.uniform(0.30, 0.45)
        b = a + length * np.array([np.cos(ang), np.sin(ang), 0.0]) + [0, 0, rng.uniform(-0.08, 0.08)]
        if np.all(b >= lo) and np.all(b <= hi):
            break
    else:  # pragma: no cover - bounds too small for a 0.30 m move
        raise ValueError("MotionBounds are too small for a 0.30-0.45 m linear motion")
    hold = rng.uniform(1.0, 2.5)
    s = _min_jerk((times - hold) / max(T_end - 2 * hold, 1e-3))
    yaw0, yaw1 = rng.uniform(-np.pi, np.pi), 0.0
    yaw1 = yaw0 + rng.uniform(-0.6, 0.6)
    out = np.empty((len(times), 4, 4))
    for i, si in enumerate(s):
        out[i] = make_pose(axis_angle_to_matrix([0, 0, 1], yaw0 + si * (yaw1 - yaw0)), a + si * (b - a))
    return out


def circular(rng: np.random.Generator, times: NDArray, bounds: MotionBounds) -> NDArray:
    radius = rng.uniform(0.09, 0.13)
    cx = _uniform(rng, bounds.x, radius + 0.01)
    cy = _uniform(rng, bounds.y, radius + 0.01)
    z = _uniform(rng, bounds.z, 0.04)
    turns = rng.uniform(0.6, 0.9) * rng.choice([-1.0, 1.0])
    phase = rng.uniform(-np.pi, np.pi)
    T_end = times[-1]
    s = _min_jerk(times / T_end)
    out = np.empty((len(times), 4, 4))
    for i, si in enumerate(s):
        ang = phase + 2 * np.pi * turns * si
        # The object also turns about the vertical with the circle: large viewpoint changes.
        out[i] = make_pose(axis_angle_to_matrix([0, 0, 1], ang), [cx + radius * np.cos(ang), cy + radius * np.sin(ang), z])
    return out


def occlusion(rng: np.random.Generator, times: NDArray, bounds: MotionBounds) -> NDArray:
    """A steady 0.18-0.28 m traverse; the env's occluder crosses the line of sight mid-way,
    so a tracker must keep moving while it sees nothing."""
    lo = np.array([bounds.x[0], bounds.y[0], bounds.z[0]]) + 0.03
    hi = np.array([bounds.x[1], bounds.y[1], bounds.z[1]]) - 0.03
    for _ in range(1000):
        a = _random_point(rng, bounds, 0.03)
        ang = rng.uniform(-np.pi, np.pi)
        b = a + rng.uniform(0.18, 0.28) * np.array([np.cos(ang), np.sin(ang), 0.0])
        if np.all(b >= lo) and np.all(b <= hi):
            break
    else:  # pragma: no cover
        raise ValueError("MotionBounds are too small for the occlusion traverse")
    s = _min_jerk(times / times[-1])
    R = axis_angle_to_matrix([0, 0, 1], rng.uniform(-np.pi, np.pi))
    return np.stack([make_pose(R, a + si * (b - a)) for si in s])


def random_motion(rng: np.random.Generator, times: NDArray, bounds: MotionBounds) -> NDArray:
    T_end = times[-1]
    knots_t = [0.0]
    while knots_t[-1] < T_end:
        knots_t.append(knots_t[-1] + rng.uniform(1.2, 3.5))  # random segment durations: speed changes
    knots_t[-1] = max(knots_t[-1], T_end)
    pts = [_random_point(rng, bounds)]
    for _ in knots_t[1:]:
        for _ in range(50):  # sharp turns: the next waypoint is far and in a new direction
            p = _random_point(rng, bounds)
            if np.linalg.norm(p - pts[-1]) > 0.12:
                break
        pts.append(p)
    yaws = np.cumsum(rng.uniform(-1.2, 1.2, len(knots_t))) + rng.uniform(-np.pi, np.pi)
    tilts = [_tilt(rng, bounds.max_tilt_deg) for _ in knots_t]
    out = np.empty((len(times), 4, 4))
    kt = np.asarray(knots_t)
    for i, t in enumerate(times):
        j = min(int(np.searchsorted(kt, t, side="right")) - 1, len(kt) - 2)
        s = float(_min_jerk((t - kt[j]) / (kt[j + 1] - kt[j])))
        p = pts[j] + s * (pts[j + 1] - pts[j])
        yaw = yaws[j] + s * (yaws[j + 1] - yaws[j])
        R0, R1 = tilts[j], tilts[j + 1]
        # Interpolate the tilt on SO(3) (axis-angle of the relative rotation).
        w = rotation_log(R0.T @ R1)
        Rt = R0 @ axis_angle_to_matrix(w, s * float(np.linalg.norm(w)))
        out[i] = make_pose(Rt @ axis_angle_to_matrix([0, 0, 1], yaw), p)
    return out


_GENERATORS: dict[str, Callable[[np.random.Generator, NDArray, MotionBounds], NDArray]] = {  # built-ins first
    "linear": linear,
    "circular": circular,
    "occlusion": occlusion,
    "random": random_motion,
}


MotionGenerator = Callable[[np.random.Generator, NDArray, MotionBounds], NDArray]


def register_scenario(name: str, generator: MotionGenerator) -> None:
    """Add a motion ``generator(rng, times, bounds) -> (len(times), 4, 4)`` world poses of the
    carried part, so ``TrackingEnv(scenario=name)`` runs it (e.g. a scripted sweep for a test or
    a study). Poses must stay inside ``bounds`` and near the grasp's upright, as the built-in ones
    do, or the env finds no reachable plan. Re-registering a built-in name is an error."""
    if name in SCENARIOS:
        raise ValueError(f"{name!r} is a built-in scenario; register another name")
    if not callable(generator):
        raise TypeError(f"the generator of scenario {name!r} must be callable (rng, times, bounds) -> poses")
    _GENERATORS[name] = generator


def scenario_names() -> tuple[str, ...]:
    """The built-in scenarios and the registered ones."""
    return tuple(_GENERATORS)


def object_motion(
    scenario: str, rng: np.random.Generator, n_steps: int = 200, control_hz: float = 10.0,
    bounds: MotionBounds = MotionBounds(),
) -> NDArray[np.float64]:
    """``(n_steps + 1, 4, 4)`` object poses (world frame) at the control instants."""
    if scenario not in _GENERATORS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {scenario_names()}")
    times = np.arange(n_steps + 1) / control_hz
    out = np.asarray(_GENERATORS[scenario](rng, times, bounds), dtype=float)
    if out.shape != (len(times), 4, 4) or not np.all(np.isfinite(out)):
        raise ValueError(f"scenario {scenario!r} must return ({len(times)}, 4, 4) finite poses, got shape {out.shape}")
    return out
