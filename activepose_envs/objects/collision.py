"""Collision geometry for MuJoCo: convex pieces whose union approximates a part.

MuJoCo collides every mesh geom through its convex hull, so a concave part
needs several convex pieces.  Two ways to get them are provided:

* :func:`convex_decomposition` for arbitrary meshes (user CAD).  It uses
  CoACD (``coacd==1.0.14``) and caches the result on disk, because a
  decomposition takes from a fraction of a second to tens of seconds.  A mesh
  that is already convex is returned as its hull without running CoACD.
* Exact construction from convex primitives in half-space form
  (:class:`Polytope`, :func:`prism`, :func:`ring_sectors`, :func:`subtract`),
  used by the procedural library where the construction is known; it is
  exact (up to polygonal approximation of circles) and takes milliseconds.

The cache directory is ``$ACTIVEPOSE_CACHE_DIR`` or, if unset,
``~/.cache/activepose_gym``; decompositions live in its ``collision/``
sub-directory, keyed by the mesh content hash and the parameters.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import manifold3d
import numpy as np
import trimesh
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from .. import cache as _cache
from .part import mesh_content_hash

#: Meshes whose volume is at least this fraction of their convex hull's are
#: treated as convex and returned as ``(hull,)``.
CONVEX_VOLUME_RATIO = 0.995
#: Pieces whose largest inscribed ball is smaller than this radius (metres)
#: are dropped as slivers.
MIN_PIECE_RADIUS = 2e-4
#: A decomposition should cover at least this fraction of the mesh volume.
MIN_COVERAGE = 0.95

_CACHE_FORMAT = 1


# --------------------------------------------------------------------------
# manifold3d conversion
# --------------------------------------------------------------------------


def to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    """Convert a watertight trimesh to a ``manifold3d.Manifold`` (float64).

    Raises ``ValueError`` if manifold3d rejects the mesh (not an oriented
    2-manifold)."""
    m = manifold3d.Manifold(
        manifold3d.Mesh64(
            vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
            tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64),
        )
    )
    if m.status() != manifold3d.Error.NoError:
        raise ValueError(f"mesh is not a closed oriented manifold: {m.status()}")
    return m


def from_manifold(m: manifold3d.Manifold) -> trimesh.Trimesh:
    """Convert a ``manifold3d.Manifold`` back to a (watertight) trimesh."""
    out = m.to_mesh64()
    vertices = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=True)


def union_volume(meshes: Iterable[trimesh.Trimesh]) -> float:
    """Volume of the union of closed meshes (m^3), via manifold3d."""
    manifolds = [to_manifold(m) for m in meshes]
    if not manifolds:
        return 0.0
    return float(manifold3d.Manifold.batch_boolean(manifolds, manifold3d.OpType.Add).volume())


def intersection_volume(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Volume of ``a`` intersected with ``b`` (m^3), via manifold3d."""
    return float((to_manifold(a) ^ to_manifold(b)).volume())


# --------------------------------------------------------------------------
# exact construction from convex primitives (half-space form)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Polytope:
    """A convex polytope ``{x in R^3 : A @ x <= b}``.

    Rows of ``A`` are unit normals.  Used to build collision pieces exactly
    from construction primitives (prisms, cones, half-spaces).
    """

    A: np.ndarray
    b: np.ndarray

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        b = np.asarray(self.b, dtype=float).reshape(-1)
        if A.shape[1] != 3 or A.shape[0] != b.shape[0]:
            raise ValueError(f"Polytope needs A (m,3) and b (m,), got {A.shape}, {b.shape}")
        norms = np.linalg.norm(A, axis=1)
        if np.any(norms < 1e-12):
            raise ValueError("Polytope half-space normals must be non-zero")
        object.__setattr__(self, "A", A / norms[:, None])
        object.__setattr__(self, "b", b / norms)

    def intersect(self, other: Polytope) -> Polytope:
        """The intersection of two polytopes."""
        return Polytope(np.vstack([self.A, other.A]), np.concatenate([self.b, other.b]))

    def with_halfspace(self, normal: Sequence[float], offset: float) -> Polytope:
        """This polytope cut by the half-space ``normal @ x <= offset``."""
        return Polytope(np.vstack([self.A, normal]), np.append(self.b, offset))

    def transformed(self, transform: np.ndarray) -> Polytope:
        """The polytope moved by a rigid 4x4 ``transform``."""
        rot, trans = np.asarray(transform, float)[:3, :3], np.asarray(transform, float)[:3, 3]
        A = self.A @ rot.T  # y = R x + t  =>  A R^T (y - t) <= b
        return Polytope(A, self.b + A @ trans)

    def chebyshev(self) -> tuple[np.ndarray, float] | None:
        """Centre and radius of the largest inscribed ball, or ``None`` if the
        polytope is empty or unbounded."""
        m = self.A.shape[0]
        res = linprog(
            c=np.array([0.0, 0.0, 0.0, -1.0]),
            A_ub=np.hstack([self.A, np.ones((m, 1))]),
            b_ub=self.b,
            bounds=[(None, None)] * 3 + [(0.0, None)],
            method="highs",
        )
        if res.status != 0:
            return None
        return np.asarray(res.x[:3]), float(res.x[3])

    def to_mesh(self, min_radius: float = MIN_PIECE_RADIUS) -> trimesh.Trimesh | None:
        """The polytope as a convex watertight mesh, or ``None`` when it is
        empty, unbounded or thinner than ``2 * min_radius``."""
        cheb = self.chebyshev()
        if cheb is None or cheb[1] < min_radius:
            return None
        hs = HalfspaceIntersection(np.hstack([self.A, -self.b[:, None]]), cheb[0])
        points = hs.intersections[np.all(np.isfinite(hs.intersections), axis=1)]
        hull = trimesh.convex.convex_hull(points)
        return hull if hull.volume > 0 else None


