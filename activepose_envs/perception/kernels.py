"""Compiled inner loops of the render-and-compare estimator (numba, ``nogil``, cached).

Three kernels, each over a contiguous range ``[h0, h1)`` of hypotheses so that the
caller can split a batch over threads (:func:`run_split`); numba's own ``parallel=True``
mode was measured to be much slower on two cores than two plain threads (FACTS.md):

* :func:`icp_refine` -- robust point-to-plane Gauss-Newton ICP of the observed points
  onto the model, all hypotheses at once, correspondences from a precomputed
  nearest-surface-point voxel grid of the model (no KD-tree at run time).
* :func:`score_poses` -- visibility-aware pixel counting: splat the model's surface
  points into a z-buffer on a coarse grid of image cells and compare with the observed
  depth and mask cell by cell.
* :func:`visibility_counts` -- how much of the model's unoccluded silhouette at one pose
  is confirmed by the observation (tracking validity).

Caching: ``cache=True`` writes the compiled code next to this module
(``__pycache__``).  When that directory is not writable (a read-only install) and the
user has not set ``NUMBA_CACHE_DIR``, it is pointed at
``$ACTIVEPOSE_CACHE_DIR/numba`` (default ``~/.cache/activepose_gym/numba``) *before*
the kernels are defined.  Without numba the same functions run as plain Python (correct
but several hundred times slower); a warning says so.
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
import warnings
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np


def _configure_numba_cache() -> str | None:
    """Point numba's cache at a writable directory when the package one is not."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    here = pathlib.Path(__file__).resolve().parent
    pycache = here / "__pycache__"
    try:
        pycache.mkdir(exist_ok=True)
        writable = os.access(pycache, os.W_OK | os.X_OK)
    except OSError:
        writable = False
    if writable:
        return None
    root = os.environ.get("ACTIVEPOSE_CACHE_DIR") or "~/.cache/activepose_gym"
    target = pathlib.Path(root).expanduser() / "numba"
    target.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(target)
    if "numba" in sys.modules:  # already imported elsewhere: update its live config too
        from numba.core import config as _cfg

        _cfg.CACHE_DIR = str(target)
    return str(target)


NUMBA_CACHE_DIR = _configure_numba_cache()

try:
    import numba

    HAVE_NUMBA = True

    def _jit(fn: Callable) -> Callable:
        return numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)

except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    warnings.warn(
        "numba is not installed: the pose estimator runs its kernels as plain Python "
        "(seconds per view instead of milliseconds). Install numba==0.68.1.",
        RuntimeWarning,
        stacklevel=2,
    )

    def _jit(fn: Callable) -> Callable:
        return fn


# --------------------------------------------------------------------------- small linear algebra


@_jit
def _solve6(A: np.ndarray, b: np.ndarray, out: np.ndarray) -> bool:
    """Solve the SPD 6x6 system ``A x = b`` by Cholesky; False if not positive definite."""
    L = np.zeros((6, 6))
    for i in range(6):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.zeros(6)
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]
    return True


@_jit
def _rodrigues(wx: float, wy: float, wz: float, R: np.ndarray) -> None:
    """Rotation matrix of the rotation vector ``(wx, wy, wz)`` into ``R`` (3x3)."""
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-12:
        R[0, 0] = 1.0; R[0, 1] = -wz; R[0, 2] = wy  # noqa: E702
        R[1, 0] = wz; R[1, 1] = 1.0; R[1, 2] = -wx  # noqa: E702
        R[2, 0] = -wy; R[2, 1] = wx; R[2, 2] = 1.0  # noqa: E702
        return
    kx, ky, kz = wx / th, wy / th, wz / th
    s, c = math.sin(th), math.cos(th)
    v = 1.0 - c
    R[0, 0] = c + kx * kx * v
    R[0, 1] = kx * ky * v - kz * s
    R[0, 2] = kx * kz * v + ky * s
    R[1, 0] = ky * kx * v + kz * s
    R[1, 1] = c + ky * ky * v
    R[1, 2] = ky * kz * v - kx * s
    R[2, 0] = kz * kx * v - ky * s
    R[2, 1] = kz * ky * v + kx * s
    R[2, 2] = c + kz * kz * v


