"""A pose posterior that lives through an episode: evidence from every real view.

Alg. 1 as the paper writes it forgets: each real view's hypotheses replace the last, and the
returned pose is the estimate of the last view, even when an earlier view was the one that
saw the part's feature.  :class:`PosePosterior` keeps every view instead:

* the hypotheses live in the sensing-arm **base frame**, so a pose estimated at one view is
  compared with what any other view saw (camera poses from forward kinematics, the env's
  ``camera_pose``);
* each real view's hypotheses **join** the set; duplicates are merged by the estimator's
  non-maximum suppression (``cluster_rot_deg`` / ``cluster_trans_frac`` of the diameter) and the
  ``max_hypotheses`` best are kept;
* every hypothesis is **scored on every real view's depth** with the estimator's
  visibility-aware score (:meth:`PoseEstimator.score_poses`; a pose from another view first
  gets a short ICP polish there, so a millimetre of misalignment is not counted against it;
  where the polish on a view fits it better, the hypothesis moves to the polished pose and
  is scored again on the earlier views, so a hypothesis a few degrees off a continuous symmetry
  converges onto the pose every view agrees on instead of standing in for it; every view
  polishes every hypothesis, in the order the views came, before all are scored);
* the weights are ``softmax(mean_v score_v / T)`` at the estimator's calibrated temperature
  ``T``: the per-view scores are **averaged**, not summed.  Views of one part are not
  independent evidence (the same sensor model, the same systematic render mismatch), and a
  sum compounds the noise-level score gaps between a part's symmetric twins: two views of a
  face-down flange, each with H ~ 0.3, summed to H = 0.02 on a wrong 60-degree twin.  With the
  mean, views that cannot tell the twins apart stay as ambiguous together as each alone,
  while one view that sees the feature (score gaps of 0.05-0.15, against T = 0.0032) still
  decides.  ``combine="sum"`` is the independent-views product, for comparison.  The
  returned pose is the best hypothesis, the entropy the normalised entropy of the weights
  (Eq. 1).

A view without a valid estimate (the part out of view or hidden) adds no evidence: the
posterior keeps what it had.

**Orbit evidence** (``config.orbit``, given the part's finite symmetries and a renderer): the
visibility-aware score cannot tell a part from its symmetric twin when the feature that breaks
the symmetry is small (a notch, a 6 mm pocket: a few tenths of a percent of the mask against a
sub-degree misalignment's few percent), and averaging over views does not change that. After
every update the best-fitting hypothesis is taken as the anchor; its orbit (the anchor composed
with each symmetry: every surface but the feature in the same place, the anchor's misalignment
shared) replaces the hypotheses near any member, each member scored as the anchor plus ``T`` x
its log-evidence, the pixels where the members differ counted on every real view that can tell
them apart (:mod:`~policies.estimation.orbit_evidence`). The look-ahead then rules out, under
every twin that still carries weight, the twins the candidate tells apart by the twin rule.

:meth:`PosePosterior.refine` is a score-guided local search of the heaviest hypotheses on the
combined score of every view: each is perturbed by +-``refine_rot_deg`` about its own axes and
+-``refine_trans`` along the base axes, the best of the perturbations kept, at steps halved per
level.  The estimator's hypotheses come from a finite grid of rotations, and ICP does not move
a pose whose depth residual is flat (a thin part seen edge-on): on four of the L-bracket's
confident-wrong first views the true pose scored 0.876-0.903 after a polish but the hypothesis
nearest it, 1.7-5.3 degrees off, only 0.78-0.81, below the wrong top-1's 0.82-0.85; the search
climbs it to the truth's score, so the posterior sees the tie it is in.  The agent runs it before
it stops (``ActivePoseConfig.refine_before_stop``), not on every view.

:meth:`PosePosterior.predict` is the look-ahead the NBV agent ranks candidates with: under each
of the top hypotheses taken as the truth, the part is imagined from the candidate
(:class:`~policies.estimation.imagination.RobotImagination`), every hypothesis is scored on
that imagined depth, and the posterior that view would give is formed; its entropy, averaged
over the truths with their weights, is the candidate's expected posterior entropy.  This is
``k`` renders and ``k`` score calls per candidate, no estimator run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import axis_angle_to_matrix, invert
from activepose_envs.perception.hypotheses import cluster, rotation_distance_deg, softmax_weights
from activepose_envs.perception.protocol import Observation, PoseEstimator, PoseHypotheses, normalized_entropy

from .orbit_evidence import OrbitEvidence, OrbitEvidenceConfig, orbit_log_evidence


#: the orbit look-ahead judges a candidate under every hypothesis of at least this weight relative
#: to the best (:meth:`PosePosterior._predict_orbit`)
ORBIT_LOOKAHEAD_MIN_WEIGHT = 1e-3


@dataclass(frozen=True)
class PosteriorConfig:
    """``max_hypotheses``: hypotheses kept (the estimator's ``top_n``, 12, so the entropy has
    the single-view scale); ``temperature``: softmax temperature of the summed scores (``None``:
    the estimator's calibrated ``config.temperature``); ``polish_iters``: ICP iterations a pose
    from another view gets before it is scored on a view (0: score as given);
    ``cluster_rot_deg`` / ``cluster_trans_frac``: the merge distance (the estimator's NMS);
    ``combine``: ``"mean"`` (default) or ``"sum"`` of the per-view scores (module docstring);
    ``predict_cells``: score-grid cells across the region for the look-ahead's imagined views
    (128, the estimator's fine grid: four times cheaper than the final 256; ``None``: the
    estimator's default)."""

    max_hypotheses: int = 12
    temperature: float | None = None
    polish_iters: int = 3
    cluster_rot_deg: float = 7.5
    cluster_trans_frac: float = 0.1
    combine: str = "mean"
    predict_cells: int | None = 128
    #: :meth:`PosePosterior.refine`: hypotheses searched, first rotation / translation steps
    #: (degrees / metres), levels (the steps halve per level), rounds per level
    refine_hypotheses: int = 6
    refine_rot_deg: float = 6.0
    refine_trans: float = 0.003
    refine_levels: int = 3
    refine_rounds: int = 2
    #: orbit evidence (:mod:`~policies.estimation.orbit_evidence`): the best hypothesis's symmetric
    #: twins join the posterior with its score plus the pixel evidence of every view for each of
    #: them, and the look-ahead asks which twins a candidate tells apart; only for a part with a
    #: finite set of symmetries (the agent passes them), ignored otherwise
    orbit: bool = True
    orbit_evidence: OrbitEvidenceConfig = field(default_factory=OrbitEvidenceConfig)

    def __post_init__(self) -> None:
        if self.combine not in ("mean", "sum"):
            raise ValueError(f"combine must be 'mean' or 'sum', got {self.combine!r}")
        if self.max_hypotheses < 1:
            raise ValueError(f"max_hypotheses must be >= 1, got {self.max_hypotheses}")
        if self.temperature is not None and not self.temperature > 0:
            raise ValueError(f"temperature must be > 0 (or None for the estimator's), got {self.temperature}")
        if self.polish_iters < 0:
            raise ValueError(f"polish_iters must be >= 0, got {self.polish_iters}")
        if self.refine_hypotheses < 1 or self.refine_levels < 1 or self.refine_rounds < 1:
            raise ValueError("refine_hypotheses, refine_levels and refine_rounds must be >= 1, got "
                             f"{self.refine_hypotheses}, {self.refine_levels}, {self.refine_rounds}")
        if not (self.refine_rot_deg > 0 and self.refine_trans > 0):
            raise ValueError(f"refine_rot_deg and refine_trans must be > 0, got {self.refine_rot_deg}, "
                             f"{self.refine_trans}")


@dataclass
class PosteriorView:
    """One real view the posterior holds: the observation and the camera it was taken from."""

    obs: Observation
    T_base_cam: NDArray[np.float64]


@dataclass
class Prediction:
    """The look-ahead at one candidate view (:meth:`PosePosterior.predict`)."""

    entropy: float  # expected posterior entropy after the view (1 where the part would not be seen)
    entropies: NDArray[np.float64]  # per assumed truth
    truth_weights: NDArray[np.float64]  # the renormalised weights of the assumed truths
    visible: NDArray[np.bool_]  # per assumed truth: would the part be seen
    views: list = field(default_factory=list)  # the imagined views (ImaginedView), per truth


class PosePosterior:
    """Pose hypotheses over an episode (module docstring).

    Args:
        estimator: any :class:`PoseEstimator` (it must implement ``score_poses``).
        diameter: the part's diameter in metres (the merge distance scales with it).
        config: :class:`PosteriorConfig`.
        centre: the point of the part (its own frame, metres) :meth:`refine` rotates about
            (default the origin; the agent passes the mesh's bounding-box centre, so a rotation
            step does not also shift a long part sideways).
    """

    def __init__(self, estimator: PoseEstimator, diameter: float, config: PosteriorConfig = PosteriorConfig(),
                 centre: NDArray | None = None, symmetries: NDArray | None = None):
        if not hasattr(estimator, "score_poses"):
            raise TypeError(f"{type(estimator).__name__} has no score_poses(obs, poses); the posterior needs an "
                            "estimator that scores given poses (see activepose_envs.perception.protocol)")
        if not diameter > 0:
            raise ValueError(f"diameter must be > 0 metres, got {diameter}")
        self.estimator = estimator
        self.diameter = float(diameter)
        c = np.zeros(3) if centre is None else np.asarray(centre, dtype=float).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"centre must be a finite 3-vector in the part's frame, got {centre!r}")
        self.centre = c
        self.config = config
        S = np.zeros((0, 4, 4)) if symmetries is None else np.asarray(symmetries, dtype=float).reshape(-1, 4, 4)
        if not np.all(np.isfinite(S)):
            raise ValueError("symmetries must be finite (S, 4, 4) rigid motions in the part frame")
        #: the part's symmetries for orbit evidence (``config.orbit``); empty: no orbit evidence
        self.symmetries = S
        #: renders the orbit members on the real views (a RobotImagination with their intrinsics;
        #: set by the agent before it adds a view, :meth:`attach_renderer`)
        self.renderer = None
        est_cfg = getattr(estimator, "config", None)
        self.temperature = float(config.temperature if config.temperature is not None
                                 else getattr(est_cfg, "temperature", 0.0032))
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every view."""
        self.views: list[PosteriorView] = []
        self.poses = np.zeros((0, 4, 4))  # T_base_obj
        self.scores = np.zeros((0, 0))  # (hypotheses, views); NaN where a view gives no evidence
        #: per hypothesis, added to the combined score (orbit evidence); every change of ``poses``
        #: (:meth:`_absorb`) sets it anew
        self.offsets = np.zeros(0)
        self.orbit: OrbitEvidence | None = None  # the last orbit evaluated (inspection)
        self.n_lost = 0  # views that gave no evidence

    @property
    def orbit_active(self) -> bool:
        """Whether orbit evidence is used: ``config.orbit``, symmetries given and a renderer attached."""
        return bool(self.config.orbit and len(self.symmetries) and self.renderer is not None)

    def attach_renderer(self, renderer) -> None:
        """The :class:`~policies.estimation.imagination.RobotImagination` orbit evidence renders
        with (the real views' intrinsics)."""
        self.renderer = renderer

    @property
    def valid(self) -> bool:
        return len(self.poses) > 0

    @property
    def total_scores(self) -> NDArray[np.float64]:
        """The combined per-view scores of each hypothesis (mean or sum, ``config.combine``;
        views without evidence left out), plus the orbit members' evidence: the weights are
        ``softmax(total_scores / T)``."""
        if self.scores.size == 0:
            return np.zeros(len(self.poses))
        return self._combine(self.scores) + self.offsets

    def _combine(self, S: NDArray) -> NDArray[np.float64]:
        total = np.nansum(S, axis=1)
        if self.config.combine == "sum":
            return total
        n = np.maximum(np.sum(~np.isnan(S), axis=1), 1)
        return total / n

    @property
    def weights(self) -> NDArray[np.float64]:
        return softmax_weights(self.total_scores, self.temperature) if self.valid else np.zeros(0)

    @property
    def entropy(self) -> float:
        """Normalised entropy of the weights (1 without hypotheses)."""
        return normalized_entropy(self.weights) if self.valid else 1.0

    @property
    def best(self) -> NDArray[np.float64]:
        """The highest-weighted ``T_base_obj``; ``ValueError`` before any valid view."""
        if not self.valid:
            raise ValueError("the posterior has no hypothesis yet (no view gave a valid estimate)")
        return self.poses[int(np.argmax(self.total_scores))].copy()

    def top(self, k: int, min_ratio: float = 0.0) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Indices of the ``k`` heaviest hypotheses with weight >= ``min_ratio`` x the best, and
        their weights renormalised to 1."""
        w = self.weights
        idx = np.argsort(-w, kind="stable")[: max(1, int(k))]
        idx = idx[w[idx] >= min_ratio * w[idx[0]]]
        return idx, w[idx] / w[idx].sum()

    def hypotheses_in(self, T_base_cam: NDArray) -> PoseHypotheses:
        """The posterior as :class:`PoseHypotheses` in the camera ``T_base_cam`` (best first)."""
        if not self.valid:
            return PoseHypotheses.invalid("no view gave a valid estimate")
        order = np.argsort(-self.total_scores, kind="stable")
        T_cam_base = invert(np.asarray(T_base_cam, dtype=float))
        return PoseHypotheses(T_cam_base @ self.poses[order], self.weights[order], self.total_scores[order],
                              extras={"posterior_views": len(self.views)})

    # ------------------------------------------------------------------ evidence
    def _score_on(self, view: PosteriorView, T_base_obj: NDArray, polish: bool, return_poses: bool = False):
        """Scores of base-frame poses on one view (and, with ``return_poses``, the polished
        base-frame poses they belong to)."""
        if len(T_base_obj) == 0:
            return (np.zeros(0), T_base_obj.copy()) if return_poses else np.zeros(0)
        T = invert(view.T_base_cam) @ T_base_obj
        kw = {"polish_iters": self.config.polish_iters} if polish and self.config.polish_iters > 0 else {}
        try:
            if return_poses and kw:
                s, P = self.estimator.score_poses(view.obs, T, return_poses=True, **kw)
                return np.asarray(s, dtype=float), view.T_base_cam @ np.asarray(P, dtype=float)
            s = np.asarray(self.estimator.score_poses(view.obs, T, **kw), dtype=float)
        except TypeError:  # an estimator whose score_poses takes no polish / return_poses option
            s = np.asarray(self.estimator.score_poses(view.obs, T), dtype=float)
        return (s, T_base_obj.copy()) if return_poses else s

    def add_view(self, obs: Observation, T_base_cam: NDArray, hypotheses: PoseHypotheses | None) -> bool:
        """Add a real view and its estimate; returns whether the view gave evidence.

        ``hypotheses`` are that view's own (``T_cam_obj``, as the estimator returned them);
        ``None`` or invalid: the view adds no hypotheses, and it adds evidence only if its mask
        has valid depth (a view that lost the part changes nothing)."""
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        view = PosteriorView(obs, T_base_cam.copy())
        new = (T_base_cam @ hypotheses.poses) if hypotheses is not None and hypotheses.valid else np.zeros((0, 4, 4))
        if not len(self.poses) and not len(new):
            self.n_lost += 1
            return False
        if not len(new) and np.all(np.isnan(self._score_on(view, self.poses, polish=False))):
            self.n_lost += 1  # the view lost the part: no evidence, nothing changes
            return False
        poses = np.concatenate([self.poses, new]) if len(new) else self.poses.copy()
        self.views.append(view)
        S = self._absorb(poses)
        if np.all(np.isnan(S[:, -1])):
            self.n_lost += 1
            return False
        return True

    def _absorb(self, poses: NDArray) -> NDArray:
        """Make ``poses`` the hypotheses: polished and scored on every view, merged, the best
        ``max_hypotheses`` kept; returns the unmerged score matrix."""
        # Each view polishes every hypothesis (kept where it fits that view better), so poses
        # estimated on different views converge onto the pose all of them agree on; then every
        # hypothesis is scored on every view by the best fit within its basin (profile likelihood).
        for v in self.views:
            _, poses = self._score_on(v, poses, polish=True, return_poses=True)
        S = np.column_stack([self._score_on(v, poses, polish=True) for v in self.views])
        total = self._combine(S)
        keep = cluster(poses, total, self.config.cluster_rot_deg, self.config.cluster_trans_frac * self.diameter,
                       self.config.max_hypotheses)
        self.poses, self.scores = poses[keep].copy(), S[keep].copy()
        self.offsets = np.zeros(len(self.poses))
        self._apply_orbit()
        return S

    def _apply_orbit(self) -> None:
        """Orbit evidence (:mod:`~policies.estimation.orbit_evidence`): the best-fitting hypothesis
        is the anchor; its orbit members replace the hypotheses within the merge distance of any
        of them, each scored as the anchor plus ``T`` x its log-evidence over every view; the
        other hypotheses stay as they are, up to ``max_hypotheses`` in all (at least the orbit)."""
        if not (self.orbit_active and self.valid and self.views):
            return
        raw = self._combine(self.scores)
        if np.all(np.isnan(raw)):
            return
        a = int(np.nanargmax(raw))
        ev = orbit_log_evidence(self.renderer, self.views, self.poses[a], self.symmetries, self.config.orbit_evidence)
        self.orbit = ev
        M = ev.members
        ang = rotation_distance_deg(self.poses[:, :3, :3], M[:, :3, :3])
        dist = np.linalg.norm(self.poses[:, None, :3, 3] - M[None, :, :3, 3], axis=-1)
        near = ((ang < self.config.cluster_rot_deg) & (dist < self.config.cluster_trans_frac * self.diameter)).any(axis=1)
        others = np.flatnonzero(~near)
        others = others[np.argsort(-raw[others], kind="stable")][: max(0, self.config.max_hypotheses - len(M))]
        SM = np.column_stack([self._score_on(v, M, polish=False) for v in self.views])
        self.poses = np.concatenate([M, self.poses[others]])
        self.scores = np.vstack([SM, self.scores[others]])
        combined = self._combine(self.scores)
        self.offsets = np.zeros(len(self.poses))
        self.offsets[: len(M)] = raw[a] + self.temperature * ev.log_evidence - combined[: len(M)]

    def refine(self) -> int:
        """Score-guided local search of the ``refine_hypotheses`` heaviest hypotheses on every
        view (module docstring); the refined poses join the set as in :meth:`add_view`.
        Returns how many of them moved."""
        if not self.valid or not self.views:
            return 0
        cfg = self.config
        idx, _ = self.top(cfg.refine_hypotheses)
        P = self.poses[idx].copy()
        current = self._combined_scores(P)
        if np.all(np.isnan(current)):
            return 0
        axes = np.vstack([np.eye(3), -np.eye(3)])
        moved = np.zeros(len(P), dtype=bool)
        c = self.centre
        for level in range(cfg.refine_levels):
            # rotations about the part's own axes through its centre: T @ [R, c - R c]
            rots = []
            for a in axes:
                D = np.eye(4)
                D[:3, :3] = axis_angle_to_matrix(a, np.radians(cfg.refine_rot_deg) / 2 ** level)
                D[:3, 3] = c - D[:3, :3] @ c
                rots.append(D)
            steps = axes * (cfg.refine_trans / 2 ** level)
            for _ in range(cfg.refine_rounds):
                C = np.repeat(P[:, None], 1 + len(rots) + len(steps), axis=1)  # (k, 13, 4, 4)
                for j, D in enumerate(rots):
                    C[:, 1 + j] = P @ D
                for j, d in enumerate(steps):
                    C[:, 1 + len(rots) + j, :3, 3] += d
                sc = self._combined_scores(C.reshape(-1, 4, 4)).reshape(len(P), -1)
                sc[:, 0] = current
                best = np.nanargmax(np.where(np.isnan(sc), -np.inf, sc), axis=1)
                moved |= best > 0
                P, current = C[np.arange(len(P)), best], sc[np.arange(len(P)), best]
        if not moved.any():
            return 0
        self._absorb(np.concatenate([self.poses, P[moved]]))
        return int(moved.sum())

    def _combined_scores(self, P: NDArray) -> NDArray[np.float64]:
        """The combined score (``combine``) of base-frame poses over every view, unpolished."""
        S = np.column_stack([self._score_on(v, P, polish=False) for v in self.views])
        out = np.full(len(P), np.nan)
        ok = ~np.all(np.isnan(S), axis=1)
        out[ok] = self._combine(S[ok])
        return out

    # ------------------------------------------------------------------ look-ahead
    def weights_after(self, scores: NDArray) -> NDArray[np.float64]:
        """The weights the posterior would have with one more view scoring the hypotheses ``scores``."""
        s = np.asarray(scores, dtype=float)[:, None]
        S = np.hstack([self.scores, s]) if self.scores.size else s
        return softmax_weights(self._combine(S) + self.offsets, self.temperature)

    def predict(self, imagination, T_base_cam: NDArray, k: int = 3, min_ratio: float = 0.1,
                truths: str = "posterior", model: str = "score") -> Prediction:
        """Expected posterior entropy after a view from ``T_base_cam`` (module docstring).

        ``imagination``: a :class:`~policies.estimation.imagination.RobotImagination` (the part
        rendered at a ``T_base_obj`` from a ``T_base_cam``).  Under each of the ``k`` heaviest
        hypotheses (weight >= ``min_ratio`` x the best) taken as the truth, the view is imagined
        and the posterior it would give is formed; a truth under which the part would not be
        seen counts as entropy 1. ``truths``: the assumed truths weighted by the posterior
        (``"posterior"``) or equally (``"uniform"``). ``model``: ``"score"`` scores every
        hypothesis on the (noisy) imagined view; ``"twin"`` rules out, under each truth, the
        hypotheses the view tells apart from it by the twin rule (:meth:`_predict_twin`;
        docs/experiments/estimation.md compares the two)."""
        if not self.valid:
            raise ValueError("predict needs a posterior with hypotheses")
        if truths not in ("posterior", "uniform"):
            raise ValueError(f"truths must be 'posterior' or 'uniform', got {truths!r}")
        if model not in ("score", "twin"):
            raise ValueError(f"model must be 'score' or 'twin', got {model!r}")
        idx, wt = self.top(k, min_ratio)
        if truths == "uniform":
            wt = np.full(len(idx), 1.0 / len(idx))
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        views = [imagination.imagine(T_base_cam, self.poses[i]) for i in idx]
        if self.orbit_active:
            return self._predict_orbit(imagination, T_base_cam, idx, wt, views, truths)
        if model == "twin":
            return self._predict_twin(imagination, T_base_cam, idx, wt, views)
        P = invert(T_base_cam) @ self.poses  # every hypothesis in the candidate camera
        H = np.ones(len(idx))
        vis = np.zeros(len(idx), dtype=bool)
        for n, v in enumerate(views):
            if not v.visible:
                continue
            try:
                s = self.estimator.score_poses(v.obs, P, cells=self.config.predict_cells) \
                    if self.config.predict_cells else self.estimator.score_poses(v.obs, P)
            except TypeError:  # an estimator without a grid option
                s = self.estimator.score_poses(v.obs, P)
            s = np.asarray(s, dtype=float)
            if np.all(np.isnan(s)):
                continue
            vis[n] = True
            H[n] = normalized_entropy(self.weights_after(s))
        return Prediction(float(np.dot(wt, H)), H, wt, vis, views)

    def _predict_twin(self, imagination, T_base_cam: NDArray, idx: NDArray, wt: NDArray, views: list) -> Prediction:
        """``model="twin"``: the look-ahead by geometry. Under each assumed truth ``a`` the view
        rules out every hypothesis it tells apart from ``a`` by the twin rule (noise-free depth
        images of the two in one window differ beyond the D435 noise on enough pixels,
        :func:`~activepose_envs.resolvability.separable_pairs`), and keeps the rest at their
        weights; hypotheses outside the ``k`` assumed truths are kept. A score on one noisy
        imagined render turns chance score gaps into confidence at the posterior's temperature;
        the twin rule asks only what the geometry can show."""
        from activepose_envs.resolvability import separable_pairs

        vis = np.array([v.visible for v in views], dtype=bool)
        H = np.ones(len(idx))
        rendered = imagination.depths(T_base_cam, self.poses[idx])
        if rendered is not None and vis.any():
            sep = separable_pairs(*rendered)
            w_all = self.weights
            for n in range(len(idx)):
                if not vis[n]:
                    continue
                w = w_all.copy()
                w[idx[sep[n]]] = 0.0  # the hypotheses this view tells apart from truth a
                H[n] = normalized_entropy(w / w.sum())
        return Prediction(float(np.dot(wt, H)), H, wt, vis, views)

    def _predict_orbit(self, imagination, T_base_cam: NDArray, idx: NDArray, wt: NDArray, views: list,
                       truths: str) -> Prediction:
        """The look-ahead with orbit evidence: the evidence a view adds is the twin rule's (a view
        tells two members apart when their noise-free depths differ on enough pixels), so under each
        hypothesis that still carries weight (>= :data:`ORBIT_LOOKAHEAD_MIN_WEIGHT` x the best; all
        of a tied orbit) taken as the truth, with its weight, the view rules out the hypotheses it
        tells apart from it. ``entropies``, ``truth_weights`` and
        ``views`` are those of the ``k`` heaviest (the imagined crops the assessor judges)."""
        from activepose_envs.resolvability import separable_pairs

        w_all = self.weights
        # every hypothesis that still carries weight: a twin at 1 % of the best keeps the entropy up
        # until some view tells it apart, so the candidates are judged on it too
        cand = np.flatnonzero(w_all >= ORBIT_LOOKAHEAD_MIN_WEIGHT * w_all.max())
        vis = np.array([v.visible for v in views], dtype=bool)
        rendered = imagination.depths(T_base_cam, self.poses[cand])
        H_idx = np.ones(len(idx))
        if rendered is None or not vis.any():
            return Prediction(1.0, H_idx, wt, vis, views)
        Z, M = rendered
        seen = M.sum(axis=(1, 2)) >= imagination.config.min_mask_pixels
        sep = separable_pairs(Z, M)
        H = np.ones(len(cand))
        for n in range(len(cand)):
            if not seen[n]:
                continue
            w = w_all.copy()
            w[cand[sep[n]]] = 0.0
            H[n] = normalized_entropy(w / w.sum())
        wc = w_all[cand] / w_all[cand].sum() if truths == "posterior" else np.full(len(cand), 1.0 / len(cand))
        pos = {int(c): n for n, c in enumerate(cand)}
        for n, i in enumerate(idx):
            H_idx[n] = H[pos[int(i)]] if int(i) in pos and vis[n] else 1.0
        return Prediction(float(np.dot(wc, H)), H_idx, wt, vis, views)


__all__ = ["PosePosterior", "PosteriorConfig", "PosteriorView", "Prediction"]
