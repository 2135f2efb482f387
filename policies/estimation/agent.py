"""The ActivePose next-best-view agent (paper Alg. 1) and the NBV loop its baselines share.

Online loop, on every real view:

1. estimate the pose hypotheses (``estimator.estimate``) and take the best, ``T_base_obj =
   T_base_cam @ T_cam_obj``;
2. assess the view's ambiguity ``p_amb`` from the object-centred crop;
3. stop when ``p_amb < tau`` or ``L`` moves were made; otherwise
4. get up to ``M`` IK-feasible candidate views from the generator G around the estimated
   object position (IK on the agent's own model of the workcell, with the part placed at
   its estimate), imagine each one (CAD at the estimate rendered from the candidate:
   :mod:`~policies.estimation.imagination`), compute the imagined view's entropy ``H_j``
   (the estimator on the imagined render) and ``p_amb_j`` (the assessor on its crop), score
   ``S_j = lambda * H_j + (1 - lambda) * p_amb_j`` and move to ``argmin_j S_j``;
5. re-estimate from the new real view and go to 2. The returned pose is the estimate of
   the last view.

The agent sees the env only through ``ActivePose/Estimation-v0``'s public observation
(``rgb``, ``depth``, ``mask``, ``intrinsics``, ``camera_pose``, ``joint_pos``) and action
(``camera_pose``, ``object_pose``, ``stop``); the robot model it plans with is its own
(:func:`~activepose_envs.workcell.compile_workcell`), as a real robot's URDF would be. A move
the env refuses as infeasible is replaced by the next-best candidate (a refusal is seen in the observation: the camera did not move), so the real arm
never stalls on a disagreement between the two models.

Baselines (paper Sec. V) are the same loop with another selection rule
(:mod:`~policies.estimation.baselines`).

The default agent (``ActivePoseConfig()``) changes three things of Alg. 1, each switchable
(``ActivePoseConfig.paper()`` turns them off, with the ones below, and is Alg. 1 exactly):

* ``memory``: a :class:`~policies.estimation.posterior.PosePosterior` over the whole episode
  (every real view's hypotheses join it, every hypothesis is scored on every real view); the
  returned pose and the entropy the agent acts on are the posterior's, not the last view's;
* ``posterior_nbv``: a candidate is scored by the *expected posterior entropy* after it
  (imagined under each of the ``nbv_hypotheses`` heaviest hypotheses, every hypothesis scored
  on each imagined view) fused with ``p_amb`` averaged the same way: ``S = lam * H~ + (1 - lam)
  * p~``; a candidate from which the part would be hidden by the robot (ray cast in the agent's
  own workcell model) or out of view under any of those hypotheses scores as unseen (1, 1);
* ``posterior_stop``: stop when the posterior is confident (``H_post < stop_posterior_entropy``)
  and the current view is judged unambiguous (``p_amb < tau``), or, once two or more views have
  given evidence, when the posterior is sure alone (``H_post < stop_confident_entropy``): the
  assessor judges one image, the posterior all of them.

Two more, also off in :meth:`ActivePoseConfig.paper`: before it stops, the posterior's heaviest
hypotheses get a score-guided local search on every view (``refine_before_stop``,
:meth:`~policies.estimation.posterior.PosePosterior.refine`) and the stop rule is checked again:
a hypothesis a few degrees off the truth that the estimator's grid and ICP left below a wrong
one climbs to it, and the view is seen to be ambiguous; G screens poses out of the arm's reach
before IK (``candidate_screening``, :data:`~activepose_envs.candidates.SCREENING`). And one
more: a draw of G in which every candidate scores as unseen is drawn again, and the agent stops
rather than move where it predicts to see nothing (``redraw_unseen``). For a part with a finite
set of symmetries (a flange, a bolt plate, a CAD file with mesh-found near-symmetries), the
posterior weighs the best hypothesis's symmetric twins by the pixels where they differ on every
real view, and the look-ahead asks which twins a candidate tells apart (``PosteriorConfig.orbit``,
:mod:`~policies.estimation.orbit_evidence`; off in :meth:`ActivePoseConfig.paper`).

A move after which the real view gives no valid estimate (the part left the image or is
hidden) is a *lost move*: the posterior keeps what it had, the view's direction is barred for
the rest of the episode (``lost_view_deg``), the trace counts it (``EpisodeTrace.lost_moves``)
and records why (``ViewRecord.lost_reason``: what the imagination predicted there and what the
estimator said).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from activepose_envs.camera import CameraIntrinsics
from activepose_envs.candidates import SAMPLINGS, SCREENING, CandidateConfig, CandidateGenerator
from activepose_envs.geometry import invert, matrix_to_quat_wxyz, pose_error, pose_to_vec9
from activepose_envs.kinematics import CameraIK, IKConfig
from activepose_envs.objects import Part, resolve_object
from activepose_envs.perception.crops import object_crop
from activepose_envs.perception.protocol import Observation, PoseEstimator, PoseHypotheses
from activepose_envs.workcell import WorkcellConfig, compile_workcell

from .imagination import ImaginationConfig, ImaginedView, RobotImagination
from .orbit_evidence import orbit_symmetries
from .posterior import PosePosterior, PosteriorConfig

SELECTIONS = ("fusion", "random")


#: The fields :meth:`ActivePoseConfig.paper` sets: every change of the default agent turned off.
PAPER_SETTINGS: dict[str, Any] = dict(memory=False, posterior_nbv=False, posterior_stop=False, lost_view_deg=0.0,
                                      max_occluded=1.0, check_path=False, candidate_sampling="cone",
                                      refine_before_stop=False, candidate_screening=False, redraw_unseen=0,
                                      stop_no_gain=False,
                                      posterior=PosteriorConfig(orbit=False))


@dataclass(frozen=True)
class ActivePoseConfig:
    """Alg. 1's parameters with the paper's defaults.

    ``K``: canonical views per part (offline, for the assessor's exemplars), ``K_u``/``K_a``:
    unambiguous/ambiguous exemplars, ``tau``: ambiguity threshold on ``p_amb``, ``M``:
    candidate views per NBV step, ``lam``: weight of the entropy in ``S = lam * H + (1 - lam) *
    p_amb``, ``L``: NBV budget (moves). ``threads``: imagined views estimated in
    parallel (default 1: the estimator's kernels already split over two threads; a benchmark
    worker hung once with 2 here, all threads waiting on locks, so more than 1 is opt-in). ``seed``: the candidate sampler's seed
    (re-seeded per episode by :meth:`NBVAgent.reset`).

    ``imagine_hypotheses``: 1 (the paper) imagines each candidate at the current best
    estimate only; ``k > 1`` imagines it under each of the top-``k`` hypotheses whose weight
    is at least ``min_hypothesis_weight`` of the best one and averages ``H_j`` and
    ``p_amb_j`` with the renormalised weights (the expected entropy under the posterior;
    ``k`` times the imagination cost).

    ``stop_entropy``: ``None`` (the paper) stops when ``p_amb < tau``; a value ``h`` stops
    only when also the estimate's own entropy ``H < h`` (the two signals must agree that the
    view is unambiguous; 0.15 is the threshold the embedded assessor is trained on).

    The default agent's changes (module docstring), all off in :meth:`paper`: ``memory``
    (the episode posterior), ``posterior_nbv`` (candidates ranked by the expected posterior
    entropy under the ``nbv_hypotheses`` heaviest hypotheses of weight >=
    ``min_hypothesis_weight`` x the best), ``posterior_stop`` (stop when ``H_post <
    stop_posterior_entropy`` and ``p_amb < tau``, or ``H_post < stop_confident_entropy`` with
    evidence from two or more views; ``None`` disables the second clause), ``lost_view_deg``
    (directions within this angle of a view that lost the part are not chosen again; 0: off),
    ``max_occluded`` (a candidate whose part is more than this share hidden by the robot, ray
    cast in the agent's model, counts as unseen; 1: no check), ``check_path`` (a candidate whose
    joint path from the current configuration hits something in the agent's model counts as
    unseen: the straight path, or with an env that plans its paths, ``info["motion_planning"] ==
    "planned"`` at reset, the path it would plan; see ``ActivePose/Estimation-v0``'s ``motion``),
    ``refine_before_stop`` (with ``memory``: before stopping, the posterior's heaviest hypotheses
    get a score-guided local search on every view, :meth:`PosePosterior.refine`, and the stop rule
    is checked again on the refined posterior), ``posterior``: the posterior's settings. ``candidate_sampling``: where G draws its ``M``
    candidates, ``"hemisphere"`` (default: the whole hemisphere above the table, so the low side
    views that show a feature near the table are among them) or ``"cone"`` (the paper's 50-degree
    cone around the current view; :meth:`paper`). ``redraw_unseen``: when every candidate of G's
    draw scores as unseen (its path blocked, its direction lost before, the part hidden by the
    robot or out of the image under the hypotheses), G draws again, up to this many times; when
    no draw has a candidate that would show the part, the agent stops (``"stop:no_view"``,
    reported as ambiguous) instead of moving where it predicts it will see nothing. A move the
    env refuses is replaced only by a candidate that would show the part. 0 (:meth:`paper`):
    Alg. 1's ``argmin S`` over the draw, unseen or not. ``stop_no_gain`` (with the posterior's
    orbit look-ahead, off in :meth:`paper`): a draw in which no candidate's expected posterior
    entropy is below the current by ``no_gain_margin`` is drawn again in the same way, and when no
    draw has one the agent stops (``"stop:no_gain"``, reported as ambiguous): the twin rule says no
    view of those would tell apart any two hypotheses that still carry weight. (When the posterior
    is already below ``stop_confident_entropy`` there is nothing left to gain for the opposite
    reason: that stop is reported as resolved.)
    """

    K: int = 48
    K_u: int = 2
    K_a: int = 2
    tau: float = 0.5
    M: int = 12
    lam: float = 0.6
    L: int = 3
    threads: int = 1
    seed: int = 0
    imagine_hypotheses: int = 1
    min_hypothesis_weight: float = 0.1
    stop_entropy: float | None = None
    memory: bool = True
    posterior_nbv: bool = True
    posterior_stop: bool = True
    nbv_hypotheses: int = 3
    nbv_truths: str = "posterior"
    nbv_model: str = "score"
    stop_posterior_entropy: float = 0.15
    stop_confident_entropy: float | None = 0.05
    lost_view_deg: float = 15.0
    max_occluded: float = 0.5
    check_path: bool = True
    refine_before_stop: bool = True
    redraw_unseen: int = 2
    stop_no_gain: bool = True
    no_gain_margin: float = 0.02
    posterior: PosteriorConfig = field(default_factory=PosteriorConfig)
    imagination: ImaginationConfig = field(default_factory=ImaginationConfig)
    #: how G samples its M candidates when ``candidates`` is None: "hemisphere" (the whole reachable
    #: hemisphere above the table: low side views of a feature near the table are among them) or
    #: "cone" (the paper's local cone around the current view); see :class:`CandidateConfig`
    candidate_sampling: str = "hemisphere"
    #: G skips poses out of the arm's reach before IK and gives up stalled solves sooner
    #: (:data:`~activepose_envs.candidates.SCREENING`; off in :meth:`paper`)
    candidate_screening: bool = True
    candidates: CandidateConfig | None = None  # None: CandidateConfig(M=M, sampling=candidate_sampling[, SCREENING])

    def __post_init__(self) -> None:
        if not 0.0 <= self.tau <= 1.0:
            raise ValueError(f"tau must be in [0, 1], got {self.tau}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam (lambda) must be in [0, 1], got {self.lam}")
        if self.M < 1 or self.L < 0:
            raise ValueError(f"need M >= 1 and L >= 0, got M={self.M}, L={self.L}")
        if self.K_u < 1 or self.K_a < 1 or self.K < self.K_u + self.K_a:
            raise ValueError(f"need K_u, K_a >= 1 and K >= K_u + K_a, got K={self.K}, K_u={self.K_u}, K_a={self.K_a}")
        if self.nbv_hypotheses < 1:
            raise ValueError(f"nbv_hypotheses must be >= 1, got {self.nbv_hypotheses}")
        if self.nbv_truths not in ("posterior", "uniform"):
            raise ValueError(f"nbv_truths must be 'posterior' or 'uniform', got {self.nbv_truths!r}")
        if self.nbv_model not in ("score", "twin"):
            raise ValueError(f"nbv_model must be 'score' or 'twin', got {self.nbv_model!r}")
        if not 0.0 <= self.max_occluded <= 1.0:
            raise ValueError(f"max_occluded must be in [0, 1], got {self.max_occluded}")
        if self.candidate_sampling not in SAMPLINGS:
            raise ValueError(f"candidate_sampling must be one of {SAMPLINGS}, got {self.candidate_sampling!r}")
        if self.redraw_unseen < 0:
            raise ValueError(f"redraw_unseen must be >= 0 (redraws of G), got {self.redraw_unseen}")
        if not 0.0 <= self.stop_posterior_entropy <= 1.0:
            raise ValueError(f"stop_posterior_entropy must be in [0, 1], got {self.stop_posterior_entropy}")

    @classmethod
    def paper(cls, **overrides: Any) -> "ActivePoseConfig":
        """Alg. 1 exactly as the paper writes it: no memory across views (the last view's
        estimate is returned), candidates imagined at the best estimate and ranked by that
        imagined view's own entropy and ``p_amb``, stop on ``p_amb < tau``, no lost-view or
        occlusion handling. ``overrides`` set other fields (e.g. ``lam``)."""
        return cls(**{**PAPER_SETTINGS, **overrides})

    @property
    def uses_posterior(self) -> bool:
        return self.memory or self.posterior_nbv or self.posterior_stop


@dataclass
class CandidateScore:
    """One evaluated candidate view."""

    T_base_cam: NDArray[np.float64]
    entropy: float  # H_j of the imagined view (1 if the part would not be visible)
    p_amb: float  # p_amb_j of the imagined crop (1 if not visible)
    score: float  # S_j
    visible: bool
    imagined: NDArray[np.uint8] | None = None  # the imagined object-centred crop (for inspection)
    #: why the candidate scored as unseen (H = p = 1), for inspection: "lost direction",
    #: "path blocked", "occluded 0.62", "out of view"; "" when it was seen
    unseen: str = ""


@dataclass
class ViewRecord:
    """What the agent saw and decided at one real view."""

    T_base_cam: NDArray[np.float64]
    T_base_obj: NDArray[np.float64] | None  # the estimate (None: no valid estimate)
    entropy: float
    p_amb: float
    #: "stop:unambiguous", "stop:budget", "stop:no_candidates", "stop:no_view" (no candidate would
    #: show the part, ``redraw_unseen``), "stop:no_gain" (no candidate would tell a weighted twin
    #: apart, ``stop_no_gain``), "stop:no_estimate", "move"
    decision: str
    hypotheses: PoseHypotheses | None = None
    candidates: list[CandidateScore] = field(default_factory=list)
    chosen: int | None = None  # index into candidates of the view moved to
    n_sampled: int = 0  # G's sampled / feasible counts
    redraws: int = 0  # G's draws after the first (``redraw_unseen``: every candidate scored unseen)
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: this view's own estimate and entropy (with ``memory`` the record's pose and entropy are
    #: the posterior's, which may differ)
    view_T_base_obj: NDArray[np.float64] | None = None
    view_entropy: float = float("nan")
    #: the view followed a move and gave no valid estimate: why (else "")
    lost_reason: str = ""
    #: the posterior after this view (with ``memory``/``posterior_*``): hypotheses in the camera
    #: frame, weights, entropy
    posterior: PoseHypotheses | None = None


@dataclass
class EpisodeTrace:
    """One episode of an agent: the views, the final estimate and the env's verdict."""

    views: list[ViewRecord] = field(default_factory=list)
    final_pose: NDArray[np.float64] | None = None
    moves: int = 0  # executed NBV moves
    rejected_moves: int = 0  # moves the env's IK refused (replaced by the next candidate)
    lost_moves: int = 0  # executed moves after which the real view gave no valid estimate
    info: dict[str, Any] = field(default_factory=dict)  # the env's last info
    seed: int | None = None
    #: the agent stopped without resolving the part (reported to the env as ``ambiguous``)
    ambiguous: bool = False
    #: when ambiguous: the hypotheses it could not tell apart, ``(T_base_obj, weight)``
    remaining: list = field(default_factory=list)

    @property
    def success(self) -> bool:
        return bool(self.info.get("is_success", False))

    @property
    def final_entropy(self) -> float:
        """The entropy the agent stopped with (the posterior's with ``memory``)."""
        return self.views[-1].entropy if self.views else 1.0


