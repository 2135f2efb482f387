"""The planning demonstrator: a teleoperator that chooses its view over the whole hemisphere.

The scripted expert (:mod:`policies.tracking.expert`) searches a ring of directions around the
current view; when the manipulation arm's sweep hides the part faster than a ring can escape, it
loses the part although clear, reachable views exist. This demonstrator plans instead:

* **Views.** Every ``replan_every`` control steps it weighs holding the current view against the
  lattice views of the camera reachability map (:mod:`activepose_envs.reachability_map`: 32
  directions over the hemisphere x 2 standoffs), anchored at the part's planned position.
* **Look-ahead (coarse).** It is the teleoperator, so it reads the plan (privileged, like the
  expert's ``anticipation="plan"``): for each option it follows an idealised camera path there (an
  orbit about the part at ``max_dir_step`` per step, the standoff at ``max_standoff_step``, no
  faster than the map's joints allow at ``joint_velocity``) over ``horizon_s``, and at each instant
  places the part and the manipulation arm where the plan puts them and ray casts the part's
  visible fraction (:meth:`~activepose_envs.visibility.VisibilityModel.visible_fractions`, against
  the cell's and the arms' visual geoms, the camera's own housing left out; the sensing arm
  stays where it is for the rays). Score: the mean visible fraction (capped at ``visible_cap``),
  minus ``w_travel`` per second to get there, minus ``w_standoff`` per metre off the preferred
  standoff. An option the map says the arm cannot reach at some instant, or where the sensing arm
  at the map's joints would touch the manipulation arm or the part at the end of the look-ahead,
  is out. This ranks the options; it does not decide.
* **Rollouts (the decision).** The idealised path is not the one flown: the env's IK clips a step
  at the joint velocity limit, the servos lag, an arm driven into the other stalls, and the
  occlusion board sweeps across whatever line of sight the camera has. So the committed option,
  and then the best-ranked others, are simulated (:meth:`PlanningDemonstrator.rollout`:
  ``rollout_steps`` control steps of :meth:`PlanningDemonstrator.command`, the env's own IK step and
  physics step on a copy of its state, the board on its schedule, the env's own visibility test).
  The committed option is kept while its rollout has no invalid frame, sees the part at
  ``min_visible`` or more on average and no option ranks ``hysteresis`` higher; otherwise up to
  ``rollout_options`` others are rolled out best-first (``rollout_options_lost`` while every
  rollout loses the part), and the best rollout wins: its mean capped visible fraction, less the
  standoff penalty and ``w_blind`` per share of invalid frames; a rollout with the part out of the
  image or more than ``max_blind_steps`` invalid frames in a row (the env's current run of invalid
  frames included) ranks after every one that keeps it. The physics is deterministic, so the committed option's trace stays true while it is flown:
  each plan extends it by ``replan_every`` steps instead of simulating it again.
* **Observable anticipation** (``anticipation="history"``, off by default): the look-ahead and
  the rollouts move the manipulation arm on from its observed joints at their last velocity (within
  the joint limits) instead of reading its plan, and the rollouts leave the occlusion board parked;
  the rest is unchanged (the arm's current state, the physics and the ray casts stay privileged).
  Its rollouts no longer match the execution, so every plan simulates them afresh.
* **Execution.** Every step it orbits from where the camera *is* towards the committed view (backing
  off first when the part is closer than ``min_distance``) and aims between the part now and its
  planned position ``lookahead`` ahead (the expert's ``aim="swing"``), each step capped in
  translation and rotation (:meth:`PlanningDemonstrator.command`, which the rollouts run too); the
  env's IK executes the flange target within the joint velocity limits.

Its cost per control step is a quarter of a coarse plan (65 options x 4 instants of ray casts) and
of the rollouts (steady state: the committed trace extended by ``replan_every`` steps, a few ms per
simulated step: 3 IK iterations, 50 physics steps and one visibility test): a median 13.9 ms on a
2-core AMD EPYC with two episodes at a time, 5.9x real time per trial with the env's own step
(``benchmarks.tracking --methods planner`` reports it; ``docs/experiments/tracking.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from activepose_envs.contacts import geom_mask
from activepose_envs.geometry import axis_angle_to_matrix, cross3, make_pose, pose_to_vec9
from activepose_envs.reachability_map import CameraReachabilityMap, ReachabilityMapConfig, arm_contacts
from activepose_envs.visibility import VisibilityConfig, VisibilityModel

from .base import T_C_E
from .expert import _swing_capped


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of :class:`PlanningDemonstrator` (module docstring)."""

    replan_every: int = 4  # control steps between plans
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
    ray_groups: tuple[int, ...] = (0, 1, 2)  # geom groups its rays test (the visual geoms; (0, 3): collision geoms)
    check_contacts: bool = True
    rollout_steps: int = 15  # control steps each checked option's execution is simulated (0: no rollouts)
    rollout_options: int = 3  # at most this many options besides the committed one are rolled out per plan
    rollout_options_lost: int = 8  # ... or this many while every rollout so far loses the part
    rollout_memory_steps: int = 6  # an option whose rollout lost to a clean committed one is not rolled out again for this long
    max_blind_steps: int = 8  # a rollout with a longer run of invalid frames (or the part out of the image) loses it
    w_blind: float = 1.0  # score per share of the rollout's frames the tracker would find invalid
    rollout_occluder: bool = True  # rollouts sweep the occlusion board on its schedule (privileged, like the plan)
    #: "plan": the look-ahead and the rollouts read the manipulation arm's plan (privileged);
    #: "history": they extrapolate its observed joints at their last velocity (no plan, no board)
    anticipation: str = "plan"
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
        if self.anticipation not in ("plan", "history"):
            raise ValueError(f"PlannerConfig.anticipation must be 'plan' or 'history', got {self.anticipation!r}")
        if min(self.rollout_steps, self.rollout_options, self.rollout_options_lost, self.max_blind_steps) < 0:
            raise ValueError("PlannerConfig: rollout_steps, rollout_options(_lost) and max_blind_steps must be >= 0")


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
    rollout: "Rollout | None" = None  # the chosen option's simulated execution (None: not rolled out)
    n_rollouts: int = 0  # options rolled out in this plan


