"""The paper's candidate-view generator G: local, IK-feasible camera poses around the object.

Given the current camera pose ``T_base_cam`` and an estimated object position (both in the
sensing arm's base frame), G samples viewing directions in a cone around the current
object->camera direction (at least ``min_angle_deg`` away from it, so candidates are new
views), at a standoff in ``standoff_range``, with the optical axis through the object and
the image roll closest to the current camera. Directions below ``min_elevation_deg`` above
the table are rejected before IK. Each pose is checked with :class:`CameraIK`; G keeps the
feasible ones and samples more, up to ``max_samples``, until ``M`` survive.

Most of G's time is IK that fails: with the hemisphere, ~60 % of the sampled poses are out of
the sensing arm's reach, and a failing solve runs until it stalls. :data:`SCREENING` (the default
agent's) rejects before IK a camera farther than ``max_reach`` from the arm's shoulder (the
joint-2 axis), and gives up a solve after ``ik_stall_window`` iterations without progress instead
of the execution IK's 30. It halves G's time (about 370 -> 180 ms for M = 12 from the hemisphere)
and rarely changes what G returns (docs/experiments/estimation.md, "G's IK cost"): of 944
hemisphere poses of the benchmark's first views none of the feasible cameras was farther than
0.74 m from the shoulder, and on 60 first views the candidates were the same but for one view,
where the short window gave up on one slowly converging solve and G drew another candidate.

``CandidateConfig(sampling="hemisphere")`` (the default agent's) draws the directions over the
whole hemisphere above ``min_elevation_deg`` instead, evenly spread: a feature that faces the
table sideways (a flange lying on its face shows its notch only in the rim wall) is seen only
from low side views, which the 50-degree cone around a high first view does not reach. Measured
on the estimation benchmark's 120 high-entropy configurations (docs/experiments/estimation.md),
a view that resolves the part is among the first view's candidates in 84.2 % of them with the
cone and 94.2 % with the hemisphere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from .geometry import invert, look_at
from .kinematics import CameraIK, IKResult
from .workcell import SENSING


@dataclass(frozen=True)
class CandidateConfig:
    """Parameters of G (paper defaults: M = 12)."""

    M: int = 12
    cone_deg: float = 50.0  # max angle between the candidate and current viewing directions
    min_angle_deg: float = 10.0
    standoff_range: tuple[float, float] = (0.30, 0.50)
    min_elevation_deg: float = 20.0  # above the table plane, seen from the object
    max_samples: int = 48
    batch: int = 16
    #: "cone": the paper's local cone around the current viewing direction; "hemisphere": the
    #: whole hemisphere above ``min_elevation_deg`` (up to ``max_elevation_deg``), spread evenly
    #: with a random azimuth offset, so low side views of a feature near the table are among the
    #: candidates; "mixed": half of each batch from each.
    sampling: str = "cone"
    max_elevation_deg: float = 85.0
    #: cameras farther than this from the sensing arm's shoulder (metres) are rejected before IK
    #: (None: every pose is solved; :data:`SCREENING`: 0.78)
    max_reach: float | None = None
    #: G's solves give up after this many iterations without progress (None: the IK's own
    #: setting; :data:`SCREENING`: 10)
    ik_stall_window: int | None = None

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"CandidateConfig.sampling must be one of {SAMPLINGS}, got {self.sampling!r}")
        if not 0 <= self.min_elevation_deg < self.max_elevation_deg <= 90:
            raise ValueError("CandidateConfig needs 0 <= min_elevation_deg < max_elevation_deg <= 90, got "
                             f"{self.min_elevation_deg} and {self.max_elevation_deg}")
        if self.max_reach is not None and not self.max_reach > 0:
            raise ValueError(f"CandidateConfig.max_reach must be > 0 metres or None, got {self.max_reach}")
        if self.ik_stall_window is not None and self.ik_stall_window < 1:
            raise ValueError(f"CandidateConfig.ik_stall_window must be >= 1 or None, got {self.ik_stall_window}")


SAMPLINGS = ("cone", "hemisphere", "mixed")
#: The default agent's screening of G's poses before and during IK (module docstring):
#: ``CandidateConfig(**SCREENING)``.
SCREENING = {"max_reach": 0.78, "ik_stall_window": 10}


@dataclass
class Candidate:
    """One IK-feasible candidate view."""

    T_base_cam: NDArray[np.float64]
    q: NDArray[np.float64]  # sensing-arm joints reaching it
    ik: IKResult


@dataclass
class CandidateSet:
    candidates: list[Candidate]
    n_sampled: int
    n_rejected_geometry: int
    n_infeasible: int
    time_ms: float


def _perpendicular_basis(axis: NDArray) -> tuple[NDArray, NDArray]:
    """Two unit vectors that make a right-handed orthonormal basis with the unit ``axis``."""
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _roll_aligned_look_at(eye: NDArray, target: NDArray, R_ref: NDArray) -> NDArray:
    """Look-at pose whose image x axis is as close as possible to ``R_ref``'s."""
    T = look_at(eye, target)
    z = T[:3, 2]
    x_ref = R_ref[:, 0] - np.dot(R_ref[:, 0], z) * z
    if np.linalg.norm(x_ref) < 1e-6:
        return T
    x = x_ref / np.linalg.norm(x_ref)
    y = np.cross(z, x)
    T[:3, :3] = np.column_stack([x, y, z])
    return T


