"""Roll-invariant image features of object-centred crops: the embedded assessor's input.

:func:`crop_features` maps a batch of (M, 224, 224, 3) uint8 crops
(:func:`~activepose_envs.perception.crops.object_crop`) to (M, 343) numbers (~2 ms per crop):
a polar gradient-orientation histogram, the Fourier magnitude of the global orientation
histogram, ring-wise intensity histograms and edge densities, a polar Fourier descriptor, and
ring-wise rotation-invariant uniform LBP histograms (radii 1, 2, 4 px at 112 x 112).
:data:`FEATURE_SETS` names subsets of them (:data:`FEATURE_GROUPS`). The per-pixel passes are
compiled with numba (two threads for batches of >= 4 crops).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from activepose_envs.perception.crops import CROP_SIZE


_FEAT_RES = 112  # crops are 2x2-averaged to 112x112 grayscale
_N_ORI = 9
_RINGS = 4
_POLAR_R, _POLAR_A, _POLAR_RB, _POLAR_H = 24, 64, 8, 6  # polar samples, rings kept, harmonics kept


def _geometry() -> dict[str, NDArray]:
    n = _FEAT_RES
    c = (n - 1) / 2.0
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    dy, dx = yy - c, xx - c
    r = np.hypot(dx, dy) / (n / 2.0)
    ring = np.clip((r * _RINGS).astype(int), 0, _RINGS)  # ring _RINGS = the corners (r > 1)
    rr = (np.arange(_POLAR_R) + 0.5) / _POLAR_R
    aa = np.arange(_POLAR_A) / _POLAR_A * 2 * np.pi
    ys = (c + rr[:, None] * (n / 2) * np.sin(aa)[None]).ravel()
    xs = (c + rr[:, None] * (n / 2) * np.cos(aa)[None]).ravel()
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    return {"radial": np.arctan2(dy, dx).ravel(), "ring": ring.ravel(),
            "ring_px": np.bincount(ring.ravel(), minlength=_RINGS + 1).astype(float),
            "py0": y0, "px0": x0, "py1": np.clip(y0 + 1, 0, n - 1), "px1": np.clip(x0 + 1, 0, n - 1),
            "pfy": ys - y0, "pfx": xs - x0}


_GEO = _geometry()

#: names and sizes of the feature groups, in order (for ``feature_set`` selection)
FEATURE_GROUPS = (("polar_ori", (_RINGS + 1) * 6), ("ori_fourier", 9), ("ring_intensity", (_RINGS + 1) * 8),
                  ("ring_edges", 3 * (_RINGS + 1)), ("stats", 3), ("polar_fourier", 2 * _POLAR_RB * _POLAR_H),
                  ("lbp", 3 * (_RINGS + 1) * 10))
_INVARIANT = ("polar_ori", "ori_fourier", "ring_intensity", "ring_edges", "stats")
FEATURE_SETS = {"invariant": _INVARIANT,
                "invariant+polar": _INVARIANT + ("polar_fourier",),
                "invariant+lbp": _INVARIANT + ("lbp",),
                "invariant+polar+lbp": tuple(n for n, _ in FEATURE_GROUPS)}


def feature_columns(feature_set: str) -> NDArray[np.int64]:
    names = FEATURE_SETS[feature_set]
    cols, k = [], 0
    for name, size in FEATURE_GROUPS:
        if name in names:
            cols.extend(range(k, k + size))
        k += size
    return np.asarray(cols, dtype=np.int64)
def validate_crops(crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.uint8]:
    if isinstance(crops, np.ndarray):
        arr = crops
        if arr.ndim == 3:
            raise ValueError(f"assess takes a batch of crops (M, {CROP_SIZE}, {CROP_SIZE}, 3), got one image {arr.shape}")
    else:
        crops = list(crops)
        for c in crops:
            a = np.asarray(c)
            if a.shape != (CROP_SIZE, CROP_SIZE, 3) or a.dtype != np.uint8:
                raise ValueError(f"every crop must be ({CROP_SIZE}, {CROP_SIZE}, 3) uint8, got {a.shape} {a.dtype}")
        arr = np.stack([np.asarray(c) for c in crops]) if crops else np.zeros((0, CROP_SIZE, CROP_SIZE, 3), np.uint8)
    if arr.ndim != 4 or arr.shape[1:] != (CROP_SIZE, CROP_SIZE, 3) or arr.dtype != np.uint8:
        raise ValueError(f"crops must be (M, {CROP_SIZE}, {CROP_SIZE}, 3) uint8, got {arr.shape} {arr.dtype}")
    return arr


def _bincount2(idx: NDArray, w: NDArray, n: int) -> NDArray:
    """Row-wise weighted bincount: idx, w (M, P) -> (M, n)."""
    M = idx.shape[0]
    off = (np.arange(M) * n)[:, None]
    return np.bincount((idx + off).ravel(), weights=w.ravel(), minlength=M * n).reshape(M, n)


def _pixel_pass_py(arr, ring, radial):  # pragma: no cover - compiled by numba below
    M = arr.shape[0]
    n = arr.shape[1] // 2
    R1 = ring.max() + 1
    nh = 1 + R1 * 6 + 18 + R1 * 8 + 3 * R1
    g = np.zeros((M, n, n), np.float32)
    mag = np.zeros((M, n, n), np.float32)
    hist = np.zeros((M, nh), np.float64)
    inv = 1.0 / (12.0 * 255.0)
    for m in range(M):
        for i in range(n):
            for j in range(n):
                acc = 0
                for a in range(2):
                    for b in range(2):
                        for ch in range(3):
                            acc += arr[m, 2 * i + a, 2 * j + b, ch]
                g[m, i, j] = acc * inv
        for i in range(n):
            for j in range(n):
                gx = g[m, i, j + 1] - g[m, i, j - 1] if 0 < j < n - 1 else 0.0
                gy = g[m, i + 1, j] - g[m, i - 1, j] if 0 < i < n - 1 else 0.0
                mg = np.sqrt(gx * gx + gy * gy)
                mag[m, i, j] = mg
                r = ring[i, j]
                hist[m, 0] += mg
                lev = min(max(int(g[m, i, j] * 8), 0), 7)
                hist[m, 1 + R1 * 6 + 18 + r * 8 + lev] += 1.0
                o = 1 + R1 * 6 + 18 + R1 * 8
                if mg > 0.03:
                    hist[m, o + r] += 1.0
                if mg > 0.08:
                    hist[m, o + R1 + r] += 1.0
                if mg > 0.2:
                    hist[m, o + 2 * R1 + r] += 1.0
                if mg > 0.0:
                    # orientations mod pi by adding pi (a float % is several times slower
                    # than the arctan2 here; ang in [-pi, pi], ang - radial in [-2 pi, 2 pi])
                    ang = np.arctan2(gy, gx)
                    a = ang + np.pi if ang < 0.0 else ang
                    if a >= np.pi:
                        a -= np.pi
                    hist[m, 1 + R1 * 6 + min(int(a * (18.0 / np.pi)), 17)] += mg
                    rel = ang - radial[i, j]
                    while rel < 0.0:
                        rel += np.pi
                    while rel >= np.pi:
                        rel -= np.pi
                    hist[m, 1 + r * 6 + min(int(rel * (6.0 / np.pi)), 5)] += mg
    return g, mag, hist


_LBP_RADII = (1, 2, 4)
_LBP_T = 0.01  # a neighbour counts as brighter when >= centre + this (grey in [0, 1]): flat areas -> code 0 / 8
_LBP_CODES = 10  # rotation-invariant uniform codes 0..8 (number of brighter neighbours) + 9 = non-uniform


def _lbp_offsets() -> NDArray[np.int64]:
    """(len(_LBP_RADII), 8, 2) integer (dy, dx) of the 8 neighbours on each circle."""
    out = np.zeros((len(_LBP_RADII), 8, 2), dtype=np.int64)
    for i, R in enumerate(_LBP_RADII):
        for k in range(8):
            a = 2 * np.pi * k / 8
            out[i, k] = (int(round(-R * np.sin(a))), int(round(R * np.cos(a))))
    return out


def _riu2_table() -> NDArray[np.int64]:
    """8-bit LBP pattern -> rotation-invariant uniform code: the number of set bits when the
    circular pattern has <= 2 0/1 transitions, else 9."""
    lut = np.zeros(256, dtype=np.int64)
    for p in range(256):
        b = [(p >> k) & 1 for k in range(8)]
        trans = sum(b[k] != b[k - 1] for k in range(8))
        lut[p] = sum(b) if trans <= 2 else 9
    return lut


def _lbp_pass_py(g, ring, offs, t, lut):  # pragma: no cover - compiled by numba below
    """Ring-wise histograms of rotation-invariant uniform LBP codes (riu2) -> (M, radii, rings, 10).
    Neighbours outside the image take the nearest edge pixel's value."""
    M, n = g.shape[0], g.shape[1]
    R1 = ring.max() + 1
    nr = offs.shape[0]
    P = 0
    for q in range(nr):
        for k in range(8):
            P = max(P, abs(offs[q, k, 0]), abs(offs[q, k, 1]))
    W = n + 2 * P
    flat = np.empty((nr, 8), np.int64)  # neighbour offsets into the flattened padded image
    for q in range(nr):
        for k in range(8):
            flat[q, k] = offs[q, k, 0] * W + offs[q, k, 1]
    hist = np.zeros((M, nr, R1, 10), np.float64)
    pad = np.empty(W * W, np.float32)
    for m in range(M):
        for i in range(W):
            si = min(max(i - P, 0), n - 1)
            for j in range(W):
                pad[i * W + j] = g[m, si, min(max(j - P, 0), n - 1)]
        for i in range(n):
            for j in range(n):
                c = g[m, i, j] + t
                r = ring[i, j]
                base = (i + P) * W + j + P
                for q in range(nr):
                    pat = 0
                    for k in range(8):
                        if pad[base + flat[q, k]] >= c:
                            pat |= 1 << k
                    hist[m, q, r, lut[pat]] += 1.0
    return hist


