"""The small interface every pose estimator of ActivePose Gym satisfies.

An estimator turns one RGB-D :class:`Observation` of a known CAD part into
:class:`PoseHypotheses` (top-N poses with weights, paper Sec. IV-A) and can follow the
part from frame to frame with :meth:`PoseEstimator.track`.  The NBV agent, the
``high_entropy`` placement and the tracking envs only use this protocol, so any
estimator that implements it can replace the built-in CPU
:class:`~activepose_envs.perception.estimator.RenderCompareEstimator`.

Plugging in FoundationPose (GPU) later
--------------------------------------
Write a class with the two methods below; no base class is needed
(:class:`PoseEstimator` is a ``typing.Protocol``, checked structurally):

* construct it with the part's mesh in metres (``Part.mesh``, part frame): FoundationPose
  takes ``FoundationPose(model_pts=mesh.vertices, model_normals=mesh.vertex_normals,
  mesh=mesh, scorer=ScorePredictor(), refiner=PoseRefinePredictor(), glctx=...)``;
* ``estimate(obs)``: call ``est.register(K=obs.intrinsics.K, rgb=obs.rgb,
  depth=obs.depth, ob_mask=obs.mask, iteration=5)``; it returns only the best pose but
  leaves the whole refined, scored hypothesis set sorted best-first in ``est.poses``
  and ``est.scores`` (poses relative to its *centred* mesh: right-multiply them by
  ``est.get_tf_to_centered_mesh()`` to get ``T_cam_obj`` of the part frame).  Cluster
  those, keep the top N, turn the scores into weights (``softmax`` with a calibrated
  temperature, as ``RenderCompareEstimator.calibrate`` does) and return
  ``PoseHypotheses(poses, weights, scores, valid=True)``; an empty mask or depth must
  give ``PoseHypotheses.invalid(reason)`` rather than raise (``register`` itself returns
  a bare translation guess there);
* ``score_poses(obs, poses)``: FoundationPose's ``ScorePredictor`` on the given poses
  (``est.scorer.predict(...)`` over renders at ``poses @ inv(tf_to_centered)``); the scores must
  be on the scale the weights' temperature uses, since a multi-view posterior sums them over
  views;
* ``track(previous_pose, obs)``: ``est.track_one(rgb, depth, K, iteration=2,
  pose_last=previous_pose @ inv(tf_to_centered))`` (centred-mesh poses again); valid
  when the mask still covers enough of the part and the refined pose's score does not
  collapse (fill :class:`TrackResult`'s fields the same way).

Poses are ``T_cam_obj`` (part frame -> OpenCV camera frame, metres); depth is metres
with 0 marking invalid pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..camera import CameraIntrinsics


@dataclass
class Observation:
    """One RGB-D view of the part.

    Attributes:
        rgb: ``(H, W, 3)`` uint8 colour image, or ``None`` (depth-only estimators).
        depth: ``(H, W)`` depth in metres, ``0`` where invalid (NaN / inf / negative
            values are treated as invalid too).  Stored as float32.
        mask: ``(H, W)`` object mask (bool, or an integer image where non-zero is the
            object).  Stored as bool.
        intrinsics: pinhole intrinsics of the (registered) images; ``width x height``
            must equal the image size.

    Raises ``ValueError`` naming the array and the shape/dtype it needs when the inputs
    do not fit together.
    """

    rgb: NDArray[np.uint8] | None
    depth: NDArray[np.float32]
    mask: NDArray[np.bool_]
    intrinsics: CameraIntrinsics

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise ValueError(
                "intrinsics must be a CameraIntrinsics; build one from a 3x3 matrix with "
                f"Observation.from_arrays(rgb, depth, mask, K), got {type(self.intrinsics).__name__}"
            )
        depth = np.asarray(self.depth)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2 or depth.size == 0:
            raise ValueError(f"depth must be a 2-D (H, W) array in metres, got shape {depth.shape}")
        if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
            raise ValueError(f"depth must be a float array in metres, got dtype {depth.dtype}")
        if np.issubdtype(depth.dtype, np.integer):
            raise ValueError(
                "depth must be float metres; an integer depth image (e.g. uint16 millimetres) must be "
                "converted first: depth_m = depth_mm.astype(np.float32) / 1000"
            )
        depth = depth.astype(np.float32, copy=True)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        H, W = depth.shape
        mask = np.asarray(self.mask)
        if mask.shape != (H, W):
            raise ValueError(f"mask must have the depth image's shape {(H, W)}, got {mask.shape}")
        if not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.integer)):
            raise ValueError(f"mask must be bool or an integer image (non-zero = object), got dtype {mask.dtype}")
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != (H, W, 3):
                raise ValueError(f"rgb must be (H, W, 3) = {(H, W, 3)} like the depth image, or None; got {rgb.shape}")
            if rgb.dtype != np.uint8:
                raise ValueError(f"rgb must be uint8, got dtype {rgb.dtype}")
            self.rgb = rgb
        K = self.intrinsics
        if (K.width, K.height) != (W, H):
            raise ValueError(
                f"intrinsics are for {K.width}x{K.height} images but the depth image is {W}x{H}; "
                "use CameraIntrinsics.scaled(W, H) for a resized image"
            )
        if not all(math.isfinite(v) for v in (K.fx, K.fy, K.cx, K.cy)) or K.fx <= 0 or K.fy <= 0:
            raise ValueError(f"intrinsics need finite, positive focal lengths, got fx={K.fx}, fy={K.fy}")
        self.depth = depth
        self.mask = mask.astype(bool, copy=False)

    @classmethod
    def from_arrays(cls, rgb: NDArray | None, depth: NDArray, mask: NDArray, K: NDArray) -> "Observation":
        """Build an observation from a 3x3 camera matrix ``K`` (size taken from ``depth``)."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"K must be the 3x3 camera matrix, got shape {K.shape}")
        d = np.asarray(depth)
        if d.ndim < 2:
            raise ValueError(f"depth must be a 2-D (H, W) array in metres, got shape {d.shape}")
        H, W = d.shape[:2]
        return cls(rgb, depth, mask, CameraIntrinsics(int(W), int(H), float(K[0, 0]), float(K[1, 1]),
                                                      float(K[0, 2]), float(K[1, 2])))

    @classmethod
    def from_env(cls, obs: Mapping[str, Any]) -> "Observation":
        """From an ``ActivePose/Estimation-v0`` observation dict (rgb, depth, mask, intrinsics)."""
        missing = {"depth", "mask", "intrinsics"} - set(obs)
        if missing:
            raise ValueError(f"the observation dict lacks {sorted(missing)}")
        return cls.from_arrays(obs.get("rgb"), obs["depth"], obs["mask"], obs["intrinsics"])


