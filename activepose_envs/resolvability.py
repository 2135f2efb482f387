"""Can any view resolve a part's pose? Resolvability of a resting configuration, by geometry.

A configuration (part, resting pose, position and yaw on the table) is **resolvable** when
some reachable view of it tells the true pose from every near-symmetric alternative: for
each near-symmetry ``S`` of the part (a rigid motion, part frame, that maps the part almost
onto itself), the depth images of the part at ``T`` and at ``T @ S`` seen from that view
differ by more than the sensor noise on enough pixels (the *twin rule* of
:mod:`~activepose_envs.perception.views`, applied to every symmetric alternative at once).
A part resting on the face its only feature opens on (a face-down flange or bolt plate) has
no such view at all: no camera above the table can resolve it.

* Near-symmetries: for a library part the symmetries of its twin
  (``Part.symmetry_transforms``, a continuous axis sampled every ``continuous_step_deg``); for
  a user's CAD file without a twin, :func:`near_symmetries` finds them from the mesh alone
  (every start rotation of a grid refined by point-to-point ICP; those whose surface lands
  within ``near_symmetry_tol`` diameters of itself, merged).
* The view set: ``n_directions`` directions spread evenly (Fibonacci) over the hemisphere
  above ``min_elevation_deg`` (G's lowest) at ``standoff`` (the nearest of G's range: the most
  pixels, so a configuration judged unresolvable is so from every standoff), rendered
  noise-free on the table
  (:class:`~activepose_envs.object_scene.ObjectScene`); a pixel counts when the depths differ by
  more than ``max(depth_tol_m, tol_sigmas * sigma_z(z))`` (the D435 axial noise at that
  depth), a view resolves ``S`` when at least ``max(min_pixels, min_fraction * mask)`` pixels
  count.
* Per resting pose, which directions resolve (:class:`RestResolvability`) is yaw- and
  position-invariant in the resting frame and cached on disk
  (``$ACTIVEPOSE_CACHE_DIR/resolvability/``); whether a configuration is resolvable then only
  asks whether the sensing arm reaches one of those directions there, at any of
  ``reach_standoffs`` (a reachability callback, e.g. the env's IK).
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .cache import cache_dir, load_or_build, write_atomic, write_npz
from .camera import D435_COLOR_640x480, CameraIntrinsics
from .depth_noise import depth_rms_error_m
from .geometry import invert, look_at, make_pose
from .objects import Part
from .progress import progress_bar


@dataclass(frozen=True)
class ResolvabilityConfig:
    """See the module docstring. ``near_symmetry_tol``: mean surface distance (in diameters) of
    a near-symmetry of a CAD file without a twin; ``near_symmetry_min_deg``: smaller rotations
    count as the identity."""

    n_directions: int = 128
    min_elevation_deg: float = 20.0
    standoff: float = 0.30
    reach_standoffs: tuple[float, ...] = (0.30, 0.40, 0.50)
    depth_tol_m: float = 0.002
    tol_sigmas: float = 3.0
    min_pixels: int = 30
    min_fraction: float = 0.005
    continuous_step_deg: float = 30.0
    near_symmetry_tol: float = 0.006
    near_symmetry_min_deg: float = 10.0


def hemisphere_directions(n: int, min_elevation_deg: float) -> NDArray[np.float64]:
    """``n`` unit vectors spread evenly (Fibonacci lattice, area-uniform) over the cap above
    ``min_elevation_deg`` (z up)."""
    z0 = np.sin(np.radians(min_elevation_deg))
    k = np.arange(n) + 0.5
    z = 1.0 - k / n * (1.0 - z0)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(np.maximum(0.0, 1.0 - z ** 2))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _rotation_angle_deg(R: NDArray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _icp_point_to_point(pts: NDArray, ref: NDArray, tree: cKDTree, R: NDArray, t: NDArray, iters: int
                        ) -> tuple[NDArray, NDArray, float]:
    for _ in range(iters):
        _, idx = tree.query(pts @ R.T + t)
        tgt = ref[idx]
        mu_p, mu_q = pts.mean(0), tgt.mean(0)
        U, _, Vt = np.linalg.svd((pts - mu_p).T @ (tgt - mu_q))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        t = mu_q - R @ mu_p
    d, _ = tree.query(pts @ R.T + t)
    return R, t, float(d.mean())


def near_symmetries(mesh: trimesh.Trimesh, tol: float = 0.006, min_deg: float = 10.0, n_points: int = 600,
                    iters: int = 12) -> NDArray[np.float64]:
    """Rigid motions ``(S, 4, 4)`` (part frame) that map ``mesh`` almost onto itself, identity
    excluded: each rotation of a ~30-degree grid over SO(3) (about the centre of mass) is refined
    by point-to-point ICP against the surface; it is kept when the mean surface distance is
    within ``tol`` diameters of the identity's (the sampling floor) and it turns by at least ``min_deg`` degrees; duplicates merged, and
    the set closed under composition (a product of two near-symmetries that passes the same
    test is one too), so a start the grid missed is still found."""
    from .perception.hypotheses import viewpoint_rotations

    diam = float(np.linalg.norm(mesh.extents))
    ref, _ = trimesh.sample.sample_surface(mesh, 4000, seed=1)
    pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=2)
    tree = cKDTree(ref)
    c = np.asarray(mesh.center_mass if mesh.is_volume else mesh.centroid, dtype=float)
    out: list[NDArray] = []
    # the sampling floor: the identity's own residual (finite samples never match exactly)
    _, _, floor = _icp_point_to_point(pts, ref, tree, np.eye(3), np.zeros(3), 0)

    def known(S: NDArray) -> bool:
        return any(_rotation_angle_deg(S[:3, :3] @ P[:3, :3].T) < min_deg
                   and np.linalg.norm(S[:3, 3] - P[:3, 3]) < 0.05 * diam for P in out)

    def accept(R: NDArray, t: NDArray, n_iter: int) -> bool:
        R, t, err = _icp_point_to_point(pts, ref, tree, R, t, n_iter)
        S = make_pose(R, t)
        if err > floor + tol * diam or _rotation_angle_deg(R) < min_deg or known(S):
            return False
        out.append(S)
        return True

    for R0 in viewpoint_rotations(1, 12):
        accept(R0.copy(), c - R0 @ c, iters)
    grown = True
    while grown and len(out) < 96:
        grown = False
        for A in list(out):
            for B in list(out):
                P = A @ B
                if accept(P[:3, :3].copy(), P[:3, 3].copy(), 3):
                    grown = True
    return np.stack(out) if out else np.zeros((0, 4, 4))


def part_symmetries(part: Part, config: ResolvabilityConfig = ResolvabilityConfig()) -> NDArray[np.float64]:
    """The near-symmetries a view must tell apart (identity excluded): the twin's symmetries for a
    library part, :func:`near_symmetries` of the mesh for a CAD file without a twin (cached on
    disk by mesh and tolerances)."""
    if part.twin is not None:
        S = np.asarray(part.symmetry.transforms(config.continuous_step_deg), dtype=float)
        keep = [T for T in S if _rotation_angle_deg(T[:3, :3]) > 1e-3]
        return np.stack(keep) if keep else np.zeros((0, 4, 4))
    key = hashlib.sha1(f"{config.near_symmetry_tol}-{config.near_symmetry_min_deg}-v1".encode()).hexdigest()[:12]
    path = cache_dir("resolvability", f"{part.content_hash[:16]}-symmetries-{key}.npy")
    return load_or_build(path, lambda p: np.load(p, allow_pickle=False),
                         lambda: near_symmetries(part.mesh, config.near_symmetry_tol, config.near_symmetry_min_deg),
                         lambda p, S: write_atomic(p, lambda f: np.save(f, S)))


@dataclass
class RestResolvability:
    """Which directions resolve one resting pose (resting frame: world axes, yaw 0, the part's
    centre above the origin).

    Attributes:
        directions: ``(D, 3)`` unit vectors from the part's centre to the camera.
        resolves: ``(D,)`` the view from that direction tells every near-symmetry apart.
        min_pixels: ``(D,)`` the fewest differing pixels over the near-symmetries there.
        n_symmetries: how many near-symmetries were tested (0: every view resolves).
        separates: ``(D, S)`` which near-symmetries the view from each direction tells apart from
            the pose, or ``None`` where only ``resolves`` was computed
            (:func:`rest_separability` computes it).
    """

    directions: NDArray[np.float64]
    resolves: NDArray[np.bool_]
    min_pixels: NDArray[np.int64]
    n_symmetries: int
    separates: NDArray[np.bool_] | None = None

    @property
    def any(self) -> bool:
        return bool(self.resolves.any())

    @property
    def share(self) -> float:
        return float(self.resolves.mean()) if len(self.resolves) else 0.0


def _symmetry_counts(scene, T_cam_obj: NDArray, T_cam_table: NDArray, symmetries: NDArray,
                     intrinsics: CameraIntrinsics, config: ResolvabilityConfig):
    """The twin rule at one view, one near-symmetry at a time: yields ``(differing pixels,
    pixels needed)`` for each of ``symmetries`` (the pose itself rendered once)."""
    f0, m0 = scene.render(T_cam_obj, intrinsics, T_cam_table=T_cam_table, rgb=False)
    need = pixels_needed(m0, config)
    for Sk in symmetries:
        f1, m1 = scene.render(T_cam_obj @ Sk, intrinsics, T_cam_table=T_cam_table, rgb=False)
        yield differing_pixels(f0.depth, m0, f1.depth, m1, config), need


def view_resolves(scene, T_cam_obj: NDArray, T_cam_table: NDArray, symmetries: NDArray, intrinsics: CameraIntrinsics,
                  config: ResolvabilityConfig = ResolvabilityConfig()) -> tuple[bool, int]:
    """Does one view (the part at ``T_cam_obj`` on the table ``T_cam_table``, rendered noise-free by
    ``scene``, an :class:`~activepose_envs.object_scene.ObjectScene` of the part) tell every
    near-symmetry apart? Returns ``(resolves, fewest differing pixels over the symmetries)``; stops
    at the first symmetry it cannot tell apart."""
    worst = np.iinfo(np.int64).max
    for n, need in _symmetry_counts(scene, T_cam_obj, T_cam_table, symmetries, intrinsics, config):
        worst = min(worst, n)
        if n < need:
            return False, worst
    return True, worst


def view_separates(scene, T_cam_obj: NDArray, T_cam_table: NDArray, symmetries: NDArray,
                   intrinsics: CameraIntrinsics, config: ResolvabilityConfig = ResolvabilityConfig()
                   ) -> NDArray[np.bool_]:
    """Which near-symmetries one view tells apart from the pose (:func:`view_resolves` for each
    of them, without stopping at the first it cannot): ``(S,)``."""
    return np.array([n >= need for n, need in _symmetry_counts(scene, T_cam_obj, T_cam_table, symmetries,
                                                               intrinsics, config)], dtype=bool)


def twin_tolerance(z: NDArray, config: ResolvabilityConfig = ResolvabilityConfig()) -> NDArray:
    """The twin rule's depth tolerance at depth ``z`` (metres): ``max(depth_tol_m, tol_sigmas *
    sigma_z(z))``, the D435 axial noise."""
    return np.maximum(config.depth_tol_m, config.tol_sigmas * float(depth_rms_error_m(1.0)) * z ** 2)


def differing_mask(z0: NDArray, m0: NDArray, z1: NDArray, m1: NDArray,
                   config: ResolvabilityConfig = ResolvabilityConfig()) -> NDArray[np.bool_]:
    """The pixels of either mask where two noise-free depth images of the same view differ by more
    than :func:`twin_tolerance` at the farther of the two depths."""
    return (np.abs(z0 - z1) > twin_tolerance(np.maximum(z0, z1), config)) & (m0 | m1)


def differing_pixels(z0: NDArray, m0: NDArray, z1: NDArray, m1: NDArray,
                     config: ResolvabilityConfig = ResolvabilityConfig()) -> int:
    """The twin rule's count: how many pixels :func:`differing_mask` marks."""
    return int(differing_mask(z0, m0, z1, m1, config).sum())