def polygon_halfplanes(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``(A2, b2)`` with ``A2 @ p <= b2`` for a convex
    counter-clockwise polygon ``(n, 2)``."""
    poly = np.asarray(polygon, dtype=float)
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward for CCW
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals, np.einsum("ij,ij->i", normals, poly)


def regular_polygon(
    radius: float, sections: int, phase: float = 0.0, circumscribed: bool = False
) -> np.ndarray:
    """Counter-clockwise regular polygon ``(sections, 2)`` approximating a
    circle of ``radius``.  Vertices lie on the circle (inscribed) or the edges
    touch it (``circumscribed=True``, so the polygon contains the circle).
    The first vertex is at angle ``phase`` (radians)."""
    angles = phase + 2.0 * np.pi * np.arange(sections) / sections
    r = radius / np.cos(np.pi / sections) if circumscribed else radius
    return np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1)


def clip_polygon(polygon: np.ndarray, normal: Sequence[float], offset: float) -> np.ndarray:
    """Clip a convex polygon ``(n, 2)`` to the half-plane ``normal @ p <= offset``
    (Sutherland-Hodgman); keeps counter-clockwise order."""
    poly = np.asarray(polygon, dtype=float)
    n = np.asarray(normal, dtype=float)
    out: list[np.ndarray] = []
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        dp, dq = n @ p - offset, n @ q - offset
        if dp <= 0:
            out.append(p)
        if dp * dq < 0:
            out.append(p + (q - p) * (dp / (dp - dq)))
    return np.asarray(out).reshape(-1, 2)


def prism(
    halfplanes: tuple[np.ndarray, np.ndarray], z_min: float, z_max: float
) -> Polytope:
    """Extrude a 2D convex region ``A2 @ (x, y) <= b2`` between two z planes."""
    A2, b2 = halfplanes
    A = np.hstack([np.asarray(A2, dtype=float), np.zeros((len(A2), 1))])
    A = np.vstack([A, [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    return Polytope(A, np.concatenate([np.asarray(b2, dtype=float), [z_max, -z_min]]))


def box(lower: Sequence[float], upper: Sequence[float]) -> Polytope:
    """An axis-aligned box ``lower <= x <= upper``."""
    eye = np.eye(3)
    return Polytope(
        np.vstack([eye, -eye]),
        np.concatenate([np.asarray(upper, float), -np.asarray(lower, float)]),
    )


def ring_sectors(
    outer: tuple[np.ndarray, np.ndarray], hole: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Convex 2D pieces covering ``outer`` minus a convex ``hole``.

    ``outer`` is a convex region in half-plane form, ``hole`` a convex
    counter-clockwise polygon that contains the origin strictly.  For every
    hole edge the piece is ``outer`` cut to the cone from the origin through
    that edge and to the far side of the edge line; the pieces are convex,
    do not enter the hole, and together cover ``outer`` outside the hole.
    """
    A_out, b_out = outer
    hole = np.asarray(hole, dtype=float)
    A_hole, b_hole = polygon_halfplanes(hole)
    if np.any(b_hole <= 0):
        raise ValueError("ring_sectors: the hole polygon must contain the origin")
    pieces = []
    for i in range(len(hole)):
        h0, h1 = hole[i], hole[(i + 1) % len(hole)]
        rows = [
            [h0[1], -h0[0]],  # left of the ray through h0: cross(h0, p) >= 0
            [-h1[1], h1[0]],  # right of the ray through h1: cross(h1, p) <= 0
            -A_hole[i],  # beyond the hole edge
        ]
        A = np.vstack([A_out, rows])
        b = np.concatenate([b_out, [0.0, 0.0, -b_hole[i]]])
        pieces.append((A, b))
    return pieces


def subtract(piece: Polytope, cutter: Polytope) -> list[Polytope]:
    """Convex pieces covering ``piece`` minus the convex ``cutter``.

    A point outside a convex cutter violates at least one of its
    half-spaces, so ``piece`` minus ``cutter`` is the union of ``piece`` cut
    to the far side of each cutter face.  Returns ``[piece]`` when the two
    do not overlap; empty results are dropped later by :meth:`Polytope.to_mesh`.
    """
    overlap = piece.intersect(cutter).chebyshev()
    if overlap is None or overlap[1] < 1e-9:
        return [piece]
    return [piece.with_halfspace(-a, -b) for a, b in zip(cutter.A, cutter.b)]


def polytopes_to_meshes(
    polytopes: Iterable[Polytope], min_radius: float = MIN_PIECE_RADIUS
) -> tuple[trimesh.Trimesh, ...]:
    """Convert polytopes to convex meshes, dropping empty ones and slivers."""
    meshes = (p.to_mesh(min_radius) for p in polytopes)
    return tuple(m for m in meshes if m is not None)


# --------------------------------------------------------------------------
# generic convex decomposition (CoACD) with an on-disk cache
# --------------------------------------------------------------------------


def cache_dir() -> Path:
    """The root cache directory (``$ACTIVEPOSE_CACHE_DIR`` or
    ``~/.cache/activepose_gym``; :func:`activepose_envs.cache.cache_dir`)."""
    return _cache.cache_dir()


def _coacd_version() -> str:
    try:
        return metadata.version("coacd")
    except metadata.PackageNotFoundError:
        return "missing"


def validate_pieces(pieces: Sequence[trimesh.Trimesh]) -> None:
    """Raise ``ValueError`` unless every piece is a finite, convex, closed
    mesh with positive volume."""
    if len(pieces) == 0:
        raise ValueError("collision decomposition produced no pieces")
    for i, piece in enumerate(pieces):
        if not np.all(np.isfinite(piece.vertices)):
            raise ValueError(f"collision piece {i} has non-finite vertices")
        if not piece.is_watertight or not piece.is_convex:
            raise ValueError(f"collision piece {i} is not a closed convex mesh")
        if not piece.volume > 0:
            raise ValueError(f"collision piece {i} has non-positive volume {piece.volume}")


def is_convex_enough(mesh: trimesh.Trimesh, ratio: float = CONVEX_VOLUME_RATIO) -> bool:
    """True if a watertight mesh fills at least ``ratio`` of its convex hull."""
    if not mesh.is_watertight:
        return False
    hull_volume = float(mesh.convex_hull.volume)
    return hull_volume > 0 and float(mesh.volume) >= ratio * hull_volume


def coverage(mesh: trimesh.Trimesh, pieces: Sequence[trimesh.Trimesh]) -> float:
    """Fraction of a watertight mesh's volume covered by the union of pieces."""
    union = manifold3d.Manifold.batch_boolean(
        [to_manifold(p) for p in pieces], manifold3d.OpType.Add
    )
    return float((to_manifold(mesh) ^ union).volume()) / float(mesh.volume)


def coacd_available() -> bool:
    """Whether the CoACD package can be imported."""
    try:
        import coacd  # noqa: F401
    except ImportError:
        return False
    return True


def _component_hulls(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """Fallback decomposition: the convex hull of every connected component."""
    hulls = []
    for component in mesh.split(only_watertight=False):
        try:
            hull = component.convex_hull
        except Exception:  # flat / degenerate component
            continue
        if hull.volume > 0:
            hulls.append(hull)
    return hulls or [mesh.convex_hull]


def _run_coacd(
    mesh: trimesh.Trimesh, max_pieces: int, threshold: float, seed: int
) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    result = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)),
        threshold=threshold,
        max_convex_hull=max_pieces,
        seed=seed,
    )
    pieces = []
    for vertices, faces in result:
        if len(vertices) < 4 or not np.all(np.isfinite(vertices)):
            continue
        try:
            hull = trimesh.Trimesh(vertices, faces, process=True).convex_hull
        except Exception:  # flat / degenerate piece
            continue
        if hull.volume > 0:
            pieces.append(hull)
    return pieces


