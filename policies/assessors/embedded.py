"""An embedded, offline ambiguity assessor: a small per-object image model (no VLM, no network).

:class:`EmbeddedAssessor` maps the same object-centred 224x224 RGB crop the VLM sees
(:func:`~activepose_envs.perception.crops.object_crop`) to ``p_amb`` in [0, 1].  It is a
judgement made from the *image* alone -- it never looks at the estimator's hypotheses at
run time -- so the NBV fusion ``S = lambda H + (1 - lambda) p_amb`` still combines two signals.

**Self-supervised training, per object** (:func:`train_embedded`):

1. ``n_views`` (840) random views are rendered with
   :class:`~activepose_envs.perception.views.ViewSampler` (part resting on the table in
   one of its stable poses, camera on the upper hemisphere at 0.3-0.5 m, random yaw,
   roll and aim offset, D435 depth noise; view ``i`` from its own generator, labelled in
   ``label_workers`` processes by :mod:`policies.assessors.labelling`: 0.10-0.13 s per view
   on two cores, so 840 views fit the two-minute budget), plus the ``K = 48`` canonical views
   (:func:`~activepose_envs.perception.canonical.canonical_views`) whose U/A exemplars are
   thus part of the training set with their labels.
2. The estimator runs on each view; its normalised entropy ``H`` is the label:
   ``ambiguous = H >= label_threshold`` (default 0.15 -- the library's feature-hidden views
   sit at H ~ 0.27 (flange) to 0.92 (keyed shaft) while feature-visible ones are ~0; a
   threshold of 0.5 would leave the flange and peg with almost no positives).  The
   logistic model is fitted to the soft target ``sigmoid((H - 0.15) / 0.06)`` (labels near
   the threshold are noisy), and a random view whose estimate misses the rendered
   ground-truth pose (> 5 mm or > 5 deg) is labelled ambiguous too (``error_label``).
   No human labels.
3. Features of each crop (:func:`crop_features`, 343 numbers, ~2 ms per crop):
   features invariant to the camera roll (the label does not depend on it): a polar
   gradient-orientation histogram (orientation relative to the radial direction x radial
   rings), the Fourier magnitude of the global orientation histogram, ring-wise intensity
   histograms and edge densities, a polar Fourier descriptor (|FFT| along the angle of
   the intensity and gradient magnitude sampled on a polar grid), and ring-wise histograms
   of rotation-invariant uniform local binary patterns (LBP riu2, radii 1, 2, 4 px at
   112 x 112) -- local corner/edge/step patterns such as a notch, keyway or pocket leave.
   Grid HOG and grayscale thumbnails were tried first and generalised worse (held-out
   AUROC ~0.5-0.65 on the flange with 150 views): they are not invariant to the random
   roll.  A small CNN (4 conv layers, 64 x 64 input, rotation augmentation) matched the
   hand features on the hex bar with 500 views but needed minutes to train on 2 busy cores.
4. An L2-regularised logistic regression on the standardised features (damped Newton,
   classes balanced), with its feature subset and regularisation picked by out-of-fold log-loss, then **Platt-calibrated**
   on out-of-fold decision values (``calib_folds``-fold, grouped by view so augmented
   copies never straddle folds) so that ``tau = 0.5`` is a meaningful threshold.

5. **The geometry stage** (``view_state``, on by default; :mod:`~policies.assessors.view_state`):
   the renderer also knows each training view's *state* -- rest pose, whether the
   symmetry-breaking feature shows (twin rule), its depth pixels, elevation, standoff, size.
   Linear models read that state from the same standardised features, and a logistic model on
   the predicted state and its pairwise products (ambiguity is a nonlinear function of it: a
   feature stops resolving in depth below some elevation, but only on the face it is on)
   judges ambiguity.  Its out-of-fold logit is stacked with the hand-feature model's by one
   logistic fit on both (replacing Platt scaling; a non-positive weight drops the stage).  On
   150 validation views per part (seed 7000 + i) it raised AUROC entropy / wrong from
   0.876 / 0.822 to 0.897 / 0.851 (bolt plate), 0.917 / 0.854 to 0.950 / 0.887 (flange) and
   0.958 / 0.970 to 0.983 / 0.988 (keyed shaft), peg and hex bar unchanged within 0.01.  On
   the benchmark's 300 held-out views (``benchmarks/results/ambiguity.md``): bolt plate
   0.869 / 0.842 -> 0.892 / 0.869, flange 0.900 / 0.853 -> 0.935 / 0.877, keyed shaft
   0.959 / 0.969 -> 0.981 / 0.984, peg, hex bar and L-bracket within 0.005 (dropped on the
   L-bracket, 2 ambiguous views).  It adds two small matrix products per call; all fitting together takes ~2 s quiet.

**Optional polar CNN** (``EmbeddedConfig(cnn=PolarCNNConfig())``, :mod:`~policies.assessors.polar_cnn`):
a small CNN on the crop in polar coordinates about its centre (exactly invariant to quarter turns,
trained from scratch in ~20 s) learns from the same labelled crops of folds 1.. of the
calibration split, and one logistic fit on fold 0 of the two models' out-of-sample decisions
stacks and calibrates them (``p = sigmoid(a z_hand + s z_state + c z_cnn + b)``, replacing Platt
scaling; ``s = 0`` without the geometry stage).  Off by default: stacked on the hand features
alone it raised held-out AUROC by 0.01-0.03 for every benchmarked part, but with the geometry
stage it adds nothing (``ambiguity.md``, '+CNN' columns), and it costs 12.8-18.2 ms per M = 12
call on these two cores (the default: 5.4-8.7 ms; target 10 ms).

The model (weights, feature scaler, Platt coefficients) is cached as
``$ACTIVEPOSE_CACHE_DIR/assessor/<part hash>-<config hash>.npz`` (default
``~/.cache/activepose_gym``) and reused; a changed part or config is a cache miss.

Ablations (the paper's text-only / random-exemplar VLM variants): ``exemplars="canonical"``
trains on only the 2+2 canonical exemplars U, A; ``exemplars="random"`` on 2+2 crops drawn at
random from the low- and high-entropy halves of the canonical views.  With 4 training crops
Platt scaling is not fitted; the logistic output is used as is (strongly regularised).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from activepose_envs.cache import cache_dir, load_entry, load_or_build, write_npz

from .logistic import _balanced_weights, _fit_logreg, _platt, _platt_targets, _sigmoid
from .polar_cnn import PolarCNN, PolarCNNConfig, train_polar_cnn
from .view_state import STATE_COLUMNS, ViewStateModel, empty_states, fit_view_state

# 3: trained on ObjectScene crops lit like the workcell; 4: one generator per training view
# (a model with the optional polar CNN or the geometry stage is saved in the same format, with
# their arrays added; both change the config's digest, so an entry is never read as the other)
CACHE_VERSION = 4
#: = activepose_envs.perception.crops.CROP_SIZE, object_crop's size (not imported here: importing
#: activepose_envs.perception loads the estimator and MuJoCo, which this module only needs to train)
CROP_SIZE = 224


@dataclass(frozen=True)
class EmbeddedConfig:
    """Settings of the embedded assessor (defaults: the benchmarked ones).

    Attributes:
        n_views: random ViewSampler views rendered and labelled (on top of the 48 canonical ones).
        seed: rng seed of the training views (benchmarks evaluate on another seed).
        label_threshold: ``ambiguous = H >= label_threshold`` (normalised entropy).
        label_softness: the logistic model is fitted to the soft target
            ``sigmoid((H - label_threshold) / label_softness)`` (0 = the hard label): views
            whose entropy sits near the threshold are labelled by a noisy estimator, so they
            pull less than clear ones.  Calibration and model selection use the hard label.
        error_label: a random training view whose estimate misses the rendered ground-truth
            pose by more than ``error_tol`` (metres, degrees; plain pose error) is labelled
            ambiguous too, whatever its entropy (still self-supervised: the renderer knows
            the pose).  Off: entropy labels only.
        include_canonical: add the canonical views (with the U/A exemplars).
        canonical_K: how many canonical views (paper: K = 48; smaller only for quick tests).
        exemplars: ``"all"`` (default: every labelled view), ``"canonical"`` (only the 2+2
            canonical U/A exemplars) or ``"random"`` (2+2 random canonical views from the
            low/high-entropy halves) -- the ablation analogues.
        augment_rot90: add the 90/180/270-degree rotations of every training crop (off:
            the features are roll-invariant already).
        feature_sets: candidate feature subsets (:data:`FEATURE_SETS`), chosen per part
            together with the L2 strength by out-of-fold log-loss.
        l2_grid: candidate L2 strengths (on standardised features).
        calib_folds: folds for the out-of-fold decisions used to choose L2 and fit Platt scaling.
        standoff_m / elevation_deg: the ViewSampler ranges of the training views.
        view_state: also fit the geometry stage (:mod:`~policies.assessors.view_state`): linear
            models read each training view's rendered state (rest pose, twin-rule feature
            visibility, feature pixels, elevation, standoff, size) from the image features, and
            a logistic model on the predicted state and its pairwise products judges ambiguity;
            its logit is stacked with the hand-feature model's on out-of-fold decisions.  Off:
            the hand-feature model alone (the model of sessions before 2026-12-18).
        state_l2: L2 strengths (on standardised features / predicted state) of the geometry
            stage's perception and judgement models (picked on validation views, seed 7000 + i,
            not on the benchmark's held-out views; the AUROCs are flat within 0.3-3 / 3-30).
        cnn: also train the polar CNN (:mod:`~policies.assessors.polar_cnn`) on the same labelled
            crops and stack it with the hand-feature model (``PolarCNNConfig()``); ``None``
            (default): the hand-feature model alone; ignored by the 2+2 exemplar ablations.
            It costs 15-22 s more training and 12.8-18.2 ms per call instead of 5.4-8.7, and
            adds no AUROC on top of the geometry stage (module docstring).
        label_workers: processes that render and label the training views
            (:func:`~policies.assessors.labelling.label_training_views`; ``None``:
            ``$ACTIVEPOSE_LABEL_WORKERS`` or the machine's cores, at most 8).  Every count gives
            the same views and labels, so it is not part of the model's cache key.
    """

    n_views: int = 840
    seed: int = 0
    label_threshold: float = 0.15
    label_softness: float = 0.06
    error_label: bool = True
    error_tol: tuple[float, float] = (0.005, 5.0)
    include_canonical: bool = True
    canonical_K: int = 48
    exemplars: str = "all"
    augment_rot90: bool = False
    feature_sets: tuple[str, ...] = ("invariant+polar+lbp",)
    l2_grid: tuple[float, ...] = (3.0, 10.0, 30.0, 100.0)
    calib_folds: int = 4
    standoff_m: tuple[float, float] = (0.3, 0.5)
    elevation_deg: tuple[float, float] = (10.0, 85.0)
    view_state: bool = True
    state_l2: tuple[float, float] = (1.0, 10.0)
    cnn: PolarCNNConfig | None = None
    label_workers: int | None = None

    def __post_init__(self) -> None:
        if self.exemplars not in ("all", "canonical", "random"):
            raise ValueError(f"exemplars must be 'all', 'canonical' or 'random', got {self.exemplars!r}")
        if self.n_views < 0:
            raise ValueError("n_views must be >= 0")
        if self.label_workers is not None and self.label_workers < 1:
            raise ValueError(f"label_workers must be >= 1 (or None: the machine's cores), got {self.label_workers}")
        if len(self.state_l2) != 2 or min(self.state_l2) <= 0:
            raise ValueError(f"state_l2 must be two positive L2 strengths (perception, judgement), got {self.state_l2!r}")
        if self.label_softness < 0:
            raise ValueError(f"label_softness must be >= 0 (0 = hard labels), got {self.label_softness}")
        unknown = [f for f in self.feature_sets if f not in FEATURE_SETS]
        if unknown or not self.feature_sets:
            raise ValueError(f"feature_sets must name some of {sorted(FEATURE_SETS)}, got {self.feature_sets!r}")

    def digest(self) -> str:
        """Content key of the settings that change the model (``label_workers`` does not)."""
        d = dataclasses.asdict(self)
        d.pop("label_workers")
        if d["cnn"] is None:
            d.pop("cnn")  # the hand-feature model keeps the key it had before the CNN option existed
        if not d["view_state"]:
            d.pop("view_state")  # ... and before the geometry stage existed
            d.pop("state_l2")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- features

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


def _columns(feature_set: str) -> NDArray[np.int64]:
    names = FEATURE_SETS[feature_set]
    cols, k = [], 0
    for name, size in FEATURE_GROUPS:
        if name in names:
            cols.extend(range(k, k + size))
        k += size
    return np.asarray(cols, dtype=np.int64)
def _validate(crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.uint8]:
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
    return _features_and_gray(np.ascontiguousarray(_validate(crops)))[0]


def _features_and_gray(arr: NDArray[np.uint8]) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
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


# ----------------------------------------------------------------------------- assessor


@dataclass
class TrainingData:
    """The labelled crops a model was trained on (kept in memory, not cached)."""

    crops: NDArray[np.uint8]
    entropies: NDArray[np.float64]
    source: NDArray[np.int64]  # 0 = random view, 1 = canonical view
    #: (n, 6) rendered view state (:data:`~policies.assessors.view_state.STATE_COLUMNS`; NaN: canonical view)
    states: NDArray[np.float64] | None = None


class EmbeddedAssessor:
    """``p_amb`` from a per-object logistic model on image features (module docstring).

    Attributes:
        last_latency_s: wall-clock seconds of the last :meth:`assess` call.
        from_cache: whether the model was loaded from the disk cache (no training ran).
        train_s: seconds spent training (rendering + labelling + fitting; 0 when cached).
        info: training summary (views, positives, chosen L2, Platt a/b, ...).
    """

    #: class-wide count of models actually trained (not loaded), for tests and logs.
    trainings: int = 0

    def __init__(self, mean: NDArray, scale: NDArray, coef: NDArray, platt: tuple[float, float],
                 config: EmbeddedConfig = EmbeddedConfig(), info: dict | None = None, constant: float | None = None,
                 columns: NDArray | None = None, cnn: PolarCNN | None = None, cnn_weight: float = 0.0,
                 state: ViewStateModel | None = None, state_weight: float = 0.0):
        self.cnn = cnn
        self.cnn_weight = float(cnn_weight)
        self.state = state
        self.state_weight = float(state_weight)
        self.columns = None if columns is None else np.asarray(columns, dtype=np.int64)
        self.mean = np.asarray(mean, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.coef = np.asarray(coef, dtype=float)
        self.platt = (float(platt[0]), float(platt[1]))
        self.config = config
        self.info = dict(info or {})
        self.constant = constant
        self.last_latency_s = 0.0
        self.from_cache = False
        self.train_s = 0.0
        self.cache_path: pathlib.Path | None = None

    # -- inference
    def decision(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.float64]:
        """The hand-feature model's logit per crop (uncalibrated; :meth:`assess` combines it with the CNN's)."""
        return self._hand_decision(crop_features(crops))

    def _standardised(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.columns is not None:
            X = X[:, self.columns]
        return (X - self.mean) / self.scale

    def _hand_decision(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._hand_logit(self._standardised(X))

    def _hand_logit(self, Xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return Xs @ self.coef[:-1] + self.coef[-1]

    def predicted_state(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> dict[str, NDArray[np.float64]]:
        """The geometry stage's reading of each crop's view state (name -> (M,) values: rest-pose and
        feature-visibility probabilities, log feature pixels, elevation / 90 deg, ...); ``{}`` without one."""
        if self.state is None:
            return {}
        P = self.state.predict_state(self._standardised(crop_features(crops)))
        return {name: P[:, j] for j, name in enumerate(self.state.names)}

    def assess(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.float64]:
        """(M,) calibrated p_amb for (M, 224, 224, 3) uint8 crops; ``ValueError`` on bad input."""
        t0 = time.perf_counter()
        arr = _validate(crops)
        if self.constant is not None:
            out = np.full(len(arr), float(self.constant))
        elif len(arr) == 0:
            out = np.zeros(0)
        else:
            a, b = self.platt
            X, gray = _features_and_gray(np.ascontiguousarray(arr))
            Xs = self._standardised(X)
            z = a * self._hand_logit(Xs) + b
            if self.state is not None:
                z = z + self.state_weight * self.state.decision(Xs)
            if self.cnn is not None:
                z = z + self.cnn_weight * self.cnn.decision_from_gray(gray)
            out = np.clip(_sigmoid(z), 0.0, 1.0)
        self.last_latency_s = time.perf_counter() - t0
        return out

    # -- persistence
    def save(self, path: pathlib.Path) -> None:
        """Write the model to ``path`` (atomically: :func:`activepose_envs.cache.write_npz`)."""
        write_npz(path, mean=self.mean, scale=self.scale, coef=self.coef, platt=np.array(self.platt),
                  constant=np.array(np.nan if self.constant is None else self.constant),
                  columns=np.array([-1] if self.columns is None else self.columns),
                  info=np.array(json.dumps(self.info, default=str)), version=np.array(CACHE_VERSION),
                  cnn_weight=np.array(self.cnn_weight),
                  cnn_config=np.array(json.dumps(None if self.cnn is None else dataclasses.asdict(self.cnn.config))),
                  state_weight=np.array(self.state_weight),
                  **({} if self.cnn is None else {f"cnn/{k}": v for k, v in self.cnn.state_arrays().items()}),
                  **({} if self.state is None else {f"state/{k}": v for k, v in self.state.arrays().items()}))

    @classmethod
    def load(cls, path: pathlib.Path, config: EmbeddedConfig) -> "EmbeddedAssessor | None":
        """The model saved at ``path``, or ``None`` when it is missing, of another format version,
        or damaged (a damaged file is named in the ``activepose_envs.cache`` log)."""
        return load_entry(path, lambda p: cls._read(p, config))

    @classmethod
    def _read(cls, path: pathlib.Path, config: EmbeddedConfig) -> "EmbeddedAssessor | None":
        with np.load(path) as z:
            if int(z["version"]) != CACHE_VERSION:
                return None
            c = float(z["constant"])
            cnn_cfg = json.loads(str(z["cnn_config"])) if "cnn_config" in z.files else None
            cnn = None
            if cnn_cfg is not None:
                cnn_cfg["channels"] = tuple(cnn_cfg["channels"])
                cnn = PolarCNN.from_arrays(PolarCNNConfig(**cnn_cfg),
                                           {k[4:]: z[k] for k in z.files if k.startswith("cnn/")})
            state_keys = [k for k in z.files if k.startswith("state/")]
            state = ViewStateModel.from_arrays({k[6:]: z[k] for k in state_keys}) if state_keys else None
            if state is not None and state.W.shape[0] != len(z["mean"]) + 1:
                return None  # a geometry stage of another feature set: retrain
            m = cls(z["mean"], z["scale"], z["coef"], tuple(z["platt"]), config, json.loads(str(z["info"])),
                    None if np.isnan(c) else c, None if int(z["columns"][0]) < 0 else z["columns"],
                    cnn, float(z["cnn_weight"]) if cnn is not None else 0.0,
                    state, float(z["state_weight"]) if state is not None else 0.0)
        m.from_cache = True
        m.cache_path = path
        return m

    @classmethod
    def for_part(cls, part, estimator=None, config: EmbeddedConfig = EmbeddedConfig(),
                 use_cache: bool = True) -> "EmbeddedAssessor":
        """The assessor of ``part`` (a Part, library name or CAD path): from the cache, or
        trained now (with ``estimator``, default ``RenderCompareEstimator(part)``) and cached.

        Trained once across concurrent processes: one trains while the others wait for its
        model and load it (:func:`activepose_envs.cache.load_or_build`)."""
        from activepose_envs.objects import resolve_object

        part = resolve_object(part) if not hasattr(part, "mesh") else part
        path = cache_path(part, config, estimator)

        def train() -> EmbeddedAssessor:
            est = estimator
            if est is None:
                from activepose_envs.perception import RenderCompareEstimator

                est = RenderCompareEstimator(part)
            return train_embedded(part, est, config)

        m = load_or_build(path, lambda p: cls._read(p, config), train, lambda p, model: model.save(p),
                          use_cache=use_cache)
        m.cache_path = path
        return m


def cache_root() -> pathlib.Path:
    return cache_dir("assessor")


def cache_path(part, config: EmbeddedConfig, estimator=None) -> pathlib.Path:
    """Cache file of the model for ``part``: keyed by the part's content, the config, the
    labelling estimator's behaviour (its labels are the estimator's entropies) and the version."""
    from activepose_envs.perception.canonical import estimator_digest

    return cache_root() / (f"{part.content_hash[:16]}-{config.digest()}-{estimator_digest(estimator)[:12]}"
                           f"-v{CACHE_VERSION}.npz")


def _sampler_settings(config: EmbeddedConfig):
    from .labelling import SamplerSettings

    return SamplerSettings(tuple(config.standoff_m), tuple(config.elevation_deg), tuple(config.error_tol))


def _stack(crops: list) -> NDArray[np.uint8]:
    return np.stack(crops) if crops else np.zeros((0, CROP_SIZE, CROP_SIZE, 3), np.uint8)


def render_labelled_views(part, estimator, n: int, seed: int, config: EmbeddedConfig = EmbeddedConfig(),
                          keep_views: bool = False):
    """``n`` random ViewSampler views drawn one after another from ``default_rng(seed)`` (the
    benchmarks' held-out sets) -> (crops (n', 224, 224, 3), entropies, [(view, hypotheses)] or
    None). Views with an empty mask or an invalid estimate are dropped."""
    from .labelling import iter_labelled

    crops, H, views = [], [], []
    for _, crop, h, _, v, hyp in iter_labelled(part, estimator, range(n), seed, _sampler_settings(config),
                                               sequential=True):
        crops.append(crop)
        H.append(h)
        if keep_views:
            views.append((v, hyp))
    return _stack(crops), np.asarray(H, dtype=float), (views if keep_views else None)


def render_training_views(part, estimator, n: int, seed: int, config: EmbeddedConfig = EmbeddedConfig()):
    """``n`` random training views -> (crops, entropies, top-1 wrong (bool)), labelled in
    ``config.label_workers`` processes; view ``i`` is drawn from ``default_rng([seed, i])``
    (:func:`~policies.assessors.labelling.view_rng`), so the set does not depend on the worker count."""
    from .labelling import label_training_views

    res = label_training_views(part, estimator, n, seed, _sampler_settings(config), workers=config.label_workers)
    return res.crops, res.entropy, res.wrong


def _rot90_augment(crops: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.concatenate([np.rot90(crops, k, axes=(1, 2)) for k in range(4)], axis=0)


def fit_from_crops(crops: NDArray[np.uint8], entropies: NDArray, config: EmbeddedConfig = EmbeddedConfig(),
                   seed: int = 0, states: NDArray[np.float64] | None = None) -> EmbeddedAssessor:
    """Fit the logistic model + Platt scaling on labelled crops (labels: ``H >= label_threshold``,
    soft targets per ``config.label_softness``).

    ``states`` (n, 6): each crop's rendered view state (:func:`~policies.assessors.view_state.state_row`;
    NaN rows: unknown, e.g. canonical views).  With ``config.view_state`` and enough views of known
    state (:data:`~policies.assessors.view_state.MIN_VIEWS`) the geometry stage is fitted and stacked
    with the hand-feature model; without ``states`` the model is the hand-feature one alone."""
    Hs = np.asarray(entropies, dtype=float)
    if states is not None:
        states = np.asarray(states, dtype=float)
        if states.shape != (len(Hs), len(STATE_COLUMNS)):
            raise ValueError(f"states must be (n, {len(STATE_COLUMNS)}) rows of view state {STATE_COLUMNS} for the "
                             f"n = {len(Hs)} crops, got {states.shape}")
    y0 = (Hs >= config.label_threshold).astype(float)
    if config.label_softness > 0:
        t0 = _sigmoid((Hs - config.label_threshold) / config.label_softness)
    else:
        t0 = y0
    n = len(y0)
    info: dict = {"n_crops": int(n), "n_ambiguous": int(y0.sum())}
    if n == 0 or y0.sum() == 0 or y0.sum() == n:
        prior = (y0.sum() + 1) / (n + 2)  # Laplace: no contrast to learn from
        info["degenerate"] = True
        return EmbeddedAssessor(np.zeros(1), np.ones(1), np.zeros(2), (1.0, 0.0), config, info, constant=float(prior))
    groups = np.arange(n)
    X0 = crop_features(crops)
    if config.augment_rot90:
        X_all = np.concatenate([X0] + [crop_features(np.ascontiguousarray(np.rot90(crops, k, axes=(1, 2))))
                                       for k in (1, 2, 3)])
        y, t = np.tile(y0, 4), np.tile(t0, 4)
        groups = np.tile(groups, 4)
    else:
        X_all, y, t = X0, y0, t0
    small = min(y0.sum(), n - y0.sum()) < config.calib_folds or n < 20
    if small:
        # ablations (2+2 exemplars): strong L2, no held-out data to calibrate on
        cols = _columns(config.feature_sets[0])
        X = X_all[:, cols]
        mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-6
        l2 = 30.0
        coef = _fit_logreg((X - mean) / scale, y, l2, _balanced_weights(y))
        info.update(l2=l2, feature_set=config.feature_sets[0], platt="none (too few crops)")
        return EmbeddedAssessor(mean, scale, coef, (1.0, 0.0), config, info, columns=cols)
    # out-of-fold decisions, folds stratified over the original views (augmented copies stay together)
    rng = np.random.default_rng(seed)
    fold = np.empty(n, dtype=int)
    for cls_ in (0.0, 1.0):
        idx = rng.permutation(np.flatnonzero(y0 == cls_))
        fold[idx] = np.arange(len(idx)) % config.calib_folds
    fold_x = fold[groups]
    best = None
    for fs in config.feature_sets:
        cols = _columns(fs)
        X = X_all[:, cols]
        for l2 in config.l2_grid:
            z = np.empty(len(y))
            for k in range(config.calib_folds):
                tr, te = fold_x != k, fold_x == k
                mu, sd = X[tr].mean(axis=0), X[tr].std(axis=0) + 1e-6
                c = _fit_logreg((X[tr] - mu) / sd, t[tr], l2, _balanced_weights(y[tr]))
                z[te] = ((X[te] - mu) / sd) @ c[:-1] + c[-1]
            a, b = _platt(z, y)
            p = np.clip(_sigmoid(a * z + b), 1e-6, 1 - 1e-6)
            ll = -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))
            if best is None or ll < best[0]:
                best = (ll, fs, l2, a, b, z)
    ll, fs, l2, a, b, z = best
    cols = _columns(fs)
    X = X_all[:, cols]
    mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-6
    coef = _fit_logreg((X - mean) / scale, t, l2, _balanced_weights(y))
    info.update(feature_set=fs, l2=l2, oof_logloss=float(ll), platt=[a, b])
    zh_all = z[:n]  # the original crops' out-of-fold decisions (augmented copies follow them)
    state, state_weight, zs_all = None, 0.0, None
    if config.view_state and states is not None:
        t_state = time.perf_counter()
        Xs0 = (X_all[:n, cols] - mean) / scale  # the original crops (augmented copies carry no new state)
        fitted = fit_view_state(Xs0, states, t0, y0, fold, *config.state_l2)
        if fitted is not None:
            state, zs_all = fitted
            info.update(state_targets=list(state.names), state_fit_s=time.perf_counter() - t_state,
                        state_views=int((~np.isnan(states[:, 0])).sum()))
            # stack the two out-of-fold decisions (replaces the hand model's Platt scaling); with
            # the CNN, the three are stacked on its held-out fold below
            ah, as_, bs = _fit_logreg(np.column_stack([zh_all, zs_all]), _platt_targets(y0), 1.0)
            if as_ <= 0:  # the geometry stage adds nothing the hand model lacks (e.g. almost no positives)
                info.update(state_dropped=f"non-positive stacking weight {as_:.3f}")
                state, zs_all = None, None
            elif config.cnn is None:
                a, b, state_weight = float(ah), float(bs), float(as_)
                info.update(platt=[a, b], state_weight=state_weight)
    cnn, cnn_weight = None, 0.0
    if config.cnn is not None:
        # The CNN learns from the views of folds 1.. and is stacked with the hand model on fold 0:
        # both models' decisions there are out-of-sample (the hand model's fold-0 decision came from
        # its model fitted on the same folds 1..), so one logistic fit of the label on the two
        # decisions calibrates the sum (it replaces the hand model's Platt scaling).
        t_cnn = time.perf_counter()
        held = fold == 0
        cnn = train_polar_cnn(crops[~held], t0[~held], config.cnn, seed=seed)
        zc = cnn.decision(crops[held])
        cols_ = [zh_all[held], zc] if state is None else [zh_all[held], zs_all[held], zc]
        w_ = _fit_logreg(np.column_stack(cols_), _platt_targets(y0[held]), 1.0)
        a, cnn_weight, b = float(w_[0]), float(w_[-2]), float(w_[-1])
        if state is not None:
            state_weight = float(w_[1])
            info.update(state_weight=state_weight)
        info.update(platt=[a, b], cnn_weight=cnn_weight, cnn_fit_s=time.perf_counter() - t_cnn,
                    cnn_train_crops=int((~held).sum()), stack_crops=int(held.sum()))
    return EmbeddedAssessor(mean, scale, coef, (a, b), config, info, columns=cols, cnn=cnn, cnn_weight=cnn_weight,
                            state=state, state_weight=state_weight)


def train_embedded(part, estimator, config: EmbeddedConfig = EmbeddedConfig()) -> EmbeddedAssessor:
    """Render, label (estimator entropy) and fit an :class:`EmbeddedAssessor` for ``part`` (no cache)."""
    from activepose_envs.perception.canonical import CanonicalConfig, canonical_views

    t0 = time.perf_counter()
    cv = canonical_views(part, estimator, CanonicalConfig(K=config.canonical_K))
    rng = np.random.default_rng(config.seed)
    wrong = np.zeros(0, dtype=bool)
    states = None
    if config.exemplars == "canonical":
        idx = np.r_[cv.U, cv.A]
        crops, H = cv.crops[idx], np.r_[np.zeros(len(cv.U)), np.ones(len(cv.A))]
        src = np.ones(len(idx), dtype=np.int64)
    elif config.exemplars == "random":
        order = np.argsort(cv.entropies, kind="stable")
        half = len(order) // 2
        lo = rng.choice(order[:half], len(cv.U), replace=False)
        hi = rng.choice(order[half:], len(cv.A), replace=False)
        idx = np.r_[lo, hi]
        crops, H = cv.crops[idx], np.r_[np.zeros(len(lo)), np.ones(len(hi))]
        src = np.ones(len(idx), dtype=np.int64)
    else:
        from .labelling import label_training_views

        res = label_training_views(part, estimator, config.n_views, config.seed, _sampler_settings(config),
                                   workers=config.label_workers)
        crops, H, wrong, states = res.crops, res.entropy, res.wrong, res.state
        if config.error_label:
            # a missed pose is labelled ambiguous (just above the threshold when its H is lower)
            H = np.where(wrong, np.maximum(H, config.label_threshold + 2 * config.label_softness + 0.05), H)
        src = np.zeros(len(H), dtype=np.int64)
        if config.include_canonical:
            ok = cv.crops.reshape(len(cv.crops), -1).max(axis=1) > 0
            crops = np.concatenate([crops, cv.crops[ok]])
            H = np.r_[H, cv.entropies[ok]]
            src = np.r_[src, np.ones(int(ok.sum()), dtype=np.int64)]
            states = np.concatenate([states, empty_states(int(ok.sum()))])
            # (A is labelled ambiguous, U unambiguous, even where the threshold would disagree)
            Hc = cv.entropies.astype(float).copy()
            Hc[cv.A] = np.maximum(Hc[cv.A], config.label_threshold)
            Hc[cv.U] = np.minimum(Hc[cv.U], 0.0)
            H[len(H) - int(ok.sum()):] = Hc[ok]
    t_fit = time.perf_counter()
    model = fit_from_crops(crops, H, config, seed=config.seed, states=states)
    EmbeddedAssessor.trainings += 1
    model.train_s = time.perf_counter() - t0
    model.info.update(part=getattr(part, "name", "?"), train_s=model.train_s, fit_s=time.perf_counter() - t_fit,
                      n_wrong=int(wrong.sum()) if config.exemplars == "all" else 0,
                      canonical_from_cache=bool(cv.from_cache), n_canonical=int((src == 1).sum()))
    model.training_data = TrainingData(crops, H, src, states)
    return model


__all__ = ["FEATURE_SETS", "EmbeddedAssessor", "EmbeddedConfig", "cache_path", "crop_features", "fit_from_crops",
           "render_labelled_views", "render_training_views", "train_embedded"]