def pixels_needed(mask: NDArray, config: ResolvabilityConfig = ResolvabilityConfig()) -> float:
    """The twin rule's threshold for a view whose part mask is ``mask``."""
    return max(config.min_pixels, config.min_fraction * max(int(mask.sum()), 1))


def separable_pairs(depths: NDArray, masks: NDArray, config: ResolvabilityConfig = ResolvabilityConfig()
                    ) -> NDArray[np.bool_]:
    """``(k, k)``: which of ``k`` poses one view tells apart by the twin rule, from their noise-free
    depth images ``(k, H, W)`` and masks of that view: ``[a, b]`` when they differ on at least
    ``max(min_pixels, min_fraction * mask of a)`` pixels (the diagonal is False)."""
    k = len(depths)
    need = [pixels_needed(m, config) for m in masks]
    out = np.zeros((k, k), dtype=bool)
    for a in range(k):
        for b in range(a + 1, k):
            n = differing_pixels(depths[a], masks[a], depths[b], masks[b], config)
            out[a, b], out[b, a] = n >= need[a], n >= need[b]
    return out


def some_view_resolves(scene, cameras: list[NDArray], T_base_obj: NDArray, T_base_table: NDArray,
                       symmetries: NDArray, intrinsics: CameraIntrinsics,
                       config: ResolvabilityConfig = ResolvabilityConfig()) -> bool:
    """Does any of the camera poses ``cameras`` (each ``T_base_cam``) resolve the part at
    ``T_base_obj`` on the table ``T_base_table`` (:func:`view_resolves`)? ``True`` for a part
    without near-symmetries (nothing to tell apart)."""
    if not len(symmetries):
        return True
    for T_base_cam in cameras:
        T_cam_base = invert(T_base_cam)
        if view_resolves(scene, T_cam_base @ T_base_obj, T_cam_base @ T_base_table, symmetries, intrinsics, config)[0]:
            return True
    return False