# --------------------------------------------------------------------------- ICP


def _jit_reassoc(fn: Callable) -> Callable:
    """Like :func:`_jit` but lets LLVM reorder sums so the reductions vectorise."""
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"}, error_model="numpy")(fn)


@_jit_reassoc
def _gram(J: np.ndarray, w: np.ndarray, r: np.ndarray, n: int, A: np.ndarray, b: np.ndarray) -> None:
    """``A = J^T diag(w) J`` and ``b = J^T diag(w) r`` over the first ``n`` columns of
    ``J`` (6, N); every reduction runs over contiguous memory so LLVM vectorises it."""
    for a in range(6):
        ja = J[a]
        s = 0.0
        for i in range(n):
            s += ja[i] * r[i] * w[i]
        b[a] = s
    for a in range(6):
        ja = J[a]
        for c in range(a + 1):
            jc = J[c]
            s = 0.0
            for i in range(n):
                s += ja[i] * jc[i] * w[i]
            A[a, c] = s
            A[c, a] = s


@_jit
def icp_refine(
    poses: np.ndarray,  # (H, 4, 4) float64, T_cam_obj, refined in place
    scene: np.ndarray,  # (M, 3) float32 observed points, camera frame
    grid_index: np.ndarray,  # (nx, ny, nz) int32 -> row of feat
    feat: np.ndarray,  # (P, 9) float32 model samples: point m, outward normal n, m x n (model frame)
    origin: np.ndarray,  # (3,) float64 model-frame position of voxel (0, 0, 0)'s corner
    inv_voxel: float,
    thresholds: np.ndarray,  # (iters,) float64 correspondence distance per iteration
    inlier_tol: float,  # |point-to-plane residual| counted as an inlier at the end
    max_rot: float,  # largest rotation step (rad)
    max_trans: float,  # largest translation step (m)
    two_sided: bool,  # accept model normals facing away from the camera
    n_model: int,  # feat[:n_model] feed the projective term; 0 disables it
    depth: np.ndarray,  # (H, W) float32 observed depth (0 = invalid)
    mask: np.ndarray,  # (H, W) bool object mask
    fx: float, fy: float, cx: float, cy: float,
    behind_tol: float,  # model points farther than this behind the observed surface are hidden
    final_pass: bool,  # one more pass after the last update for exact final statistics
    out_A: np.ndarray,  # (H, 6, 6) normal matrix of the last iteration (model-frame twist)
    out_stats: np.ndarray,  # (H, 4): scene inliers, scene correspondences, their SSE, projective inliers
    h0: int,
    h1: int,
) -> None:
    """Robust point-to-plane ICP of the observation onto the model for hypotheses ``h0..h1``.

    *Scene term*: the correspondence of an observed point is the model sample stored in
    its voxel of the model-frame grid (~1 mm), weighted by the kernel
    ``(1 - d^2/thr^2)^2`` of the point-to-point distance ``d`` (0 beyond ``thr``) and
    dropped when the model normal faces away from the camera.

    *Projective term* (KinectFusion-style data association): every camera-facing model
    sample ``feat[:n_model]`` that projects onto a mask pixel with valid depth is paired
    with that pixel's back-projected point (same kernel, model normal) -- unless it lies
    more than ``behind_tol`` *behind* the observed surface (hidden: no evidence).  It
    keeps the model's visible surface from floating in front of the observation, which
    the scene term alone allows (a partial view of a rim slides onto the far wall of a
    bore).

    Gauss-Newton in the model frame: residual ``n . (R^T (q - t) - m)``, Jacobian
    ``[m x n, n]`` (precomputed per sample) for the twist ``(w, v)``; update
    ``R <- R exp(w), t <- t + R v`` from Levenberg-damped normal equations, the step
    clamped to ``max_rot`` / ``max_trans``.  ``out_A`` is the last normal matrix.
    """
    M = scene.shape[0]
    Hh, W = depth.shape
    nx, ny, nz = grid_index.shape
    n_iter = thresholds.shape[0]
    ifx = 1.0 / fx
    ify = 1.0 / fy
    o0, o1, o2 = origin[0], origin[1], origin[2]
    qn2 = np.empty(M)
    for k in range(M):
        qn2[k] = 0.09 * (scene[k, 0] ** 2 + scene[k, 1] ** 2 + scene[k, 2] ** 2)
    A = np.zeros((6, 6))
    b = np.zeros(6)
    x = np.zeros(6)
    dR = np.zeros((3, 3))
    Jb = np.empty((6, M + n_model))
    wb = np.empty(M + n_model)
    rb = np.empty(M + n_model)
    for h in range(h0, h1):
        T = poses[h]
        n_pass = n_iter + 1 if final_pass else n_iter
        for it in range(n_pass):
            last = it == n_pass - 1
            exact = last and final_pass
            thr = thresholds[it] if it < n_iter else thresholds[n_iter - 1]
            thr2 = thr * thr
            inv_thr2 = 1.0 / thr2
            n_used = 0
            n_in = 0
            n_in_p = 0
            sse = 0.0
            cnt = 0
            r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
            r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
            r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
            tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
            ux = r00 * tx + r10 * ty + r20 * tz  # u = R^T t
            uy = r01 * tx + r11 * ty + r21 * tz
            uz = r02 * tx + r12 * ty + r22 * tz
            for k in range(M + n_model):
                if k < M:
                    qx, qy, qz = scene[k, 0], scene[k, 1], scene[k, 2]
                    wx = r00 * qx + r10 * qy + r20 * qz  # R^T q
                    wy = r01 * qx + r11 * qy + r21 * qz
                    wz = r02 * qx + r12 * qy + r22 * qz
                    px, py, pz = wx - ux, wy - uy, wz - uz
                    ix = int((px - o0) * inv_voxel)
                    iy = int((py - o1) * inv_voxel)
                    iz = int((pz - o2) * inv_voxel)
                    ix = 0 if ix < 0 else (nx - 1 if ix >= nx else ix)
                    iy = 0 if iy < 0 else (ny - 1 if iy >= ny else iy)
                    iz = 0 if iz < 0 else (nz - 1 if iz >= nz else iz)
                    g = grid_index[ix, iy, iz]
                    ex, ey, ez = px - feat[g, 0], py - feat[g, 1], pz - feat[g, 2]
                    d2 = ex * ex + ey * ey + ez * ez
                    if d2 >= thr2:
                        continue
                    nmx, nmy, nmz = feat[g, 3], feat[g, 4], feat[g, 5]
                    if not two_sided:
                        fq = nmx * wx + nmy * wy + nmz * wz  # n_c . q
                        if fq > 0.0 and fq * fq > qn2[k]:
                            continue  # model normal faces away from the camera
                    r = nmx * ex + nmy * ey + nmz * ez
                    n_used += 1
                    if abs(r) <= inlier_tol:
                        n_in += 1
                    sse += r * r
                    j0, j1, j2 = feat[g, 6], feat[g, 7], feat[g, 8]
                else:
                    i = k - M
                    mx, my, mz = feat[i, 0], feat[i, 1], feat[i, 2]
                    nmx, nmy, nmz = feat[i, 3], feat[i, 4], feat[i, 5]
                    if nmx * (mx + ux) + nmy * (my + uy) + nmz * (mz + uz) >= 0.0:  # n_c . m_c
                        if not two_sided:
                            continue
                        nmx, nmy, nmz = -nmx, -nmy, -nmz
                    zc = r20 * mx + r21 * my + r22 * mz + tz
                    if zc <= 1e-4:
                        continue
                    izc = 1.0 / zc
                    fu = fx * (r00 * mx + r01 * my + r02 * mz + tx) * izc + cx
                    fv = fy * (r10 * mx + r11 * my + r12 * mz + ty) * izc + cy
                    if fu < 0.0 or fv < 0.0 or fu >= W or fv >= Hh:
                        continue
                    iu = int(fu)
                    iv = int(fv)
                    if not mask[iv, iu]:
                        continue
                    d = depth[iv, iu]
                    if d <= 0.0 or d < zc - behind_tol:
                        continue  # hidden behind the observed surface: no evidence
                    qx = (iu + 0.5 - cx) * ifx * d
                    qy = (iv + 0.5 - cy) * ify * d
                    ex = r00 * qx + r10 * qy + r20 * d - ux - mx
                    ey = r01 * qx + r11 * qy + r21 * d - uy - my
                    ez = r02 * qx + r12 * qy + r22 * d - uz - mz
                    d2 = ex * ex + ey * ey + ez * ez
                    if d2 >= thr2:
                        continue
                    r = nmx * ex + nmy * ey + nmz * ez
                    if abs(r) <= inlier_tol:
                        n_in_p += 1
                    j0 = my * nmz - mz * nmy
                    j1 = mz * nmx - mx * nmz
                    j2 = mx * nmy - my * nmx
                if exact:
                    w = 1.0
                else:
                    u = 1.0 - d2 * inv_thr2
                    w = u * u
                Jb[0, cnt] = j0
                Jb[1, cnt] = j1
                Jb[2, cnt] = j2
                Jb[3, cnt] = nmx
                Jb[4, cnt] = nmy
                Jb[5, cnt] = nmz
                wb[cnt] = w
                rb[cnt] = r
                cnt += 1
            _gram(Jb, wb, rb, cnt, A, b)
            if last:
                out_A[h, :, :] = A
                out_stats[h, 0] = n_in
                out_stats[h, 1] = n_used
                out_stats[h, 2] = sse
                out_stats[h, 3] = n_in_p
                if final_pass:
                    break
            if n_used < 6:
                continue
            tr = 0.0
            for a_ in range(6):
                tr += A[a_, a_]
            for a_ in range(6):
                A[a_, a_] += 1e-3 * A[a_, a_] + 1e-7 * tr
            if not _solve6(A, b, x):
                continue
            wn = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            if wn > max_rot:
                sc = max_rot / wn
                x[0] *= sc; x[1] *= sc; x[2] *= sc  # noqa: E702
            vn = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
            if vn > max_trans:
                sc = max_trans / vn
                x[3] *= sc; x[4] *= sc; x[5] *= sc  # noqa: E702
            _rodrigues(x[0], x[1], x[2], dR)
            # t <- t + R v ; R <- R dR
            T[0, 3] += r00 * x[3] + r01 * x[4] + r02 * x[5]
            T[1, 3] += r10 * x[3] + r11 * x[4] + r12 * x[5]
            T[2, 3] += r20 * x[3] + r21 * x[4] + r22 * x[5]
            for rr in range(3):
                a0 = T[rr, 0]
                a1 = T[rr, 1]
                a2 = T[rr, 2]
                T[rr, 0] = a0 * dR[0, 0] + a1 * dR[1, 0] + a2 * dR[2, 0]
                T[rr, 1] = a0 * dR[0, 1] + a1 * dR[1, 1] + a2 * dR[2, 1]
                T[rr, 2] = a0 * dR[0, 2] + a1 * dR[1, 2] + a2 * dR[2, 2]
        # re-orthonormalise (Gram-Schmidt on the columns) against drift
        c0 = T[:3, 0].copy()
        c0 /= math.sqrt(c0[0] ** 2 + c0[1] ** 2 + c0[2] ** 2)
        c1 = T[:3, 1] - (T[0, 1] * c0[0] + T[1, 1] * c0[1] + T[2, 1] * c0[2]) * c0
        c1 /= math.sqrt(c1[0] ** 2 + c1[1] ** 2 + c1[2] ** 2)
        T[0, 0], T[1, 0], T[2, 0] = c0[0], c0[1], c0[2]
        T[0, 1], T[1, 1], T[2, 1] = c1[0], c1[1], c1[2]
        T[0, 2] = c0[1] * c1[2] - c0[2] * c1[1]
        T[1, 2] = c0[2] * c1[0] - c0[0] * c1[2]
        T[2, 2] = c0[0] * c1[1] - c0[1] * c1[0]


