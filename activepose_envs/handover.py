"""The hand-over planner of ``ActivePose/PegInHole-v0``: from the estimated peg pose to the
insertion, and the arm motion and outcome checks of the insertion itself.

:class:`HandoverPlanner` works on a compiled peg-in-hole workcell (its ``MjModel`` and the
``MjData`` it simulates), the IK solvers of both arms, the socket fixture and the visibility
models of the peg and the socket. It holds no episode state: every call reads and writes the
simulation it was given. What it does, in the order :meth:`HandoverPlanner.hand_over` runs it:

* **survey** (:meth:`~HandoverPlanner.survey_view`): the wrist camera moves out of the
  manipulation arm's way, to a view of the estimated peg and the socket's nominal pose, along a
  clear joint route (:meth:`~HandoverPlanner.sensing_route`: straight, through home, or sampled
  with RRT-Connect where the camera was left close beside the other arm);
* **grasp** (:meth:`~HandoverPlanner.grasp`): a top-down grasp planned from the *estimated*
  peg pose (:func:`~activepose_envs.insertion.table_grasp`); the fingers close on the peg with
  real contacts and, once they hold it, the hand-object weld is switched on at the relative
  pose the fingers produced; then the arm lifts;
* **tracking view and carry**: the first tracking view of the insertion is scored on an azimuth
  x elevation grid (:meth:`~HandoverPlanner.tracking_view`, visibility of the peg past the hand
  in the hover configuration and of the socket at its nominal pose), reached along a
  collision-free joint path (:meth:`~HandoverPlanner.arm_path_free`); the peg is carried
  upright, open loop on the estimate, to the hover pose over the socket's nominal pose
  (:meth:`~HandoverPlanner.carry`). The camera moves first unless the carry would sweep
  through it or that view sees too little of the socket; then the carry goes first and the
  view is chosen after it.

During the insertion, :meth:`HandoverPlanner.drive_arms` executes one control step of both
arms (velocity-limited differential IK, then the physics substeps, with the peg-socket contact
force), and :func:`stalled_in_contact` and :func:`timeout_cause` judge a jam and a timeout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from .contacts import contact_arrays, geom_mask
from .geometry import axis_angle_to_matrix, invert, look_at, make_pose
from .insertion import SOCKET_CENTRE_HEIGHT, SeatState, SocketFixture, contact_force, relative_error, table_grasp
from .kinematics import ArmIK, CameraIK, IKResult
from .motion_planning import rrt_connect
from .objects.library import peg_pose_in_socket
from .trajectory import JointTrajectory, follow
from .visibility import VisibilityModel
from .workcell import Workcell

if TYPE_CHECKING:  # the task settings live with the env
    from .envs.peg_in_hole import PegInHoleConfig

#: Joint travel (rad, largest joint) between the configurations a sampled route's segment is
#: checked at (:meth:`HandoverPlanner.sensing_route`).
ROUTE_CHECK_RAD = 0.05
#: samples one sampled camera route may draw (RRT-Connect; ~0.1 ms per checked configuration)
ROUTE_SAMPLES = 600

#: One scored tracking view: ``(score, q_view, text, socket visibility, worst peg visibility)``.
ScoredView = tuple[float, NDArray, str, float, float]


@dataclass
class ArmStep:
    """What one insertion control step did (:meth:`HandoverPlanner.drive_arms`)."""

    camera: IKResult  #: the sensing arm's IK step (``reason`` says when it held)
    tcp: IKResult  #: the manipulation arm's IK step
    peak_force: float  #: N: the largest peg-socket contact force over the substeps
    force: float  #: N: the peg-socket contact force at the end of the step


class HandoverPlanner:
    """Scripted hand-over from an estimate to the insertion (see the module docstring).

    Args:
        workcell: the compiled peg-in-hole workcell (with the socket, :func:`~activepose_envs.
            insertion.add_socket`); its model is the one ``data`` simulates.
        data: the simulation state the planner moves.
        camera_ik: the wrist camera's IK (sensing arm, OpenCV camera-pose targets).
        flange_ik: the sensing flange's IK (insertion-phase camera targets).
        manip_ik: the manipulation TCP's IK (the peg's geoms ignored: it grasps them).
        socket: the socket fixture of ``workcell``.
        peg_visibility, socket_visibility: ray-cast visibility of the peg and of the socket.
        config: the task settings (:class:`~activepose_envs.envs.peg_in_hole.PegInHoleConfig`).
    """

    def __init__(self, workcell: Workcell, data: mujoco.MjData, camera_ik: CameraIK, flange_ik: ArmIK,
                 manip_ik: ArmIK, socket: SocketFixture, peg_visibility: VisibilityModel,
                 socket_visibility: VisibilityModel, config: "PegInHoleConfig"):
        self.workcell = workcell
        self.model = workcell.model
        self.data = data
        self.ids = workcell.ids
        self.camera_ik = camera_ik
        self.flange_ik = flange_ik
        self.manip_ik = manip_ik
        self.socket = socket
        self.peg_visibility = peg_visibility
        self.socket_visibility = socket_visibility
        self.config = config
        self.T_world_base = workcell.T_world_base("sensing")
        self.T_base_world = invert(self.T_world_base)
        self.T_world_mbase = workcell.T_world_base("manip")
        self.hand_body = int(self.model.site_bodyid[self.ids.tcp_site])
        self._scratch: mujoco.MjData | None = None
        #: per arm ("sensing", "manip"): geom masks of :meth:`arm_path_free` (its geoms, the ignored ones)
        self._path_masks: dict[str, tuple[NDArray[np.bool_], NDArray[np.bool_]]] = {}

    # ------------------------------------------------------------------ poses
    def T_world_obj(self) -> NDArray:
        """The peg's true pose (world frame)."""
        b = self.ids.object_body
        return make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def T_world_tcp(self) -> NDArray:
        """The manipulation arm's tool-centre point (world frame)."""
        s = self.ids.tcp_site
        return make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_hand(self) -> NDArray:
        """The manipulation arm's hand body (world frame)."""
        b = self.hand_body
        return make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    # ------------------------------------------------------------------ reset
    def sample_socket(self, rng: np.random.Generator, tries: int = 20) -> NDArray | None:
        """Draw a socket pose (``config.socket_region``, ``socket_yaw_deg``) where the correct
        insertion is kinematically feasible: the manipulation arm reaches the grasp of the peg
        as it lies (its true pose) at the hover pose and 30 mm into the hole. The socket is left
        at the last pose tried; returns the feasible ``T_world_socket`` or None after ``tries``."""
        cfg = self.config
        T_true = self.T_world_obj()
        T_tcp = table_grasp(T_true, self.T_world_mbase[:2, 3])
        T_obj_tcp = invert(T_true) @ T_tcp
        x0, x1, y0, y1 = cfg.socket_region
        for _ in range(tries):
            yaw = np.radians(rng.uniform(*cfg.socket_yaw_deg))
            T_ws = make_pose(axis_angle_to_matrix([0, 0, 1], yaw),
                             [rng.uniform(x0, x1), rng.uniform(y0, y1), SOCKET_CENTRE_HEIGHT])
            self.socket.set_pose(self.data, T_ws)
            mujoco.mj_forward(self.model, self.data)
            ok = True
            q = self.data.qpos.copy()
            for ins in (-cfg.carry_hover, 0.03):
                T_w_tcp = T_ws @ peg_pose_in_socket(ins) @ T_obj_tcp
                res = self.manip_ik.solve(invert(self.T_world_mbase) @ T_w_tcp, q)
                if not res.feasible:
                    ok = False
                    break
                q[self.ids.manip_qpos[:7]] = res.q
            if ok:
                return T_ws
        return None

    # ------------------------------------------------------------------ arm motion
    def follow_manip(self, q_goal: NDArray, speed: float = 0.5) -> None:
        """Move the manipulation arm to ``q_goal`` (minimum-jerk at ``speed`` x its joint speed
        limits, then settle)."""
        ids = self.ids
        traj = JointTrajectory.plan(np.vstack([self.data.qpos[ids.manip_qpos[:7]], q_goal]),
                                    max_velocity=speed * np.array([2.175] * 4 + [2.61] * 3))
        follow(self.model, self.data, traj, ids.manip_qpos[:7], ids.manip_act[:7], None, settle_time=0.2)

    def set_gripper(self, opening: float, seconds: float) -> None:
        """Command the finger opening (m, both fingers) and simulate ``seconds``."""
        a = self.ids.manip_act[7]
        self.data.ctrl[a] = 255.0 * np.clip(opening / 2.0, 0.0, 0.04) / 0.04
        for _ in range(int(seconds / self.model.opt.timestep)):
            mujoco.mj_step(self.model, self.data)

    def move_sensing(self, path: list[NDArray]) -> None:
        """Move the sensing arm along joint-space waypoints (minimum-jerk, then settle)."""
        traj = JointTrajectory.plan(np.vstack(path))
        follow(self.model, self.data, traj, self.ids.sensing_qpos, self.ids.sensing_act, None, settle_time=0.2)

    def sensing_path_free(self, q0: NDArray, q1: NDArray, n: int = 12) -> bool:
        """Whether the sensing arm's straight joint path ``q0 -> q1`` is collision-free."""
        return self.arm_path_free("sensing", q0, q1, n)

    def arm_path_free(self, arm_name: str, q0: NDArray, q1: NDArray, n: int = 12) -> bool:
        """Whether an arm's (``"sensing"`` or ``"manip"``) straight joint path ``q0 -> q1``
        stays clear of the rest of the cell, checked at ``n - 1`` configurations on a scratch
        copy of the state (the held peg moves with the hand)."""
        if arm_name not in ("sensing", "manip"):
            raise ValueError(f"arm_name must be 'sensing' or 'manip', got {arm_name!r}")
        if self._scratch is None:
            self._scratch = mujoco.MjData(self.model)
        d = self._scratch
        if arm_name not in self._path_masks:  # (the arm's geoms, geoms its contacts may touch)
            ik = self.camera_ik if arm_name == "sensing" else self.manip_ik
            self._path_masks[arm_name] = (geom_mask(self.model, ik.arm_geoms), geom_mask(
                self.model, self.ids.object_geoms.tolist() if arm_name == "manip" else ()))
        arm, ignore = self._path_masks[arm_name]
        adr = self.ids.sensing_qpos if arm_name == "sensing" else self.ids.manip_qpos[:7]
        T_hand_obj = invert(self.T_world_hand()) @ self.T_world_obj()
        q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
        for s in np.linspace(0.0, 1.0, n)[1:]:
            d.qpos[:] = self.data.qpos
            d.qpos[adr] = q0 + s * (q1 - q0)
            if arm_name == "manip":
                mujoco.mj_kinematics(self.model, d)
                b = self.hand_body
                T = make_pose(d.xmat[b].reshape(3, 3), d.xpos[b]) @ T_hand_obj
                _set_free_joint(d.qpos, self.ids.object_qpos, T)
            d.mocap_pos[:], d.mocap_quat[:] = self.data.mocap_pos, self.data.mocap_quat
            d.eq_active[:] = self.data.eq_active
            # contacts need the geoms' poses only (kinematics, then collision)
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_collision(self.model, d)
            g1, g2, dist = contact_arrays(d)
            if np.any((arm[g1] != arm[g2]) & ~(ignore[g1] | ignore[g2]) & (dist < 0.0)):
                return False
        return True

    def pose_arm_with_peg(self, q_manip: NDArray, T_hand_obj: NDArray) -> None:
        """Kinematics only: the manipulation arm at ``q_manip`` with the peg in its hand."""
        self.data.qpos[self.ids.manip_qpos[:7]] = q_manip
        mujoco.mj_kinematics(self.model, self.data)
        _set_free_joint(self.data.qpos, self.ids.object_qpos, self.T_world_hand() @ T_hand_obj)
        mujoco.mj_kinematics(self.model, self.data)

    # ------------------------------------------------------------------ the hand-over
    def hand_over(self, T_world_est: NDArray, socket_prior: NDArray, wrist_camera: bool = True) -> dict[str, Any]:
        """Survey, grasp, first tracking view and carry, planned from the estimated peg pose
        ``T_world_est`` and the socket's nominal pose ``socket_prior`` (see the module
        docstring). ``wrist_camera``: the insertion is tracked by the wrist camera (else the
        world camera: no tracking view is chosen). Returns the record: ``survey_view``,
        ``grasp`` (:meth:`grasp`), and once the grasp holds, ``carry`` and (wrist camera)
        ``tracking_view``."""
        rec: dict[str, Any] = {"survey_view": self.survey_view(T_world_est, socket_prior)}
        grasp = self.grasp(T_world_est)
        rec["grasp"] = grasp
        if not grasp["ok"]:
            return rec
        if not wrist_camera:
            rec["carry"] = self.carry(T_world_est, socket_prior)
            return rec
        # Camera first (the manipulation arm is still over the pick area), carry second.
        # Carry first and choose the view after it if the carry would sweep through the
        # sensing arm, or if the camera-first view sees too little of the socket (the
        # views that would see it can be blocked by the arm still over the pick area);
        # the camera waits where it was, or at home if the carry would hit it there.
        ids, task = self.ids, self.config
        q_keep = self.data.qpos[ids.sensing_qpos].copy()
        # before the carry: the nominal distance only (the hover configuration it predicts
        # visibility for is not reached yet; a poor view sends the carry first instead)
        view = self.tracking_view(T_world_est, socket_prior, task.tracking_standoffs[:1])
        q_first = self.data.qpos[ids.sensing_qpos].copy()
        configs = self.transfer_configs(T_world_est, socket_prior)

        def carry_free() -> bool:
            return len(configs) >= 2 and all(self.arm_path_free("manip", a, b)
                                             for a, b in zip(configs[:-1], configs[1:]))

        socket_poor = view["socket_visibility"] < task.min_socket_visibility
        was_free = carry_free()
        if was_free and not socket_poor:
            rec["carry"] = self.carry(T_world_est, socket_prior)
        else:
            self.move_sensing([q_first, q_keep])
            blocked = was_free and not carry_free()  # the camera's start posture is in the carry's way
            if blocked:
                q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
                route = self.sensing_route(q_keep, q_home)
                if route is not None:
                    self.move_sensing(route)  # park the camera at home for the carry
                    blocked = not carry_free()
                    if blocked:
                        self.move_sensing(route[::-1])
            if blocked:  # nowhere for the camera to wait: camera first, as before
                self.move_sensing([q_keep, q_first])
                rec["carry"] = self.carry(T_world_est, socket_prior)
            else:
                rec["carry"] = self.carry(T_world_est, socket_prior)
                first = view
                view = self.tracking_view(T_world_est, socket_prior)
                view["order"] = ("carry first" if not was_free else
                                 f"carry first (the camera-first view saw {first['socket_visibility']:.2f} "
                                 "of the socket)")
        rec["tracking_view"] = view
        return rec

    def survey_view(self, T_world_est: NDArray, socket_prior: NDArray) -> str:
        """Move the wrist camera out of the manipulation arm's way, to a view of the
        estimated peg and the socket's nominal pose. The view looks from the side the
        fingers will face at the insertion (the hand is horizontal there: seen from behind
        it, it would hide the peg), 45 deg up, or the nearest reachable azimuth. An estimate
        with no top-down grasp (a standing peg) gets no survey: the camera stays. The camera goes
        there along a clear joint path only (:meth:`sensing_route`)."""
        ids = self.ids
        try:
            T_tcp = table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        except ValueError as e:
            return f"no survey view: {e} (the camera stays)"
        T_ins = socket_prior @ peg_pose_in_socket(0.0) @ invert(T_world_est) @ T_tcp
        h = T_ins[:2, 2]
        az0 = float(np.arctan2(h[1], h[0])) if np.linalg.norm(h) > 1e-3 else np.pi / 2
        mid = 0.5 * (T_world_est[:3, 3] + socket_prior[:3, 3])
        mid[2] = 0.06
        # Azimuths from the far side of the table (x > 0) round to the sensing arm's side
        # (+y): the manipulation arm comes from the near, -y corner and would hide the peg.
        azs = np.radians(np.arange(0.0, 141.0, 20.0))
        azs = azs[np.argsort(np.abs(np.angle(np.exp(1j * (azs - az0)))))]
        views = []
        for el, a in [(el, a) for a in azs[:4] for el in (45, 60)] + [(55, a) for a in azs[4:]]:
            e = np.radians(el)
            d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            res = self.camera_ik.solve(self.T_base_world @ look_at(mid + self.config.survey_standoff * d, mid),
                                       self.data.qpos)
            if res.feasible:
                views.append((el, a, res.q))
        # the first view with a straight or home route; only then a sampled route, in the same order
        q_now = self.data.qpos[ids.sensing_qpos].copy()
        budget = self.config.survey_sample_budget  # sampled routes of all views together (bounds the time)
        for sample in (False, True):
            for el, a, q in views:
                if sample and budget < 1:
                    return "no survey view with a clear path within the sampling budget (the camera stays)"
                stats: dict = {}
                route = self.sensing_route(q_now, q, sample=sample, max_samples=min(ROUTE_SAMPLES, budget),
                                           stats=stats)
                budget -= stats.get("samples", 0)
                if route is not None:  # a view whose joint path would push through the other arm is passed over
                    self.move_sensing(route)
                    how = ("" if len(route) == 2 else ", via home" if not sample else
                           f", sampled route of {len(route) - 1} segments")
                    return f"ok (azimuth {np.degrees(a):.0f} deg, elevation {el} deg{how})"
        return "no feasible survey view with a clear path (the camera stays)"

    def sensing_route(self, q0: NDArray, q1: NDArray, sample: bool = True, max_samples: int = ROUTE_SAMPLES,
                      stats: dict | None = None) -> list[NDArray] | None:
        """Collision-free joint waypoints of the sensing arm from ``q0`` to ``q1`` (each segment a
        straight joint path, checked by :meth:`sensing_path_free`): the straight path, else one
        through its home posture (as ``Estimation-v0``'s planned motion), else, with ``sample``, a
        sampled route (:func:`~activepose_envs.motion_planning.rrt_connect`, seeded, so a trial
        replays exactly: a camera left close beside the manipulation arm has few clear
        directions; at most ``max_samples`` samples, their count written to ``stats["samples"]``);
        ``None`` when none is found."""
        free = self.sensing_path_free
        if free(q0, q1):
            return [q0, q1]
        q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
        if free(q0, q_home) and free(q_home, q1):
            return [q0, q_home, q1]
        if not sample:
            return None

        def segment_free(a: NDArray, b: NDArray) -> bool:  # checked every ROUTE_CHECK_RAD of joint travel
            return free(a, b, n=max(2, int(np.ceil(np.max(np.abs(b - a)) / ROUTE_CHECK_RAD)) + 1))

        ik = self.camera_ik
        return rrt_connect(np.asarray(q0, dtype=float), np.asarray(q1, dtype=float), segment_free,
                           ik.joint_lower, ik.joint_upper, np.random.default_rng(0), max_samples=max_samples,
                           stats=stats)

    def park_camera(self) -> bool:
        """Move the sensing arm to its home posture along a clear route (:meth:`sensing_route`);
        ``False`` (and no motion) when it is there already or no route is clear."""
        q_now = self.data.qpos[self.ids.sensing_qpos].copy()
        q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
        route = None if np.allclose(q_now, q_home, atol=1e-3) else self.sensing_route(q_now, q_home)
        if route is None:
            return False
        self.move_sensing(route)
        return True

    def _grasp_joints(self, T_tcp: NDArray) -> tuple[list[NDArray] | None, IKResult | None]:
        """The manipulation arm's pre-grasp and grasp joints for the TCP pose ``T_tcp`` (world),
        or ``(None, the failed IK result)``."""
        T_mb_w = invert(self.T_world_mbase)
        q = self.data.qpos.copy()
        path = []
        for dz in (self.config.pregrasp_height, 0.0):
            T = T_tcp.copy()
            T[2, 3] += dz
            res = self.manip_ik.solve(T_mb_w @ T, q)
            if not res.feasible:
                return None, res
            q[self.ids.manip_qpos[:7]] = res.q
            path.append(res.q)
        return path, None

    def grasp(self, T_world_est: NDArray) -> dict[str, Any]:
        """Pick the peg from its estimated pose ``T_world_est``: pre-grasp, descend, close the
        fingers, weld the peg at the pose they hold it in, lift. Returns the record: ``ok``,
        ``reason`` (when not ok), ``finger_width_mm``, ``grasp_error_mm`` / ``grasp_error_deg``
        (the peg in the hand vs the planned grasp), ``lifted_mm``, ``wrong_pose`` (off the plan
        by more than ``config.grasp_tol``), ``camera_parked`` (the grasp's or the lift's IK failed
        with the sensing arm elsewhere, so it was moved home, :meth:`park_camera`, and the IK
        tried again)."""
        cfg, ids = self.config, self.ids
        rec: dict[str, Any] = {"ok": False}
        try:
            T_tcp = table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        except ValueError as e:
            rec["reason"] = f"no grasp: {e}"
            return rec
        path, failed = self._grasp_joints(T_tcp)
        if path is None and self.park_camera():
            # the camera's posture (the survey view) may be in the hand's way, touching it or
            # close enough that the IK's collision avoidance stalls: the grasp is tried again
            rec["camera_parked"] = True
            path, failed = self._grasp_joints(T_tcp)
        if path is None:
            rec["reason"] = f"grasp unreachable ({failed.reason})"
            return rec
        self.set_gripper(0.08, 0.2)
        self.follow_manip(path[0])
        self.follow_manip(path[1], speed=0.15)
        self.set_gripper(0.0, 0.8)
        width = float(self.data.qpos[ids.manip_qpos[7]] + self.data.qpos[ids.manip_qpos[8]])
        rec["finger_width_mm"] = width * 1e3
        T_w_obj = self.T_world_obj()
        # The grasp as planned (TCP in the estimated peg frame) vs as it physically is.
        T_obj_tcp_plan = invert(T_world_est) @ T_tcp
        T_obj_tcp_real = invert(T_w_obj) @ self.T_world_tcp()
        dt, dr = relative_error(T_obj_tcp_plan, T_obj_tcp_real)
        rec.update(grasp_error_mm=dt * 1e3, grasp_error_deg=dr)
        if width < 0.01:  # closed on nothing: the peg is not between the fingers
            rec["reason"] = "grasp missed the peg"
            return rec
        # Hold: the weld at the relative pose the fingers produced.
        self.weld_peg(invert(self.T_world_hand()) @ T_w_obj)
        T = T_tcp.copy()
        T[2, 3] += cfg.lift_height
        T_mb_lift = invert(self.T_world_mbase) @ T
        res = self.manip_ik.solve(T_mb_lift, self.data.qpos)
        if not res.feasible and self.park_camera():
            rec["camera_parked"] = True  # the camera was in the lift's way
            res = self.manip_ik.solve(T_mb_lift, self.data.qpos)
        if res.feasible:
            self.follow_manip(res.q, speed=0.3)
        else:
            rec["lift_ik"] = f"{res.reason} {res.contacts}"
        rec["lifted_mm"] = float((self.T_world_obj()[2, 3] - T_w_obj[2, 3]) * 1e3)
        rec["ok"] = rec["lifted_mm"] > 0.5 * cfg.lift_height * 1e3
        if not rec["ok"]:
            rec["reason"] = "the peg did not come up with the hand"
        rec["wrong_pose"] = bool(dt > cfg.grasp_tol[0] or dr > cfg.grasp_tol[1])
        return rec

    def weld_peg(self, T_hand_obj: NDArray) -> None:
        """Switch on the hand-object weld with the peg at ``T_hand_obj`` in the hand (this writes
        the weld's relative pose into the model's ``eq_data``)."""
        e = self.ids.grasp_weld
        m = self.model
        m.eq_data[e, 0:3] = 0.0
        m.eq_data[e, 3:6] = T_hand_obj[:3, 3]
        mq = np.zeros(4)
        mujoco.mju_mat2Quat(mq, np.ascontiguousarray(T_hand_obj[:3, :3]).ravel())
        m.eq_data[e, 6:10] = mq
        m.eq_data[e, 10] = 1.0
        self.data.eq_active[e] = 1

    def transfer_configs(self, T_world_est: NDArray, socket_prior: NDArray) -> list[NDArray]:
        """Manipulation-arm joint configurations the insertion will pass through, as the
        robot expects them from its estimate: now (lifted), peg turned upright above the
        lift point, and hovering over the socket's nominal pose."""
        T_obj_tcp = invert(T_world_est) @ table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        T_hover = socket_prior @ peg_pose_in_socket(-self.config.carry_hover) @ T_obj_tcp
        T_up = make_pose(T_hover[:3, :3], 0.5 * (self.T_world_tcp()[:3, 3] + T_hover[:3, 3]))
        T_up[2, 3] = max(self.T_world_tcp()[2, 3], T_hover[2, 3]) + 0.05
        T_mb_w = invert(self.T_world_mbase)
        q = self.data.qpos.copy()
        out = [q[self.ids.manip_qpos[:7]].copy()]
        res = self.manip_ik.solve(T_mb_w @ T_up, q)
        if res.feasible:  # the via point is optional
            q[self.ids.manip_qpos[:7]] = res.q
            out.append(res.q)
        res = self.manip_ik.solve(T_mb_w @ T_hover, q)
        if not res.feasible:  # once more from the home posture (another IK branch)
            q_home = q.copy()
            q_home[self.ids.manip_qpos[:7]] = self.workcell.config.manip_home
            res = self.manip_ik.solve(T_mb_w @ T_hover, q_home)
            out = out[:1]
        if not res.feasible:
            return out[:1]
        out.append(res.q)
        return out

    def carry(self, T_world_est: NDArray, socket_prior: NDArray) -> str:
        """Carry the peg, upright, to the hover pose over the socket's nominal pose (joint-space
        minimum-jerk moves through a via point above the lift point). Open loop on the
        estimate: the insertion controller closes the loop on the perceived poses from there."""
        configs = self.transfer_configs(T_world_est, socket_prior)
        if len(configs) < 2:
            return "carry unreachable: the insertion starts from the lift pose"
        for q in configs[1:]:
            self.follow_manip(q, speed=0.4)
        return "ok"

    # ------------------------------------------------------------------ view scoring
    def tracking_view(self, T_world_est: NDArray, socket_prior: NDArray,
                      standoffs: tuple[float, ...] | None = None) -> dict[str, Any]:
        """After the lift: the first tracking view of the insertion. Of an azimuth x
        elevation grid (aimed between the peg's hover pose and the socket's nominal pose), the
        reachable view, with a collision-free joint path, that sees the most of the peg past
        the hand in the hover configuration (:meth:`transfer_configs`) and of the socket.
        The grid is searched at the camera distances ``standoffs`` (default
        ``config.tracking_standoffs``) in turn: the next distance only when no view found so far
        sees ``min_socket_visibility`` of the socket and ``min_visible_fraction`` of the peg (a
        socket far out on the table can be reachable only from nearer, or visible past the hand
        only from farther). The camera moves there; returns ``{"view": description,
        "socket_visibility": ...}``. Visibility is ray-cast on the simulated scene; the robot
        can compute the same from its own arm model and its estimate of the peg."""
        task = self.config
        standoffs = tuple(task.tracking_standoffs if standoffs is None else standoffs)
        scored: list[ScoredView] = []
        for standoff in standoffs:
            scored += self.score_tracking_views(T_world_est, socket_prior, standoff)
            scored.sort(key=lambda c: -c[0])
            found = self.first_free_view(scored)
            if found is None:
                continue
            path, (_, _, text, sock, peg) = found
            if (sock >= task.min_socket_visibility and peg >= task.min_visible_fraction) \
                    or standoff == standoffs[-1]:
                self.move_sensing(path)
                return {"view": text + (" (via home)" if len(path) == 3 else ""), "socket_visibility": sock}
        return {"view": "no collision-free tracking view (the camera stays)", "socket_visibility": 0.0}

    def score_tracking_views(self, T_world_est: NDArray, socket_prior: NDArray, standoff: float) -> list[ScoredView]:
        """``(score, q_view, text, socket visibility, worst peg visibility)`` of every reachable
        view of the azimuth x elevation grid at camera distance ``standoff`` (two IK branches).
        The simulation state is restored afterwards."""
        ids = self.ids
        q_now, qvel = self.data.qpos.copy(), self.data.qvel.copy()
        T_hand_obj = invert(self.T_world_hand()) @ self.T_world_obj()
        configs = self.transfer_configs(T_world_est, socket_prior)[-1:]  # where the tracked insertion starts
        peg = (socket_prior @ peg_pose_in_socket(-self.config.carry_hover))[:3, 3]
        aim = 0.6 * peg + 0.4 * socket_prior[:3, 3]
        K = self.workcell.wrist_intrinsics()
        scored: list[ScoredView] = []
        q_start_home = q_now.copy()
        q_start_home[ids.sensing_qpos] = self.workcell.config.sensing_home
        for el in (30.0, 45.0, 60.0):
            for az in np.arange(-20.0, 340.0, 30.0):
                e, a = np.radians(el), np.radians(az)
                d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                T_view = self.T_base_world @ look_at(aim + standoff * d, aim)
                # Two IK branches: from the current posture and from home (a different elbow
                # may reach the view without crossing the other arm).
                sols = [r.q for r in (self.camera_ik.solve(T_view, q_now), self.camera_ik.solve(T_view, q_start_home))
                        if r.feasible]
                if len(sols) == 2 and np.abs(sols[0] - sols[1]).max() < 0.05:
                    sols = sols[:1]
                for q_view in sols:
                    self.data.qpos[:] = q_now
                    self.data.qpos[ids.sensing_qpos] = q_view
                    worst = 1.0
                    for q_m in configs:
                        self.pose_arm_with_peg(q_m, T_hand_obj)
                        T_wc = make_pose(self.data.site_xmat[ids.wrist_site].reshape(3, 3),
                                         self.data.site_xpos[ids.wrist_site])
                        vis = self.peg_visibility.compute(self.data, T_wc, K)
                        worst = min(worst, vis.visible_fraction if vis.in_fov else 0.0)
                    # The socket at its nominal pose, seen past the arm in its last configuration.
                    T_true = self.socket.pose(self.data)
                    self.socket.set_pose(self.data, socket_prior)
                    mujoco.mj_kinematics(self.model, self.data)
                    sv = self.socket_visibility.compute(self.data, T_wc, K)
                    self.socket.set_pose(self.data, T_true)
                    sock = sv.visible_fraction if sv.in_fov else 0.0
                    score = min(worst, sock, 0.6) + 0.05 * (worst + sock)  # both well enough in view
                    scored.append((score, q_view, f"azimuth {az:.0f} deg, elevation {el:.0f} deg, "
                                                  f"{standoff * 100:.0f} cm away, worst peg visibility {worst:.2f}, "
                                                  f"socket visibility {sock:.2f}", sock, worst))
        self.data.qpos[:] = q_now
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)
        return scored

    def first_free_view(self, scored: list[ScoredView]) -> tuple[list[NDArray], ScoredView] | None:
        """The first of the (sorted) ``scored`` views the camera can reach without sweeping
        through the other arm, straight in joint space or through its home posture: its joint
        path and entry, or None."""
        q0 = self.data.qpos[self.ids.sensing_qpos].copy()
        q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
        for entry in scored:
            for path in ([q0, entry[1]], [q0, q_home, entry[1]]):
                if all(self.sensing_path_free(a, b) for a, b in zip(path[:-1], path[1:])):
                    return path, entry
        return None

    # ------------------------------------------------------------------ the insertion
    def drive_arms(self, T_base_flange: NDArray, T_base_tcp: NDArray, dt: float, n_substeps: int) -> ArmStep:
        """One insertion control step of ``dt`` seconds: velocity-limited differential IK of the
        sensing flange towards ``T_base_flange`` and of the manipulation TCP towards
        ``T_base_tcp`` (both in the sensing base frame), executed over ``n_substeps`` physics
        steps. A camera motion that would end in contact is not executed (the sensing arm
        holds); the manipulation arm keeps its links off the table and the cell but may come
        close to the socket (the force the peg meets there is reported)."""
        cfg, ids = self.config, self.ids
        rs = self.flange_ik.step_towards(T_base_flange, self.data.qpos, dt, cfg.sensing_max_velocity,
                                         cfg.ik_iterations)
        if rs.contacts:  # safety: the sensing arm does not drive into the other arm, the peg or the cell
            rs.q = self.data.qpos[ids.sensing_qpos].copy()
            rs.reason = "held (the motion would collide)"
        T_mb_b = invert(self.T_world_mbase) @ self.T_world_base
        # the manipulation arm keeps its links off the table and the cell (a low socket otherwise
        # has link 5 pressed on the table and the peg dragged sideways into a jam), but not off the
        # socket: the hand must come within the clearance of its top to seat the peg (the force
        # guard watches that contact)
        rm = self.manip_ik.step_towards(T_mb_b @ T_base_tcp, self.data.qpos, dt, cfg.manip_max_velocity,
                                        cfg.ik_iterations, avoid_collisions=True, may_touch=self.socket.geoms)
        q0s, q0m = self.data.qpos[ids.sensing_qpos].copy(), self.data.qpos[ids.manip_qpos[:7]].copy()
        peak = 0.0
        for i in range(1, n_substeps + 1):
            s = i / n_substeps
            self.data.ctrl[ids.sensing_act] = q0s + s * (rs.q - q0s)
            self.data.ctrl[ids.manip_act[:7]] = q0m + s * (rm.q - q0m)
            mujoco.mj_step(self.model, self.data)
            peak = max(peak, contact_force(self.model, self.data, ids.object_geoms, self.socket.geoms))
        force = float(contact_force(self.model, self.data, ids.object_geoms, self.socket.geoms))
        mujoco.mj_forward(self.model, self.data)
        return ArmStep(rs, rm, peak, force)