def _cache_path(part: Part, T_rest: NDArray, config: ResolvabilityConfig) -> pathlib.Path:
    key = hashlib.sha1(json.dumps(asdict(config), sort_keys=True).encode() + np.round(T_rest, 6).tobytes())
    return cache_dir("resolvability", f"{part.content_hash[:16]}-{key.hexdigest()[:16]}.npz")


def rest_resolvability(part: Part, T_rest: NDArray, config: ResolvabilityConfig = ResolvabilityConfig(),
                       symmetries: NDArray | None = None, intrinsics: CameraIntrinsics = D435_COLOR_640x480
                       ) -> RestResolvability:
    """Which directions resolve ``part`` resting as ``T_rest`` (world <- part, lowest point on
    z = 0); cached on disk by part, resting pose and config."""
    return load_or_build(_cache_path(part, T_rest, config), _read_rest,
                         lambda: _compute_rest(part, T_rest, config, symmetries, intrinsics), _write_rest)


def rest_separability(part: Part, T_rest: NDArray, config: ResolvabilityConfig = ResolvabilityConfig(),
                      symmetries: NDArray | None = None, intrinsics: CameraIntrinsics = D435_COLOR_640x480
                      ) -> RestResolvability:
    """:func:`rest_resolvability` with ``separates`` filled in: for every direction, which
    near-symmetries its view tells apart (what :func:`configuration_resolvable` needs with
    ``jointly=True``); cached on disk beside it (every symmetry rendered at every direction: about
    ``n_directions x S`` renders once per resting pose)."""
    path = _cache_path(part, T_rest, config)
    path = path.with_name(path.stem + "-separates-v1.npz")
    return load_or_build(path, _read_rest,
                         lambda: _compute_rest(part, T_rest, config, symmetries, intrinsics, every_symmetry=True),
                         _write_rest)