# --------------------------------------------------------------------------- scoring


@_jit
def _splat(
    T: np.ndarray, points: np.ndarray, normals: np.ndarray, edge_dist: np.ndarray, n_points: int,
    fx: float, fy: float, cx: float, cy: float,
    u0: float, v0: float, cell: float, half: float, gw: int, gh: int, two_sided: bool,
    zbuf: np.ndarray, bbox: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray,
) -> int:
    """Z-buffer the model's camera-facing surface points into ``zbuf`` (gh, gw) as surfels.

    Cell ``(r, c)`` is sampled along the ray through the image point
    ``(u0 + c*cell + half, v0 + r*cell + half)``, i.e. direction ``(ray_x[c], ray_y[r], 1)``.
    Each point is a disc in its tangent plane of radius 1.2 cell footprints, shrunk to
    the point's distance to the nearest sharp edge (>= 0.35 footprints) so that discs do
    not overhang edges (which would put surface in front of what is seen through a hole
    or past a rim).  The disc is intersected with the rays of the 2x2 cells around the
    point's sub-cell position and writes the exact ray depth where a ray hits it
    (hole-free for a point spacing up to ~1.5 cell footprints; slanted surfaces get their
    true depth and grazing ones do not bleed into neighbouring cells).  ``bbox`` receives
    (c0, c1, r0, r1) of the touched cells.  Returns the number of points on the grid.
    """
    r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
    r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
    r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    ux = r00 * tx + r10 * ty + r20 * tz  # R^T t: n_c . p_c = n . (m + R^T t)
    uy = r01 * tx + r11 * ty + r21 * tz
    uz = r02 * tx + r12 * ty + r22 * tz
    inv_cell = 1.0 / cell
    shift = half / cell
    kfoot = cell / (fx if fx < fy else fy)
    cmin, cmax, rmin, rmax = gw, -1, gh, -1
    n_on = 0
    for i in range(n_points):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        nx_, ny_, nz_ = normals[i, 0], normals[i, 1], normals[i, 2]
        facing = nx_ * (px + ux) + ny_ * (py + uy) + nz_ * (pz + uz)
        if facing >= 0.0:
            if not two_sided:
                continue
            nx_, ny_, nz_, facing = -nx_, -ny_, -nz_, -facing
        z = r20 * px + r21 * py + r22 * pz + tz
        if z <= 1e-4:
            continue
        iz = 1.0 / z
        x = r00 * px + r01 * py + r02 * pz + tx
        y = r10 * px + r11 * py + r12 * pz + ty
        fu = ((fx * x * iz + cx) - u0) * inv_cell - shift
        fv = ((fy * y * iz + cy) - v0) * inv_cell - shift
        if fu < -1.0 or fv < -1.0 or fu >= gw or fv >= gh:
            continue
        iu = int(math.floor(fu))
        iv = int(math.floor(fv))
        n_on += 1
        ncx = r00 * nx_ + r01 * ny_ + r02 * nz_
        ncy = r10 * nx_ + r11 * ny_ + r12 * nz_
        ncz = r20 * nx_ + r21 * ny_ + r22 * nz_
        foot = kfoot * z
        rad = 1.2 * foot
        ed = edge_dist[i]
        if ed < rad:
            rad = ed if ed > 0.35 * foot else 0.35 * foot
        rad2 = rad * rad
        c_lo = iu if iu >= 0 else 0
        c_hi = iu + 1 if iu + 1 < gw else gw - 1
        r_lo = iv if iv >= 0 else 0
        r_hi = iv + 1 if iv + 1 < gh else gh - 1
        for rr in range(r_lo, r_hi + 1):
            ry = ray_y[rr]
            for cc in range(c_lo, c_hi + 1):
                rx = ray_x[cc]
                den = ncx * rx + ncy * ry + ncz
                if den > -1e-6:
                    continue
                zc = facing / den  # ray depth at the tangent plane: n.p / n.r (both negative)
                hx, hy, hz = rx * zc - x, ry * zc - y, zc - z
                if hx * hx + hy * hy + hz * hz > rad2:
                    continue  # the ray misses this surfel's disc
                if zc < zbuf[rr, cc]:
                    zbuf[rr, cc] = zc
        if c_lo < cmin:
            cmin = c_lo
        if c_hi > cmax:
            cmax = c_hi
        if r_lo < rmin:
            rmin = r_lo
        if r_hi > rmax:
            rmax = r_hi
    bbox[0], bbox[1], bbox[2], bbox[3] = cmin, cmax, rmin, rmax
    return n_on


