"""Where the sensing arm's wrist camera can look from: a precomputed camera reachability map.

A view is a look-at point ``p`` (world frame), a viewing direction ``d`` (unit, from the point
towards the camera) and a standoff ``r``: the camera at ``p + r d``, its optical axis through
``p``, the image upright (:func:`~activepose_envs.geometry.look_at`). Whether the sensing arm can
take such a view, and with which joints, costs one full IK solve (~10 ms): too much for a planner
that weighs a hemisphere of views every few control steps. :class:`CameraReachabilityMap` solves
them once on a grid of look-at points (the tracking scenarios' motion bounds), a fixed lattice of
directions (:func:`view_directions`, equal-area over the hemisphere) and a few standoffs, with the
workcell's own IK (:class:`~activepose_envs.kinematics.CameraIK`'s solver, a coarser tolerance,
warm-started from the neighbouring solution), and answers queries by trilinear interpolation over
the look-at grid: a view is reachable when every grid neighbour with weight is, and its joints
are the weighted mean of theirs (one IK branch: neighbours are solved from each other).

The map is of the sensing arm, its camera and the static cell (table, frame) only: the
manipulation arm and the part move, so a planner checks them itself (contacts at the map's
joints, :func:`arm_contacts`). It depends on the workcell's sensing arm and on
:class:`ReachabilityMapConfig` (both in its key). The default map ships with the package
(``camera_reachability.npz``, written by ``python -m activepose_envs.reachability_map
--package-data``); any other map (another config, a changed workcell) is built on first use (about
16 minutes on two busy cores for the default grid, with a progress bar) and cached under
``$ACTIVEPOSE_CACHE_DIR/reachability`` (:mod:`activepose_envs.cache`).
"""

from __future__ import annotations

import hashlib
import pathlib
from dataclasses import astuple, dataclass

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from .cache import cache_dir, load_or_build, write_npz
from .contacts import contact_arrays
from .geometry import invert, look_at
from .kinematics import ArmIK, IKConfig
from .progress import progress_bar
from .workcell import Workcell

FORMAT = 1
#: The default map, shipped with the package (its key is checked before it is used).
PACKAGED_MAP = pathlib.Path(__file__).with_name("camera_reachability.npz")
#: Maps loaded in this process, by key (:meth:`CameraReachabilityMap.for_workcell`).
_LOADED: dict[str, "CameraReachabilityMap"] = {}


@dataclass(frozen=True)
class ReachabilityMapConfig:
    """The map's grid (world frame, metres; the default box holds the tracking scenarios'
    :class:`~activepose_envs.scenarios.MotionBounds` with a margin)."""

    x: tuple[float, float] = (-0.19, 0.29)
    y: tuple[float, float] = (-0.29, 0.19)
    z: tuple[float, float] = (0.04, 0.34)
    spacing: float = 0.08
    n_directions: int = 32
    min_elevation_deg: float = 15.0
    max_elevation_deg: float = 80.0
    standoffs: tuple[float, ...] = (0.30, 0.40)
    pos_tol: float = 3e-3  # a planning map: coarser than the execution IK's 1 mm / 0.5 deg
    rot_tol_deg: float = 1.5

    def __post_init__(self) -> None:
        if self.spacing <= 0:
            raise ValueError(f"ReachabilityMapConfig.spacing must be > 0 metres, got {self.spacing}")
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"ReachabilityMapConfig.{name} must be (low, high) with high > low, got {(lo, hi)}")
        if self.n_directions < 4:
            raise ValueError(f"ReachabilityMapConfig.n_directions must be >= 4, got {self.n_directions}")
        if not 0 <= self.min_elevation_deg < self.max_elevation_deg <= 90:
            raise ValueError("ReachabilityMapConfig needs 0 <= min_elevation_deg < max_elevation_deg <= 90")
        if not self.standoffs or min(self.standoffs) <= 0.17:
            raise ValueError(f"ReachabilityMapConfig.standoffs must be > 0.17 m (the D435's min-Z), got {self.standoffs}")

    def axes(self) -> tuple[NDArray, NDArray, NDArray]:
        """The grid's node coordinates along x, y and z."""
        def ax(lo_hi):
            lo, hi = lo_hi
            n = max(2, int(np.ceil((hi - lo) / self.spacing - 1e-9)) + 1)
            return np.linspace(lo, hi, n)
        return ax(self.x), ax(self.y), ax(self.z)