def normalized_entropy(weights: NDArray | list[float]) -> float:
    """Normalised Shannon entropy of a discrete distribution (paper Eq. 1).

    ``H = -sum p_i log p_i / log N`` with ``p = weights / sum(weights)`` and
    ``N = len(weights)``; ``0 log 0 = 0``.  In ``[0, 1]``: 0 when one hypothesis
    carries all the weight, 1 for a uniform distribution.  ``N == 1`` gives 0 (a single
    hypothesis is certain).  Raises ``ValueError`` for an empty, negative, non-finite or
    all-zero weight vector.
    """
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.size == 0:
        raise ValueError("normalized_entropy needs at least one weight")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    total = w.sum()
    if total <= 0:
        raise ValueError("weights sum to zero; they must contain a positive value")
    if w.size == 1:
        return 0.0
    p = w / total
    nz = p[p > 0]
    h = float(-(nz * np.log(nz)).sum() / np.log(w.size))
    return min(1.0, max(0.0, h))


@dataclass
class PoseHypotheses:
    """Top-N pose hypotheses of one view.

    Attributes:
        poses: ``(N, 4, 4)`` ``T_cam_obj``, best first (``N`` may be 0 when invalid).
        weights: ``(N,)`` non-negative, summing to 1 (empty when invalid).
        scores: ``(N,)`` the estimator's raw scores (higher is better) the weights come
            from.
        valid: ``False`` when no pose could be estimated at all; ``reason`` says why.
        reason: ``""`` or a human-readable cause ("empty mask", "no valid depth in
            mask", ...).
        timings_ms: wall-clock milliseconds per stage (estimator-specific keys plus
            ``"total"``).
        extras: estimator-specific diagnostics (e.g. the number of hypotheses scored).
    """

    poses: NDArray[np.float64]
    weights: NDArray[np.float64]
    scores: NDArray[np.float64]
    valid: bool = True
    reason: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def invalid(cls, reason: str, timings_ms: dict[str, float] | None = None) -> "PoseHypotheses":
        """An empty, invalid result with its reason."""
        return cls(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), False, reason, dict(timings_ms or {}))

    @property
    def best(self) -> NDArray[np.float64]:
        """The highest-ranked pose (4, 4). Raises ``ValueError`` when invalid."""
        if not self.valid or len(self.poses) == 0:
            raise ValueError(f"no pose hypothesis: {self.reason or 'empty hypothesis set'}")
        return self.poses[0]

    @property
    def entropy(self) -> float:
        """Normalised entropy of the weights (Eq. 1), in [0, 1].

        Defined as **1.0 for an invalid result** (no pose: maximal uncertainty), so an
        NBV rule that minimises entropy never prefers a view where the part cannot be
        seen.
        """
        if not self.valid or len(self.weights) == 0:
            return 1.0
        return normalized_entropy(self.weights)

    def __len__(self) -> int:
        return len(self.poses)


@dataclass
class TrackResult:
    """Outcome of one tracking update.

    Attributes:
        pose: ``(4, 4)`` refined ``T_cam_obj`` (the previous pose when invalid).
        valid: whether the pose can be trusted (enough of the part visible, the
            refinement fitted, no implausible jump).
        visible_fraction: fraction of the part's unoccluded silhouette at ``pose`` that
            the observation confirms (inside the image, on the mask, at the right
            depth), in [0, 1]; silhouette cells on the mask without valid depth are left
            out (no evidence either way).
        fitness: fraction of the observed mask points the model explains after
            refinement, in [0, 1].
        reason: ``""`` when valid, else why not.
        timings_ms: wall-clock milliseconds per stage.
    """

    pose: NDArray[np.float64]
    valid: bool
    visible_fraction: float
    fitness: float
    reason: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class PoseEstimator(Protocol):
    """What the rest of ActivePose Gym needs from a pose estimator (see module docstring)."""

    def estimate(self, obs: Observation) -> PoseHypotheses:
        """Top-N hypotheses of the part's pose in one view; never raises on an empty view."""
        ...

    def track(self, previous_pose: np.ndarray, obs: Observation) -> TrackResult:
        """Refine ``previous_pose`` (T_cam_obj) against a new view and judge validity."""
        ...

    def score_poses(self, obs: Observation, poses: NDArray) -> NDArray[np.float64]:
        """The estimator's score (higher is better, the scale its weights' temperature is
        calibrated on) of each given pose ``T_cam_obj`` ``(P, 4, 4)`` on ``obs``; NaN for
        every pose when the view gives no evidence (empty mask, no valid depth). Lets a
        multi-view posterior (:mod:`policies.estimation.posterior`) weigh hypotheses from
        other views on this one."""
        ...


__all__ = ["Observation", "PoseEstimator", "PoseHypotheses", "TrackResult", "normalized_entropy"]
