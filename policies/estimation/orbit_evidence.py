"""Feature evidence between a pose and its symmetric twins, from every real view.

A part with near-symmetries ``S_k`` (a flange's six bolt holes and its flip, a bolt plate's four,
a hex bar's twelve; :func:`~activepose_envs.resolvability.part_symmetries`) has, for any pose
``A``, the **orbit** ``A @ S_k``: poses that put every surface but the part's small feature in
the same place.  Seen from any camera, the depth images of two orbit members are identical
except where the feature is, *whatever A's own millimetre of misalignment* (it is shared by the
whole orbit).  Comparing orbit members instead of independently fitted hypotheses therefore
removes the alignment noise that swamps a small feature in the estimator's score (a sub-degree
offset moves the visibility-aware score by as much as a 6 mm pocket or a notch does): only the
pixels where the members differ are compared, and there the observation either shows the
feature or the plain surface.

Per real view (:func:`orbit_log_evidence`):

* the members are rendered noise-free with the table from the view's camera, all in one window
  (:meth:`~policies.estimation.imagination.RobotImagination.depths`), the observed depth cut to
  the same window;
* a pixel *agrees* with a member when the observed depth is within the twin rule's tolerance of
  the member's (``max(depth_tol_m, tol_sigmas * sigma_z(z))``, the D435 axial noise); pixels
  where the observation is closer than every member by more than that are an occluder (the other
  arm, the gripper) and count for nobody, pixels without depth neither;
* the view's best member ``b`` is the one most pixels agree with among the pixels where the
  members differ; every other member ``k`` that **the view can tell apart from b by the twin
  rule** (their noise-free depths differ on at least ``max(min_pixels, min_fraction * mask)``
  pixels, :mod:`activepose_envs.resolvability`) loses
  ``log_odds * min(cap, (agree_b - agree_k) / need)`` over those pixels. A view that cannot tell
  two members apart adds nothing about them, however many views there are: the sub-threshold
  differences are what misalignment and sensor noise also produce, and summing them over views is
  what made summed scores confidently wrong on hidden features.

The log-evidence of the members is the sum over views, shifted so the best is 0.
:class:`~policies.estimation.posterior.PosePosterior` adds it to the anchor's score for every
member (``orbit`` in :class:`~policies.estimation.posterior.PosteriorConfig`).  ``need`` pixels'
lead is ``log_odds`` (4 by default: odds of ~55 to 1 from one decisive view, so one view that
shows the feature on the twin rule's threshold takes the posterior entropy of a two-way tie from
1 to ~0.1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from activepose_envs.resolvability import ResolvabilityConfig, differing_mask, pixels_needed, twin_tolerance


@dataclass(frozen=True)
class OrbitEvidenceConfig:
    """``log_odds``: the log-odds one view adds for a lead of the twin rule's ``need`` pixels;
    ``cap``: one view adds at most ``cap * log_odds`` against a member (a single view never
    outweighs any number of others by more than that); ``twin_rule``: the tolerance and the
    pixels needed (:class:`~activepose_envs.resolvability.ResolvabilityConfig`, the benchmark's
    resolvability uses the same)."""

    log_odds: float = 6.0
    cap: float = 2.0
    twin_rule: ResolvabilityConfig = field(default_factory=ResolvabilityConfig)

    def __post_init__(self) -> None:
        if not self.log_odds > 0:
            raise ValueError(f"log_odds must be > 0, got {self.log_odds}")
        if not self.cap > 0:
            raise ValueError(f"cap must be > 0, got {self.cap}")


@dataclass
class OrbitEvidence:
    """The evidence over one orbit (:func:`orbit_log_evidence`)."""

    members: NDArray[np.float64]  # (k, 4, 4) T_base_obj, the anchor first
    log_evidence: NDArray[np.float64]  # (k,) <= 0, the best member 0
    deciding_views: NDArray[np.int64]  # (k,) views that told the member apart from that view's best
    per_view: NDArray[np.float64]  # (k, n_views) each view's contribution


def orbit_members(anchor: NDArray, symmetries: NDArray) -> NDArray[np.float64]:
    """``anchor @ S_k`` for the identity and every near-symmetry ``S_k`` (part frame), the anchor first."""
    A = np.asarray(anchor, dtype=float)
    S = np.asarray(symmetries, dtype=float).reshape(-1, 4, 4)
    return np.concatenate([A[None], A[None] @ S]) if len(S) else A[None].copy()


def view_log_evidence(z_obs: NDArray, Z: NDArray, M: NDArray, config: OrbitEvidenceConfig = OrbitEvidenceConfig()
                      ) -> NDArray[np.float64]:
    """One view's contribution (module docstring) from the observed depth ``z_obs`` ``(h, w)``
    (0 where invalid) and the members' noise-free depths ``Z`` and masks ``M`` ``(k, h, w)`` in
    the same window; ``(k,)``, 0 for the view's best member and for every member the view cannot
    tell apart from it."""
    tr = config.twin_rule
    z_obs = np.asarray(z_obs, dtype=float)
    Z = np.asarray(Z, dtype=float)
    M = np.asarray(M, dtype=bool)
    k = len(Z)
    out = np.zeros(k)
    if k < 2:
        return out
    valid = np.isfinite(z_obs) & (z_obs > 0)
    tol = twin_tolerance(Z, tr)  # (k, h, w)
    agree = valid[None] & (np.abs(z_obs[None] - Z) <= tol)
    occluder = valid & np.all(z_obs[None] < Z - tol, axis=0)
    usable = valid & ~occluder
    # pixels where some members differ beyond the tolerance, on some member's mask
    differ = (np.ptp(Z, axis=0) > twin_tolerance(Z.max(axis=0), tr)) & M.any(axis=0) & usable
    if not differ.any():
        return out
    counts = (agree & differ[None]).sum(axis=(1, 2))
    b = int(np.argmax(counts))
    need = pixels_needed(M[b], tr)
    for j in range(k):
        if j == b:
            continue
        pair = differing_mask(Z[b], M[b], Z[j], M[j], tr)
        if int(pair.sum()) < need:  # the view cannot tell j from b (twin rule on the renders)
            continue
        px = pair & usable
        lead = int((agree[b] & px).sum()) - int((agree[j] & px).sum())
        if lead > 0:
            out[j] = -config.log_odds * min(config.cap, lead / need)
    return out


def orbit_log_evidence(imagination, views: list, anchor: NDArray, symmetries: NDArray,
                       config: OrbitEvidenceConfig = OrbitEvidenceConfig()) -> OrbitEvidence:
    """The orbit of ``anchor`` (``T_base_obj``) under ``symmetries`` and its log-evidence on the
    real ``views`` (each with ``obs``, an :class:`~activepose_envs.perception.protocol.Observation`
    of the full image, and ``T_base_cam``), rendered by ``imagination`` (a
    :class:`~policies.estimation.imagination.RobotImagination` with the views' intrinsics)."""
    members = orbit_members(anchor, symmetries)
    k = len(members)
    per_view = np.zeros((k, len(views)))
    for n, v in enumerate(views):
        r = imagination.depths(v.T_base_cam, members, return_window=True)
        if r is None:
            continue
        Z, M, (u0, v0, w, h) = r
        z_obs = np.asarray(v.obs.depth, dtype=float)[v0:v0 + h, u0:u0 + w]
        per_view[:, n] = view_log_evidence(z_obs, Z, M, config)
    L = per_view.sum(axis=1)
    L = L - L.max() if k else L
    return OrbitEvidence(members, L, (per_view < 0).sum(axis=1), per_view)





def refine_symmetry(mesh, S: NDArray, n_points: int = 5000, n_reference: int = 60000, iters: int = 40,
                    keep: float = 0.8) -> NDArray[np.float64]:
    """A near-symmetry ``S`` (part frame) made exact on the symmetric part of the surface: trimmed
    point-to-point ICP of the surface mapped by ``S`` onto itself, the ``1 - keep`` worst-matching
    points (the feature that breaks the symmetry) left out of every fit. A mesh-found
    near-symmetry (:func:`~activepose_envs.resolvability.near_symmetries`, fitted to the whole
    surface, feature included) is 0.5-1.2 degrees off on the hex bar; its orbit members would then
    differ on every edge, not only at the feature."""
    import trimesh
    from scipy.spatial import cKDTree

    ref, _ = trimesh.sample.sample_surface(mesh, n_reference, seed=3)
    pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=4)
    tree = cKDTree(ref)
    T = np.asarray(S, dtype=float).copy()
    for _ in range(iters):
        q = pts @ T[:3, :3].T + T[:3, 3]
        d, i = tree.query(q)
        m = d <= np.quantile(d, keep)
        a, b = pts[m], ref[i[m]]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = cb - R @ ca
    return T