@_jit
def _rays(u0: float, v0: float, cell: float, half: float, gw: int, gh: int,
          fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    ray_x = np.empty(gw)
    ray_y = np.empty(gh)
    for c in range(gw):
        ray_x[c] = (u0 + c * cell + half - cx) / fx
    for r in range(gh):
        ray_y[r] = (v0 + r * cell + half - cy) / fy
    return ray_x, ray_y


@_jit
def score_poses(
    poses: np.ndarray,  # (H, 4, 4) float64
    points: np.ndarray,  # (P, 3) float32 model surface samples (LOD-ordered)
    normals: np.ndarray,  # (P, 3) float32
    edge_dist: np.ndarray,  # (P,) float32 distance to the nearest sharp edge
    n_points: int,  # use points[:n_points]
    fx: float, fy: float, cx: float, cy: float,
    u0: float, v0: float, cell: float, half: float,  # cell (r, c) is sampled at u0 + c*cell + half
    obs_depth: np.ndarray,  # (gh, gw) float32 observed depth at cell centres (0 = invalid)
    obs_label: np.ndarray,  # (gh, gw) uint8: 0 background, 1 object mask, 2 background next to the mask
    n_mask_valid: int,  # cells with label 1 and valid depth
    tau: float,  # depth agreement margin (m)
    two_sided: bool,
    out: np.ndarray,  # (H, 4) float64: inliers, see-through, unexplained, model cells
    h0: int,
    h1: int,
) -> None:
    """Visibility-aware pixel-count comparison of rendered hypotheses with the observation.

    Per cell with rendered model depth ``z`` and observed depth ``d`` (valid):

    * ``|z - d| <= tau`` on a mask cell: **inlier**;
    * ``z < d - tau`` (the camera sees *through* where the model claims a surface): a
      **see-through** violation, on mask and background cells alike (not on the one-cell
      border around the mask, which absorbs splat dilation and mask edge noise);
    * ``z > d - tau`` off the mask: the model is hidden behind something closer -- no
      penalty;
    * a valid mask cell with no model surface within ``tau`` (none rendered, or the
      model lies behind it): **unexplained**.

    Cells with invalid depth count for nothing.
    """
    gh, gw = obs_depth.shape
    zbuf = np.empty((gh, gw), dtype=np.float32)
    bbox = np.zeros(4, dtype=np.int64)
    inf = np.float32(np.inf)
    ray_x, ray_y = _rays(u0, v0, cell, half, gw, gh, fx, fy, cx, cy)
    zbuf[:, :] = inf
    for h in range(h0, h1):
        _splat(poses[h], points, normals, edge_dist, n_points, fx, fy, cx, cy, u0, v0, cell, half, gw, gh,
               two_sided, zbuf, bbox, ray_x, ray_y)
        inl = 0
        see = 0
        behind_mask = 0
        covered_mask = 0
        model_cells = 0
        if bbox[1] >= 0:
            for r in range(bbox[2], bbox[3] + 1):
                for c in range(bbox[0], bbox[1] + 1):
                    z = zbuf[r, c]
                    if z == inf:
                        continue
                    model_cells += 1
                    d = obs_depth[r, c]
                    if d <= 0.0:
                        continue
                    lab = obs_label[r, c]
                    diff = z - d
                    if lab == 1:
                        covered_mask += 1
                        if diff < -tau:
                            see += 1
                        elif diff <= tau:
                            inl += 1
                        else:
                            behind_mask += 1
                    elif lab == 0:
                        if diff < -tau:
                            see += 1
            zbuf[bbox[2]: bbox[3] + 1, bbox[0]: bbox[1] + 1] = inf
        out[h, 0] = inl
        out[h, 1] = see
        out[h, 2] = (n_mask_valid - covered_mask) + behind_mask
        out[h, 3] = model_cells


@_jit
def visibility_counts(
    T: np.ndarray, points: np.ndarray, normals: np.ndarray, edge_dist: np.ndarray, n_points: int,
    fx: float, fy: float, cx: float, cy: float, cell: float,
    depth: np.ndarray,  # (H, W) float32 full-resolution observed depth
    mask: np.ndarray,  # (H, W) bool object mask
    tau: float, two_sided: bool, max_cells: int,
) -> np.ndarray:
    """Counts for the tracking validity test at one pose.

    Renders the model (unclipped by the image) on cells of ``cell`` pixels and returns
    ``[model_cells, cells_inside_image, confirmed_cells, unknown_cells]`` where
    *confirmed* cells are inside the image, on the mask and agree with the observed depth
    within ``tau``, and *unknown* ones are on the mask without valid depth.
    The grid is limited to ``max_cells`` per side (the model is then coarsened).
    """
    H, W = depth.shape
    res = np.zeros(4)
    r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
    r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
    r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    umin, umax, vmin, vmax = 1e18, -1e18, 1e18, -1e18
    for i in range(n_points):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        z = r20 * px + r21 * py + r22 * pz + tz
        if z <= 1e-4:
            continue
        x = r00 * px + r01 * py + r02 * pz + tx
        y = r10 * px + r11 * py + r12 * pz + ty
        u = fx * x / z + cx
        v = fy * y / z + cy
        umin = min(umin, u)
        umax = max(umax, u)
        vmin = min(vmin, v)
        vmax = max(vmax, v)
    if umax < umin:
        return res
    span = max(umax - umin, vmax - vmin) + 2.0 * cell
    c = max(cell, span / max_cells)
    u0 = umin - c
    v0 = vmin - c
    gw = int((umax - u0) / c) + 3
    gh = int((vmax - v0) / c) + 3
    zbuf = np.empty((gh, gw), dtype=np.float32)
    zbuf[:, :] = np.float32(np.inf)
    bbox = np.zeros(4, dtype=np.int64)
    ray_x, ray_y = _rays(u0, v0, c, 0.5 * c, gw, gh, fx, fy, cx, cy)
    _splat(T, points, normals, edge_dist, n_points, fx, fy, cx, cy, u0, v0, c, 0.5 * c, gw, gh, two_sided, zbuf,
           bbox, ray_x, ray_y)
    for r in range(gh):
        for cc in range(gw):
            z = zbuf[r, cc]
            if z == np.float32(np.inf):
                continue
            res[0] += 1
            u = int(math.floor(u0 + (cc + 0.5) * c))
            v = int(math.floor(v0 + (r + 0.5) * c))
            if u < 0 or v < 0 or u >= W or v >= H:
                continue
            res[1] += 1
            d = depth[v, u]
            if mask[v, u]:
                if d <= 0.0:
                    res[3] += 1
                elif abs(z - d) <= tau:
                    res[2] += 1
    return res


@_jit
def visible_centroids(R: np.ndarray, points: np.ndarray, n_points: int, cell: float, cells: int,
                      out: np.ndarray) -> None:
    """Centroid of the visible samples of the model under each rotation ``R[h]`` (camera axes).

    Orthographic z-buffer of ``cells`` x ``cells`` cells of size ``cell`` centred on the
    origin: each cell keeps its nearest sample; ``out[h]`` is the mean of the kept
    samples (the surface weighted by its projected area, self-occlusion removed).
    """
    zb = np.empty((cells, cells))
    win = np.empty((cells, cells), dtype=np.int64)
    half = cells // 2
    for h in range(R.shape[0]):
        zb[:, :] = np.inf
        win[:, :] = -1
        for i in range(n_points):
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            x = R[h, 0, 0] * px + R[h, 0, 1] * py + R[h, 0, 2] * pz
            y = R[h, 1, 0] * px + R[h, 1, 1] * py + R[h, 1, 2] * pz
            z = R[h, 2, 0] * px + R[h, 2, 1] * py + R[h, 2, 2] * pz
            c = int(math.floor(x / cell)) + half
            r = int(math.floor(y / cell)) + half
            if c < 0 or r < 0 or c >= cells or r >= cells:
                continue
            if z < zb[r, c]:
                zb[r, c] = z
                win[r, c] = i
        sx = sy = sz = 0.0
        n = 0
        for r in range(cells):
            for c in range(cells):
                i = win[r, c]
                if i < 0:
                    continue
                px, py, pz = points[i, 0], points[i, 1], points[i, 2]
                sx += R[h, 0, 0] * px + R[h, 0, 1] * py + R[h, 0, 2] * pz
                sy += R[h, 1, 0] * px + R[h, 1, 1] * py + R[h, 1, 2] * pz
                sz += R[h, 2, 0] * px + R[h, 2, 1] * py + R[h, 2, 2] * pz
                n += 1
        if n > 0:
            out[h, 0], out[h, 1], out[h, 2] = sx / n, sy / n, sz / n
        else:
            out[h, 0], out[h, 1], out[h, 2] = 0.0, 0.0, 0.0


# --------------------------------------------------------------------------- threading

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:  # estimates may run in several threads at once
        if _POOL is None or _POOL._max_workers < n:  # noqa: SLF001 - sizing check only
            _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="activepose-kernels")
        return _POOL