def view_directions(n: int, min_elevation_deg: float, max_elevation_deg: float) -> NDArray[np.float64]:
    """``(n, 3)`` unit directions (world frame, z up) spread with equal area over the band of
    elevations (a Fibonacci lattice in sin(elevation) and azimuth)."""
    s_lo, s_hi = np.sin(np.radians(min_elevation_deg)), np.sin(np.radians(max_elevation_deg))
    i = np.arange(n)
    s = s_lo + (s_hi - s_lo) * (i + 0.5) / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    c = np.sqrt(1 - s * s)
    return np.column_stack([c * np.cos(phi), c * np.sin(phi), s])


def _sensing_key(wc: Workcell) -> str:
    """A digest of what the map depends on in the model: the sensing arm's kinematic tree and
    collision geometry, and the static cell's geoms (not the part or the manipulation arm)."""
    m = wc.model
    base = wc.ids.sensing_base_body
    bodies = sorted(mink.get_subtree_body_ids(m, base))
    manip = set(mink.get_subtree_body_ids(m, wc.ids.manip_base_body))
    h = hashlib.sha256()
    h.update(np.round(m.body_pos[bodies], 6).tobytes())
    h.update(np.round(m.body_quat[bodies], 6).tobytes())
    h.update(np.round(m.jnt_range, 6).tobytes())
    static = [g for g in range(m.ngeom) if m.geom_bodyid[g] not in manip and m.geom_bodyid[g] != wc.ids.object_body
              and (m.geom_contype[g] or m.geom_conaffinity[g])]
    h.update(np.round(m.geom_size[static], 6).tobytes())
    h.update(np.round(m.geom_pos[static], 6).tobytes())
    h.update(m.geom_type[static].tobytes())
    return h.hexdigest()[:16]