try:
    import numba as _numba

    _pixel_pass = _numba.njit(cache=True, nogil=True)(_pixel_pass_py)
    _lbp_pass = _numba.njit(cache=True, nogil=True)(_lbp_pass_py)
except Exception:  # pragma: no cover - numba missing: slow pure-Python fallback
    _pixel_pass = _pixel_pass_py
    _lbp_pass = _lbp_pass_py

_LBP_OFFS = _lbp_offsets()
_LBP_LUT = _riu2_table()


_RING2D = _GEO["ring"].reshape(_FEAT_RES, _FEAT_RES)
_RADIAL2D = _GEO["radial"].reshape(_FEAT_RES, _FEAT_RES)
_POOL: ThreadPoolExecutor | None = None


def _passes(arr: NDArray[np.uint8]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    g, mag, hist = _pixel_pass(arr, _RING2D, _RADIAL2D)
    return g, mag, hist, _lbp_pass(g, _RING2D, _LBP_OFFS, _LBP_T, _LBP_LUT)


def _compiled_passes(arr: NDArray[np.uint8]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The per-pixel passes; batches of >= 4 crops are split over two threads (numba releases the GIL)."""
    global _POOL
    if len(arr) < 4 or (os.cpu_count() or 1) < 2:
        return _passes(arr)
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="embedded-assessor")
    h = len(arr) // 2
    parts = list(_POOL.map(_passes, (arr[:h], arr[h:])))
    return tuple(np.concatenate([a[k] for a in parts]) for k in range(4))  # type: ignore[return-value]


def crop_features(crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.float64]:
    """Roll-invariant image features of a batch of 224x224 RGB crops -> (M, 193).

    All computed on the 112x112 grayscale (2x2 mean) about the crop centre: (1) a polar
    gradient histogram -- gradient orientation *relative to the radial direction* (6
    bins) x 5 radial rings, magnitude weighted; (2) |FFT| of the global 18-bin
    orientation histogram (harmonics 1-9); (3) an 8-level intensity histogram per ring;
    (4) edge density per ring at three gradient thresholds; (5) log gradient energy,
    mean and std intensity; (6) polar Fourier descriptor: intensity and gradient
    magnitude sampled on 24 radii x 64 angles, |FFT| along the angle (harmonics 0-5),
    radii pooled to 8 -- invariant to an in-plane rotation about the crop centre.
    """
    return features_and_gray(np.ascontiguousarray(validate_crops(crops)))[0]


def features_and_gray(arr: NDArray[np.uint8]) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """:func:`crop_features` of validated crops, and their 112x112 grayscale (2x2 mean of R, G, B
    in [0, 1]: the polar CNN's input)."""
    M = arr.shape[0]
    g, mag2d, hist, lbp = _compiled_passes(arr)
    R1 = _RINGS + 1
    total = hist[:, :1] + 1e-6
    polar = hist[:, 1:1 + R1 * 6] / total
    gh = hist[:, 1 + R1 * 6:1 + R1 * 6 + 18] / total
    fmag = np.abs(np.fft.rfft(gh, axis=1))[:, 1:]
    o = 1 + R1 * 6 + 18
    inten = hist[:, o:o + R1 * 8] / np.repeat(_GEO["ring_px"], 8)[None]
    o += R1 * 8
    edges = [hist[:, o + k * R1:o + (k + 1) * R1] / _GEO["ring_px"][None] for k in range(3)]
    gflat = g.reshape(M, -1)
    stats = np.column_stack([np.log(total[:, 0]), gflat.mean(1), gflat.std(1)])
    G = _GEO
    pf = []
    for im in (g, mag2d):
        v = (im[:, G["py0"], G["px0"]] * (1 - G["pfy"]) * (1 - G["pfx"]) + im[:, G["py0"], G["px1"]] * (1 - G["pfy"]) * G["pfx"]
             + im[:, G["py1"], G["px0"]] * G["pfy"] * (1 - G["pfx"]) + im[:, G["py1"], G["px1"]] * G["pfy"] * G["pfx"])
        F = np.abs(np.fft.rfft(v.reshape(M, _POLAR_R, _POLAR_A), axis=2))[:, :, :_POLAR_H] / _POLAR_A
        F = F.reshape(M, _POLAR_RB, _POLAR_R // _POLAR_RB, _POLAR_H).mean(axis=2)
        pf.append(np.log1p(10 * F).reshape(M, -1))
    lbp = (lbp / _GEO["ring_px"][None, None, :, None]).reshape(M, -1)
    return np.concatenate([polar, fmag, inten, *edges, stats, *pf, lbp], axis=1), g


__all__ = ["FEATURE_GROUPS", "FEATURE_SETS", "crop_features", "feature_columns", "features_and_gray", "validate_crops"]