def _read_rest(path: pathlib.Path) -> RestResolvability:
    with np.load(path) as z:
        sep = z["separates"].astype(bool) if "separates" in z.files else None
        return RestResolvability(z["directions"], z["resolves"].astype(bool), z["min_pixels"], int(z["n_symmetries"]),
                                 sep)


def _write_rest(path: pathlib.Path, out: RestResolvability) -> None:
    extra = {} if out.separates is None else {"separates": out.separates}
    write_npz(path, directions=out.directions, resolves=out.resolves, min_pixels=out.min_pixels,
              n_symmetries=out.n_symmetries, **extra)


def _compute_rest(part: Part, T_rest: NDArray, config: ResolvabilityConfig, symmetries: NDArray | None,
                  intrinsics: CameraIntrinsics, every_symmetry: bool = False) -> RestResolvability:
    from .object_scene import ObjectScene, ObjectSceneConfig

    S = part_symmetries(part, config) if symmetries is None else np.asarray(symmetries, dtype=float)
    dirs = hemisphere_directions(config.n_directions, config.min_elevation_deg)
    resolves = np.ones(len(dirs), dtype=bool)
    min_px = np.full(len(dirs), np.iinfo(np.int64).max, dtype=np.int64)
    separates = np.ones((len(dirs), len(S)), dtype=bool) if every_symmetry else None
    T_rest = np.asarray(T_rest, dtype=float)
    centre = T_rest[:3, :3] @ part.mesh.bounds.mean(axis=0) + T_rest[:3, 3]
    if len(S):
        scene = ObjectScene(part.mesh, ObjectSceneConfig(max_size=(intrinsics.width, intrinsics.height)))
        bar = progress_bar(len(dirs), f"resolvability of {part.name} (a resting pose)", unit="view")
        try:
            for k, d in enumerate(dirs):
                T_cam_world = invert(look_at(centre + config.standoff * d, centre))
                if every_symmetry:
                    separates[k] = view_separates(scene, T_cam_world @ T_rest, T_cam_world, S, intrinsics, config)
                    resolves[k] = bool(separates[k].all())
                else:
                    resolves[k], min_px[k] = view_resolves(scene, T_cam_world @ T_rest, T_cam_world, S, intrinsics,
                                                           config)
                bar.update(1)
        finally:
            bar.close()
            scene.close()
    return RestResolvability(dirs, resolves, min_px, len(S), separates)


