"""The paper's Table V methods as compositions of an estimation agent (phase 1 of
``ActivePose/PegInHole-v0``) and a camera policy for the insertion (phase 2), plus the
episode runner the benchmark and the tests share.

=========================  ======================  ==============================
method                     grasp-time estimation   camera during the insertion
=========================  ======================  ==============================
fixed_view+world_camera    Fixed-View              the fixed world camera tracks
fixed_view+pose_servo      Fixed-View              wrist camera, Pose-Servo
random_nbv+pose_servo      Random-NBV              wrist camera, Pose-Servo
activepose                 ActivePose (the default wrist camera, diffusion tracker
                           posterior agent)
activepose_paper           ActivePose (Alg. 1)     wrist camera, diffusion tracker
activepose_stopH           Alg. 1, stop also       wrist camera, diffusion tracker
                           needs H < 0.15
activepose_cnn             Alg. 1, assessor        wrist camera, diffusion tracker
                           + polar CNN
=========================  ======================  ==============================

``activepose_stopH`` and ``activepose_cnn`` are ablations, not the paper's methods:
``activepose_stopH`` is Alg. 1 with ``ActivePoseConfig(stop_entropy=0.15)`` (stop only when
``p_amb < tau`` *and* the estimate's normalised entropy is below 0.15), the best row of the
estimation benchmark's Table I; ``activepose_cnn`` is Alg. 1 with the embedded assessor's
optional polar CNN stacked on its features (``EmbeddedConfig(cnn=PolarCNNConfig())``).

The estimation agents are :mod:`policies.estimation`'s (they drive phase 1 through
:class:`~activepose_envs.envs.peg_in_hole.EstimationPhase`, unchanged). Without that
package, ``fixed_view`` falls back to :class:`EstimateOnce` (our estimator on the first view,
then stop). The diffusion tracker is :class:`policies.tracking.diffusion.DiffusionTracker`
with its shipped checkpoint; :func:`make_camera_policy` says clearly when it is missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from activepose_envs.envs.estimation import action_from_poses
from activepose_envs.envs.peg_in_hole import EstimationPhase
from activepose_envs.geometry import invert

from .camera import BothInView, BothInViewConfig, HoldCamera
from .insertion import InsertionConfig, PoseInsertionController


@dataclass(frozen=True)
class AssemblyMethod:
    name: str
    estimation: str  # "fixed_view", "random_nbv", "activepose" (policies.estimation names)
    camera: str  # "world_camera", "pose_servo", "diffusion"

    @property
    def tracker_camera(self) -> str:
        return "world" if self.camera == "world_camera" else "wrist"


METHODS: dict[str, AssemblyMethod] = {m.name: m for m in (
    AssemblyMethod("fixed_view+world_camera", "fixed_view", "world_camera"),
    AssemblyMethod("fixed_view+pose_servo", "fixed_view", "pose_servo"),
    AssemblyMethod("random_nbv+pose_servo", "random_nbv", "pose_servo"),
    AssemblyMethod("activepose", "activepose", "diffusion"),
    AssemblyMethod("activepose_paper", "activepose_paper", "diffusion"),
    AssemblyMethod("activepose_stopH", "activepose_stopH", "diffusion"),  # ablation (module docstring)
    AssemblyMethod("activepose_cnn", "activepose_cnn", "diffusion"),  # ablation (module docstring)
    # Reference, not a method: the true pose handed over (privileged), i.e. what grasp, carry
    # and insertion achieve on their own.
    AssemblyMethod("oracle+pose_servo", "oracle", "pose_servo"),
)}


class OracleEstimate:
    """Privileged reference: sends the *true* peg pose with ``stop=1`` (evaluation only; it
    reads ``info["privileged"]``), so a trial fails only in the grasp, carry or insertion."""

    name = "oracle"

    def run(self, env, seed: int | None = None, options: dict | None = None) -> dict:
        obs, info = env.reset(seed=seed, options=options)
        env.step(action_from_poses(obs["camera_pose"], info["privileged"]["T_base_obj"], True))
        return {"moves": 0}


class EstimateOnce:
    """Fixed-View without :mod:`policies.estimation`: our estimator's best hypothesis of
    the first view, sent with ``stop=1``. Same ``run(env, seed)`` as the NBV agents."""

    name = "estimate_once"

    def __init__(self, part, estimator=None):
        if estimator is None:
            from activepose_envs.perception import RenderCompareEstimator

            estimator = RenderCompareEstimator(part)
        self.estimator = estimator

    def run(self, env, seed: int | None = None, options: dict | None = None) -> dict:
        from activepose_envs.perception import Observation

        obs, info = env.reset(seed=seed, options=options)
        hyp = self.estimator.estimate(Observation.from_env(obs))
        T_base_obj = obs["camera_pose"] @ hyp.poses[0]
        env.step(action_from_poses(obs["camera_pose"], T_base_obj, True))
        return {"moves": 0, "entropy": float(hyp.entropy)}


def make_estimation_agent(kind: str, part, workcell_config=None):
    """The phase-1 agent of a method (see the module docstring)."""
    if kind == "oracle":
        return OracleEstimate()
    try:
        from policies.estimation import EMBEDDED_ASSESSOR_VARIANTS, make_agent
    except ImportError:
        if kind != "fixed_view":
            raise RuntimeError(f"estimation method {kind!r} needs policies.estimation (the NBV agent)") from None
        return EstimateOnce(part)
    if kind in EMBEDDED_ASSESSOR_VARIANTS:  # Alg. 1 with another embedded assessor (activepose_cnn)
        from activepose_envs.perception import RenderCompareEstimator
        from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig

        estimator = RenderCompareEstimator(part)
        assessor = EmbeddedAssessor.for_part(part, estimator, EmbeddedConfig(**EMBEDDED_ASSESSOR_VARIANTS[kind]))
        return make_agent("activepose_paper", part, assessor=assessor, estimator=estimator,
                          workcell_config=workcell_config)
    return make_agent(kind, part, workcell_config=workcell_config)


def make_camera_policy(kind: str, checkpoint: str | None = None):
    """The phase-2 sensing-arm policy of a method."""
    if kind == "world_camera":
        return HoldCamera()
    if kind == "pose_servo":
        return BothInView()
    if kind == "diffusion":
        try:
            from policies.tracking.diffusion import DEFAULT_CHECKPOINT, DiffusionTracker
        except ImportError as e:
            raise RuntimeError(f"the diffusion tracker is not available ({e}); see policies/tracking/diffusion.py") from None
        path = checkpoint or DEFAULT_CHECKPOINT
        # The learned tracker sees the peg's own tracked pose, as in its training data (the
        # carry leaves the peg hovering over the socket, so the socket is in view with it).
        return BothInView(DiffusionTracker(path), BothInViewConfig(weight_socket=0.0))
    raise ValueError(f"unknown camera policy {kind!r}; choose world_camera, pose_servo or diffusion")


def run_episode(env, agent, camera_policy, seed: int,
                insertion: InsertionConfig = InsertionConfig()) -> dict[str, Any]:
    """One PegInHole-v0 episode: ``agent`` estimates, the env grasps, the controller inserts."""
    phase1 = EstimationPhase(env)
    trace = agent.run(phase1, seed=seed)
    if phase1.handover is None:
        raise RuntimeError("the estimation agent returned before handing over (it never sent stop)")
    obs, info, done = phase1.handover
    u = env.unwrapped
    record: dict[str, Any] = {"socket_in_world_view": bool(u._socket_in_world_view())}
    steps = 0
    if not done:
        ctl = PoseInsertionController(insertion)
        ctl.reset(obs, info)
        camera_policy.reset(obs, info)
        while True:
            obs, _, terminated, truncated, info = env.step({"camera": camera_policy.act(obs), "tcp": ctl.act(obs)})
            steps += 1
            if terminated or truncated:
                break
    est = info.get("estimation") or {}
    grasp = info.get("grasp") or {}
    moves = getattr(trace, "moves", None)
    if moves is None and isinstance(trace, dict):
        moves = trace.get("moves", 0)
    record.update({
        "is_success": bool(info.get("is_success", False)),
        "failure_cause": info.get("failure_cause"),
        "insertion_outcome": info.get("insertion_outcome"),
        "estimation_success": bool(est.get("is_success", False)),
        "estimation_trans_mm": est.get("trans_mm"), "estimation_rot_deg": est.get("rot_deg"),
        "nbv_moves": int(moves or 0),
        "grasp_ok": bool(grasp.get("ok", False)), "grasp_error_mm": grasp.get("grasp_error_mm"),
        "grasp_error_deg": grasp.get("grasp_error_deg"), "grasp_reason": grasp.get("reason"),
        "camera_parked": bool(grasp.get("camera_parked", False)), "lift_ik": grasp.get("lift_ik"),
        "tracker_locked": (info.get("tracker") or {}).get("locked"),
        "tracker_offset_deg": (info.get("tracker") or {}).get("offset_rot_deg"),
        "peak_force_n": float(info.get("peak_force", 0.0)), "seat": info.get("seat"),
        "insert_steps": steps, "socket_ever_tracked": bool(info.get("socket_ever_tracked", False)),
    })
    return record


__all__ = ["AssemblyMethod", "METHODS", "EstimateOnce", "OracleEstimate", "make_estimation_agent", "make_camera_policy", "run_episode"]
