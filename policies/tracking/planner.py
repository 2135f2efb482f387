"""The planning demonstrator: a teleoperator that chooses its view over the whole hemisphere.

The scripted expert (:mod:`policies.tracking.expert`) searches a ring of directions around the
current view; when the manipulation arm's sweep hides the part faster than a ring can escape, it
loses the part although clear, reachable views exist. This demonstrator plans instead:

* **Views.** Every ``replan_every`` control steps it weighs holding the current view against the
  lattice views of the camera reachability map (:mod:`activepose_envs.reachability_map`: 32
  directions over the hemisphere x 2 standoffs), anchored at the part's planned position.
* **Look-ahead.** It is the teleoperator, so it reads the plan (privileged, like the expert's
  ``anticipation="plan"``): for each option it follows the camera's path there (an orbit about the
  part at ``max_dir_step`` per step, the standoff at ``max_standoff_step``, no faster than the
  map's joints allow at ``joint_velocity``) over ``horizon_s``, and at each instant places the part
  and the manipulation arm where the plan puts them and ray casts the part's visible fraction
  (:meth:`~activepose_envs.visibility.VisibilityModel.visible_fractions`, against the cell's and
  the arms' collision geoms; the sensing arm stays where it is for the rays).
* **Score.** The mean visible fraction over the instants (capped at ``visible_cap``: beyond it more
  is not better), minus ``w_travel`` per second to get there, minus ``w_standoff`` per metre off
  the preferred standoff. An option the map says the arm cannot reach at some instant, or where the
  sensing arm at the map's joints would touch the manipulation arm or the part at the end of the
  look-ahead, is out.
* **Commitment.** It keeps its committed option unless another scores ``hysteresis`` more, or the
  committed one falls below ``min_visible`` at some instant (so it does not dither).
* **Execution.** Every step it orbits from where the camera *is* towards the committed view (backing
  off first when the part is closer than ``min_distance``) and aims between the part now and its
  planned position ``lookahead`` ahead (the expert's ``aim="swing"``), each step capped in
  translation and rotation; the env's IK executes the flange target within the joint velocity limits.

Its cost is one plan per ``replan_every`` steps (65 options x 4 instants of ray casts, no IK):
16 ms of planning per control step and recording at about 5x real time on a 2-core machine where
the shipped tracker's inference takes 29 ms; 42 ms per step on a 2-core machine about 4x slower
(``benchmarks.tracking --methods planner`` reports the policy time per step; the measurements are
in ``docs/experiments/tracking.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from activepose_envs.contacts import geom_mask
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9
from activepose_envs.reachability_map import CameraReachabilityMap, ReachabilityMapConfig, arm_contacts
from activepose_envs.visibility import VisibilityConfig, VisibilityModel

from .base import T_C_E
from .expert import _swing_capped


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of :class:`PlanningDemonstrator` (module docstring)."""

    replan_every: int = 3  # control steps between plans
    horizon_s: tuple[float, ...] = (0.2, 0.5, 0.9, 1.4)  # look-ahead instants of a plan
    lookahead: float = 0.4  # s: the camera aims between the part now and this far along its plan
    preferred_standoff: float = 0.36
    visible_cap: float = 0.8
    min_visible: float = 0.5
    hysteresis: float = 0.08
    w_worst: float = 0.0  # weight of the worst instant's visibility against the mean over the look-ahead
    w_travel: float = 0.15  # score per second of travel at the joint velocity limit
    w_standoff: float = 0.5  # score per metre off the preferred standoff
    max_dir_step: float = 0.24  # rad per step the viewing direction may turn (orbit)
    min_distance: float = 0.26  # m: closer than this the camera backs off before it orbits on
    max_standoff_step: float = 0.02  # m per step
    max_step: float = 0.09  # m per step of the camera target (the env's IK clips it to the joint limits)
    max_rot_step: float = 0.35  # rad per step of the camera target
    max_roll_step: float = 0.05
    joint_velocity: float = 2.0  # rad/s (the env's sensing_max_velocity)
    visibility_points: int = 48  # surface samples of the planning visibility model
    check_contacts: bool = True
    reach: ReachabilityMapConfig = ReachabilityMapConfig()

    def __post_init__(self) -> None:
        if self.replan_every < 1:
            raise ValueError(f"PlannerConfig.replan_every must be >= 1 step, got {self.replan_every}")
        if not self.horizon_s or min(self.horizon_s) <= 0:
            raise ValueError(f"PlannerConfig.horizon_s must be positive look-ahead times, got {self.horizon_s}")
        if not 0 < self.visible_cap <= 1 or not 0 <= self.min_visible <= 1:
            raise ValueError("PlannerConfig.visible_cap must be in (0, 1] and min_visible in [0, 1]")
        if self.max_dir_step <= 0 or self.max_step <= 0 or self.joint_velocity <= 0:
            raise ValueError("PlannerConfig: max_dir_step, max_step and joint_velocity must be > 0")