def orbit_symmetries(part) -> NDArray[np.float64]:
    """The symmetries whose orbits :func:`orbit_log_evidence` compares: for a library part with a
    discrete symmetry, its twin's (exact); for a CAD file without a twin, its mesh-found
    near-symmetries each made exact by :func:`refine_symmetry` (cached on disk by mesh). A
    continuous symmetry axis (a shaft, a peg) has no finite orbit: ``(0, 4, 4)`` (the posterior
    then works without orbit evidence)."""
    from activepose_envs.cache import cache_dir, load_or_build, write_atomic
    from activepose_envs.resolvability import part_symmetries

    if part.twin is not None:
        if int(part.symmetry.order) == 0:
            return np.zeros((0, 4, 4))
        return part_symmetries(part)
    S = part_symmetries(part)
    if not len(S):
        return S
    path = cache_dir("orbit", f"{part.content_hash[:16]}-exact-symmetries-v1.npy")
    return load_or_build(path, lambda p: np.load(p, allow_pickle=False),
                         lambda: np.stack([refine_symmetry(part.mesh, s) for s in S]),
                         lambda p, out: write_atomic(p, lambda f: np.save(f, out)))

__all__ = ["OrbitEvidence", "OrbitEvidenceConfig", "orbit_log_evidence", "orbit_members", "orbit_symmetries",
           "refine_symmetry", "view_log_evidence"]