class CameraReachabilityMap:
    """Reachability and joints of lattice views over a grid of look-at points (module docstring).

    Build or load it with :meth:`for_workcell`; query with :meth:`query`."""

    def __init__(self, config: ReachabilityMapConfig, feasible: NDArray[np.bool_], q: NDArray[np.float32],
                 directions: NDArray[np.float64]):
        self.config = config
        self.axes = config.axes()
        shape = tuple(len(a) for a in self.axes)
        n_views = (len(directions), len(config.standoffs))
        if feasible.shape != shape + n_views or q.shape != shape + n_views + (7,):
            raise ValueError(f"reachability map arrays have shapes {feasible.shape} / {q.shape}, expected "
                             f"{shape + n_views} / {shape + n_views + (7,)}")
        self.feasible = feasible
        self.q = q
        self.directions = directions
        self.standoffs = np.asarray(config.standoffs, dtype=float)

    # ------------------------------------------------------------------ building
    @classmethod
    def for_workcell(cls, wc: Workcell, config: ReachabilityMapConfig = ReachabilityMapConfig(),
                     use_cache: bool = True) -> "CameraReachabilityMap":
        """The map of ``wc``'s sensing arm: the shipped one when its key matches, else read from the
        cache, or built (progress bar) and cached. Loaded once per process and key (every planner of
        a recording or a benchmark worker shares it; ``use_cache=False`` builds anew)."""
        key = map_key(wc, config)
        if use_cache and key in _LOADED:
            return _LOADED[key]
        m = cls._read(PACKAGED_MAP, config, key) if use_cache and PACKAGED_MAP.is_file() else None
        if m is None:
            path = cache_dir("reachability", f"camera-map-{key}.npz")
            m = load_or_build(path, lambda p: cls._read(p, config, key), lambda: cls.build(wc, config),
                              lambda p, v: v.save(p, key), use_cache=use_cache)
        _LOADED[key] = m
        return m

    def save(self, path: pathlib.Path | str, key: str) -> pathlib.Path:
        """Write the map (atomically) with its ``key`` (:func:`map_key`)."""
        return write_npz(path, compressed=True, feasible=self.feasible, q=self.q, directions=self.directions,
                         key=np.array(key))

    @classmethod
    def _read(cls, path: pathlib.Path, config: ReachabilityMapConfig, key: str) -> "CameraReachabilityMap | None":
        """The map stored at ``path``, or ``None`` when its key is not ``key`` (another workcell or config)."""
        with np.load(path) as z:
            if str(z["key"]) != key:
                return None
            return cls(config, z["feasible"].astype(bool), z["q"].astype(np.float32), z["directions"])

    @classmethod
    def build(cls, wc: Workcell, config: ReachabilityMapConfig = ReachabilityMapConfig()) -> "CameraReachabilityMap":
        """Solve every (grid point, direction, standoff) view with the workcell's camera IK; the
        manipulation arm and the part are ignored (they move; planners check them)."""
        m = wc.model
        ignore = set(mink.get_subtree_geom_ids(m, wc.ids.manip_base_body)) | set(wc.ids.object_geoms.tolist())
        ik = ArmIK(wc, "sensing", "wrist_cam_optical",
                   IKConfig(pos_tol=config.pos_tol, rot_tol_deg=config.rot_tol_deg, stall_window=15),
                   ignore_geoms=ignore)
        data = wc.make_data()
        a = wc.ids.object_qpos
        data.qpos[a: a + 3] = [0.0, 0.0, -2.0]  # the part out of the way
        q_home = data.qpos.copy()
        T_base_world = invert(wc.T_world_base("sensing"))
        xs, ys, zs = config.axes()
        dirs = view_directions(config.n_directions, config.min_elevation_deg, config.max_elevation_deg)
        shape = (len(xs), len(ys), len(zs), len(dirs), len(config.standoffs))
        feasible = np.zeros(shape, dtype=bool)
        q_out = np.zeros(shape + (7,), dtype=np.float32)
        qadr = wc.ids.sensing_qpos
        # Visit the grid in a serpentine order so each solve starts from a neighbour's solution.
        order = [(i, j, k) for i in range(len(xs))
                 for j in (range(len(ys)) if i % 2 == 0 else reversed(range(len(ys))))
                 for k in (range(len(zs)) if j % 2 == 0 else reversed(range(len(zs))))]
        with progress_bar(len(order) * len(dirs) * len(config.standoffs), "camera reachability map (first use)",
                          unit="view") as bar:
            last = np.tile(q_home, (len(dirs), len(config.standoffs), 1))
            for i, j, k in order:
                p = np.array([xs[i], ys[j], zs[k]])
                for di, d in enumerate(dirs):
                    for si, r in enumerate(config.standoffs):
                        T = T_base_world @ look_at(p + r * d, p)
                        res = ik.solve(T, last[di, si])
                        if not res.feasible and not np.allclose(last[di, si], q_home):
                            res = ik.solve(T, q_home)  # the neighbour's branch may not reach it
                        if res.feasible:
                            feasible[i, j, k, di, si] = True
                            q_out[i, j, k, di, si] = res.q
                            last[di, si, qadr] = res.q
                        bar.update(1)
        return cls(config, feasible, q_out, dirs)

    # ------------------------------------------------------------------ queries
    def _cell(self, p: NDArray) -> tuple[NDArray, NDArray]:
        """Indices (8, 3) of the grid nodes around ``p`` and their trilinear weights (8,);
        outside the grid, the nearest face's nodes."""
        idx, frac = [], []
        for a, v in zip(self.axes, p):
            t = float(np.clip((v - a[0]) / (a[1] - a[0]), 0, len(a) - 1 - 1e-9))
            i0 = int(t)
            idx.append(i0)
            frac.append(t - i0)
        corners = np.array([[di, dj, dk] for di in (0, 1) for dj in (0, 1) for dk in (0, 1)])
        w = np.prod(np.where(corners == 1, np.array(frac), 1 - np.array(frac)), axis=1)
        return corners + np.array(idx), w

    def inside(self, p: NDArray) -> bool:
        """Whether the look-at point ``p`` (world) is inside the map's grid."""
        return all(a[0] - 1e-9 <= v <= a[-1] + 1e-9 for a, v in zip(self.axes, p))

    def query(self, p_world: NDArray) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """For look-at point ``p_world``: ``(reachable (D, S), joints (D, S, 7))`` of every lattice
        view (``self.directions`` x ``self.standoffs``). Reachable = every grid neighbour with
        weight > 1e-6 reaches it; joints = their weighted mean (only meaningful where reachable)."""
        nodes, w = self._cell(np.asarray(p_world, dtype=float))
        keep = w > 1e-6
        nodes, w = nodes[keep], w[keep] / w[keep].sum()
        f = self.feasible[nodes[:, 0], nodes[:, 1], nodes[:, 2]]  # (n, D, S)
        q = self.q[nodes[:, 0], nodes[:, 1], nodes[:, 2]].astype(float)  # (n, D, S, 7)
        return f.all(axis=0), np.einsum("n,ndsj->dsj", w, q)

    def reachable_share(self) -> float:
        """Share of all (grid point, view) entries the arm reaches."""
        return float(self.feasible.mean())