def _cache_path(mesh_hash: str, params: dict) -> Path:
    key = hashlib.sha256(
        json.dumps({"mesh": mesh_hash, **params}, sort_keys=True).encode()
    ).hexdigest()
    return cache_dir() / "collision" / f"{key}.npz"


def _load_cached(path: Path) -> tuple[trimesh.Trimesh, ...]:
    with np.load(path) as data:
        count = int(data["count"])
        pieces = tuple(
            trimesh.Trimesh(data[f"v{i}"], data[f"f{i}"], process=False)
            for i in range(count)
        )
    validate_pieces(pieces)  # ValueError: a damaged entry, rebuilt
    return pieces


def _store_cached(path: Path, pieces: Sequence[trimesh.Trimesh]) -> None:
    arrays: dict[str, np.ndarray] = {"count": np.asarray(len(pieces))}
    for i, piece in enumerate(pieces):
        arrays[f"v{i}"] = np.asarray(piece.vertices, dtype=np.float64)
        arrays[f"f{i}"] = np.asarray(piece.faces, dtype=np.int64)
    _cache.write_npz(path, **arrays)


def convex_decomposition(
    mesh: trimesh.Trimesh,
    max_pieces: int = 16,
    *,
    threshold: float = 0.05,
    seed: int = 0,
    use_cache: bool = True,
) -> tuple[trimesh.Trimesh, ...]:
    """Approximate ``mesh`` by at most ``max_pieces`` convex pieces.

    A mesh that is already (almost) convex, i.e. watertight with at least
    :data:`CONVEX_VOLUME_RATIO` of its hull's volume, is returned as
    ``(hull,)`` immediately.  Without CoACD installed, the hulls of the
    connected components are returned (with a ``RuntimeWarning``, uncached).
    Otherwise CoACD runs with concavity
    ``threshold`` (smaller = more, tighter pieces) and a fixed ``seed``; the
    result is cached under :func:`cache_dir` keyed by the mesh content hash,
    the parameters and the CoACD version.

    Every returned piece is a finite convex hull with positive volume.  For
    watertight input a coverage below :data:`MIN_COVERAGE` of the mesh
    volume triggers a ``RuntimeWarning``.
    """
    if max_pieces < 1:
        raise ValueError(f"max_pieces must be >= 1, got {max_pieces}")
    if len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("convex_decomposition needs a non-empty mesh with finite vertices")
    if max_pieces == 1 or is_convex_enough(mesh):
        pieces: tuple[trimesh.Trimesh, ...] = (mesh.convex_hull,)
        validate_pieces(pieces)
        return pieces

    if not coacd_available():
        warnings.warn(
            "CoACD is not installed (pip install coacd==1.0.14); approximating the "
            "collision geometry by the convex hull of each connected component",
            RuntimeWarning,
            stacklevel=2,
        )
        pieces = tuple(_component_hulls(mesh))
        validate_pieces(pieces)
        return pieces

    params = {
        "format": _CACHE_FORMAT,
        "coacd": _coacd_version(),
        "max_pieces": int(max_pieces),
        "threshold": float(threshold),
        "seed": int(seed),
    }
    if not use_cache:
        return _decompose(mesh, max_pieces, threshold, seed)
    # decomposed once across concurrent processes (activepose_envs.cache.load_or_build)
    return _cache.load_or_build(_cache_path(mesh_content_hash(mesh), params), _load_cached,
                                lambda: _decompose(mesh, max_pieces, threshold, seed), _store_cached)


def _decompose(mesh: trimesh.Trimesh, max_pieces: int, threshold: float, seed: int) -> tuple[trimesh.Trimesh, ...]:
    """CoACD's pieces of ``mesh``, validated (the hull if CoACD gives none), warning on a low coverage."""
    pieces = tuple(_run_coacd(mesh, max_pieces, threshold, seed))
    if not pieces:  # CoACD failed: fall back to the hull rather than nothing
        warnings.warn(
            "CoACD returned no usable piece; using the convex hull as collision",
            RuntimeWarning,
            stacklevel=2,
        )
        pieces = (mesh.convex_hull,)
    validate_pieces(pieces)
    try:
        covered = coverage(mesh, pieces) if mesh.is_watertight and mesh.volume > 0 else 1.0
    except ValueError:  # manifold3d rejects the mesh: coverage unknown
        covered = 1.0
    if covered < MIN_COVERAGE:
        warnings.warn(
            f"collision pieces cover only {covered:.1%} of the mesh volume; "
            "lower `threshold` for a tighter decomposition",
            RuntimeWarning,
            stacklevel=2,
        )
    return pieces
