"""Per-part precomputation for render-and-compare: surface samples and a nearest-point grid.

:class:`ModelData` holds everything the estimator needs about a CAD model, derived
once from its mesh and cached in memory and on disk:

* ``points`` / ``normals``: area-uniform surface samples with outward face normals,
  ordered **coarse to fine** so that ``points[:level_counts[k]]`` has a spacing of about
  ``level_spacing[k]`` (a nested voxel-grid subsampling: each level only adds points in
  voxels the coarser levels left empty).  Scoring picks the coarsest prefix whose
  spacing is below one grid cell's footprint, so its cost follows the image size of
  the part, not the mesh's triangle count.
* ``grid_index``: a voxel grid over the model's bounding box plus a margin whose
  every voxel stores the row of the nearest finest-level surface point (exact nearest
  neighbour of the voxel centre, by KD-tree at build time).  ICP looks correspondences
  up in O(1).  The voxel is ``diameter / grid_resolution`` (0.6-0.9 mm for the
  library parts).

Everything scales with the part's diameter, so any CAD file works without tuning.
Disk cache: ``$ACTIVEPOSE_CACHE_DIR/estimator/<content_hash>-<params hash>.npz``
(default ``~/.cache/activepose_gym``); an unwritable cache directory only costs the
rebuild (about a second per part).
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from ..cache import cache_dir, load_or_build, write_npz

#: Bump when the content of a ModelData changes for the same parameters.
MODEL_FORMAT_VERSION = 2


@dataclass(frozen=True)
class ModelParams:
    """Parameters of the per-part precomputation (all relative to the part diameter).

    Attributes:
        level_divisions: surface-sample spacings as ``diameter / d`` for each level,
            coarse to fine (default 24, 48, 96, 192: 3.4 / 1.7 / 0.85 / 0.42 mm for the
            flange).
        grid_resolution: nearest-point grid voxel = ``diameter / grid_resolution``.
        grid_margin: the grid extends this fraction of the diameter beyond the
            bounding box on every side (points outside are clamped to the border).
        oversample: dense samples drawn per finest-level point before subsampling.
        sharp_edge_deg: mesh edges whose faces meet at more than this angle are
            *sharp*; each sample stores its distance to the nearest one so that its
            splat never overhangs the edge.
        seed: sampling seed (the result is deterministic).
    """

    level_divisions: tuple[int, ...] = (24, 48, 96, 192)
    grid_resolution: int = 128
    grid_margin: float = 0.15
    oversample: float = 3.0
    sharp_edge_deg: float = 35.0
    seed: int = 0

    def digest(self) -> str:
        payload = json.dumps({"v": MODEL_FORMAT_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ModelData:
    """Precomputed model of one CAD mesh (see the module docstring). Read-only arrays."""

    points: NDArray[np.float32]  # (P, 3)
    normals: NDArray[np.float32]  # (P, 3)
    edge_dist: NDArray[np.float32]  # (P,) distance to the nearest sharp edge (m)
    level_counts: NDArray[np.int64]  # (L,) prefix lengths, coarse to fine
    level_spacing: NDArray[np.float64]  # (L,) metres
    grid_index: NDArray[np.int32]  # (nx, ny, nz) rows of grid_points
    grid_points: NDArray[np.float32]  # (G, 3)
    grid_normals: NDArray[np.float32]  # (G, 3)
    grid_origin: NDArray[np.float64]  # (3,)
    voxel: float
    diameter: float
    two_sided: bool  # the mesh is not watertight: normals may be inconsistent

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    def level_for_spacing(self, max_spacing: float) -> int:
        """Number of points of the coarsest level whose spacing is <= ``max_spacing``."""
        ok = np.nonzero(self.level_spacing <= max_spacing)[0]
        k = int(ok[0]) if len(ok) else len(self.level_spacing) - 1
        return int(self.level_counts[k])


def mesh_diameter(mesh: trimesh.Trimesh) -> float:
    """Largest distance between two points of the mesh (over its convex-hull vertices)."""
    try:
        pts = np.asarray(mesh.convex_hull.vertices, dtype=float)
    except Exception:  # flat or degenerate meshes have no 3D hull
        pts = np.asarray(mesh.vertices, dtype=float)
    best = 0.0
    for s in range(0, len(pts), 2048):
        blk = pts[s: s + 2048]
        best = max(best, float((((blk[:, None] - pts[None]) ** 2).sum(-1)).max()))
    return float(np.sqrt(best))


def _nested_levels(points: NDArray, spacings: NDArray, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    """Order ``points`` coarse to fine by nested voxel subsampling; returns (order, counts)."""
    perm = rng.permutation(len(points))
    pts = points[perm]
    selected = np.zeros(len(pts), dtype=bool)
    order: list[NDArray] = []
    counts = []
    lo = pts.min(axis=0)
    for s in spacings:
        keys3 = np.floor((pts - lo) / s).astype(np.int64)
        dims = keys3.max(axis=0) + 1
        keys = (keys3[:, 0] * dims[1] + keys3[:, 1]) * dims[2] + keys3[:, 2]
        occupied = np.unique(keys[selected])
        cand = np.nonzero(~selected & ~np.isin(keys, occupied))[0]
        _, first = np.unique(keys[cand], return_index=True)
        new = cand[np.sort(first)]
        selected[new] = True
        order.append(new)
        counts.append(int(selected.sum()))
    return perm[np.concatenate(order)], np.asarray(counts, dtype=np.int64)


def _nearest_point_grid(points: NDArray[np.float32], lo: NDArray, dims: NDArray, voxel: float,
                        band: float = 4.0) -> NDArray[np.int32]:
    """Row of the nearest surface point for every voxel centre.

    Exact (KD-tree) within ``band`` voxels of the surface, where ICP residuals are
    computed; farther out the nearest *seeded voxel* from a Euclidean distance transform
    (error below one voxel, only used to pull far-off points back).
    """
    ijk = np.floor((points - lo) / voxel).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < dims), axis=1)
    seed_of = np.full(tuple(dims), -1, dtype=np.int64)
    seed_of[tuple(ijk[inside].T)] = np.nonzero(inside)[0]
    dist, nearest = distance_transform_edt(seed_of < 0, return_indices=True)
    grid = seed_of[tuple(nearest)]
    near = np.nonzero(dist.ravel() <= band)[0]
    centres = lo + (np.stack(np.unravel_index(near, tuple(dims)), axis=1) + 0.5) * voxel
    _, idx = cKDTree(points.astype(np.float64)).query(centres, k=1)
    flat = grid.reshape(-1)
    flat[near] = idx
    return np.ascontiguousarray(flat.reshape(tuple(dims)).astype(np.int32))


def _sharp_edge_distance(mesh: trimesh.Trimesh, points: NDArray, sharp_deg: float, spacing: float
                         ) -> NDArray[np.float32]:
    """Distance of every point to the nearest sharp mesh edge (inf when there is none)."""
    angles = np.asarray(mesh.face_adjacency_angles)
    edges = np.asarray(mesh.face_adjacency_edges)[angles > np.radians(sharp_deg)]
    if len(edges) == 0:
        return np.full(len(points), np.inf, dtype=np.float32)
    a = mesh.vertices[edges[:, 0]]
    b = mesh.vertices[edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    n_seg = np.maximum(1, np.ceil(length / (0.5 * spacing)).astype(int))
    idx = np.repeat(np.arange(len(edges)), n_seg + 1)
    frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n_seg])
    samples = a[idx] + frac[:, None] * (b - a)[idx]
    d, _ = cKDTree(samples).query(points.astype(np.float64), k=1)
    return np.asarray(d, dtype=np.float32)


def build_model_data(mesh: trimesh.Trimesh, params: ModelParams = ModelParams()) -> ModelData:
    """Sample the surface and build the nearest-point grid (about a second per part)."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("the model must be a non-empty trimesh.Trimesh (metres, part frame)")
    diameter = mesh_diameter(mesh)
    if not np.isfinite(diameter) or diameter <= 0:
        raise ValueError("the model mesh is degenerate (zero diameter)")
    rng = np.random.default_rng(params.seed)
    spacings = diameter / np.asarray(params.level_divisions, dtype=float)
    area = float(mesh.area)
    n_dense = int(min(2_000_000, max(20_000, params.oversample * area / spacings[-1] ** 2)))
    pts, face = trimesh.sample.sample_surface(mesh, n_dense, seed=int(params.seed))
    nrm = np.asarray(mesh.face_normals, dtype=float)[face]
    order, counts = _nested_levels(np.asarray(pts), spacings, rng)
    points = np.ascontiguousarray(pts[order], dtype=np.float32)
    normals = np.ascontiguousarray(nrm[order], dtype=np.float32)

    voxel = diameter / params.grid_resolution
    lo = np.asarray(mesh.bounds[0], dtype=float) - params.grid_margin * diameter
    hi = np.asarray(mesh.bounds[1], dtype=float) + params.grid_margin * diameter
    dims = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 2)
    grid_index = _nearest_point_grid(points, lo, dims, voxel)
    edge_dist = _sharp_edge_distance(mesh, points, params.sharp_edge_deg, spacings[-1])
    return ModelData(
        points=points, normals=normals, edge_dist=edge_dist, level_counts=counts, level_spacing=spacings,
        grid_index=grid_index, grid_points=points, grid_normals=normals,
        grid_origin=lo, voxel=float(voxel), diameter=float(diameter),
        two_sided=not bool(mesh.is_watertight),
    )