def configuration_resolvable(rest: RestResolvability, T_world_obj: NDArray, T_rest: NDArray, centre_obj: NDArray,
                             standoffs: tuple[float, ...], reachable: Callable[[NDArray], bool],
                             jointly: bool = False) -> tuple[bool, int]:
    """Is a configuration resolvable: does ``reachable(T_world_cam)`` accept a view from one of
    ``rest``'s resolving directions, turned by the configuration's yaw (``T_world_obj`` against
    its resting pose ``T_rest``), at one of ``standoffs``? Returns ``(resolvable, reachability
    checks made)``; stops at the first reachable view.

    ``jointly``: resolvable by a *set* of views, each near-symmetry told apart by some reachable
    view (not necessarily the same one: a flange whose notch no single view shows apart from
    every twin may still have each twin ruled out by one view or another); needs ``rest.separates``
    (:func:`rest_separability`)."""
    R_yaw = np.asarray(T_world_obj, dtype=float)[:3, :3] @ np.asarray(T_rest, dtype=float)[:3, :3].T
    c = np.asarray(T_world_obj, dtype=float)[:3, :3] @ centre_obj + np.asarray(T_world_obj, dtype=float)[:3, 3]
    if jointly:
        if rest.separates is None:
            raise ValueError("jointly=True needs the per-symmetry separability (rest_separability), "
                             "this RestResolvability has only 'resolves'")
        if rest.n_symmetries == 0:
            return True, 0
        if not rest.separates.any(axis=0).all():
            return False, 0  # a twin no direction tells apart, reachable or not
        n = 0
        known: dict[int, bool] = {}

        def seen_from(k: int) -> bool:
            nonlocal n
            if k not in known:
                known[k] = False
                for r in standoffs:
                    n += 1
                    if reachable(look_at(c + r * (R_yaw @ rest.directions[k]), c)):
                        known[k] = True
                        break
            return known[k]

        # the twin the fewest directions tell apart first (a hidden configuration fails there
        # early); each direction's reachability is checked at most once
        for s in np.argsort(rest.separates.sum(axis=0), kind="stable"):
            dirs = np.flatnonzero(rest.separates[:, s])
            if any(known.get(int(k), False) for k in dirs):
                continue
            if not any(seen_from(int(k)) for k in dirs if int(k) not in known):
                return False, n
        return True, n
    if not rest.any:
        return False, 0
    n = 0
    for r in standoffs:
        for k in np.flatnonzero(rest.resolves):
            n += 1
            if reachable(look_at(c + r * (R_yaw @ rest.directions[k]), c)):
                return True, n
    return False, n


__all__ = ["differing_mask", "differing_pixels", "pixels_needed", "twin_tolerance", "separable_pairs", "ResolvabilityConfig", "RestResolvability", "configuration_resolvable", "hemisphere_directions",
           "near_symmetries", "part_symmetries", "rest_resolvability", "rest_separability", "some_view_resolves",
           "view_resolves", "view_separates"]
