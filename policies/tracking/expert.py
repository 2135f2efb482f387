"""The scripted teleoperator: a privileged expert that produces the demonstrations.

What it knows that a policy does not (all read from the env, documented as privileged):

* the object's true pose now and, with ``anticipation="plan"``, its planned motion
  ``lookahead`` seconds ahead (``env._motion``, the manipulation arm's plan), so it
  anticipates motion and keeps moving through occlusions instead of waiting for the
  tracker. With ``anticipation="history"`` it extrapolates the part's past motion instead
  (its mean velocity over the last ``history_frames`` true positions, as a teleoperator
  watching the part would): the motion the tracker policy observes, not the plan ahead;
* the visibility model of the scene (which viewing directions are hidden by the hand,
  the arm or the occluder), so it picks unoccluded viewpoints and re-acquires after an
  occlusion.

What it does: every step it chooses a camera position at the standoff ``standoff`` from
the anticipated object position, along the current viewing direction blended with a
preferred elevation; every ``replan_every`` steps it scores a few alternative directions
with the visibility model and the camera IK and moves towards the best (more visible,
reachable, close to the current one). The alternatives are random perturbations of the
current direction (``alternatives="random"``) or a fixed ring of ``n_alternatives``
directions ``ring_angle_deg`` around it (``"ring"``): the same state then gives the same
choice, so the demonstrations are a function of the state. With ``alternatives="soft"`` it
scores the ring *every* step and turns (by ``soft_gain`` of the angle) towards the mean of the
ring and the current direction weighted by ``exp((score - best) / soft_temperature)``: no
re-planning phase and no argmax, so a small change of the state changes the label a little (the
ring's argmax jumps by centimetres where two directions tie); ~2.5x the scoring cost of "ring".
A ring 25 deg around a view that the manipulation arm's wrist blocks is often blocked as a whole:
all its weights are alike, their mean is the current direction and the soft expert stays put
until the pose is lost (most of its failures in the circular and random scenarios).  With
``escape_rings_deg`` (e.g. ``(55, 90)``) it also scores those wider rings whenever the
manipulation arm hides more than ``1 - min_visible`` of the part, and a clear direction there
dominates the weights.  Not when the part is merely leaving the image (turning away then loses
it), nor behind the occlusion scenario's occluder (it passes by; waiting is better): measured on
benchmarks.tracking's 320 trials, benchmarks/results/tracking.md.  With ``occluder_lookahead``
(seconds, privileged like ``anticipation="plan"``) every direction is also judged with the
manipulation arm and its part where the arm's plan puts them that far ahead (kinematics only, the
state restored), and counts as the worse of now and then: a view the arm is about to sweep across
is left while the camera can still travel, instead of after it is blocked.
The camera looks at the object;
motion per step is capped (smooth), and the env's IK executes it within the joint velocity
limits.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import axis_angle_to_matrix, cross3, look_at, make_pose, pose_to_vec9, rotation_log

from .base import T_C_E


@dataclass(frozen=True)
class ExpertConfig:
    standoff: float = 0.36
    lookahead: float = 0.6  # seconds
    preferred_elevation_deg: float = 55.0
    elevation_pull: float = 0.1  # per step, towards the preferred elevation
    max_step: float = 0.035  # m per step
    max_rot_step: float = 0.2  # rad per step
    replan_every: int = 5
    n_alternatives: int = 8
    min_visible: float = 0.6
    max_dir_step: float = 0.12  # rad per step the viewing direction may turn
    anticipation: str = "plan"  # "plan" (privileged manipulation plan) or "history" (observed motion)
    history_frames: int = 5  # "history": frames of the part's past positions its velocity is taken over
    alternatives: str = "random"  # "random" perturbations, a fixed "ring", or "soft" (ring every step, weighted)
    ring_angle_deg: float = 25.0  # "ring"/"soft": angle between the current direction and each alternative
    soft_temperature: float = 0.2  # "soft": score scale of the weights exp((score - best) / temperature)
    soft_gain: float = 0.5  # "soft": share of the angle to the weighted direction turned per step
    #: "soft": when the manipulation arm hides more than ``1 - min_visible`` of the part from the
    #: current direction, also score rings this far (deg) around it (``n_alternatives`` directions
    #: each), so that a view blocked by the arm that carries the part is left for a clear one; () = off
    escape_rings_deg: tuple[float, ...] = ()
    #: seconds: also judge each direction by what it will see when the manipulation arm (and the
    #: part it carries) have moved this far along their *plan* (privileged), so that a view the
    #: arm is about to sweep across is left before it is blocked; 0 = the current arm only
    occluder_lookahead: float = 0.0
    #: how the camera is turned to the look-at point each step (within ``max_rot_step``):
    #: ``"look_at"`` slerps towards ``look_at``'s upright pose; ``"swing"`` turns the optical axis
    #: by the smallest rotation and rolls towards upright only with what is left (<= ``max_roll_step``)
    aim: str = "look_at"
    max_roll_step: float = 0.05  # rad per step, "swing"

    def __post_init__(self) -> None:
        if self.anticipation not in ("plan", "history"):
            raise ValueError(f"anticipation must be 'plan' (the manipulation plan, privileged) or 'history' "
                             f"(extrapolate the observed motion), got {self.anticipation!r}")
        if self.alternatives not in ("random", "ring", "soft"):
            raise ValueError(f"alternatives must be 'random', 'ring' or 'soft', got {self.alternatives!r}")
        if self.soft_temperature <= 0:
            raise ValueError(f"soft_temperature must be > 0, got {self.soft_temperature}")
        if not 0 < self.soft_gain <= 1:
            raise ValueError(f"soft_gain must be in (0, 1], got {self.soft_gain}")
        if self.history_frames < 2:
            raise ValueError(f"history_frames must be >= 2 (a velocity needs two positions), got {self.history_frames}")
        if any(not 0 < a < 180 for a in self.escape_rings_deg):
            raise ValueError(f"escape_rings_deg must be angles in (0, 180) degrees, got {self.escape_rings_deg!r}")
        if self.escape_rings_deg and self.alternatives != "soft":
            raise ValueError("escape_rings_deg works with alternatives='soft' only (the others re-plan on min_visible)")
        if self.lookahead < 0:
            raise ValueError(f"lookahead must be >= 0 seconds, got {self.lookahead}")
        if self.aim not in ("look_at", "swing"):
            raise ValueError(f"aim must be 'look_at' or 'swing', got {self.aim!r}")
        if self.occluder_lookahead < 0:
            raise ValueError(f"occluder_lookahead must be >= 0 seconds, got {self.occluder_lookahead}")


def parse_escape_rings(text: str) -> tuple[float, ...]:
    """``"55,90"`` -> ``(55.0, 90.0)`` (the command lines' ``--expert-escape-rings``); ``""`` -> ``()``.

    Raises ``ValueError`` naming the item that is not a number."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            out.append(float(item))
        except ValueError:
            raise ValueError(f"escape rings must be comma-separated angles in degrees (e.g. 55,90), got {item!r}") from None
    return tuple(out)


#: the ``--expert-*`` options (as ``argparse`` destinations) and their defaults, those of :class:`ExpertConfig`
EXPERT_OPTION_DEFAULTS: dict[str, Any] = {
    "expert_anticipation": ExpertConfig.anticipation, "expert_alternatives": ExpertConfig.alternatives,
    "expert_escape_rings": ",".join(f"{a:g}" for a in ExpertConfig.escape_rings_deg),
    "expert_occluder_lookahead": ExpertConfig.occluder_lookahead, "expert_aim": ExpertConfig.aim}


def add_expert_arguments(ap) -> None:
    """The ``--expert-*`` options of :class:`ExpertConfig` on an ``argparse`` parser (the command lines
    that run the expert: ``benchmarks.tracking``, ``policies.teleop.record``); read them back with
    :func:`expert_config_from_args`."""
    dflt = EXPERT_OPTION_DEFAULTS
    ap.add_argument("--expert-anticipation", choices=["plan", "history"], default=dflt["expert_anticipation"],
                    help="the expert aims ahead on the manipulation plan (privileged) or on the part's "
                         "observed motion (learnable from the policy's inputs)")
    ap.add_argument("--expert-alternatives", choices=["random", "ring", "soft"], default=dflt["expert_alternatives"],
                    help="the expert's alternative viewing directions: random, a fixed ring (deterministic), "
                         "or soft (the ring scored every step, score-weighted: labels continuous in the state)")
    ap.add_argument("--expert-escape-rings", type=str, default=dflt["expert_escape_rings"],
                    help="soft expert: comma-separated ring angles (deg) also scored while the manipulation arm "
                         "hides the part, e.g. 55,90 (ExpertConfig.escape_rings_deg; default: none)")
    ap.add_argument("--expert-occluder-lookahead", type=float, default=dflt["expert_occluder_lookahead"],
                    help="the expert also judges each view by what it will see this many seconds along the "
                         "manipulation plan (privileged), leaving views the arm is about to block "
                         "(ExpertConfig.occluder_lookahead; default 0: the current arm only)")
    ap.add_argument("--expert-aim", choices=["look_at", "swing"], default=dflt["expert_aim"],
                    help="the expert turns the camera towards look_at's upright pose, or turns its optical axis by "
                         "the smallest rotation and rolls upright only with what is left (ExpertConfig.aim)")


def expert_config_from_args(args) -> ExpertConfig:
    """The :class:`ExpertConfig` of the options :func:`add_expert_arguments` added (``args`` may also be
    a ``dict`` holding some of them, e.g. a benchmark job; the rest take their defaults);
    ``ValueError`` (naming the option's rule) for a bad combination or value."""
    if isinstance(args, dict):
        args = SimpleNamespace(**{k: args.get(k, v) for k, v in EXPERT_OPTION_DEFAULTS.items()})
    return ExpertConfig(anticipation=args.expert_anticipation, alternatives=args.expert_alternatives,
                        escape_rings_deg=parse_escape_rings(args.expert_escape_rings),
                        occluder_lookahead=args.expert_occluder_lookahead, aim=args.expert_aim)


def _slerp_capped(R0: NDArray, R1: NDArray, max_angle: float) -> NDArray:
    w = rotation_log(R0.T @ R1)
    if np.linalg.norm(w) <= max_angle:
        return R1
    return R0 @ axis_angle_to_matrix(w, max_angle)


def _swing_capped(R0: NDArray, p_cam: NDArray, p_look: NDArray, max_angle: float, max_roll: float) -> NDArray:
    """Turn the OpenCV camera ``R0`` so its optical axis (z) points from ``p_cam`` at ``p_look``.

    The axis is turned by the smallest rotation (a swing about ``z x z_des``, at most ``max_angle``);
    what is left of the step's budget, at most ``max_roll``, rolls the image towards upright (as
    ``look_at`` would).  Unlike a capped slerp towards ``look_at``'s pose, a large roll difference
    (near-vertical views, where ``look_at``'s roll turns quickly) never keeps the axis off the part."""
    z0 = R0[:, 2]
    z1 = p_look - p_cam
    z1 = z1 / max(float(np.linalg.norm(z1)), 1e-9)
    axis = cross3(z0, z1)
    ang = float(np.arccos(np.clip(z0 @ z1, -1.0, 1.0)))
    swing = min(ang, max_angle)
    R = axis_angle_to_matrix(axis, swing) @ R0 if np.linalg.norm(axis) > 1e-9 else R0.copy()
    budget = min(max_angle - swing, max_roll)
    if budget > 0:
        R_up = look_at(p_cam, p_cam + R[:, 2])[:3, :3]  # same axis, upright image
        twist = float(np.arctan2(cross3(R[:, 0], R_up[:, 0]) @ R[:, 2], R[:, 0] @ R_up[:, 0]))
        R = axis_angle_to_matrix(R[:, 2], float(np.clip(twist, -budget, budget))) @ R
    return R


class ScriptedExpert:
    """Privileged camera teleoperator for ``TrackingEnv`` (needs the unwrapped env)."""

    def __init__(self, env, config: ExpertConfig = ExpertConfig(), seed: int = 0):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.config = config
        self.rng = np.random.default_rng(seed)
        self._dir: NDArray | None = None
        self._k = 0
        self._resync = False
        self._past: deque[NDArray] = deque(maxlen=config.history_frames)
        #: the manipulation arm's bodies, its kinematic subtree (it carries the part, so its
        #: occlusion lasts; the occlusion scenario's occluder passes by)
        self._carrier_bodies = frozenset(mink.get_subtree_body_ids(self.env.model, self.env.ids.manip_base_body))
        #: this step's planned carrier pose (``_plan_carrier``), with ``occluder_lookahead``
        self._planned: tuple[NDArray, NDArray, NDArray] | None = None

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        e = self.env
        p = e.data.xpos[e.ids.object_body]
        cam = e.T_world_cam("wrist")[:3, 3]
        d = cam - p
        self._dir = d / np.linalg.norm(d)
        self._k = 0
        self._resync = False
        self._past.clear()

    def follow_camera(self) -> None:
        """Take the camera's *current* viewing direction as the expert's own at the next ``act``.

        The expert keeps an intended viewing direction between steps; when another policy has
        driven the camera (DAgger, :mod:`policies.teleop.dagger`), its label must correct from
        where the camera is, not steer back to a direction the driving policy never saw."""
        self._resync = True

    def _future_object(self, dt_ahead: float) -> NDArray:
        e = self.env
        T_now = e.T_world_obj_true()
        if self.config.anticipation == "history":
            past = np.asarray(self._past)
            if len(past) < 2:
                return T_now[:3, 3].copy()
            v = (past[-1] - past[0]) / (len(past) - 1)  # metres per control step
            return T_now[:3, 3] + v * dt_ahead * e.config.control_hz
        motion = e._motion
        k_now = e._t
        k_f = min(len(motion) - 1, k_now + int(round(dt_ahead * e.config.control_hz)))
        # The plan is of the carried (TCP) frame; the object moves with it rigidly.
        delta = motion[k_f][:3, 3] - motion[min(k_now, len(motion) - 1)][:3, 3]
        return T_now[:3, 3] + delta

    def _score_direction(self, d: NDArray, p_cam_anchor: NDArray, p_look: NDArray) -> float:
        """Visibility (privileged) of the part from direction ``d``, or -1 if unreachable."""
        return self._score_and_visibility(d, p_cam_anchor, p_look)[0]

    def _score_and_visibility(self, d: NDArray, p_cam_anchor: NDArray, p_look: NDArray
                              ) -> tuple[float, float, float]:
        """``(score, visible fraction, carrier-occluded fraction)`` of ``d``; ``(-1, 0, 0)`` if unreachable.

        The carrier-occluded fraction is the share of the part's front-facing surface that the
        manipulation arm (which carries it) hides; the rest of what is not visible is hidden by
        other things (the occlusion scenario's occluder, which passes by) or outside the image."""
        e = self.env
        cam = p_cam_anchor + self.config.standoff * d
        if cam[2] < 0.1:
            return -1.0, 0.0, 0.0
        T_wc = look_at(cam, p_look)
        res = e.camera_ik.solve(e.T_base_world @ T_wc, e.data.qpos)
        if not res.feasible:
            return -1.0, 0.0, 0.0
        q_save = e.data.qpos[e.ids.sensing_qpos].copy()
        e.data.qpos[e.ids.sensing_qpos] = res.q
        mujoco.mj_kinematics(e.model, e.data)
        vis = e.visibility.compute(e.data, T_wc, e.wrist_K_full)
        visible = vis.visible_fraction
        occluded = self._carrier_share(vis)
        if self._planned is not None:
            # the same camera with the manipulation arm and its part where the plan puts them:
            # a view is as good as the worse of now and then
            idx, q_planned, p_obj = self._planned
            q_now = e.data.qpos[idx].copy()
            e.data.qpos[idx] = q_planned
            mujoco.mj_kinematics(e.model, e.data)
            vis_f = e.visibility.compute(e.data, look_at(cam, p_obj), e.wrist_K_full)
            e.data.qpos[idx] = q_now
            visible = min(visible, vis_f.visible_fraction)
            occluded = max(occluded, self._carrier_share(vis_f))
        e.data.qpos[e.ids.sensing_qpos] = q_save
        mujoco.mj_kinematics(e.model, e.data)
        # Prefer small joint motion (no arm reconfiguration) and the current direction.
        joint_move = float(np.linalg.norm(res.q - q_save))
        return visible - 0.1 * joint_move + 0.2 * float(d @ self._dir), visible, occluded

    def _carrier_share(self, vis) -> float:
        """Share of the part's front-facing surface that the manipulation arm (its carrier) hides."""
        return sum(n for b, n in vis.blocked_by.items() if b in self._carrier_bodies) / max(vis.n_front, 1)

    def _plan_carrier(self, dt_ahead: float) -> tuple[NDArray, NDArray, NDArray]:
        """Where the manipulation arm's plan puts it, and the part in its hand, ``dt_ahead`` s from now:
        ``(qpos indices, their values then, the part's position then)``.  The same for every direction
        scored in a step (the sensing arm's joints do not move the other chain), so computed once per
        step; ``data`` is left as it was."""
        e = self.env
        k_f = min(len(e._q_manip) - 1, e._t + int(round(dt_ahead * e.config.control_hz)))
        a = e.ids.object_qpos
        idx = np.r_[np.asarray(e.ids.manip_qpos[:7]), np.arange(a, a + 7)]
        q_now = e.data.qpos[idx].copy()
        e.data.qpos[e.ids.manip_qpos[:7]] = e._q_manip[k_f]
        mujoco.mj_kinematics(e.model, e.data)
        p_obj = e.put_object_in_hand()[:3, 3].copy()
        q_planned = e.data.qpos[idx].copy()
        e.data.qpos[idx] = q_now
        mujoco.mj_kinematics(e.model, e.data)
        return idx, q_planned, p_obj

    def _alternatives(self, d: NDArray, angle_deg: float | None = None) -> list[NDArray]:
        """Candidate viewing directions around ``d`` (unit vectors, above the horizontal)."""
        cfg = self.config
        out = []
        if cfg.alternatives == "random":
            for _ in range(cfg.n_alternatives):
                alt = d + self.rng.normal(0, 0.45, 3)
                alt[2] = abs(alt[2]) + 0.2
                out.append(alt / np.linalg.norm(alt))
            return out
        # A ring around d: axes perpendicular to d, starting from the horizontal one.
        u = np.cross(d, [0.0, 0.0, 1.0])
        u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-6 else np.array([1.0, 0.0, 0.0])
        w = np.cross(d, u)
        ang = np.radians(cfg.ring_angle_deg if angle_deg is None else angle_deg)
        for i in range(cfg.n_alternatives):
            phi = 2 * np.pi * i / cfg.n_alternatives
            alt = np.cos(ang) * d + np.sin(ang) * (np.cos(phi) * u + np.sin(phi) * w)
            alt[2] = max(alt[2], 0.2)
            out.append(alt / np.linalg.norm(alt))
        return out

    def _soft_direction(self, d: NDArray, p_cam_anchor: NDArray, p_look: NDArray) -> NDArray:
        """``"soft"``: the score-weighted mean of ``d`` and its ring, turned towards by ``soft_gain``.

        Every step, no re-planning phase and no argmax: the chosen direction moves continuously
        with the scores, so nearby states give nearby labels."""
        cfg = self.config
        dirs = [d, *self._alternatives(d)]
        sv = [self._score_and_visibility(a, p_cam_anchor, p_look) for a in dirs]
        if cfg.escape_rings_deg and sv[0][2] > 1.0 - cfg.min_visible:
            # occluded (the manipulation arm or hand in the line of sight): the near ring may be blocked
            # as a whole, its weights then all alike and its mean the current direction; wider rings
            # offer a way out, and a clear one dominates the weights
            wide = [a for ang in cfg.escape_rings_deg for a in self._alternatives(d, ang)]
            dirs += wide
            sv += [self._score_and_visibility(a, p_cam_anchor, p_look) for a in wide]
        s = np.array([x[0] for x in sv])
        w = np.exp((s - s.max()) / cfg.soft_temperature)
        m = (w[:, None] * np.asarray(dirs)).sum(axis=0)
        m = m / max(float(np.linalg.norm(m)), 1e-9)
        ang = float(np.arccos(np.clip(m @ d, -1, 1)))
        return axis_angle_to_matrix(np.cross(d, m), cfg.soft_gain * ang) @ d  # identity if m is along d

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        if self._dir is None:
            raise RuntimeError("ScriptedExpert.reset(obs, info) must be called first")
        e = self.env
        cfg = self.config
        p_now = e.data.xpos[e.ids.object_body].copy()
        if self._resync:
            d = e.T_world_cam("wrist")[:3, 3] - p_now
            self._dir = d / max(float(np.linalg.norm(d)), 1e-9)
            self._resync = False
        self._past.append(p_now)  # one act per control step
        self._planned = self._plan_carrier(cfg.occluder_lookahead) if cfg.occluder_lookahead > 0 else None
        p_fut = self._future_object(cfg.lookahead)
        p_look = 0.5 * (p_now + p_fut)
        T_wc = e.T_world_cam("wrist")
        # Nominal direction: the current one, pulled towards the preferred elevation.
        d = self._dir.copy()
        el = np.arcsin(np.clip(d[2], -1, 1))
        horiz = d[:2] / max(np.linalg.norm(d[:2]), 1e-6)
        el += cfg.elevation_pull * (np.radians(cfg.preferred_elevation_deg) - el)
        d = np.r_[np.cos(el) * horiz, np.sin(el)]
        if cfg.alternatives == "soft":
            best = self._soft_direction(d, p_fut, p_look)
        else:
            best, best_s = d, self._score_direction(d, p_fut, p_look)
            if best_s < cfg.min_visible or self._k % cfg.replan_every == 0:
                for alt in self._alternatives(d):
                    sc = self._score_direction(alt, p_fut, p_look)
                    if sc > best_s + 0.05:
                        best, best_s = alt, sc
        # Turn the viewing direction towards the best one gradually (smooth demonstrations).
        ang = float(np.arccos(np.clip(best @ self._dir, -1, 1)))
        if ang > cfg.max_dir_step:
            axis = np.cross(self._dir, best)
            if np.linalg.norm(axis) > 1e-9:
                best = axis_angle_to_matrix(axis, cfg.max_dir_step) @ self._dir
        self._dir = best / np.linalg.norm(best)
        self._k += 1
        cam_des = p_fut + cfg.standoff * self._dir
        step = cam_des - T_wc[:3, 3]
        n = np.linalg.norm(step)
        if n > cfg.max_step:
            step *= cfg.max_step / n
        p_new = T_wc[:3, 3] + step
        if cfg.aim == "swing":
            R_new = _swing_capped(T_wc[:3, :3], p_new, p_look, cfg.max_rot_step, cfg.max_roll_step)
        else:
            R_new = _slerp_capped(T_wc[:3, :3], look_at(p_new, p_look)[:3, :3], cfg.max_rot_step)
        T_be = e.T_base_world @ make_pose(R_new, p_new) @ T_C_E
        return pose_to_vec9(T_be)


__all__ = ["ScriptedExpert", "ExpertConfig", "parse_escape_rings", "add_expert_arguments", "expert_config_from_args",
           "EXPERT_OPTION_DEFAULTS"]