# --------------------------------------------------------------------------- caching

_MEMORY: dict[str, ModelData] = {}


def estimator_cache_dir() -> pathlib.Path:
    """``$ACTIVEPOSE_CACHE_DIR/estimator`` (default ``~/.cache/activepose_gym/estimator``)."""
    return cache_dir("estimator")


def _save(path: pathlib.Path, data: ModelData) -> None:
    arrays = {k: v for k, v in data.__dict__.items() if isinstance(v, np.ndarray) and k != "grid_points"
              and k != "grid_normals"}
    scalars = {"voxel": data.voxel, "diameter": data.diameter, "two_sided": data.two_sided}
    write_npz(path, compressed=True, scalars=np.array(json.dumps(scalars)), **arrays)


def _load(path: pathlib.Path) -> ModelData:
    with np.load(path, allow_pickle=False) as z:
        scalars = json.loads(str(z["scalars"]))
        arrays = {k: z[k] for k in z.files if k != "scalars"}
    return ModelData(grid_points=arrays["points"], grid_normals=arrays["normals"], **arrays,
                     voxel=float(scalars["voxel"]), diameter=float(scalars["diameter"]),
                     two_sided=bool(scalars["two_sided"]))


def model_data_for(mesh: trimesh.Trimesh, content_hash: str, params: ModelParams = ModelParams()) -> ModelData:
    """The :class:`ModelData` of ``mesh``, from memory, disk, or built once (then stored;
    :func:`activepose_envs.cache.load_or_build`)."""
    key = f"{content_hash[:24]}-{params.digest()}"
    if key in _MEMORY:
        return _MEMORY[key]
    data = load_or_build(estimator_cache_dir() / f"{key}.npz", _load, lambda: build_model_data(mesh, params), _save)
    for v in data.__dict__.values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    _MEMORY[key] = data
    return data


__all__ = ["ModelData", "ModelParams", "build_model_data", "estimator_cache_dir", "mesh_diameter",
           "model_data_for"]