@dataclass
class _Trace:
    """A simulated execution of one option: the state after its last step and what each step saw."""

    view: tuple[int, int] | None
    t0: int  # the env step it starts from; entry j is the state after step t0 + j
    data: mujoco.MjData
    vis: list = field(default_factory=list)
    fov: list = field(default_factory=list)
    qpos: list = field(default_factory=list)
    lost: bool = False  # it lost the part at its last step and is not simulated on


class _TracePool:
    """The planner's simulated executions: the committed option's trace (kept and extended while it
    is flown), the traces of the plan being made, and spare physics copies to simulate new ones on."""

    def __init__(self, model: mujoco.MjModel):
        self._model = model
        self.committed: _Trace | None = None
        self._plan: list[_Trace] | None = None  # None: no plan is being made
        self._spare: list[mujoco.MjData] = []

    def new_data(self) -> mujoco.MjData:
        return self._spare.pop() if self._spare else mujoco.MjData(self._model)

    def begin_plan(self) -> None:
        self._plan = []

    def add(self, tr: _Trace) -> None:
        """A rollout's trace: kept for the plan being made; outside a plan its physics copy is
        recycled (unless it is the committed trace)."""
        if self._plan is not None:
            self._plan.append(tr)
        elif tr is not self.committed:
            self._recycle(tr)

    def finish_plan(self, view: tuple[int, int] | None) -> None:
        """The plan chose ``view``: its trace (if it was rolled out) becomes the committed one, the
        plan's other traces and the previous committed one are recycled."""
        traces, self._plan = self._plan or [], None
        keep = next((tr for tr in traces if tr.view == view), None)
        for tr in traces + ([self.committed] if self.committed is not None else []):
            if tr is not keep:
                self._recycle(tr)
        self.committed = keep

    def abandon_plan(self) -> None:
        """A plan failed: recycle its traces, keep the committed one."""
        traces, self._plan = self._plan or [], None
        for tr in traces:
            if tr is not self.committed:
                self._recycle(tr)

    def forget(self) -> None:
        """Drop the committed trace (a new episode, or another policy drove the camera)."""
        if self.committed is not None:
            self._recycle(self.committed)
            self.committed = None

    def _recycle(self, tr: _Trace) -> None:
        if all(tr.data is not x for x in self._spare):
            self._spare.append(tr.data)