@dataclass
class PlannedView:
    """The outcome of one plan: the chosen lattice view and what it was judged on."""

    direction: int  # index into the map's directions; -1: hold the current view
    standoff: int  # index into the map's standoffs; -1: hold the current view
    score: float
    visible: NDArray[np.float64]  # visible fraction at each look-ahead instant
    travel_s: float
    n_scored: int  # views scored (reachable at every instant)
    switched: bool


def _slerp_dir(a: NDArray, b: NDArray, s: float) -> NDArray:
    """Unit direction ``s`` of the way from ``a`` to ``b`` on the great circle."""
    ang = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
    if ang < 1e-9 or s <= 0:
        return a.copy()
    if s >= 1:
        return b.copy()
    axis = np.cross(a, b)
    if np.linalg.norm(axis) < 1e-9:  # opposite: any perpendicular axis
        axis = np.cross(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.cross(a, [1.0, 0.0, 0.0])
    return axis_angle_to_matrix(axis, s * ang) @ a


class PlanningDemonstrator:
    """Privileged camera teleoperator for ``TrackingEnv`` that plans over the hemisphere (module
    docstring). ``reset(obs, info)`` then ``act(obs)``, like every tracking policy."""

    def __init__(self, env, config: PlannerConfig = PlannerConfig(), reach_map: CameraReachabilityMap | None = None):
        e = env.unwrapped if hasattr(env, "unwrapped") else env
        self.env = e
        self.config = config
        self.map = reach_map or CameraReachabilityMap.for_workcell(e.workcell, config.reach)
        m = e.model
        self._data = mujoco.MjData(m)  # the planner's scratch state; the env's stays untouched
        # rays against the cell and the arms' collision geoms (convex, a little larger than the
        # visual meshes: a conservative and several times cheaper occlusion test)
        self._vis = VisibilityModel(m, e.part.mesh, e.ids.object_body,
                                    VisibilityConfig(n_points=config.visibility_points, geom_groups=(0, 3)))
        self._sensing_geoms = geom_mask(m, [g for g in mink.get_subtree_geom_ids(m, e.ids.sensing_base_body)
                                            if m.geom_contype[g] or m.geom_conaffinity[g]])
        self._other_geoms = geom_mask(m, [g for g in mink.get_subtree_geom_ids(m, e.ids.manip_base_body)
                                          if m.geom_contype[g] or m.geom_conaffinity[g]] + e.ids.object_geoms.tolist())
        self._dir: NDArray | None = None
        self._r = config.preferred_standoff
        self._view: tuple[int, int] | None = None  # the lattice view moved to; None: hold the current view
        self._planned = False
        self._k = 0
        self.last_plan: PlannedView | None = None
        self.plans: list[PlannedView] = []

    # ------------------------------------------------------------------ the plan (privileged)
    def _planned_state(self, k: int) -> tuple[NDArray, NDArray]:
        """``(manipulation-arm joints, part position (world))`` at control step ``k`` of the plan
        (the part where the hand at those joints holds it); leaves the scratch state there."""
        e = self.env
        q_m = e._q_manip[int(min(max(k, 0), len(e._q_manip) - 1))]
        return q_m, self._place(q_m)

    def _place(self, q_manip: NDArray) -> NDArray:
        """The scratch state's manipulation arm at ``q_manip`` with the part in its hand; returns
        the part's position (world)."""
        e, d = self.env, self._data
        d.qpos[e.ids.manip_qpos[:7]] = q_manip
        mujoco.mj_kinematics(e.model, d)
        return e.put_object_in_hand(d)[:3, 3].copy()

    def _sync(self) -> None:
        """The scratch state from the env's, the occlusion scenario's occluder parked: it sweeps
        across whatever line of sight the camera has, so no choice of view avoids it."""
        e, d = self.env, self._data
        d.qpos[:] = e.data.qpos
        d.mocap_pos[:] = e.data.mocap_pos
        d.mocap_quat[:] = e.data.mocap_quat
        d.mocap_pos[e.ids.occluder_mocap] = [0.0, 0.0, -5.0]

    def plan(self) -> PlannedView | None:
        """Weigh holding the current view and every lattice view over the look-ahead and commit to
        the best (the committed option is kept unless another scores ``hysteresis`` more or it falls
        below ``min_visible``); ``None`` when no option is clear of the manipulation arm."""
        e, cfg, d = self.env, self.config, self._data
        hz = e.config.control_hz
        self._sync()
        q_now = e.data.qpos[e.ids.sensing_qpos].copy()
        dirs, standoffs = self.map.directions, self.map.standoffs
        D, S = len(dirs), len(standoffs)
        hold = D * S  # the last option: hold the current viewing direction and distance
        cand_dir = np.vstack([np.repeat(dirs, S, axis=0), self._dir[None]])
        cand_r = np.r_[np.tile(standoffs, D), self._r]
        T_len = len(cfg.horizon_s)
        states = [self._planned_state(e._t + int(round(t * hz))) for t in cfg.horizon_s]
        # Reachable at every instant (the map), and the joints there; holding keeps today's joints.
        ok = np.ones(hold + 1, dtype=bool)
        q_at = np.repeat(q_now[None, None], T_len, axis=0).repeat(hold + 1, axis=1)
        for i, (_, p) in enumerate(states):
            f, q = self.map.query(p)
            ok[:hold] &= f.reshape(-1) & self.map.inside(p)
            q_at[i, :hold] = q.reshape(hold, 7)
        # The orbit from the current direction to each option: its share done at each instant.
        ang = np.arccos(np.clip(cand_dir @ self._dir, -1.0, 1.0))
        travel = np.abs(q_at[-1] - q_now).max(axis=-1) / cfg.joint_velocity  # seconds at the joint limit
        steps_needed = np.maximum(np.maximum(ang / cfg.max_dir_step, np.abs(cand_r - self._r) / cfg.max_standoff_step),
                                  travel * hz)
        steps_needed[hold] = 0.0
        visible = np.zeros((T_len, hold + 1))
        contact = np.zeros(hold + 1, dtype=bool)
        cand = np.flatnonzero(ok)
        qadr = e.ids.sensing_qpos
        for i, (t, (q_m, p)) in enumerate(zip(cfg.horizon_s, states)):
            self._place(q_m)
            if cfg.check_contacts and i == T_len - 1:
                # at the end of the look-ahead each option's camera is where it was sent: would the
                # sensing arm (the map's joints there) touch the manipulation arm or the part?
                for c in cand:
                    d.qpos[qadr] = q_at[i, c]
                    contact[c] = arm_contacts(e.model, d, self._sensing_geoms, self._other_geoms)
            d.qpos[qadr] = q_now  # the rays: the sensing arm where it is (it rarely hides its own camera)
            mujoco.mj_kinematics(e.model, d)
            done = np.minimum(1.0, t * hz / np.maximum(steps_needed[cand], 1e-9))
            dvec = np.array([_slerp_dir(self._dir, cand_dir[c], float(sh)) for c, sh in zip(cand, done)])
            eyes = p[None] + (self._r + done * (cand_r[cand] - self._r))[:, None] * dvec
            visible[i, cand] = self._vis.visible_fractions(d, eyes, p, e.wrist_K_full, static=False)
        valid = ok & ~contact
        if not valid.any():
            self.last_plan = None
            return None
        capped = np.minimum(visible, cfg.visible_cap)
        score = ((1 - cfg.w_worst) * capped.mean(axis=0) + cfg.w_worst * capped.min(axis=0) - cfg.w_travel * steps_needed / hz
                 - cfg.w_standoff * np.abs(cand_r - cfg.preferred_standoff))
        score = np.where(valid, score, -np.inf)
        # The committed option: the lattice view being moved to, or holding.
        committed = hold if self._view is None else self._view[0] * S + self._view[1]
        best = int(np.argmax(score))
        switched = best != committed
        if committed >= 0 and valid[committed] and visible[:, committed].min() >= cfg.min_visible \
                and score[committed] >= score[best] - cfg.hysteresis:
            best, switched = committed, False
        self._planned = True
        self._view = None if best == hold else (best // S, best % S)
        plan = PlannedView(-1 if best == hold else best // S, -1 if best == hold else best % S, float(score[best]),
                           visible[:, best].copy(), float(steps_needed[best] / hz), int(valid.sum()), switched)
        self.last_plan = plan
        self.plans.append(plan)
        return plan

    # ------------------------------------------------------------------ policy API
    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self._from_camera()
        self._view = None
        self._planned = False
        self._k = 0
        self.last_plan = None
        self.plans = []

    def _from_camera(self) -> None:
        """The viewing direction and distance from where the camera is now."""
        e = self.env
        v = e.T_world_cam("wrist")[:3, 3] - e.data.xpos[e.ids.object_body]
        self._r = float(np.linalg.norm(v))
        self._dir = v / max(self._r, 1e-9)

    def follow_camera(self) -> None:
        """Another policy drove the camera (DAgger, :mod:`policies.teleop.dagger`): forget the
        committed view; the next ``act`` plans afresh from where the camera is."""
        self._from_camera()
        self._view = None
        self._planned = False

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        if self._dir is None:
            raise RuntimeError("PlanningDemonstrator.reset(obs, info) must be called first")
        e, cfg = self.env, self.config
        hz = e.config.control_hz
        self._from_camera()  # plan and orbit on from where the camera is, not from where it was sent
        d_now = self._dir.copy()
        if self._k % cfg.replan_every == 0 or not self._planned:
            self.plan()
        self._k += 1
        p_now = e.data.xpos[e.ids.object_body].copy()
        self._sync()
        _, p_fut = self._planned_state(e._t + int(round(cfg.lookahead * hz)))
        _, p_next = self._planned_state(e._t + 1)
        if self._view is not None:
            target_dir = self.map.directions[self._view[0]]
            target_r = float(self.map.standoffs[self._view[1]])
            ang = float(np.arccos(np.clip(target_dir @ self._dir, -1, 1)))
            self._dir = _slerp_dir(self._dir, target_dir, min(1.0, cfg.max_dir_step / max(ang, 1e-9)))
            self._r += float(np.clip(target_r - self._r, -cfg.max_standoff_step, cfg.max_standoff_step))
        else:  # holding: keep the direction, drift back to the preferred distance
            self._r += float(np.clip(cfg.preferred_standoff - self._r, -cfg.max_standoff_step / 2, cfg.max_standoff_step / 2))
        p_look = 0.5 * (p_now + p_fut)
        T_wc = e.T_world_cam("wrist")
        cam = T_wc[:3, 3]
        if float(np.linalg.norm(cam - p_next)) < cfg.min_distance:
            self._dir = d_now  # too close to the part (it came at the camera): back off before orbiting on
        step = p_next + self._r * self._dir - cam
        n = float(np.linalg.norm(step))
        if n > cfg.max_step:
            step *= cfg.max_step / n
        p_new = cam + step
        R_new = _swing_capped(T_wc[:3, :3], p_new, p_look, cfg.max_rot_step, cfg.max_roll_step)
        return pose_to_vec9(e.T_base_world @ make_pose(R_new, p_new) @ T_C_E)


__all__ = ["PlanningDemonstrator", "PlannerConfig", "PlannedView"]
