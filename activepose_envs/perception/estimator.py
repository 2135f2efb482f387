"""A training-free, CAD-based pose-hypothesis estimator: render-and-compare on depth.

:class:`RenderCompareEstimator` implements :class:`~.protocol.PoseEstimator` on the CPU
in the spirit of FoundationPose's hypothesise-refine-score loop (paper Sec. IV-A), with
geometry in place of the learned refiner and scorer.  Per view:

1. **Start hypotheses.**  42 icosphere viewpoints x 12 in-plane rotations = 504 start
   rotations (FoundationPose clusters its 42 x 6 grid to ~252; the finer in-plane step
   pays off here), turned towards the ray through the centroid of the observed mask
   points.  Each start's translation puts the model's *visible* surface centroid for
   that rotation (orthographic z-buffer, precomputed per part) on that centroid -- the
   mask centre back-projected at the observed depth.
2. **Batched refinement** of all hypotheses at once (:func:`.kernels.icp_refine`, numba,
   two threads): robust point-to-plane Gauss-Newton ICP with two correspondence sets --
   observed mask points (eroded by a pixel, strided to <= 500) matched to the model
   through a precomputed nearest-surface-point voxel grid (diameter/128, 0.6-0.9 mm for
   the library parts), and camera-facing model samples matched projectively to the
   pixel they land on (unless hidden behind the observed surface), which keeps a partial
   view from sliding the model onto an inner surface.  A Tukey-like kernel whose radius
   shrinks from a quarter of the diameter to three depth-noise margins.  *Screening*: 4
   cheap iterations (150 points) for all 504 starts, duplicates merged, the best 80 go
   on for 7 full iterations.
3. **Visibility-aware score** (:func:`.kernels.score_poses`): the model's surface samples
   are z-buffered as surfels (discs in their tangent plane, not overhanging sharp edges)
   onto a grid of image cells over the mask's region, and compared with the observed
   depth cell by cell: ``score = (inliers - see_through - unexplained) / mask_cells`` --
   mask cells whose depth the model reproduces within ``tau``, minus cells where the
   camera sees *through* the model (model surface in front of the observed depth by more
   than ``tau``, on or off the mask), minus valid mask cells that no model surface
   explains.  Model surface *behind* a closer observed surface off the mask is an
   occlusion and costs nothing.  Plain counting (the prototype found truncated
   quadratic costs worse); ``tau = max(3 sigma_z(z), 0.02 diameter)`` with the D435
   noise ``sigma_z = 3.77e-3 z^2``.  Three resolutions: 64 cells across the region for
   the refined set, 128 for the best 48 after the sweep, 256 (about one pixel at 640x480)
   for the final 24.
4. **Near-symmetry sweep.**  For the 4 best hypotheses of distinct orbits, the rotation
   axis the observation constrains least is read off the ICP normal equations (smallest
   eigenvector of the rotational Schur complement, which also locates the axis;
   :func:`.hypotheses.least_constrained_axis`) -- no symmetry labels.  Each is rotated
   about its axis in 10-degree steps (35 new poses each); these and the 24 best distinct
   poses get 3 more ICP iterations and are re-scored.  This is what finds a small feature
   (a notch, a keyway, a D-flat) next to which the start grid landed.
5. **Clustering and weights.**  Greedy SE(3) non-maximum suppression (7.5 deg and 10 %
   of the diameter) keeps the ``top_n = 12`` best distinct poses; weights are
   ``softmax(score / temperature)`` with the temperature calibrated on held-out
   rendered views (:func:`.calibration.calibrate`, see
   :attr:`EstimatorConfig.temperature`).  ``N = 12`` holds every pose of the library's
   most ambiguous discrete case (a 6-fold flange with its feature hidden gives 6 equally
   good poses: entropy ``log 6 / log 12 = 0.72``) and leaves room for the rest.

:meth:`RenderCompareEstimator.track` refines a previous pose with 8 ICP iterations and
reports it invalid when the refined model's unoccluded silhouette is mostly unconfirmed
by the observation (out of view / occluded), too few mask points fit, too few mask
pixels remain, or the pose jumped implausibly -- FoundationPose-tracking-style validity.

All thresholds scale with the part's diameter or with the depth noise at the observed
distance, so any CAD file works without tuning.  Per-part data (surface samples, the
nearest-point grid) are cached in memory and on disk (:mod:`.model`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import binary_dilation, binary_erosion

from ..depth_noise import depth_rms_error_m
from ..geometry import pose_error, validate_pose_matrix
from ..objects import Part, mesh_content_hash, resolve_object
from . import kernels
from .hypotheses import (
    cluster,
    least_constrained_axis,
    rotation_distance_deg,
    rotation_z_to,
    softmax_weights,
    sweep_about_axes,
    viewpoint_rotations,
)
from .model import ModelData, ModelParams, model_data_for
from .protocol import Observation, PoseHypotheses, TrackResult

#: D435 axial noise coefficient: sigma_z = coeff * z^2, from the default D435NoiseConfig.
D435_SIGMA_COEFF = float(depth_rms_error_m(1.0))


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`RenderCompareEstimator`; the defaults are the benchmarked ones.

    Lengths given as ``*_frac`` are fractions of the part's diameter.

    Hypotheses: ``view_subdivisions`` (icosphere level: 1 -> 42 viewpoints),
    ``n_inplane`` in-plane rotations per viewpoint (12 -> 504 starts), ``top_n``
    hypotheses returned (12).

    Observation: ``max_scene_points`` ICP points from the mask (500), ``erode_px`` mask
    erosion before picking them (1 px, skipped for masks under ``erode_min_px`` = 400),
    ``min_valid_px`` fewest valid-depth mask pixels for any estimate (20).

    ICP: ``screen_iters`` (4) cheap iterations for every start with
    ``screen_scene_points`` (150) observed points and ``screen_projective_fraction`` (0.15)
    of the coarsest model samples in the projective term, then the best
    ``keep_after_screen`` (80) distinct poses get ``icp_iters`` (7) more with all points and
    ``projective_fraction`` (0.5); the correspondence radius shrinks from
    ``icp_start_frac`` (0.25) to ``icp_end_tau`` x tau (3) over these 11 iterations; the
    swept set gets ``polish_iters`` (3) from ``polish_start_frac`` (0.06).  Steps are
    limited to ``max_step_rot_deg`` (15 deg) and ``max_step_trans_frac`` (0.1).

    Score: ``coarse_cells`` / ``fine_cells`` / ``final_cells`` (64 / 128 / 256) grid cells
    across the region of interest -- the mask's bounding box grown by ``roi_margin_frac``
    (0.3) of its size on each side; ``keep_for_fine`` (48) and ``keep_for_final`` (24)
    poses reach the finer grids.  Splats use the coarsest sample level with a spacing
    below ``splat_spacing`` (1.5) cell footprints.  ``tau = max(tau_sigmas * sigma_coeff
    * z^2, tau_min_frac * diameter)`` (3 sigma, D435 coefficient, 0.02).
    ``border_cells`` (0): background cells this close to the mask never count as
    see-through (raise it for imprecise masks, e.g. from a learned segmenter).

    Sweep: ``sweep_seeds`` (4) best poses of distinct orbits swept in ``sweep_step_deg``
    (10 deg) steps; ``keep_after_coarse`` (24) distinct poses carried along unswept.

    Final polish: the ``final_polish_top`` (8) best distinct poses on the finest grid get
    ``final_polish_iters`` (6) more ICP iterations at the final correspondence radius and
    are re-scored there; a pose keeps its polished version only where the score improved.
    Without it a hypothesis left a few degrees off by the sweep's 10-degree step could rank
    below a worse-fitting symmetric flip and make the estimate confidently wrong (a peg
    rolled end over end: H = 0.002 with the correct pose, 0.5 deg off, ranked second at
    score 0.838 against the truth's 0.900).

    Clustering: same cluster within ``cluster_rot_deg`` (7.5 deg) and
    ``cluster_trans_frac`` (0.1).

    ``temperature``: softmax temperature of the normalised scores (0.0032), calibrated
    with ``python -m activepose_envs.perception.calibration --views 25 --seed 1000``:
    the minimum mean NLL of the correct hypothesis (0.297) over 25 views of each of the
    four library parts (D435 noise, 640x480, seeds disjoint from the benchmark's); the
    entropy AUROC on those views is 0.922 there (0.929 at the smallest temperature
    tried, 0.001; the curve is flat below 0.005).

    Tracking: ``track_iters`` (8) ICP iterations from ``track_start_frac`` (0.2);
    invalid when ``visible_fraction < track_min_visible`` (0.35), ``fitness <
    track_min_fitness`` (0.6), fewer than ``track_min_mask_px`` valid mask pixels (50 at
    640x480 with fx = fy = 615.6 px, scaled by ``fx * fy``, at least ``min_valid_px``), or a jump beyond
    ``track_max_jump_frac`` (0.5 diameters) or ``track_max_jump_deg`` (45 deg).

    ``threads``: worker threads for the kernels (2).  ``model``: per-part
    precomputation (:class:`~.model.ModelParams`).
    """

    view_subdivisions: int = 1
    n_inplane: int = 12
    top_n: int = 12
    max_scene_points: int = 500
    erode_px: int = 1
    erode_min_px: int = 400
    min_valid_px: int = 20
    screen_iters: int = 4
    screen_scene_points: int = 150
    keep_after_screen: int = 80
    icp_iters: int = 7
    icp_start_frac: float = 0.25
    icp_end_tau: float = 3.0
    polish_iters: int = 3
    polish_start_frac: float = 0.06
    max_step_rot_deg: float = 15.0
    max_step_trans_frac: float = 0.1
    projective_fraction: float = 0.5
    screen_projective_fraction: float = 0.15
    coarse_cells: int = 64
    fine_cells: int = 128
    splat_spacing: float = 1.5
    roi_margin_frac: float = 0.3
    border_cells: int = 0
    tau_sigmas: float = 3.0
    sigma_coeff: float = D435_SIGMA_COEFF
    tau_min_frac: float = 0.02
    sweep_seeds: int = 4
    sweep_step_deg: float = 10.0
    keep_after_coarse: int = 24
    keep_for_fine: int = 48
    keep_for_final: int = 24
    final_cells: int = 256
    final_polish_top: int = 8
    final_polish_iters: int = 6
    cluster_rot_deg: float = 7.5
    cluster_trans_frac: float = 0.1
    temperature: float = 0.0032
    track_iters: int = 8
    track_start_frac: float = 0.2
    track_min_visible: float = 0.35
    track_min_fitness: float = 0.6
    track_min_mask_px: int = 50
    track_max_jump_frac: float = 0.5
    track_max_jump_deg: float = 45.0
    threads: int = 2
    model: ModelParams = field(default_factory=ModelParams)

    def __post_init__(self) -> None:
        for name in ("view_subdivisions", "n_inplane", "top_n", "max_scene_points", "icp_iters", "coarse_cells",
                     "fine_cells", "threads", "min_valid_px"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"EstimatorConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.temperature > 0:
            raise ValueError(f"EstimatorConfig.temperature must be > 0, got {self.temperature!r}")


@dataclass
class _Prepared:
    """Per-observation arrays shared by the stages."""

    depth: NDArray[np.float32]
    mask: NDArray[np.bool_]
    scene: NDArray[np.float32]
    centroid: NDArray[np.float64]  # mean of the observed part points (camera frame)
    z_med: float
    tau: float
    n_valid: int
    fx: float
    fy: float
    cx: float
    cy: float
    roi: tuple[int, int, int, int]  # u0, v0, u1, v1 (exclusive)


@dataclass
class _Grid:
    """The observation sampled on a cell grid over the region of interest."""

    u0: float
    v0: float
    cell: float
    half: float
    depth: NDArray[np.float32]
    label: NDArray[np.uint8]
    n_mask_valid: int
    n_points: int  # model points to splat (LOD prefix)


def _as_part(part_or_mesh: Part | trimesh.Trimesh | str | os.PathLike) -> tuple[trimesh.Trimesh, str, str]:
    if isinstance(part_or_mesh, Part):
        return part_or_mesh.mesh, part_or_mesh.content_hash, part_or_mesh.name
    if isinstance(part_or_mesh, trimesh.Trimesh):
        if len(part_or_mesh.faces) == 0:
            raise ValueError("the mesh has no faces; pass a triangle mesh in metres")
        return part_or_mesh, mesh_content_hash(part_or_mesh), "mesh"
    if isinstance(part_or_mesh, (str, os.PathLike)):
        part = resolve_object(part_or_mesh)
        return part.mesh, part.content_hash, part.name
    raise ValueError(
        "RenderCompareEstimator needs a Part, a trimesh.Trimesh (metres, part frame), a library name or a CAD "
        f"file path; got {type(part_or_mesh).__name__}"
    )


class RenderCompareEstimator:
    """Render-and-compare pose hypotheses and tracking for one CAD part (module docstring).

    Args:
        part_or_mesh: a :class:`~activepose_envs.objects.Part`, a ``trimesh.Trimesh`` in
            metres (part frame), a library name or a CAD path (``resolve_object``).
        config: :class:`EstimatorConfig`.
    """

    def __init__(self, part_or_mesh: Part | trimesh.Trimesh | str | os.PathLike,
                 config: EstimatorConfig = EstimatorConfig()) -> None:
        self.config = config
        self.mesh, self.content_hash, self.name = _as_part(part_or_mesh)
        t0 = time.perf_counter()
        self.model: ModelData = model_data_for(self.mesh, self.content_hash, config.model)
        kernels.warmup()
        m = self.model
        self._feat = np.ascontiguousarray(
            np.hstack([m.points, m.normals, np.cross(m.points, m.normals)]).astype(np.float32))
        self._n_proj = int(round(config.projective_fraction * m.level_counts[0]))
        self._n_proj_screen = int(round(config.screen_projective_fraction * m.level_counts[0]))
        self._R_grid = viewpoint_rotations(config.view_subdivisions, config.n_inplane)
        self._c_vis = self._visible_centroids(self._R_grid)
        self.setup_ms = (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ helpers
    def _visible_centroids(self, R: NDArray, cells: int = 48) -> NDArray[np.float64]:
        """Centroid of the *visible* surface for each rotation (camera axes, object at the origin).

        An orthographic z-buffer of ``cells`` x ``cells`` over the part's diameter keeps
        the nearest sample per cell (self-occlusion removed); the centroid of the kept
        samples weights the surface by its projected area, like the observed mask points.
        """
        m = self.model
        spacing = m.diameter / cells
        n = m.level_for_spacing(0.5 * spacing)
        out = np.zeros((len(R), 3))
        kernels.visible_centroids(np.ascontiguousarray(R, dtype=np.float64), m.points, n, spacing, 2 * cells + 2,
                                  out)
        return out

    def _thresholds(self, start: float, end: float, n: int) -> NDArray[np.float64]:
        start = max(start, end)
        return np.geomspace(start, end, n) if n > 1 else np.array([end])

    def _prepare(self, obs: Observation) -> _Prepared | str:
        """Validate and condense the observation; a string says why no estimate is possible."""
        if not isinstance(obs, Observation):
            raise ValueError(
                f"estimate/track need an Observation (rgb, depth, mask, intrinsics), got {type(obs).__name__}; "
                "build one with Observation(...), Observation.from_arrays(...) or Observation.from_env(obs)"
            )
        cfg = self.config
        depth, mask = obs.depth, obs.mask
        if not mask.any():
            return "empty mask"
        valid = mask & (depth > 0)
        n_valid = int(valid.sum())
        if n_valid == 0:
            return "no valid depth in mask"
        if n_valid < cfg.min_valid_px:
            return f"only {n_valid} mask pixels have valid depth (need >= {cfg.min_valid_px})"
        z_med = float(np.median(depth[valid]))
        valid &= np.abs(depth - z_med) < self.model.diameter  # drop mask pixels off the part
        n_valid = int(valid.sum())
        K = obs.intrinsics
        sel = valid
        if cfg.erode_px > 0 and n_valid >= cfg.erode_min_px:
            eroded = binary_erosion(mask, iterations=cfg.erode_px) & valid
            if eroded.sum() >= 0.3 * n_valid:
                sel = eroded
        vs, us = np.nonzero(sel)
        step = max(1, int(np.ceil(len(vs) / cfg.max_scene_points)))
        vs, us = vs[::step], us[::step]
        z = depth[vs, us].astype(np.float64)
        scene = np.column_stack([(us + 0.5 - K.cx) / K.fx * z, (vs + 0.5 - K.cy) / K.fy * z, z]).astype(np.float32)
        mv, mu = np.nonzero(valid)
        zv = depth[mv, mu].astype(np.float64)
        centroid = np.array([((mu + 0.5 - K.cx) / K.fx * zv).mean(), ((mv + 0.5 - K.cy) / K.fy * zv).mean(), zv.mean()])
        tau = max(cfg.tau_sigmas * cfg.sigma_coeff * z_med ** 2, cfg.tau_min_frac * self.model.diameter)
        rows = np.nonzero(mask.any(axis=1))[0]
        cols = np.nonzero(mask.any(axis=0))[0]
        v0, v1, u0, u1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        mu_, mv_ = int(cfg.roi_margin_frac * (u1 - u0)) + 2, int(cfg.roi_margin_frac * (v1 - v0)) + 2
        H, W = depth.shape
        roi = (max(0, u0 - mu_), max(0, v0 - mv_), min(W, u1 + mu_), min(H, v1 + mv_))
        return _Prepared(depth, mask, np.ascontiguousarray(scene), centroid, z_med, tau, n_valid,
                         K.fx, K.fy, K.cx, K.cy, roi)

    def _grid(self, prep: _Prepared, n_cells: int) -> _Grid:
        u0, v0, u1, v1 = prep.roi
        cell = max(1, int(np.ceil(max(u1 - u0, v1 - v0) / n_cells)))
        gw, gh = int(np.ceil((u1 - u0) / cell)), int(np.ceil((v1 - v0) / cell))
        H, W = prep.depth.shape
        us = np.minimum(u0 + np.arange(gw) * cell + cell // 2, W - 1)
        vs = np.minimum(v0 + np.arange(gh) * cell + cell // 2, H - 1)
        d = np.ascontiguousarray(prep.depth[np.ix_(vs, us)])
        m = prep.mask[np.ix_(vs, us)]
        label = np.zeros(m.shape, dtype=np.uint8)
        if self.config.border_cells > 0:
            ring = binary_dilation(m, structure=np.ones((3, 3), bool), iterations=self.config.border_cells)
            label[ring & ~m] = 2
        label[m] = 1
        n_mask_valid = int((m & (d > 0)).sum())
        # the nearest surface is up to a radius closer than the median depth
        z_near = max(prep.z_med - 0.5 * self.model.radius, 0.5 * prep.z_med)
        footprint = cell * z_near / max(prep.fx, prep.fy)
        n_points = self.model.level_for_spacing(self.config.splat_spacing * footprint)
        return _Grid(float(u0), float(v0), float(cell), float(cell // 2) + 0.5, d, label, max(n_mask_valid, 1),
                     n_points)

    def _icp(self, poses: NDArray, prep: _Prepared, thresholds: NDArray, scene: NDArray | None = None,
             n_proj: int | None = None, final_pass: bool = False) -> tuple[NDArray, NDArray]:
        """Refine ``poses`` in place; returns the last normal matrices and the fit statistics."""
        m = self.model
        n = len(poses)
        A = np.zeros((n, 6, 6))
        stats = np.zeros((n, 4))
        scene = prep.scene if scene is None else scene
        kernels.run_split(
            kernels.icp_refine, n, self.config.threads, poses, scene, m.grid_index, self._feat,
            m.grid_origin, 1.0 / m.voxel, np.ascontiguousarray(thresholds, dtype=np.float64), prep.tau,
            np.radians(self.config.max_step_rot_deg), self.config.max_step_trans_frac * m.diameter, m.two_sided,
            self._n_proj if n_proj is None else n_proj, prep.depth, prep.mask, prep.fx, prep.fy, prep.cx, prep.cy,
            prep.tau, final_pass, A, stats,
        )
        return A, stats

    def _score(self, poses: NDArray, prep: _Prepared, grid: _Grid) -> tuple[NDArray, NDArray]:
        m = self.model
        out = np.zeros((len(poses), 4))
        kernels.run_split(
            kernels.score_poses, len(poses), self.config.threads, poses, m.points, m.normals, m.edge_dist,
            grid.n_points,
            prep.fx, prep.fy, prep.cx, prep.cy, grid.u0, grid.v0, grid.cell, grid.half, grid.depth, grid.label,
            grid.n_mask_valid, prep.tau, m.two_sided, out,
        )
        score = (out[:, 0] - out[:, 1] - out[:, 2]) / grid.n_mask_valid
        return score, out

    # ------------------------------------------------------------------ protocol
    def estimate(self, obs: Observation) -> PoseHypotheses:
        """Top-N pose hypotheses with weights for one view (see the module docstring).

        Returns ``PoseHypotheses(valid=False, reason=...)`` for an empty mask, a mask
        without valid depth or too few valid pixels; raises ``ValueError`` only for
        inputs of the wrong type.
        """
        cfg = self.config
        timings: dict[str, float] = {}
        t_start = time.perf_counter()
        t = t_start

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + (now - t) * 1e3
            t = now

        prep = self._prepare(obs)
        if isinstance(prep, str):
            timings["total"] = (time.perf_counter() - t_start) * 1e3
            return PoseHypotheses.invalid(prep, timings)
        m = self.model
        coarse = self._grid(prep, cfg.coarse_cells)
        fine = self._grid(prep, cfg.fine_cells)
        R_ray = rotation_z_to(prep.centroid)
        n0 = len(self._R_grid)
        poses = np.zeros((n0, 4, 4))
        poses[:, :3, :3] = R_ray[None] @ self._R_grid
        poses[:, :3, 3] = prep.centroid[None] - self._c_vis @ R_ray.T
        poses[:, 3, 3] = 1.0
        lap("prepare")

        end = max(cfg.icp_end_tau * prep.tau, 2.0 * m.voxel)
        schedule = self._thresholds(cfg.icp_start_frac * m.diameter, end, cfg.screen_iters + cfg.icp_iters)
        trans_thr = cfg.cluster_trans_frac * m.diameter
        # screening: a few cheap iterations for every start, then drop duplicates and the worst
        step = max(1, int(np.ceil(len(prep.scene) / cfg.screen_scene_points)))
        _, st = self._icp(poses, prep, schedule[: cfg.screen_iters], np.ascontiguousarray(prep.scene[::step]),
                          self._n_proj_screen)
        fit = st[:, 0] * step + st[:, 3]
        keep = cluster(poses, fit, cfg.cluster_rot_deg, trans_thr, cfg.keep_after_screen)
        poses = np.ascontiguousarray(poses[keep])
        lap("screen")
        A, _ = self._icp(poses, prep, schedule[cfg.screen_iters:])
        lap("icp")
        s_coarse, _ = self._score(poses, prep, coarse)
        lap("score")
        keep = cluster(poses, s_coarse, cfg.cluster_rot_deg, trans_thr, cfg.keep_after_coarse)
        angles = np.radians(np.arange(cfg.sweep_step_deg, 360.0 - 1e-6, cfg.sweep_step_deg))
        swept, ratios = self._sweep(poses, A, keep, angles, trans_thr)
        cand = np.ascontiguousarray(np.concatenate([poses[keep], swept]))
        lap("sweep")
        self._icp(cand, prep, self._thresholds(cfg.polish_start_frac * m.diameter, end, cfg.polish_iters))
        lap("refine")
        s_mid, _ = self._score(cand, prep, coarse)
        cand = np.ascontiguousarray(cand[cluster(cand, s_mid, cfg.cluster_rot_deg, trans_thr, cfg.keep_for_fine)])
        s_fine, counts = self._score(cand, prep, fine)
        if cfg.final_cells > cfg.fine_cells and cfg.keep_for_final > 0:
            best = cluster(cand, s_fine, cfg.cluster_rot_deg, trans_thr, cfg.keep_for_final)
            cand = np.ascontiguousarray(cand[best])
            final = self._grid(prep, cfg.final_cells)
            s_fine, counts = self._score(cand, prep, final)
        else:
            final = fine
        lap("rescore")
        if cfg.final_polish_top > 0 and cfg.final_polish_iters > 0:
            idx = cluster(cand, s_fine, cfg.cluster_rot_deg, trans_thr, cfg.final_polish_top)
            polished = np.ascontiguousarray(cand[idx])
            self._icp(polished, prep, np.full(cfg.final_polish_iters, end))
            s_pol, c_pol = self._score(polished, prep, final)
            better = s_pol > s_fine[idx]
            cand[idx[better]] = polished[better]
            s_fine[idx[better]] = s_pol[better]
            counts[idx[better]] = c_pol[better]
        lap("polish")
        top = cluster(cand, s_fine, cfg.cluster_rot_deg, trans_thr, cfg.top_n)
        scores = s_fine[top]
        weights = softmax_weights(scores, cfg.temperature)
        lap("cluster")
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        extras: dict[str, Any] = {
            "n_start": n0, "n_refined": len(cand), "n_scene_points": len(prep.scene), "tau_m": prep.tau,
            "coarse_cell_px": coarse.cell, "fine_cell_px": fine.cell, "splat_points": fine.n_points,
            "mask_cells": fine.n_mask_valid, "counts": counts[top], "sweep_axis_ratio": ratios,
            "temperature": cfg.temperature,
        }
        return PoseHypotheses(cand[top].copy(), weights, scores, True, "", timings, extras)

    def _sweep(self, poses: NDArray, A: NDArray, order: NDArray, angles: NDArray, trans_thr: float
               ) -> tuple[NDArray, NDArray]:
        """Sweep the best poses about their least-constrained axes (``sweep_seeds`` orbits).

        Seeds are taken best-first from ``order``, skipping any pose that an earlier
        seed's sweep already passes near (within the sweep step and the clustering
        distance), so that e.g. both flips of a shaft get swept, not four spins of one.
        """
        cfg = self.config
        out: list[NDArray] = []
        ratios: list[float] = []
        if len(angles) == 0:
            return np.zeros((0, 4, 4)), np.zeros(0)
        near_deg = max(cfg.cluster_rot_deg, 0.75 * cfg.sweep_step_deg)
        for i in order:
            if len(out) >= cfg.sweep_seeds:
                break
            if out:
                done = np.concatenate(out)
                ang = rotation_distance_deg(poses[i][None, :3, :3], done[:, :3, :3])[0]
                dist = np.linalg.norm(done[:, :3, 3] - poses[i][:3, 3], axis=1)
                if np.any((ang < near_deg) & (dist < trans_thr)):
                    continue
            a, c, ratio = least_constrained_axis(A[i])
            orbit = sweep_about_axes(poses[i][None], a[None], c[None], np.concatenate([[0.0], angles]))
            out.append(orbit)
            ratios.append(ratio)
        swept = np.concatenate([o[1:] for o in out]) if out else np.zeros((0, 4, 4))
        return swept, np.asarray(ratios)

    def score_poses(self, obs: Observation, poses: NDArray, polish_iters: int = 0, return_poses: bool = False,
                    cells: int | None = None
                    ) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The visibility-aware score of each given pose ``T_cam_obj`` ``(P, 4, 4)`` on ``obs``,
        on the finest grid (``final_cells``), the scale the weights' temperature is calibrated on.

        ``polish_iters > 0`` first refines a copy of each pose with that many ICP iterations at
        the final correspondence radius and keeps the better of the two scores (a profile
        likelihood: a pose estimated on another view is judged by the best fit within its
        basin, so a millimetre of misalignment between views does not count as evidence
        against it).  All NaN when the view gives no evidence (empty mask, too little depth).
        ``return_poses``: also return the poses the scores belong to (the polished copy where it
        scored better, else the given pose). ``cells``: grid cells across the region (default
        ``final_cells``; ``fine_cells`` scores about four times faster, for look-ahead on
        imagined views).
        """
        P = np.asarray(poses, dtype=float)
        if P.ndim != 3 or P.shape[1:] != (4, 4):
            raise ValueError(f"poses must be an (P, 4, 4) array of T_cam_obj, got shape {P.shape}")
        if len(P) == 0:
            return (np.zeros(0), P.copy()) if return_poses else np.zeros(0)
        prep = self._prepare(obs)
        if isinstance(prep, str):
            nan = np.full(len(P), np.nan)
            return (nan, P.copy()) if return_poses else nan
        cfg = self.config
        grid = self._grid(prep, int(cells) if cells else cfg.final_cells)
        P = np.ascontiguousarray(P)
        s, _ = self._score(P, prep, grid)
        out = P.copy()
        if polish_iters > 0:
            end = max(cfg.icp_end_tau * prep.tau, 2.0 * self.model.voxel)
            Q = P.copy()
            self._icp(Q, prep, np.full(int(polish_iters), end))
            sq, _ = self._score(Q, prep, grid)
            better = sq > s
            out[better] = Q[better]
            s = np.where(better, sq, s)
        return (s, out) if return_poses else s

    def reweight(self, hyp: PoseHypotheses, temperature: float) -> PoseHypotheses:
        """The same hypotheses with weights recomputed at another ``temperature``."""
        if not hyp.valid:
            return hyp
        return replace(hyp, weights=softmax_weights(hyp.scores, temperature))

    def track(self, previous_pose: np.ndarray, obs: Observation) -> TrackResult:
        """Refine ``previous_pose`` (T_cam_obj) on a new view and judge its validity.

        Invalid (``valid=False``, ``pose`` = the previous pose, with a reason) when the
        view has too few valid mask pixels, when less than ``track_min_visible`` of the
        refined model's unoccluded silhouette is confirmed by the observation (out of the
        field of view or occluded), when fewer than ``track_min_fitness`` of the mask
        points fit the model, or when the refinement jumped more than
        ``track_max_jump_frac`` diameters / ``track_max_jump_deg`` degrees.
        """
        cfg = self.config
        t0 = time.perf_counter()
        prev = validate_pose_matrix(previous_pose, "previous_pose")
        prep = self._prepare(obs)
        # A part's pixel area scales with fx * fy (the image area at 4:3 sizes, less at 16:9 ones).
        K = obs.intrinsics
        min_px = max(cfg.min_valid_px, int(round(cfg.track_min_mask_px * (K.fx * K.fy) / 615.6 ** 2)))
        if isinstance(prep, str):
            return TrackResult(prev.copy(), False, 0.0, 0.0, prep, {"total": (time.perf_counter() - t0) * 1e3})
        if prep.n_valid < min_px:
            return TrackResult(prev.copy(), False, 0.0, 0.0,
                               f"only {prep.n_valid} valid mask pixels (need >= {min_px})",
                               {"total": (time.perf_counter() - t0) * 1e3})
        m = self.model
        pose = np.ascontiguousarray(prev[None].copy())
        end = max(2.0 * prep.tau, 2.0 * m.voxel)
        _, stats = self._icp(pose, prep, self._thresholds(cfg.track_start_frac * m.diameter, end, cfg.track_iters),
                             final_pass=True)
        t_icp = time.perf_counter()
        T = pose[0]
        fitness = float(stats[0, 0] / max(len(prep.scene), 1))
        roi_size = max(prep.roi[2] - prep.roi[0], prep.roi[3] - prep.roi[1])
        cell = max(1.0, float(np.ceil(roi_size / cfg.fine_cells)))
        z_near = max(prep.z_med - 0.5 * m.radius, 0.5 * prep.z_med)
        n_pts = m.level_for_spacing(cfg.splat_spacing * cell * z_near / max(prep.fx, prep.fy))
        vis = kernels.visibility_counts(T, m.points, m.normals, m.edge_dist, n_pts, prep.fx, prep.fy, prep.cx,
                                        prep.cy, cell, prep.depth, prep.mask, prep.tau, m.two_sided, 256)
        known = vis[0] - vis[3]  # mask cells without depth are no evidence either way
        visible = float(vis[2] / known) if known > 0 else 0.0
        dt, dr = pose_error(T, prev)
        reasons = []
        if visible < cfg.track_min_visible:
            reasons.append(f"only {visible:.0%} of the part's silhouette is confirmed "
                           f"(need {cfg.track_min_visible:.0%})")
        if fitness < cfg.track_min_fitness:
            reasons.append(f"only {fitness:.0%} of the mask points fit the model (need {cfg.track_min_fitness:.0%})")
        if dt > cfg.track_max_jump_frac * m.diameter or dr > cfg.track_max_jump_deg:
            reasons.append(f"the pose jumped {dt * 1e3:.0f} mm / {dr:.0f} deg")
        valid = not reasons
        timings = {"icp": (t_icp - t0) * 1e3, "visibility": (time.perf_counter() - t_icp) * 1e3,
                   "total": (time.perf_counter() - t0) * 1e3}
        return TrackResult(T.copy() if valid else prev.copy(), valid, visible, fitness, "; ".join(reasons), timings)


__all__ = ["D435_SIGMA_COEFF", "EstimatorConfig", "RenderCompareEstimator"]