@dataclass
class _BeatenOptions:
    """Options whose rollout lost to a clean committed option, with the env step it happened: they
    are not rolled out again for ``rollout_memory_steps`` while that option stays committed."""

    committed: int = -1
    at: dict[int, int] = field(default_factory=dict)

    def against(self, committed: int) -> None:
        """Forget what another committed option beat."""
        if committed != self.committed:
            self.at, self.committed = {}, committed

    def recent(self, option: int, t: int, window: int) -> bool:
        return t - self.at.get(option, -10**9) < window

    def record(self, options, t: int) -> None:
        self.at.update({int(c): t for c in options})

    def clear(self) -> None:
        self.at, self.committed = {}, -1


@dataclass
class Rollout:
    """An option's execution simulated with the env's own velocity-limited IK step."""

    visible: NDArray[np.float64]  # visible fraction at each simulated step (0 where out of the image)
    in_fov: NDArray[np.bool_]
    n_invalid: int  # frames the tracker would find invalid (out of the image or below its visible share)
    lost_at: int  # first step out of the image or of a run of more than ``max_blind_steps`` invalid frames; -1: kept

    @property
    def lost(self) -> bool:
        return self.lost_at >= 0


def _slerp_dir(a: NDArray, b: NDArray, s: float) -> NDArray:
    """Unit direction ``s`` of the way from ``a`` to ``b`` on the great circle."""
    ang = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
    if ang < 1e-9 or s <= 0:
        return a.copy()
    if s >= 1:
        return b.copy()
    axis = cross3(a, b)
    if np.linalg.norm(axis) < 1e-9:  # opposite: any perpendicular axis
        axis = cross3(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else cross3(a, [1.0, 0.0, 0.0])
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
        self._traces = _TracePool(m)  # the committed option's simulated execution, the plan's rollouts
        self._manip_velocity = np.zeros(7)  # rad per control step ("history" anticipation)
        self._manip_last: NDArray | None = None
        self._beaten = _BeatenOptions()
        # rays against the cell and the arms' collision geoms (convex, a little larger than the
        # visual meshes: a conservative and several times cheaper occlusion test)
        # the rays test what the camera sees (the visual geoms, as the env's own test does; about half
        # the cost per ray of the arms' collision meshes here); the camera's own mount and housing are
        # left out: a look-ahead eye a few centimetres from the camera would otherwise start inside it
        self._vis = VisibilityModel(m, e.part.mesh, e.ids.object_body,
                                    VisibilityConfig(n_points=config.visibility_points, geom_groups=config.ray_groups),
                                    exclude_body=int(m.cam_bodyid[e.ids.wrist_cam]))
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
        """``(manipulation-arm joints, part position (world))`` at control step ``k`` (the part
        where the hand at those joints holds it); leaves the scratch state there."""
        q_m = self._manip_at(k)
        return q_m, self._place(q_m)

    def _manip_at(self, k: int) -> NDArray:
        """The manipulation arm's joints at control step ``k``: its plan's (``anticipation="plan"``),
        or its joints now moved on at their last observed velocity, within the joint limits
        (``"history"``)."""
        e = self.env
        if self.config.anticipation == "plan":
            return e._q_manip[int(min(max(k, 0), len(e._q_manip) - 1))]
        q_now = e.data.qpos[e.ids.manip_qpos[:7]]
        q = q_now + max(k - e._t, 0) * self._manip_velocity
        return np.clip(q, e.manip_ik.joint_lower, e.manip_ik.joint_upper)

    @property
    def _board_in_rollouts(self) -> bool:
        """Rollouts sweep the occlusion board on its schedule: a part of the plan, so only when the
        plan is read (``anticipation="plan"``) and ``rollout_occluder`` is on."""
        return self.config.rollout_occluder and self.config.anticipation == "plan"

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
            # one ray test per direction: its standoffs share it (the rollouts judge the distance)
            rep = cand[np.unique(cand // S, return_index=True)[1]]
            done = np.minimum(1.0, t * hz / np.maximum(steps_needed[rep], 1e-9))
            dvec = np.array([_slerp_dir(self._dir, cand_dir[c], float(sh)) for c, sh in zip(rep, done)])
            eyes = p[None] + (self._r + done * (cand_r[rep] - self._r))[:, None] * dvec
            vis_rep = self._vis.visible_fractions(d, eyes, p, e.wrist_K_full, static=False)
            visible[i, cand] = vis_rep[np.searchsorted(rep // S, cand // S)]
        valid = ok & ~contact
        if not valid.any():
            self.last_plan = None
            return None
        capped = np.minimum(visible, cfg.visible_cap)
        score = ((1 - cfg.w_worst) * capped.mean(axis=0) + cfg.w_worst * capped.min(axis=0) - cfg.w_travel * steps_needed / hz
                 - cfg.w_standoff * np.abs(cand_r - cfg.preferred_standoff))
        raw_score = score
        score = np.where(valid, score, -np.inf)
        # The committed option: the lattice view being moved to, or holding.
        committed = hold if self._view is None else self._view[0] * S + self._view[1]
        view_of = lambda c: None if c == hold else (c // S, c % S)  # noqa: E731
        rollouts: dict[int, Rollout] = {}
        if cfg.rollout_steps > 0:
            standoff_pen = -cfg.w_standoff * np.abs(cand_r - cfg.preferred_standoff)  # (travel: the rollout flies it)
            self._traces.begin_plan()
            try:
                best, switched = self._choose_by_rollout(raw_score, standoff_pen, valid, committed, view_of, rollouts)
            except BaseException:
                self._traces.abandon_plan()
                raise
            self._traces.finish_plan(view_of(best))
        else:
            best = int(np.argmax(score))
            switched = best != committed
            if valid[committed] and visible[:, committed].min() >= cfg.min_visible \
                    and score[committed] >= score[best] - cfg.hysteresis:
                best, switched = committed, False
        self._planned = True
        self._view = view_of(best)
        plan = PlannedView(-1 if best == hold else best // S, -1 if best == hold else best % S, float(raw_score[best]),
                           visible[:, best].copy(), float(steps_needed[best] / hz), int(valid.sum()), switched,
                           rollouts.get(best), len(rollouts))
        self.last_plan = plan
        self.plans.append(plan)
        return plan

    def _choose_by_rollout(self, score: NDArray, penalties: NDArray, valid: NDArray, committed: int, view_of,
                           rollouts: dict[int, "Rollout"]) -> tuple[int, bool]:
        """Check the look-ahead's ranking against the execution itself: the committed option is
        rolled out first and kept while its rollout keeps the part at ``min_visible`` or more on
        average, with no invalid frame, and no option scores ``hysteresis`` more; otherwise options
        are rolled out best-first (at most ``rollout_options``) and the rollout decides: its mean
        (capped) visible fraction, less the option's standoff ``penalties`` (its travel is flown in the
        rollout) and ``w_blind`` per share of invalid frames (an option whose rollout loses the part ranks after
        every one that keeps it, the latest loss first)."""
        cfg = self.config
        n = cfg.rollout_steps

        def net(c: int) -> float:
            r = rollouts[c]
            pen = cfg.w_blind * r.n_invalid / n
            if r.lost:
                pen += 10.0 + (n - r.lost_at) / n
            return float(np.minimum(r.visible, cfg.visible_cap).mean() + penalties[c]) - pen

        order = [int(c) for c in np.argsort(-np.where(valid, score, -np.inf)) if valid[c]]
        # The committed option is judged by its rollout alone (the map's reach and the look-ahead's
        # end-point contact check are the coarse model the rollout replaces).
        rollouts[committed] = r = self.rollout(view_of(committed))
        clean = not r.lost and r.n_invalid == 0 and r.visible.mean() >= cfg.min_visible
        self._beaten.against(committed)
        t = self.env._t
        if clean:  # options whose rollout lost to this clean committed one lately are not rolled out again
            order = [c for c in order if not self._beaten.recent(c, t, cfg.rollout_memory_steps)]
            if not order or score[order[0]] <= score[committed] + cfg.hysteresis:
                return committed, False
        tried = 0
        for c in order:
            kept = any(not x.lost for x in rollouts.values())
            if tried >= (cfg.rollout_options if kept else cfg.rollout_options_lost):
                break
            if c in rollouts:
                continue
            rollouts[c] = self.rollout(view_of(c))
            tried += 1
            if not rollouts[c].lost and rollouts[c].n_invalid == 0:
                break  # best-first: a clean rollout of the best unrolled option ends the search
        nets = {c: net(c) for c in rollouts}
        best = max(nets, key=nets.get)
        if best != committed and nets[committed] >= nets[best] - cfg.hysteresis and not rollouts[committed].lost:
            best = committed
        if best == committed and clean:
            self._beaten.record([c for c in rollouts if c != committed], t)
        return best, best != committed

    def rollout(self, view: tuple[int, int] | None, steps: int | None = None) -> "Rollout":
        """Simulate executing ``view`` (a lattice view ``(direction, standoff)``; ``None``: hold the
        current view) for ``steps`` control steps (default ``rollout_steps``) from the env's current
        state, on a copy of the env's physics: :meth:`command` each step, the env's own
        velocity-limited IK step (``sensing_ik.step_towards``) and its physics step
        (:meth:`~activepose_envs.envs.tracking.TrackingEnv.advance`: the servos' lag, joint limits and
        contacts included; the manipulation arm on its plan, the occlusion board on its schedule
        unless ``rollout_occluder`` is off), and the part's visibility from the camera where the
        simulated joints put it (the env's own visibility test, which its ``"fast"`` tracker's validity
        is made of). A sensing arm driven into the
        manipulation arm stalls there in the rollout as it would for real (its actuators saturate).

        The physics is deterministic, so the committed option's simulated trace stays true while
        it is executed: a later call for the same option extends that trace (``replan_every`` steps
        per plan) instead of simulating it again, when the env's joints are where it predicted."""
        e, cfg = self.env, self.config
        n = cfg.rollout_steps if steps is None else int(steps)
        tr = self._traces.committed
        if tr is not None and not tr.lost and tr.view == view and tr.t0 < e._t <= tr.t0 + len(tr.qpos) \
                and np.allclose(tr.qpos[e._t - tr.t0 - 1], e.data.qpos, atol=1e-7):
            del tr.vis[: e._t - tr.t0], tr.fov[: e._t - tr.t0], tr.qpos[: e._t - tr.t0]
            tr.t0 = e._t
        else:
            tr = _Trace(view, e._t, self._traces.new_data())
            mujoco.mj_copyData(tr.data, e.model, e.data)  # positions, velocities, servo states
            if not self._board_in_rollouts:
                tr.data.mocap_pos[e.ids.occluder_mocap] = [0.0, 0.0, -5.0]
            mujoco.mj_forward(e.model, tr.data)
        self._extend(tr, n)
        self._traces.add(tr)  # plan() keeps the chosen option's trace
        vis = np.zeros(n)
        fov = np.zeros(n, dtype=bool)
        m = min(n, len(tr.vis))  # a trace that lost the part is not simulated on: the rest counts as unseen
        vis[:m], fov[:m] = tr.vis[:m], tr.fov[:m]
        ok = fov & (vis >= e.config.min_visible_fraction)
        return Rollout(vis, fov, int((~ok).sum()), self._lost_at(vis, fov))

    def _lost_at(self, vis, fov) -> int:
        """The first step at which a rollout from the env's current step loses the part (out of
        the image, or more than ``max_blind_steps`` invalid frames in a row, counting the run of
        invalid frames the env is already in), ``-1`` if it keeps it."""
        min_vis, run = self.env.config.min_visible_fraction, self.env._invalid_run
        for j, (v, f) in enumerate(zip(vis, fov)):
            run = 0 if (f and v >= min_vis) else run + 1
            if not f or run > self.config.max_blind_steps:
                return j
        return -1

    def _extend(self, tr: "_Trace", n: int) -> None:
        """Simulate ``tr`` on until it covers ``n`` steps or loses the part (out of the image, or more
        than ``max_blind_steps`` invalid frames in a row)."""
        e, cfg = self.env, self.config
        hz = e.config.control_hz
        d = tr.data
        site = e.ids.wrist_site
        board = self._board_in_rollouts
        self._sync()  # the scratch state for the plan's part positions (only its manipulation arm moves)
        T_wc = make_pose(d.site_xmat[site].reshape(3, 3), d.site_xpos[site].copy())
        while len(tr.vis) < n and not tr.lost:
            k = tr.t0 + len(tr.vis)
            p_now = d.xpos[e.ids.object_body].copy()
            _, p_fut = self._planned_state(k + int(round(cfg.lookahead * hz)))
            _, p_next = self._planned_state(k + 1)
            T_target = self.command(T_wc, p_now, p_next, p_fut, tr.view)
            res = e.sensing_ik.step_towards(e.T_base_world @ T_target @ T_C_E, d.qpos, e.dt,
                                            e.config.sensing_max_velocity, e.config.ik_iterations)
            e.advance(d, res.q, k, occluder=board,
                      q_manip=None if cfg.anticipation == "plan" else (self._manip_at(k), self._manip_at(k + 1)))
            T_wc = make_pose(d.site_xmat[site].reshape(3, 3), d.site_xpos[site].copy())
            # the env's own visibility test (visual geoms): the rollout sees what its tracker will
            v = e.visibility.compute(d, T_wc, e.wrist_K_full)
            tr.vis.append(v.visible_fraction)
            tr.fov.append(v.in_fov)
            tr.qpos.append(d.qpos.copy())
            tr.lost = self._lost_at(tr.vis, tr.fov) >= 0  # no earlier step lost it: only this one can

    # ------------------------------------------------------------------ policy API
    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self._from_camera()
        self._manip_velocity, self._manip_last = np.zeros(7), None
        self._view = None
        self._planned = False
        self._k = 0
        self.last_plan = None
        self.plans = []
        self._forget_rollouts()

    def _forget_rollouts(self) -> None:
        self._traces.forget()
        self._beaten.clear()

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
        self._forget_rollouts()

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        if self._dir is None:
            raise RuntimeError("PlanningDemonstrator.reset(obs, info) must be called first")
        e, cfg = self.env, self.config
        hz = e.config.control_hz
        self._from_camera()  # plan and orbit on from where the camera is, not from where it was sent
        q_m = e.data.qpos[e.ids.manip_qpos[:7]].copy()
        if self._manip_last is not None:
            self._manip_velocity = q_m - self._manip_last
        self._manip_last = q_m
        if self._k % cfg.replan_every == 0 or not self._planned:
            self.plan()
        self._k += 1
        p_now = e.data.xpos[e.ids.object_body].copy()
        self._sync()
        _, p_fut = self._planned_state(e._t + int(round(cfg.lookahead * hz)))
        _, p_next = self._planned_state(e._t + 1)
        T_new = self.command(e.T_world_cam("wrist"), p_now, p_next, p_fut, self._view)
        return pose_to_vec9(e.T_base_world @ T_new @ T_C_E)

    def command(self, T_world_cam: NDArray, p_now: NDArray, p_next: NDArray, p_fut: NDArray,
                view: tuple[int, int] | None) -> NDArray[np.float64]:
        """The camera target (OpenCV, world) of one control step: orbit from where the camera is
        towards ``view`` (``None``: hold the direction, drift to the preferred standoff), backing off
        first when the part at ``p_next`` is closer than ``min_distance``, and aim between the part
        now and ``p_fut``, each capped per step (the module docstring's execution)."""
        cfg = self.config
        cam = T_world_cam[:3, 3]
        v = cam - p_now
        r = float(np.linalg.norm(v))
        d_now = v / max(r, 1e-9)
        direction = d_now
        if view is not None:
            target_dir = self.map.directions[view[0]]
            target_r = float(self.map.standoffs[view[1]])
            ang = float(np.arccos(np.clip(target_dir @ d_now, -1, 1)))
            direction = _slerp_dir(d_now, target_dir, min(1.0, cfg.max_dir_step / max(ang, 1e-9)))
            r += float(np.clip(target_r - r, -cfg.max_standoff_step, cfg.max_standoff_step))
        else:  # holding: keep the direction, drift back to the preferred distance
            r += float(np.clip(cfg.preferred_standoff - r, -cfg.max_standoff_step / 2, cfg.max_standoff_step / 2))
        if float(np.linalg.norm(cam - p_next)) < cfg.min_distance:
            direction = d_now  # too close to the part (it came at the camera): back off before orbiting on
        step = p_next + r * direction - cam
        n = float(np.linalg.norm(step))
        if n > cfg.max_step:
            step *= cfg.max_step / n
        p_new = cam + step
        R_new = _swing_capped(T_world_cam[:3, :3], p_new, 0.5 * (p_now + p_fut), cfg.max_rot_step, cfg.max_roll_step)
        return make_pose(R_new, p_new)


__all__ = ["PlanningDemonstrator", "PlannerConfig", "PlannedView", "Rollout"]