def stalled_in_contact(history: list[tuple[float, float]], insertion: float, force: float,
                       config: "PegInHoleConfig") -> bool:
    """Jammed: pressed against the socket (> ``config.jam_force``) without getting deeper by
    ``jam_progress`` for ``jam_steps`` control steps. Appends this step's ``(insertion depth,
    contact force)`` to ``history`` (the episode's, oldest first) and judges its tail."""
    history.append((insertion, force))
    h = history[-config.jam_steps:]
    if len(h) < config.jam_steps:
        return False
    return (all(f > config.jam_force for _, f in h)
            and max(d for d, _ in h) - h[0][0] < config.jam_progress)


def timeout_cause(seat: SeatState, socket_ever_tracked: bool, force: float) -> str:
    """The failure cause of an insertion that ran out of steps: ``"socket out of view"`` (never
    tracked), ``"insertion jam"`` (at the mouth or in the hole, pressed or partly in), else
    ``"timeout"``."""
    if not socket_ever_tracked:
        return "socket out of view"
    near = seat.lateral < 0.01 and -0.01 < seat.insertion < 0.03
    if near and (force > 0.5 or seat.insertion > 0.0):
        return "insertion jam"
    return "timeout"


def _set_free_joint(qpos: NDArray, adr: int, T: NDArray) -> None:
    """Write a free joint's position and (w, x, y, z) quaternion at ``qpos[adr:adr + 7]``."""
    qpos[adr: adr + 3] = T[:3, 3]
    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(T[:3, :3]).ravel())
    qpos[adr + 3: adr + 7] = wxyz


__all__ = ["HandoverPlanner", "ArmStep", "ScoredView", "stalled_in_contact", "timeout_cause"]
