"""Object placement strategies for the estimation environment.

A placement decides where the object rests on the table and which first view the sensing
camera gets. ``random`` (paper: Random Placement) draws a stable resting pose of the part
(trimesh's quasi-static stable poses, weighted by their probability), a random yaw and a
random position in the workspace, then lets physics settle it; the first camera view looks
at the object from a random direction above the table at a random standoff.

New strategies (e.g. ``high_entropy``, which needs the estimator's entropy map) register
with :func:`register_placement`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import trimesh
from numpy.typing import NDArray

from .geometry import axis_angle_to_matrix, make_pose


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


@dataclass
class PlacementSample:
    """Where the object starts (world frame) and the desired first camera view."""

    T_world_obj: NDArray[np.float64]
    view_direction: NDArray[np.float64]  # unit vector from the object to the camera (world)
    standoff: float
    #: True: the first view must be exactly this direction (else the env may perturb it
    #: to find a reachable one); False: any nearby reachable view will do.
    exact_view: bool = False
    #: the canonical entropy of the intended first view (high_entropy placement), if known
    expected_entropy: float | None = None
    #: which of the env's stable poses the part was put in (None: not a stable pose)
    rest_index: int | None = None
    #: the placement already judged the configuration: resolvable by some reachable view
    #: (:mod:`activepose_envs.resolvability`) or not; None: not judged
    resolvable: bool | None = None


class Placement(Protocol):
    """Draw an object pose and a first view. ``env`` is the :class:`EstimationEnv`."""

    def __call__(self, env, rng: np.random.Generator) -> PlacementSample: ...


@dataclass(frozen=True)
class RandomPlacement:
    """Paper's Random Placement: uniform position and yaw, a stable resting orientation."""

    elevation_deg: tuple[float, float] = (40.0, 80.0)
    azimuth_deg: tuple[float, float] = (120.0, 240.0)  # about the object, 180 = towards the robots
    standoff: tuple[float, float] = (0.32, 0.45)

    def __call__(self, env, rng: np.random.Generator) -> PlacementSample:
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


_PLACEMENTS: dict[str, Callable[[], Placement]] = {"random": RandomPlacement}
#: placements that register themselves when first asked for: name -> the module that does
_LAZY: dict[str, str] = {"high_entropy": "activepose_envs.perception.high_entropy",
                         "hidden_feature": "activepose_envs.perception.high_entropy"}


def register_placement(name: str, factory: Callable[[], Placement]) -> None:
    """Make ``placement=name`` available to ``ActivePose/Estimation-v0``."""
    _PLACEMENTS[name] = factory


def available_placements() -> list[str]:
    """Every placement name ``make_placement`` accepts (registered or registering on first use)."""
    return sorted(set(_PLACEMENTS) | set(_LAZY))


def make_placement(name: str) -> Placement:
    """Instantiate a registered placement strategy, with a clear error for unknown names."""
    if name in _LAZY and name not in _PLACEMENTS:
        import importlib

        importlib.import_module(_LAZY[name])  # registers itself
    if name not in _PLACEMENTS:
        raise ValueError(f"unknown placement {name!r}; available: {available_placements()}")
    return _PLACEMENTS[name]()