class CandidateGenerator:
    """G(T_base_cam, p_base_obj) -> IK-feasible candidate camera poses."""

    def __init__(self, ik: CameraIK, config: CandidateConfig = CandidateConfig()):
        self.ik = ik
        self.config = config
        # Table normal in the sensing-arm base frame.
        self._up_base = invert(ik.wc.T_world_base("sensing"))[:3, :3] @ np.array([0.0, 0.0, 1.0])
        #: the shoulder (joint 2's axis, fixed in the base frame whatever the joints)
        self.shoulder_base = _shoulder_in_base(ik)

    def out_of_reach(self, T_base_cam: NDArray) -> bool:
        """Whether the camera of ``T_base_cam`` is farther than ``max_reach`` from the shoulder."""
        r = self.config.max_reach
        return r is not None and float(np.linalg.norm(T_base_cam[:3, 3] - self.shoulder_base)) > r

    def sample_poses(self, T_base_cam: NDArray, p_base_obj: NDArray, n: int, rng: np.random.Generator) -> list[NDArray]:
        """``n`` geometric candidates (no IK), each a ``T_base_cam``; may return fewer (elevation)."""
        cfg = self.config
        if cfg.sampling == "hemisphere":
            return self._sample_hemisphere(T_base_cam, p_base_obj, n, rng)
        if cfg.sampling == "mixed":
            k = n // 2
            return (self._sample_cone(T_base_cam, p_base_obj, n - k, rng)
                    + self._sample_hemisphere(T_base_cam, p_base_obj, k, rng))
        return self._sample_cone(T_base_cam, p_base_obj, n, rng)

    def _sample_hemisphere(self, T_base_cam: NDArray, p_base_obj: NDArray, n: int, rng: np.random.Generator
                           ) -> list[NDArray]:
        """``n`` directions spread evenly over the band of elevations (equal area: a Fibonacci
        lattice in sin(elevation) and azimuth, rotated by a random azimuth and jittered), minus
        those within ``min_angle_deg`` of the current view."""
        cfg = self.config
        p_obj = np.asarray(p_base_obj, dtype=float)
        d0 = T_base_cam[:3, 3] - p_obj
        d0 /= np.linalg.norm(d0)
        up = self._up_base
        e1, e2 = _perpendicular_basis(up)
        s_lo, s_hi = np.sin(np.radians(cfg.min_elevation_deg)), np.sin(np.radians(cfg.max_elevation_deg))
        golden = np.pi * (3.0 - np.sqrt(5.0))
        offset, u0 = rng.uniform(0, 2 * np.pi), rng.uniform()
        cos_min = np.cos(np.radians(cfg.min_angle_deg))
        out = []
        for i in range(n):
            s = s_lo + (s_hi - s_lo) * ((i + u0) % n) / n
            c = np.sqrt(max(0.0, 1 - s * s))
            phi = offset + i * golden + rng.uniform(-0.5, 0.5) * golden
            d = s * up + c * (np.cos(phi) * e1 + np.sin(phi) * e2)
            if np.dot(d, d0) > cos_min:
                continue
            r = rng.uniform(*cfg.standoff_range)
            out.append(_roll_aligned_look_at(p_obj + r * d, p_obj, T_base_cam[:3, :3]))
        return out

    def _sample_cone(self, T_base_cam: NDArray, p_base_obj: NDArray, n: int, rng: np.random.Generator) -> list[NDArray]:
        cfg = self.config
        p_obj = np.asarray(p_base_obj, dtype=float)
        d0 = T_base_cam[:3, 3] - p_obj
        d0 /= np.linalg.norm(d0)
        e1, e2 = _perpendicular_basis(d0)  # an orthonormal basis around the current direction
        lo, hi = np.cos(np.radians(cfg.min_angle_deg)), np.cos(np.radians(cfg.cone_deg))
        out = []
        sin_min_el = np.sin(np.radians(cfg.min_elevation_deg))
        for _ in range(n):
            cos_t = rng.uniform(hi, lo)  # uniform on the spherical cap band
            sin_t = np.sqrt(max(0.0, 1 - cos_t**2))
            phi = rng.uniform(0, 2 * np.pi)
            d = cos_t * d0 + sin_t * (np.cos(phi) * e1 + np.sin(phi) * e2)
            if np.dot(d, self._up_base) < sin_min_el:
                continue
            r = rng.uniform(*cfg.standoff_range)
            out.append(_roll_aligned_look_at(p_obj + r * d, p_obj, T_base_cam[:3, :3]))
        return out

    def generate(
        self,
        T_base_cam: NDArray,
        p_base_obj: NDArray,
        qpos: NDArray,
        rng: np.random.Generator,
    ) -> CandidateSet:
        """Sample until ``M`` feasible candidates are found or ``max_samples`` were tried."""
        cfg = self.config
        t0 = time.perf_counter()
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        found: list[Candidate] = []
        sampled = rejected = infeasible = 0
        while len(found) < cfg.M and sampled < cfg.max_samples:
            n = min(cfg.batch, cfg.max_samples - sampled)
            poses = self.sample_poses(T_base_cam, p_base_obj, n, rng)
            sampled += n
            rejected += n - len(poses)
            for T in poses:
                if self.out_of_reach(T):
                    rejected += 1
                    continue
                res = self.ik.solve(T, qpos, stall_window=cfg.ik_stall_window)
                if res.feasible:
                    found.append(Candidate(T, res.q, res))
                    if len(found) == cfg.M:
                        break
                else:
                    infeasible += 1
        return CandidateSet(found, sampled, rejected, infeasible, (time.perf_counter() - t0) * 1e3)


def _shoulder_in_base(ik: CameraIK) -> NDArray[np.float64]:
    """The sensing arm's shoulder (the origin of ``link2``, on joint 2's axis) in its base frame."""
    wc = ik.wc
    body = mujoco.mj_name2id(wc.model, mujoco.mjtObj.mjOBJ_BODY, SENSING + "link2")
    if body < 0:
        raise ValueError(f"the workcell has no body {SENSING + 'link2'!r}: G needs the sensing arm's shoulder")
    d = wc.make_data()
    mujoco.mj_kinematics(wc.model, d)
    return (invert(wc.T_world_base("sensing")) @ np.r_[d.xpos[body], 1.0])[:3]


def view_angle_deg(T_a: NDArray, T_b: NDArray) -> float:
    """Angle between two cameras' optical axes (degrees)."""
    c = float(np.dot(T_a[:3, 2], T_b[:3, 2]))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