def map_key(wc: Workcell, config: ReachabilityMapConfig) -> str:
    """What a map depends on: its format, its config and the workcell's sensing arm and static cell."""
    return hashlib.sha256(repr((FORMAT, astuple(config), _sensing_key(wc))).encode()).hexdigest()[:16]


def arm_contacts(model: mujoco.MjModel, data: mujoco.MjData, arm: NDArray[np.bool_], other: NDArray[np.bool_]) -> bool:
    """Whether any geom of the mask ``arm`` touches (penetrates) any of the mask ``other`` in
    ``data`` (masks from :func:`~activepose_envs.contacts.geom_mask`; positions as set by the
    caller; runs ``mj_kinematics`` + ``mj_collision``)."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    g1, g2, dist = contact_arrays(data)
    return bool(np.any((dist < 0) & ((arm[g1] & other[g2]) | (arm[g2] & other[g1]))))


def main(argv: list[str] | None = None) -> int:
    """``python -m activepose_envs.reachability_map [--package-data] [--rebuild]``: build (or load)
    the default map and print its size; ``--package-data`` writes it as the shipped map."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--package-data", action="store_true", help=f"write the map to {PACKAGED_MAP.name} in the package")
    ap.add_argument("--rebuild", action="store_true", help="build anew, ignoring the shipped and cached maps")
    args = ap.parse_args(argv)
    from .objects import resolve_object
    from .workcell import WorkcellConfig, compile_workcell

    part = resolve_object("flange")  # the map does not depend on the part (it is not in its key)
    wc = compile_workcell(part.mesh, part.collision, WorkcellConfig())
    config = ReachabilityMapConfig()
    m = CameraReachabilityMap.for_workcell(wc, config, use_cache=not args.rebuild)
    print(f"camera reachability map {m.feasible.shape}: {100 * m.reachable_share():.1f} % of the views reachable")
    if args.package_data:
        m.save(PACKAGED_MAP, map_key(wc, config))
        print(f"wrote {PACKAGED_MAP} ({PACKAGED_MAP.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["CameraReachabilityMap", "PACKAGED_MAP", "ReachabilityMapConfig", "arm_contacts", "map_key",
           "view_directions"]