def run_split(kernel: Callable, n: int, threads: int, *args) -> None:
    """Call ``kernel(*args, h0, h1)`` on ``threads`` contiguous slices of ``range(n)``.

    The kernels release the GIL, so the slices run concurrently; with ``threads <= 1``
    or few items the call stays on this thread.
    """
    if n <= 0:
        return
    if threads <= 1 or n < 2 * threads or not HAVE_NUMBA:
        kernel(*args, 0, n)
        return
    bounds = np.linspace(0, n, threads + 1).astype(int)
    futures = [_pool(threads).submit(kernel, *args, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
    for f in futures:
        f.result()


def warmup() -> None:
    """Compile (or load from the cache) every kernel for the argument types the estimator
    passes (per-part arrays are read-only), so the first estimate pays no compilation."""

    def ro(a: np.ndarray) -> np.ndarray:
        a.setflags(write=False)
        return a

    poses = np.eye(4)[None].copy()
    poses[0, 2, 3] = 0.3
    pts = ro(np.array([[0.0, 0.0, -0.01], [0.001, 0.0, -0.01]], dtype=np.float32))
    nrm = ro(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=np.float32))
    ed = ro(np.full(2, np.inf, dtype=np.float32))
    gi = ro(np.zeros((2, 2, 2), dtype=np.int32))
    origin = ro(np.zeros(3))
    feat = np.ascontiguousarray(np.hstack([pts, nrm, np.cross(pts, nrm)]).astype(np.float32))
    scene = np.ascontiguousarray(pts + np.float32([0, 0, 0.3]))
    A = np.zeros((1, 6, 6))
    st = np.zeros((1, 4))
    od = np.full((4, 4), 0.29, dtype=np.float32)
    om = np.ones((4, 4), dtype=np.bool_)
    for final in (False, True):
        icp_refine(poses, scene, gi, feat, origin, 100.0, np.array([0.01, 0.005]), 0.002, 0.3, 0.05, False, 2,
                   od, om, 500.0, 500.0, 2.0, 2.0, 0.003, final, A, st, 0, 1)
    label = np.ones((4, 4), dtype=np.uint8)
    out = np.zeros((1, 4))
    score_poses(poses, pts, nrm, ed, 2, 500.0, 500.0, 2.0, 2.0, 0.0, 0.0, 1.0, 0.5, od, label, 16, 0.003, False,
                out, 0, 1)
    visibility_counts(poses[0], pts, nrm, ed, 2, 500.0, 500.0, 2.0, 2.0, 1.0, od, om, 0.003, False, 64)
    visible_centroids(np.eye(3)[None].copy(), pts, 2, 0.001, 8, np.zeros((1, 3)))


__all__ = ["HAVE_NUMBA", "NUMBA_CACHE_DIR", "icp_refine", "run_split", "score_poses", "visibility_counts",
           "visible_centroids", "warmup"]