def _fusion(lam: float, H: NDArray, p: NDArray) -> NDArray:
    return lam * H + (1.0 - lam) * p


class NBVAgent:
    """Alg. 1's loop; ``selection="fusion"`` with ``lam`` is ActivePose (``lam = 1``: rank by
    entropy only; ``lam = 0``: by ``p_amb`` only), ``selection="random"`` picks one random
    feasible candidate. ``max_moves`` caps the moves below ``L`` (Random-NBV: 1).

    Args:
        part: the CAD part (a :class:`Part`, library name or CAD path) the env was made with.
        assessor: anything with ``assess(crops) -> p_amb`` (embedded or VLM); ``None`` builds
            the embedded default for ``part`` (trained and cached on first use).
        estimator: a :class:`PoseEstimator`; ``None`` = ``RenderCompareEstimator(part)``.
        workcell_config: the workcell the env was made with (the agent's robot model).
    """

    name = "nbv"

    def __init__(self, part: Part | str, assessor=None, estimator: PoseEstimator | None = None,
                 config: ActivePoseConfig = ActivePoseConfig(), selection: str = "fusion",
                 max_moves: int | None = None, workcell_config: WorkcellConfig | None = None,
                 ik_config: IKConfig | None = None):
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
        self.part = resolve_object(part) if not isinstance(part, Part) else part
        self.config = config
        self.selection = selection
        self.max_moves = config.L if max_moves is None else min(int(max_moves), config.L)
        if estimator is None:
            from activepose_envs.perception import RenderCompareEstimator

            estimator = RenderCompareEstimator(self.part)
        self.estimator = estimator
        if assessor is None:
            from policies.assessors.embedded import EmbeddedAssessor

            assessor = EmbeddedAssessor.for_part(self.part, estimator)
        self.assessor = assessor
        self.workcell = compile_workcell(self.part.mesh, self.part.collision, workcell_config or WorkcellConfig())
        self._data = self.workcell.make_data()
        mujoco.mj_resetDataKeyframe(self.workcell.model, self._data, self.workcell.ids.key_home)
        self.ik = CameraIK(self.workcell, ik_config or IKConfig())
        self.generator = CandidateGenerator(self.ik, config.candidates or CandidateConfig(
            M=config.M, sampling=config.candidate_sampling, **(SCREENING if config.candidate_screening else {})))
        self.T_world_base = self.workcell.T_world_base("sensing")
        self.T_base_world = invert(self.T_world_base)
        self._centre = np.r_[self.part.mesh.bounds.mean(axis=0), 1.0]
        self._imagination: RobotImagination | None = None
        self._pool = ThreadPoolExecutor(max(1, config.threads)) if config.threads > 1 else None
        self.rng = np.random.default_rng(config.seed)
        self._motion_planning = "straight"  # the env's, read at reset (see reset)
        self.trace = EpisodeTrace()
        self._pending: list[int] = []  # remaining candidates, best first, for a refused move
        self._last_valid: NDArray | None = None
        diameter = float(np.linalg.norm(self.part.mesh.extents))
        self.posterior = None
        if config.uses_posterior:
            symmetries = orbit_symmetries(self.part) if config.posterior.orbit else None
            self.posterior = PosePosterior(self.estimator, diameter, config.posterior, centre=self._centre[:3],
                                           symmetries=symmetries)
        self._lost_dirs: list[NDArray] = []  # base-frame directions (part -> camera) that lost the part
        self._visibility = None  # VisibilityModel in the agent's workcell (built on first use)
        self._vis_data = self.workcell.make_data()
        mujoco.mj_resetDataKeyframe(self.workcell.model, self._vis_data, self.workcell.ids.key_home)

    # ------------------------------------------------------------------ episode
    def reset(self, obs: dict | None = None, info: dict | None = None, *, seed: int | None = None) -> None:
        """Start a new episode (``seed`` re-seeds the candidate sampler; ``obs``/``info`` are
        accepted for the ``policy.reset(obs, info)`` convention of ``activepose-inspect``)."""
        self.rng = np.random.default_rng(self.config.seed if seed is None else seed)
        #: how the env makes a move's joint path (its ``info["motion_planning"]``; ``check_path``
        #: checks candidates the same way): "straight" unless the env says "planned"
        self._motion_planning = str((info or {}).get("motion_planning", "straight"))
        self.trace = EpisodeTrace(seed=seed)
        self._pending = []
        self._last_valid = None
        self._lost_dirs = []
        if self.posterior is not None:
            self.posterior.reset()

    def run(self, env, seed: int | None = None, options: dict | None = None) -> EpisodeTrace:
        """Reset ``env`` (Estimation-v0 or anything with its interface) and run one episode."""
        obs, info = env.reset(seed=seed, options=options)
        self.reset(obs, info, seed=seed)
        while True:
            action = self.act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            self.trace.info = info
            if terminated or truncated:
                return self.trace

    # ------------------------------------------------------------------ one decision
    def act(self, obs: dict) -> dict[str, Any]:
        """One decision on the current observation: a stop with the estimate, or a move."""
        last = self.trace.views[-1] if self.trace.views else None
        if last is not None and last.decision == "move":
            if _same_view(np.asarray(obs["camera_pose"], dtype=float), last.T_base_cam):
                # The env refused the move (the camera did not move): take the next-best candidate.
                self.trace.rejected_moves += 1
                if self._pending:
                    j = self._pending.pop(0)
                    last.chosen = j
                    return self._move(last.candidates[j].T_base_cam, last.T_base_obj)
                last.decision = "stop:no_candidates"
                return self._stop(last.T_base_obj)
            self.trace.moves += 1
        rec = self._evaluate_current(obs)
        self.trace.views.append(rec)
        if rec.decision != "move":
            return self._stop(rec.T_base_obj)
        return self._move(rec.candidates[rec.chosen].T_base_cam, rec.T_base_obj)

    def viz_extras(self):
        """For :class:`~activepose_envs.viz.RerunRecorder` (``activepose-inspect``), after each
        :meth:`act`: the current view's hypotheses (the episode posterior where the agent keeps
        one; poses, weights, the entropy it acts on, ``p_amb``), its scored candidates (frustums
        coloured by ``S``, labelled with ``S``, ``H`` and ``p_amb`` or why they count as unseen,
        with their imagined crops) and the chosen view, the view's own entropy as a scalar and a
        line of text with the decision. Reads :attr:`trace` only."""
        if not self.trace.views:
            return
        v = self.trace.views[-1]
        key = (len(self.trace.views), self.trace.rejected_moves)
        retry = getattr(self, "_viz_key", None) is not None and self._viz_key[0] == key[0] and self._viz_key != key
        self._viz_key = key
        post = v.posterior is not None and v.posterior.valid
        hyp = v.posterior if post else v.hypotheses
        p_amb = None if np.isnan(v.p_amb) else float(v.p_amb)
        if hyp is not None and hyp.valid:
            w = np.asarray(hyp.weights, dtype=float)
            yield "hypotheses", {"poses": [v.T_base_cam @ P for P in hyp.poses], "weights": w,
                                 "entropy": float(v.entropy), "p_amb": p_amb,
                                 "labels": [f"#{i} w={wi:.2f}" for i, wi in enumerate(w)]}
        if not np.isnan(v.view_entropy):
            yield "estimation/metrics", {"view_entropy": float(v.view_entropy)}
        if v.candidates:
            scores = [0.0 if np.isnan(c.score) else c.score for c in v.candidates]
            labels = []
            for j, c in enumerate(v.candidates):
                if np.isnan(c.score):
                    lab = f"#{j} (random pick)" if j == v.chosen else f"#{j}"
                elif c.unseen or not c.visible:
                    lab = f"#{j} S={c.score:.2f} unseen: {c.unseen or 'out of view'}"
                else:
                    lab = f"#{j} S={c.score:.3f} H={c.entropy:.2f} p={c.p_amb:.2f}"
                labels.append(lab)
            yield "candidates", {"poses": [c.T_base_cam for c in v.candidates], "scores": scores,
                                 "chosen": v.chosen, "labels": labels,
                                 "imagined": [c.imagined for c in v.candidates]}
        n = len(self.trace.views) - 1
        text = (f"view {n}: {'posterior' if post else 'view'} H={v.entropy:.3f}"
                + ("" if np.isnan(v.view_entropy) or not post else f" (this view's {v.view_entropy:.3f})")
                + (f", p_amb={p_amb:.3f}" if p_amb is not None else "")
                + (f", {len(hyp.weights)} hypotheses, top w={float(np.max(hyp.weights)):.2f}"
                   if hyp is not None and hyp.valid else ", no valid estimate")
                + f"; decision {v.decision}")
        if v.decision == "move" and v.chosen is not None and v.candidates:
            c = v.candidates[v.chosen]
            text += (f" -> candidate #{v.chosen} of {len(v.candidates)}"
                     + ("" if np.isnan(c.score) else f" (S={c.score:.3f})"))
            if retry:
                text += " (the env refused the previous choice)"
        if v.lost_reason:
            text += f"; lost move: {v.lost_reason}"
        yield "estimation/events", text

    def _stop(self, T_base_obj: NDArray | None) -> dict[str, Any]:
        T = T_base_obj if T_base_obj is not None else (self._last_valid if self._last_valid is not None else np.eye(4))
        self.trace.final_pose = T
        last = self.trace.views[-1] if self.trace.views else None
        # Ambiguous: the agent stopped without its unambiguity rule holding (budget spent, no
        # candidates, no estimate); the hypotheses it could not tell apart go with it.
        self.trace.ambiguous = last is None or last.decision != "stop:unambiguous"
        if last is not None and last.decision == "stop:fixed_view":  # no assessor: the estimate's own entropy
            self.trace.ambiguous = not last.entropy < self.config.stop_posterior_entropy
        if last is not None and last.decision == "stop:no_gain":
            # nothing left to gain because the posterior is already sure (its orbit evidence
            # decided on this very view): reported as resolved, not ambiguous
            h = self.config.stop_confident_entropy
            self.trace.ambiguous = not (h is not None and last.entropy < h)
        if self.trace.ambiguous and self.posterior is not None and self.posterior.valid:
            idx, w = self.posterior.top(self.config.posterior.max_hypotheses, self.config.min_hypothesis_weight)
            self.trace.remaining = [(self.posterior.poses[i].copy(), float(wi)) for i, wi in zip(idx, w)]
        elif self.trace.ambiguous and last is not None and last.hypotheses is not None and last.hypotheses.valid:
            hw = np.asarray(last.hypotheses.weights)
            keep = np.flatnonzero(hw >= self.config.min_hypothesis_weight * hw.max())
            self.trace.remaining = [(last.T_base_cam @ last.hypotheses.poses[i], float(hw[i] / hw[keep].sum()))
                                    for i in keep]
        return {"camera_pose": pose_to_vec9(np.eye(4)), "object_pose": pose_to_vec9(T), "stop": 1,
                "ambiguous": int(self.trace.ambiguous)}

    def _move(self, T_base_cam: NDArray, T_base_obj: NDArray | None) -> dict[str, Any]:
        T = T_base_obj if T_base_obj is not None else np.eye(4)
        # A move means the part is not resolved yet: should the env end the episode on it (its
        # step limit), the estimate it scores is reported as ambiguous.
        return {"camera_pose": pose_to_vec9(T_base_cam), "object_pose": pose_to_vec9(T), "stop": 0, "ambiguous": 1}

    def estimate_view(self, obs: dict) -> tuple[PoseHypotheses, NDArray | None, float, float]:
        """(hypotheses, T_base_obj or None, H, p_amb) of a real observation."""
        return self._estimate(Observation.from_env(obs), np.asarray(obs["camera_pose"], dtype=float), {})

    def _estimate(self, o: Observation, T_base_cam: NDArray, timings_ms: dict[str, float]
                  ) -> tuple[PoseHypotheses, NDArray | None, float, float]:
        t0 = time.perf_counter()
        hyp = self.estimator.estimate(o)
        t1 = time.perf_counter()
        if not hyp.valid or o.rgb is None or not o.mask.any():
            return hyp, None, 1.0, 1.0
        p = float(np.asarray(self.assessor.assess(object_crop(o.rgb, o.mask)[None]))[0])
        timings_ms.update({"estimate": (t1 - t0) * 1e3, "assess": (time.perf_counter() - t1) * 1e3})
        return hyp, T_base_cam @ hyp.best, float(hyp.entropy), p

    def _evaluate_current(self, obs: dict) -> ViewRecord:
        T_base_cam = np.asarray(obs["camera_pose"], dtype=float)
        o = Observation.from_env(obs)
        timings: dict[str, float] = {}
        hyp, T_obj, H, p = self._estimate(o, T_base_cam, timings)
        rec = ViewRecord(T_base_cam, T_obj, H, p, "move", hypotheses=hyp, timings_ms=timings,
                         view_T_base_obj=T_obj, view_entropy=H)
        cfg = self.config
        after_move = bool(self.trace.views) and self.trace.views[-1].decision == "move"
        if T_obj is None and after_move:
            self._note_lost(rec, hyp)
        if T_obj is not None:
            self._last_valid = T_obj
        if self.posterior is not None:
            t0 = time.perf_counter()
            if not cfg.memory:
                self.posterior.reset()
            self.posterior.attach_renderer(self.imagination(o.intrinsics))
            self.posterior.add_view(o, T_base_cam, hyp if hyp.valid else None)
            rec.timings_ms["posterior"] = (time.perf_counter() - t0) * 1e3
            rec.posterior = self.posterior.hypotheses_in(T_base_cam)
            if cfg.memory and self.posterior.valid:
                rec.T_base_obj = self.posterior.best
                rec.entropy = self.posterior.entropy
                self._last_valid = rec.T_base_obj
        budget_left = min(int(np.asarray(obs.get("nbv_remaining", cfg.L))), self.max_moves - self.trace.moves)
        if rec.T_base_obj is None and self._last_valid is None:
            rec.decision = "stop:no_estimate"
        elif self._unambiguous(rec, T_obj is not None) and not self._refuted_on_refine(rec, T_obj is not None):
            rec.decision = "stop:unambiguous"
        elif budget_left <= 0:
            rec.decision = "stop:budget"
        if rec.decision != "move":
            return rec
        T_plan = rec.T_base_obj if rec.T_base_obj is not None else self._last_valid
        t0 = time.perf_counter()
        cset = self.generator.generate(T_base_cam, (T_plan @ self._centre)[:3], self._agent_qpos(obs, T_plan), self.rng)
        rec.timings_ms["candidates"] = (time.perf_counter() - t0) * 1e3
        rec.n_sampled = cset.n_sampled
        if not cset.candidates:
            rec.decision = "stop:no_candidates"
            return rec
        poses = [c.T_base_cam for c in cset.candidates]
        if self.selection == "random":
            j = int(self.rng.integers(len(poses)))
            rec.candidates = [CandidateScore(T, float("nan"), float("nan"), float("nan"), True) for T in poses]
            rec.chosen = j
            self._pending = [i for i in self.rng.permutation(len(poses)) if i != j]
            return rec
        t1 = time.perf_counter()
        rec.candidates = self._score_draw(cset.candidates, rec, T_plan, o.intrinsics, obs)
        while cfg.redraw_unseen and not self._draw_usable(rec.candidates):
            if rec.redraws == cfg.redraw_unseen:
                # no draw has a view that would show the part, or (orbit look-ahead) one that
                # would tell any weighted twin apart
                rec.decision = "stop:no_view" if not any(c.visible for c in rec.candidates) else "stop:no_gain"
                return rec
            rec.redraws += 1
            cset = self.generator.generate(T_base_cam, (T_plan @ self._centre)[:3], self._agent_qpos(obs, T_plan),
                                           self.rng)
            rec.n_sampled += cset.n_sampled
            if cset.candidates:
                rec.candidates = self._score_draw(cset.candidates, rec, T_plan, o.intrinsics, obs)
        rec.timings_ms["nbv_evaluation"] = (time.perf_counter() - t1) * 1e3
        order = np.argsort([c.score for c in rec.candidates], kind="stable")
        rec.chosen = int(order[0])
        # after a refusal the next-best candidate replaces the move (only one that would show the part)
        self._pending = [int(i) for i in order[1:] if not cfg.redraw_unseen or rec.candidates[i].visible]
        return rec

    def _draw_usable(self, candidates: Sequence[CandidateScore]) -> bool:
        """Is a draw of G worth moving to: some candidate would show the part and, with
        ``stop_no_gain`` and the orbit look-ahead (a part with finite symmetries), some candidate
        is predicted to tell a weighted twin apart (expected posterior entropy below the current
        by more than ``no_gain_margin``), counting candidates whose joint path from here is
        blocked (another move may open the way to them)? The orbit look-ahead asks the twin rule on noise-free
        renders: when no candidate separates any two hypotheses that carry weight, no move of
        this draw can change the posterior."""
        if not any(c.visible for c in candidates):
            return False
        cfg, post = self.config, self.posterior
        if not (cfg.stop_no_gain and post is not None and post.orbit_active and post.valid and cfg.posterior_nbv):
            return True
        H = post.entropy
        margin = cfg.no_gain_margin
        if any(c.visible and c.entropy < H - margin for c in candidates):
            return True
        # a view the arm cannot reach from here (its joint path blocked) may be reachable after a
        # move: while one of those would tell a twin apart, moving on is worth it
        for c in candidates:
            if c.unseen == "path blocked" and self._imagination is not None:
                pr = post.predict(self._imagination, c.T_base_cam, cfg.nbv_hypotheses, cfg.min_hypothesis_weight,
                                  cfg.nbv_truths, cfg.nbv_model)
                if pr.visible.all() and pr.entropy < H - margin:
                    return True
        return False

    def _score_draw(self, candidates: Sequence, rec: ViewRecord, T_plan: NDArray, intrinsics: CameraIntrinsics,
                    obs: dict) -> list[CandidateScore]:
        """Score one draw of G: under the posterior (``posterior_nbv``) or at the imagined poses."""
        if self.config.posterior_nbv and self.posterior is not None and self.posterior.valid:
            return self.score_candidates_posterior(candidates, intrinsics, obs, rec.timings_ms)
        return self.score_candidates([c.T_base_cam for c in candidates], self._imagined_poses(rec, T_plan),
                                     intrinsics, rec.timings_ms)

    def _refuted_on_refine(self, rec: ViewRecord, view_valid: bool) -> bool:
        """``refine_before_stop``: before it stops, the posterior's heaviest hypotheses get a
        local search on every view (:meth:`PosePosterior.refine`); whether the stop rule still
        holds on the refined posterior (``rec`` is updated to it)."""
        post = self.posterior
        if not (self.config.refine_before_stop and self.config.memory and post is not None and post.valid):
            return False
        t0 = time.perf_counter()
        moved = post.refine()
        rec.timings_ms["refine"] = (time.perf_counter() - t0) * 1e3
        if not moved:
            return False
        rec.posterior = post.hypotheses_in(rec.T_base_cam)
        rec.T_base_obj, rec.entropy = post.best, post.entropy
        self._last_valid = rec.T_base_obj
        return not self._unambiguous(rec, view_valid)

    def _unambiguous(self, rec: ViewRecord, view_valid: bool) -> bool:
        """The stop rule (Alg. 1's ``p_amb < tau``; with ``posterior_stop`` the posterior's, see
        the module docstring)."""
        cfg = self.config
        if not cfg.posterior_stop or self.posterior is None:
            return view_valid and rec.p_amb < cfg.tau and (cfg.stop_entropy is None or rec.entropy < cfg.stop_entropy)
        if not self.posterior.valid:
            return False
        H_post = self.posterior.entropy
        if view_valid and rec.p_amb < cfg.tau and H_post < cfg.stop_posterior_entropy and (
                cfg.stop_entropy is None or rec.view_entropy < cfg.stop_entropy):
            return True
        n_evidence = len(self.posterior.views) - self.posterior.n_lost
        return (cfg.memory and cfg.stop_confident_entropy is not None and n_evidence >= 2
                and H_post < cfg.stop_confident_entropy)

    def _note_lost(self, rec: ViewRecord, hyp: PoseHypotheses) -> None:
        """The move before this view lost the part: count it, bar its direction, say why."""
        self.trace.lost_moves += 1
        prev = self.trace.views[-1]
        chosen = prev.candidates[prev.chosen] if prev.chosen is not None and prev.candidates else None
        said = "the imagined view said visible" if chosen is None or chosen.visible else \
            "the imagined view already said hidden"
        if chosen is not None:
            dt, dr = pose_error(rec.T_base_cam, chosen.T_base_cam)
            if dt > 0.01 or dr > 2.0:
                said += f"; the arm stopped {dt * 1e3:.0f} mm / {dr:.0f} deg short of it (blocked on its way)"
        rec.lost_reason = f"no valid estimate ({hyp.reason or 'invalid'}); {said}"
        if self.config.lost_view_deg > 0 and prev.T_base_obj is not None:
            # the aim and where the arm ended
            for T in ([rec.T_base_cam] if chosen is None else [chosen.T_base_cam, rec.T_base_cam]):
                d = T[:3, 3] - (prev.T_base_obj @ self._centre)[:3]
                self._lost_dirs.append(d / max(np.linalg.norm(d), 1e-9))

    def _barred(self, T_base_cam: NDArray, T_base_obj: NDArray) -> bool:
        """Is this view's direction within ``lost_view_deg`` of one that lost the part?"""
        if not self._lost_dirs or self.config.lost_view_deg <= 0:
            return False
        d = T_base_cam[:3, 3] - (T_base_obj @ self._centre)[:3]
        d = d / max(np.linalg.norm(d), 1e-9)
        c = np.cos(np.radians(self.config.lost_view_deg))
        return any(float(np.dot(d, e)) > c for e in self._lost_dirs)

    def occluded_fraction(self, q_sensing: NDArray, T_base_obj: NDArray, T_base_cam: NDArray,
                          intrinsics: CameraIntrinsics) -> float:
        """Share of the part's camera-facing surface the robot hides from ``T_base_cam`` with the
        sensing arm at ``q_sensing`` and the part at ``T_base_obj`` (ray cast in the agent's own
        workcell model, :class:`~activepose_envs.visibility.VisibilityModel`)."""
        from activepose_envs.visibility import VisibilityModel

        wc = self.workcell
        if self._visibility is None:
            self._visibility = VisibilityModel(wc.model, self.part.mesh, wc.ids.object_body)
        d = self._vis_data
        d.qpos[:] = self._place_part(d.qpos, T_base_obj)
        d.qpos[wc.ids.sensing_qpos] = q_sensing
        mujoco.mj_kinematics(wc.model, d)
        vis = self._visibility.compute(d, self.T_world_base @ T_base_cam, intrinsics)
        if vis.n_front == 0:
            return 1.0
        return float(sum(vis.blocked_by.values()) / vis.n_front)

    def score_candidates_posterior(self, candidates: Sequence, intrinsics: CameraIntrinsics, obs: dict,
                                   timings_ms: dict[str, float] | None = None) -> list[CandidateScore]:
        """Score candidates under the posterior (module docstring): ``H~`` the expected posterior
        entropy over the heaviest hypotheses, ``p~`` their imagined crops' ``p_amb`` averaged with
        the same weights, ``S = lam * H~ + (1 - lam) * p~``. A candidate whose direction lost
        the part before, or from which the robot would hide the part (``max_occluded``) or the
        part would leave the image under any of those hypotheses, scores ``H = p = 1``."""
        cfg = self.config
        post = self.posterior
        im = self.imagination(intrinsics)
        T_best = post.best
        t0 = time.perf_counter()
        preds = []
        unseen: list[str] = []  # why a candidate scores as unseen (inspection only)
        q_now = self._agent_qpos(obs, T_best)
        for c in candidates:
            barred = self._barred(c.T_base_cam, T_best)
            why = "lost direction" if barred else ""
            if cfg.check_path and not barred and self._path_blocked(q_now, c.q):
                barred = True  # the joint path the env executes would hit something
                why = "path blocked"
            occ = 0.0
            if cfg.max_occluded < 1.0 and not barred:
                occ = self.occluded_fraction(c.q, T_best, c.T_base_cam, intrinsics)
            if barred or occ > cfg.max_occluded:
                preds.append(None)
                unseen.append(why or f"occluded {occ:.2f}")
                continue
            unseen.append("")
            preds.append(post.predict(im, c.T_base_cam, cfg.nbv_hypotheses, cfg.min_hypothesis_weight,
                                      cfg.nbv_truths, cfg.nbv_model))
        t1 = time.perf_counter()
        crops, owners = [], []
        for j, pr in enumerate(preds):
            if pr is None or not pr.visible.all():
                continue
            for n, v in enumerate(pr.views):
                crops.append(v.crop)
                owners.append((j, n))
        p_by = {}
        if crops and cfg.lam < 1:
            pa = np.asarray(self.assessor.assess(np.stack(crops)), dtype=float)
            for (j, n), val in zip(owners, pa):
                p_by[(j, n)] = float(val)
        t2 = time.perf_counter()
        out = []
        for j, (c, pr) in enumerate(zip(candidates, preds)):
            ok = pr is not None and bool(pr.visible.all())
            if not ok:
                Hj, pj = 1.0, 1.0
            else:
                Hj = pr.entropy
                pj = float(np.dot(pr.truth_weights, [p_by.get((j, n), 0.0) for n in range(len(pr.views))])) \
                    if cfg.lam < 1 else 0.0
            crop = pr.views[0].crop if pr is not None and pr.views and pr.views[0].visible else None
            out.append(CandidateScore(np.asarray(c.T_base_cam), float(Hj), float(pj),
                                      float(_fusion(cfg.lam, np.array(Hj), np.array(pj))), ok, crop,
                                      unseen=unseen[j] or ("" if ok else "out of view")))
        if timings_ms is not None:
            timings_ms.update({"posterior_predict": (t1 - t0) * 1e3, "imagined_assess": (t2 - t1) * 1e3})
        return out

    def _path_blocked(self, q_now: NDArray, q_target: NDArray) -> bool:
        """Would the joint path the env executes to ``q_target`` hit something in the agent's
        model? The straight path, or with an env that plans (``motion="planned"``) the one it
        plans: straight when clear, else through the sensing arm's home configuration."""
        if self._motion_planning == "planned":
            home = self._data.qpos[self.workcell.ids.sensing_qpos]
            return self.ik.plan_path(q_now, q_target, via=[home]) is None
        return bool(self.ik.path_contacts(q_now, q_target))

    def _imagined_poses(self, rec: ViewRecord, T_plan: NDArray) -> list[tuple[NDArray, float]]:
        """The object poses (base frame) to imagine candidates under, with their weights."""
        k = self.config.imagine_hypotheses
        hyp = rec.hypotheses
        if k <= 1 or rec.T_base_obj is None or hyp is None or not hyp.valid:
            return [(T_plan, 1.0)]
        w = np.asarray(hyp.weights, dtype=float)
        idx = [i for i in np.argsort(-w)[:k] if w[i] >= self.config.min_hypothesis_weight * w.max()]
        ws = w[idx] / w[idx].sum()
        return [(rec.T_base_cam @ hyp.poses[i], float(wi)) for i, wi in zip(idx, ws)]

    def _agent_qpos(self, obs: dict, T_base_obj: NDArray) -> NDArray:
        """The agent's model state: measured sensing joints, the part at its estimate."""
        q = self._place_part(self._data.qpos, T_base_obj)
        q[self.workcell.ids.sensing_qpos] = np.asarray(obs["joint_pos"], dtype=float)
        return q

    def _place_part(self, qpos: NDArray, T_base_obj: NDArray) -> NDArray:
        """A copy of ``qpos`` with the part's free joint at ``T_base_obj``."""
        q = np.array(qpos, dtype=float)
        T_world_obj = self.T_world_base @ T_base_obj
        a = self.workcell.ids.object_qpos
        q[a: a + 3] = T_world_obj[:3, 3]
        q[a + 3: a + 7] = matrix_to_quat_wxyz(T_world_obj[:3, :3])
        return q

    # ------------------------------------------------------------------ NBV scoring
    def imagination(self, intrinsics: CameraIntrinsics) -> RobotImagination:
        im = self._imagination
        if im is None or im.intrinsics != intrinsics:
            if im is not None:
                im.close()
            im = self._imagination = RobotImagination(self.part.mesh, intrinsics, self.T_base_world,
                                                      self.config.imagination)
        return im

    def score_candidates(self, poses: Sequence[NDArray], T_base_obj: NDArray | list[tuple[NDArray, float]],
                         intrinsics: CameraIntrinsics, timings_ms: dict[str, float] | None = None
                         ) -> list[CandidateScore]:
        """Imagine every candidate view and score it (``S = lam * H + (1 - lam) * p_amb``).

        ``T_base_obj``: the estimate, or a list of ``(pose, weight)`` hypotheses whose
        imagined ``H`` and ``p_amb`` are averaged with the weights. A candidate from which the
        part would not be visible scores ``H = p = 1``. With ``lam = 0`` the imagined views are
        not estimated, with ``lam = 1`` not assessed.
        """
        hyps = [(np.asarray(T_base_obj, dtype=float), 1.0)] if isinstance(T_base_obj, np.ndarray) else T_base_obj
        n = len(poses)
        H = np.zeros(n)
        p = np.zeros(n)
        tm: dict[str, float] = {}
        first: list[ImaginedView] = []
        for k, (T_obj, w) in enumerate(hyps):
            Hk, pk, views = self._score_one(poses, T_obj, intrinsics, tm)
            H += w * Hk
            p += w * pk
            if k == 0:
                first = views
        if timings_ms is not None:
            timings_ms.update(tm)
        S = _fusion(self.config.lam, H, p)
        return [CandidateScore(np.asarray(T), float(H[i]), float(p[i]), float(S[i]), first[i].visible,
                               first[i].crop, unseen="" if first[i].visible else "out of view")
                for i, T in enumerate(poses)]

    def _score_one(self, poses: Sequence[NDArray], T_base_obj: NDArray, intrinsics: CameraIntrinsics,
                   tm: dict[str, float]):
        lam = self.config.lam
        im = self.imagination(intrinsics)
        t0 = time.perf_counter()
        views: list[ImaginedView] = [im.imagine(T, T_base_obj) for T in poses]
        t1 = time.perf_counter()
        vis = [i for i, v in enumerate(views) if v.visible]
        H = np.ones(len(views))
        p = np.ones(len(views))
        if vis and lam > 0:
            obs_list = [views[i].obs for i in vis]
            if self._pool is not None and len(obs_list) > 1:
                hyps = list(self._pool.map(self.estimator.estimate, obs_list))
            else:
                hyps = [self.estimator.estimate(o) for o in obs_list]
            H[vis] = [h.entropy if h.valid else 1.0 for h in hyps]
        t2 = time.perf_counter()
        if vis and lam < 1:
            p[vis] = np.asarray(self.assessor.assess(np.stack([views[i].crop for i in vis])), dtype=float)
        t3 = time.perf_counter()
        for key, dt in (("imagine_renders", t1 - t0), ("imagined_estimates", t2 - t1), ("imagined_assess", t3 - t2)):
            tm[key] = tm.get(key, 0.0) + dt * 1e3
        return H, p, views

    def close(self) -> None:
        if self._imagination is not None:
            self._imagination.close()
            self._imagination = None
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        self._visibility = None


def _same_view(T_a: NDArray, T_b: NDArray, trans_m: float = 1e-3, rot_deg: float = 0.5) -> bool:
    dt, dr = pose_error(T_a, T_b)
    return dt < trans_m and dr < rot_deg


class ActivePoseAgent(NBVAgent):
    """ActivePose (paper Alg. 1): fused entropy + assessor ranking, ``lam = 0.6``."""

    name = "activepose"


__all__ = ["PAPER_SETTINGS", "ActivePoseAgent", "ActivePoseConfig", "CandidateScore", "EpisodeTrace", "NBVAgent", "ViewRecord"]
