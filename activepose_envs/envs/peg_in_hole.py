"""``ActivePose/PegInHole-v0``: the paper's end-to-end case study (Table V) in simulation.

One episode has two phases.

**1. Estimate** (exactly ``ActivePose/Estimation-v0``, inherited from
:class:`~activepose_envs.envs.estimation.EstimationEnv`): the D-peg lies on the table in a
random resting pose (lying poses only: it must be picked from above; ``placement=
"lying_high_entropy"`` starts the camera at one of the lying poses' high-entropy canonical views
instead, the paper's ambiguous start), the wrist camera views it; actions are ``{"camera_pose", "object_pose", "stop"}``, observations the wrist
RGB-D dict. An estimation agent drives this phase unchanged (wrap the env in
:class:`EstimationPhase` if the agent expects the episode to end at ``stop``).

**Hand-over and grasp** (scripted, inside the ``stop`` step): the manipulation arm plans a
top-down grasp from the *estimated* peg pose (:func:`~activepose_envs.insertion.table_grasp`),
approaches, closes its fingers on the peg with real finger contacts, and once they hold
it switches on the hand-object weld at the relative pose the fingers produced (the
Franka hand's 70 N grip does not slip at insertion forces; soft-contact friction grips
in MuJoCo creep, which would add an artefact the real task does not have), then lifts.
The wrist camera first parks out of the way; after the lift it moves (along a
collision-free joint path) to the view that best sees the peg past the hand and the
socket at the hover pose, and the arm carries the peg upright to that hover pose over the
socket's *nominal* pose (open loop, planned from the estimate; the insertion closes the
loop). The trackers are handed over from the estimate (:mod:`activepose_envs.assembly_tracker`):
a flipped estimate gives a flipped grasp *and* a tracker locked on the flipped pose.

**2. Insert**: each 0.1 s step the action is ``{"camera": (9,), "tcp": (9,)}``: the sensing
flange target (as in the tracking envs) and the manipulation TCP target, both in the
sensing-arm base frame as ``[x, y, z, r6d]``, executed by velocity-limited differential IK
over 50 physics steps (a camera motion that would end in contact is not executed: the
sensing arm holds, ``info["ik"]["camera"]`` says so). Observations: ``agent_pos`` (9, sensing flange), ``environment_state``
(10, tracked peg pose + validity, the tracking envs' convention), ``socket_state`` (10,
tracked socket pose + validity; before the first valid frame, the socket's nominal pose
from the cell layout, ``socket_prior_sigma`` off), ``tcp_pose`` (9), ``force`` (1, the
peg's contact force with the socket, as a wrist F/T sensor reads it). The trackers run on
the wrist camera, or the world camera with ``tracker_camera="world"``.

The episode ends when the peg is seated (success: tip within ``SeatTolerance.depth`` of
the hole floor, aligned, peak contact force below ``SeatTolerance.max_force``), on excessive
force, on pose-loss (more than ``max_invalid`` consecutive invalid peg frames), when the
socket has not been tracked after ``socket_wait_steps``, when the peg is pressed against the
socket without progress for ``jam_steps``, or after ``max_insert_steps``.
``info["failure_cause"]`` names the cause of a failure:
``"wrong grasp pose"`` (the peg sits in the hand more than ``grasp_tol`` off the planned
grasp, or the grasp missed or was unreachable), ``"pose-loss"``, ``"insertion jam"`` (stuck
in contact short of the floor, or excessive force), ``"socket out of view"`` (the socket
was never tracked), ``"timeout"``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..assembly_tracker import BasinConfig, HandoverTracker
from ..camera import validate_image_size
from ..geometry import axis_angle_to_matrix, invert, make_pose, mujoco_cam_to_opencv, pose_to_vec9, vec9_to_pose
from ..grasp import HAND_TO_TCP
from ..insertion import (SOCKET_CENTRE_HEIGHT, ContactConfig, SeatTolerance, SocketFixture, add_socket,
                         contact_force, relative_error, seat_state, table_grasp)
from ..kinematics import ArmIK, IKConfig
from ..objects import Part
from ..objects.library import make_socket, peg_pose_in_socket
from ..placement import PlacementSample, RandomPlacement, StablePoses
from ..spaces import PoseVectorSpace
from ..trajectory import JointTrajectory, follow
from ..visibility import VisibilityConfig, VisibilityModel
from ..workcell import Workcell, WorkcellConfig, compile_workcell
from .estimation import EstimationEnv
from .tracking import TrackerNoise

FAILURE_CAUSES = ("wrong grasp pose", "pose-loss", "insertion jam", "socket out of view", "timeout")


@dataclass(frozen=True)
class PegInHoleConfig:
    """Task settings (metres, degrees, seconds)."""

    #: socket centre region on the table (x0, x1, y0, y1), world frame (partly outside the
    #: world camera's view, see PEG_IN_HOLE_WORKCELL)
    socket_region: tuple[float, float, float, float] = (0.02, 0.22, -0.36, -0.14)
    socket_yaw_deg: tuple[float, float] = (-30.0, 30.0)
    socket_prior_sigma: float = 0.02  # nominal socket position error (m) before it is seen
    clearance: float = 0.001  # per side
    control_hz: float = 10.0
    max_insert_steps: int = 250
    max_invalid: int = 10
    min_visible_fraction: float = 0.3  # peg
    socket_min_visible_fraction: float = 0.2
    sensing_max_velocity: float = 2.0  # rad/s
    manip_max_velocity: float = 1.5  # rad/s
    ik_iterations: int = 3
    pregrasp_height: float = 0.08
    lift_height: float = 0.12
    carry_hover: float = 0.07  # m: the carry ends with the peg tip this far above the nominal hole mouth
    survey_standoff: float = 0.45  # m: the wrist camera's view of peg and socket during the pick
    #: m: camera distances of the first insertion-tracking view, searched in turn (the next only
    #: when the earlier ones give no view that sees enough of both peg and socket); the view
    #: chosen before the carry uses the first only (a poor one sends the carry first)
    tracking_standoffs: tuple[float, ...] = (0.45, 0.38, 0.52)
    #: below this visible fraction of the socket in the camera-first tracking view, the peg is
    #: carried first and the view chosen again (the arm over the pick area may block the others)
    min_socket_visibility: float = 0.3
    grasp_tol: tuple[float, float] = (0.004, 8.0)  # (m, deg): peg in hand vs the planned grasp
    seat: SeatTolerance = field(default_factory=SeatTolerance)
    contact: ContactConfig = field(default_factory=ContactConfig)
    basin: BasinConfig = field(default_factory=BasinConfig)
    #: a 60 mm fixture is found from its nominal pose (socket_prior_sigma off) when in view
    socket_basin: BasinConfig = field(default_factory=lambda: BasinConfig(0.08, 30.0))
    settle_steps: int = 3  # control steps the peg must stay seated
    socket_wait_steps: int = 60  # the socket never tracked by then: "socket out of view"
    jam_steps: int = 30  # pressed this long (> jam_force) without jam_progress deeper: "insertion jam"
    jam_force: float = 5.0  # N
    jam_progress: float = 0.0005  # m

    def __post_init__(self) -> None:
        if not self.tracking_standoffs or any(not (0.0 < d < 1.5) for d in self.tracking_standoffs):
            raise ValueError(f"tracking_standoffs must be one or more camera distances in metres in (0, 1.5), "
                             f"got {self.tracking_standoffs!r}")


#: The workcell of this task: the peg's workspace kept clear of the socket region (y > -0.1),
#: and a world camera mounted closer over the pick area (0.6 m away, like a fixed cell camera
#: over a fixture) so that part of the socket region lies outside its view, as in the paper:
#: the socket's centre is in its image for ~85% of the region, the hover pose above it ~65%.
PEG_IN_HOLE_WORKCELL = WorkcellConfig(workspace=(-0.05, 0.15, -0.06, 0.12), world_cam_eye=(0.40, 0.10, 0.50),
                                      world_cam_target=(0.05, -0.05, 0.0))


@dataclass(frozen=True)
class LyingPlacement(RandomPlacement):
    """Random placement over the peg's lying resting poses (it is picked from above)."""

    max_axis_tilt_deg: float = 20.0

    def __call__(self, env, rng: np.random.Generator) -> PlacementSample:
        stable: StablePoses = env.stable_poses
        lying = np.zeros(len(stable.probs), dtype=bool)
        lying[stable.lying(self.max_axis_tilt_deg)] = True
        p = np.where(lying, stable.probs, 0.0)
        p = p / p.sum()
        i = int(rng.choice(len(p), p=p))
        yaw = rng.uniform(-np.pi, np.pi)
        x0, x1, y0, y1 = env.workcell.config.workspace
        T = make_pose(axis_angle_to_matrix([0, 0, 1], yaw)) @ stable.transforms[i]
        T[:3, 3] += [rng.uniform(x0, x1), rng.uniform(y0, y1), 0.0]
        el = np.radians(rng.uniform(*self.elevation_deg))
        az = np.radians(rng.uniform(*self.azimuth_deg))
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return PlacementSample(T, d, float(rng.uniform(*self.standoff)))


#: ``placement=`` names of PegInHole-v0 (anything else: a Placement instance)
PLACEMENTS = ("lying", "lying_high_entropy")


class PegInHoleEnv(EstimationEnv):
    """Estimate, grasp and insert the D-peg (see the module docstring)."""

    def __init__(self, placement: str | Any = "lying", tracker_camera: str = "wrist",
                 config: PegInHoleConfig | None = None, tracker_noise: TrackerNoise | None = None,
                 workcell_config: WorkcellConfig | None = None, **kwargs):
        if "image_size" in kwargs:  # checked before the socket is built (EstimationEnv checks it again)
            validate_image_size(kwargs["image_size"])
        if tracker_camera not in ("wrist", "world"):
            raise ValueError(f"tracker_camera must be 'wrist' or 'world', got {tracker_camera!r}")
        if "object" in kwargs and kwargs["object"] != "peg":
            raise ValueError("PegInHole-v0 is built around the library 'peg' and its socket; do not pass object=")
        self.task = config or PegInHoleConfig()
        self.socket_part: Part = make_socket(self.task.clearance)
        if isinstance(placement, str) and placement not in PLACEMENTS:
            raise ValueError(f"PegInHole-v0 placement must be one of {PLACEMENTS} (the peg is picked from above, so it "
                             f"lies) or a Placement instance, got {placement!r}")
        if placement == "lying":
            place = LyingPlacement()
        elif placement == "lying_high_entropy":  # the paper's ambiguous start, among the lying poses
            from ..perception.high_entropy import HighEntropyPlacement

            place = HighEntropyPlacement(max_axis_tilt_deg=LyingPlacement.max_axis_tilt_deg, require=None)
        else:
            place = placement
        wc = workcell_config or PEG_IN_HOLE_WORKCELL
        super().__init__(object="peg", placement=place, workcell_config=wc, **kwargs)
        self._init_kwargs.update(placement=placement, tracker_camera=tracker_camera, config=config,
                                 tracker_noise=tracker_noise, workcell_config=workcell_config)
        self._init_kwargs.pop("object", None)
        self.placement_name = placement if isinstance(placement, str) else type(placement).__name__
        self.tracker_camera = tracker_camera
        self.tracker_noise = (tracker_noise or TrackerNoise()) if self.noise else None
        ids = self.workcell.ids
        self.ids = ids
        self.socket = SocketFixture(self.model)
        self.T_world_mbase = self.workcell.T_world_base("manip")
        # The TCP may go below the camera-lens height limit (grasping on the table).
        self.manip_ik = ArmIK(self.workcell, "manip", "tcp", IKConfig(min_camera_height=-1.0),
                              ignore_geoms=set(ids.object_geoms.tolist()))
        self.flange_ik = ArmIK(self.workcell, "sensing", "flange")  # phase-2 camera moves (flange targets)
        vis_cfg = VisibilityConfig()
        self.peg_tracker = HandoverTracker(self.model, VisibilityModel(self.model, self.part.mesh, ids.object_body,
                                                                       vis_cfg),
                                           self.part.symmetry_transforms(), self.tracker_noise,
                                           self.task.min_visible_fraction, self.task.basin)
        self.socket_tracker = HandoverTracker(self.model, VisibilityModel(self.model, self.socket_part.mesh,
                                                                          self.socket.body, vis_cfg),
                                              np.eye(4)[None], self.tracker_noise,
                                              self.task.socket_min_visible_fraction, self.task.socket_basin)
        self.dt = 1.0 / self.task.control_hz
        self.n_substeps = int(round(self.dt / self.model.opt.timestep))
        self._hand_body = int(self.model.site_bodyid[ids.tcp_site])
        self._finger_geoms = np.array([g for g in ids.hand_geoms.tolist()
                                       if self.model.geom_contype[g] or self.model.geom_conaffinity[g]])
        self.insert_observation_space = spaces.Dict({
            "agent_pos": spaces.Box(-np.inf, np.inf, (9,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (10,), np.float64),
            "socket_state": spaces.Box(-np.inf, np.inf, (10,), np.float64),
            "tcp_pose": spaces.Box(-np.inf, np.inf, (9,), np.float64),
            "force": spaces.Box(0.0, np.inf, (1,), np.float64),
        })
        self.insert_action_space = spaces.Dict({"camera": PoseVectorSpace(position_bound=1.5),
                                                "tcp": PoseVectorSpace(position_bound=1.5)})
        self._phase = "estimate"

    def _compile_workcell(self, cfg: WorkcellConfig) -> Workcell:
        return compile_workcell(self.part.mesh, self.part.collision, cfg,
                                customize=lambda spec: add_socket(spec, make_socket(self.task.clearance),
                                                                  self.task.contact))

    # ------------------------------------------------------------------ poses
    @property
    def phase(self) -> str:
        """``"estimate"``, ``"insert"`` or ``"done"``."""
        return self._phase

    def T_world_obj(self) -> NDArray:
        b = self.ids.object_body
        return make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def T_world_tcp(self) -> NDArray:
        s = self.ids.tcp_site
        return make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_hand(self) -> NDArray:
        b = self._hand_body
        return make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def T_base_e(self) -> NDArray:
        s = self.ids.sensing_flange_site
        return self.T_base_world @ make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_tracker_cam(self) -> NDArray:
        if self.tracker_camera == "wrist":
            s = self.ids.wrist_site
            return make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])
        c = self.ids.world_cam
        return mujoco_cam_to_opencv(make_pose(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c]))

    def seat(self):
        """Privileged: the true peg pose relative to the socket (:class:`SeatState`)."""
        return seat_state(invert(self.socket.pose(self.data)) @ self.T_world_obj())

    # ------------------------------------------------------------------ reset
    def _sample_socket(self, rng: np.random.Generator) -> bool:
        """A socket pose where the correct insertion is kinematically feasible."""
        cfg = self.task
        T_true = self.T_world_obj()
        T_tcp = table_grasp(T_true, self.T_world_mbase[:2, 3])
        T_obj_tcp = invert(T_true) @ T_tcp
        x0, x1, y0, y1 = cfg.socket_region
        for _ in range(20):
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
                self._T_world_socket = T_ws
                return True
        return False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        for attempt in range(20):
            obs, info = super().reset(seed=seed if attempt == 0 else None, options=options)
            if self._sample_socket(self.np_random):
                break
        else:
            raise RuntimeError("PegInHole-v0: no socket pose with a feasible insertion in 20 placements")
        rng = self.np_random
        self._track_rng = np.random.default_rng(rng.integers(2**63))
        prior = self._T_world_socket.copy()
        prior[:2, 3] += rng.normal(0, self.task.socket_prior_sigma, 2)
        self._socket_prior = prior
        self._phase = "estimate"
        self._record: dict[str, Any] = {}
        self._peak_force = 0.0
        self._t = 0
        self._invalid_run = 0
        self._seated_run = 0
        self._depth_history: list[tuple[float, float]] = []
        mujoco.mj_forward(self.model, self.data)
        obs = self._observe()  # the socket now in its place
        info = self._info()
        info["phase"] = "estimate"
        info["socket_in_world_view"] = self._socket_in_world_view()
        return obs, info

    def _socket_in_world_view(self) -> bool:
        c = self.ids.world_cam
        T = mujoco_cam_to_opencv(make_pose(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c]))
        vis = self.socket_tracker.visibility.compute(self.data, T, self.world_K)
        return bool(vis.in_fov and vis.visible_fraction >= self.task.socket_min_visible_fraction)

    @property
    def world_K(self):
        return self.workcell.world_intrinsics()

    # ------------------------------------------------------------------ grasp
    def _follow_manip(self, q_goal: NDArray, speed: float = 0.5) -> None:
        ids = self.ids
        traj = JointTrajectory.plan(np.vstack([self.data.qpos[ids.manip_qpos[:7]], q_goal]),
                                    max_velocity=speed * np.array([2.175] * 4 + [2.61] * 3))
        follow(self.model, self.data, traj, ids.manip_qpos[:7], ids.manip_act[:7], None, settle_time=0.2)

    def _set_gripper(self, opening: float, seconds: float) -> None:
        a = self.ids.manip_act[7]
        self.data.ctrl[a] = 255.0 * np.clip(opening / 2.0, 0.0, 0.04) / 0.04
        for _ in range(int(seconds / self.model.opt.timestep)):
            mujoco.mj_step(self.model, self.data)

    def _survey_view(self, T_world_est: NDArray) -> str:
        """Move the wrist camera out of the manipulation arm's way, to a view of the
        estimated peg and the socket's nominal pose. The view looks from the side the
        fingers will face at the insertion (the hand is horizontal there: seen from behind
        it, it would hide the peg), 45 deg up, or the nearest reachable azimuth."""
        from ..geometry import look_at

        ids = self.ids
        T_tcp = table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        T_ins = self._socket_prior @ peg_pose_in_socket(0.0) @ invert(T_world_est) @ T_tcp
        h = T_ins[:2, 2]
        az0 = float(np.arctan2(h[1], h[0])) if np.linalg.norm(h) > 1e-3 else np.pi / 2
        mid = 0.5 * (T_world_est[:3, 3] + self._socket_prior[:3, 3])
        mid[2] = 0.06
        # Azimuths from the far side of the table (x > 0) round to the sensing arm's side
        # (+y): the manipulation arm comes from the near, -y corner and would hide the peg.
        azs = np.radians(np.arange(0.0, 141.0, 20.0))
        azs = azs[np.argsort(np.abs(np.angle(np.exp(1j * (azs - az0)))))]
        for el, a in [(el, a) for a in azs[:4] for el in (45, 60)] + [(55, a) for a in azs[4:]]:
            e = np.radians(el)
            d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            res = self.ik.solve(self.T_base_world @ look_at(mid + self.task.survey_standoff * d, mid), self.data.qpos)
            if res.feasible:
                traj = JointTrajectory.plan(np.vstack([self.data.qpos[ids.sensing_qpos], res.q]))
                follow(self.model, self.data, traj, ids.sensing_qpos, ids.sensing_act, None, settle_time=0.2)
                return f"ok (azimuth {np.degrees(a):.0f} deg, elevation {el} deg)"
        return "no feasible survey view (the camera stays)"

    def _transfer_configs(self, T_world_est: NDArray) -> list[NDArray]:
        """Manipulation-arm joint configurations the insertion will pass through, as the
        robot expects them from its estimate: now (lifted), peg turned upright above the
        lift point, and hovering over the socket's nominal pose."""
        T_obj_tcp = invert(T_world_est) @ table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        T_hover = self._socket_prior @ peg_pose_in_socket(-self.task.carry_hover) @ T_obj_tcp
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

    def _carry(self, T_world_est: NDArray) -> str:
        """Carry the peg, upright, to the hover pose over the socket's nominal pose (joint-space
        minimum-jerk moves through a via point above the lift point). Open loop on the
        estimate: the insertion controller closes the loop on the perceived poses from there."""
        configs = self._transfer_configs(T_world_est)
        if len(configs) < 2:
            return "carry unreachable: the insertion starts from the lift pose"
        for q in configs[1:]:
            self._follow_manip(q, speed=0.4)
        return "ok"

    def _pose_arm_with_peg(self, q_manip: NDArray, T_hand_obj: NDArray) -> None:
        """Kinematics only: the manipulation arm at ``q_manip`` with the peg in its hand."""
        ids = self.ids
        self.data.qpos[ids.manip_qpos[:7]] = q_manip
        mujoco.mj_kinematics(self.model, self.data)
        T = self.T_world_hand() @ T_hand_obj
        a = ids.object_qpos
        self.data.qpos[a: a + 3] = T[:3, 3]
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(T[:3, :3]).ravel())
        self.data.qpos[a + 3: a + 7] = wxyz
        mujoco.mj_kinematics(self.model, self.data)

    def _tracking_view(self, T_world_est: NDArray, standoffs: tuple[float, ...] | None = None) -> dict[str, Any]:
        """After the lift: the first tracking view of the insertion. Of an azimuth x
        elevation grid (aimed between the peg's hover pose and the socket's nominal pose), the
        reachable view, with a collision-free joint path, that sees the most of the peg past
        the hand in the hover configuration (:meth:`_transfer_configs`) and of the socket.
        The grid is searched at the camera distances ``standoffs`` (default
        ``tracking_standoffs``) in turn: the next distance only when no view found so far sees
        ``min_socket_visibility`` of the socket and ``min_visible_fraction`` of the peg (a socket
        far out on the table can be reachable only from nearer, or visible past the hand only
        from farther). Visibility is ray-cast on the simulated scene; the robot can compute the
        same from its own arm model and its estimate of the peg."""
        task = self.task
        standoffs = tuple(task.tracking_standoffs if standoffs is None else standoffs)
        scored: list[tuple[float, Any, str, float, float]] = []
        for standoff in standoffs:
            scored += self._score_tracking_views(T_world_est, standoff)
            scored.sort(key=lambda c: -c[0])
            found = self._first_free_view(scored)
            if found is None:
                continue
            path, (_, _, text, sock, peg) = found
            if (sock >= task.min_socket_visibility and peg >= task.min_visible_fraction) \
                    or standoff == standoffs[-1]:
                self._move_sensing(path)
                return {"view": text + (" (via home)" if len(path) == 3 else ""), "socket_visibility": sock}
        return {"view": "no collision-free tracking view (the camera stays)", "socket_visibility": 0.0}

    def _score_tracking_views(self, T_world_est: NDArray, standoff: float) -> list[tuple[float, Any, str, float, float]]:
        """``(score, q_view, text, socket visibility, worst peg visibility)`` of every reachable
        view of the azimuth x elevation grid at camera distance ``standoff`` (two IK branches)."""
        from ..geometry import look_at

        ids = self.ids
        q_now, qvel = self.data.qpos.copy(), self.data.qvel.copy()
        T_hand_obj = invert(self.T_world_hand()) @ self.T_world_obj()
        configs = self._transfer_configs(T_world_est)[-1:]  # where the tracked insertion starts
        peg = (self._socket_prior @ peg_pose_in_socket(-self.task.carry_hover))[:3, 3]
        aim = 0.6 * peg + 0.4 * self._socket_prior[:3, 3]
        K = self.workcell.wrist_intrinsics()
        scored: list[tuple[float, Any, str, float, float]] = []
        q_start_home = q_now.copy()
        q_start_home[ids.sensing_qpos] = self.workcell.config.sensing_home
        for el in (30.0, 45.0, 60.0):
            for az in np.arange(-20.0, 340.0, 30.0):
                e, a = np.radians(el), np.radians(az)
                d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                T_view = self.T_base_world @ look_at(aim + standoff * d, aim)
                # Two IK branches: from the current posture and from home (a different elbow
                # may reach the view without crossing the other arm).
                sols = [r.q for r in (self.ik.solve(T_view, q_now), self.ik.solve(T_view, q_start_home)) if r.feasible]
                if len(sols) == 2 and np.abs(sols[0] - sols[1]).max() < 0.05:
                    sols = sols[:1]
                for q_view in sols:
                    self.data.qpos[:] = q_now
                    self.data.qpos[ids.sensing_qpos] = q_view
                    worst = 1.0
                    for q_m in configs:
                        self._pose_arm_with_peg(q_m, T_hand_obj)
                        T_wc = make_pose(self.data.site_xmat[ids.wrist_site].reshape(3, 3),
                                         self.data.site_xpos[ids.wrist_site])
                        vis = self.peg_tracker.visibility.compute(self.data, T_wc, K)
                        worst = min(worst, vis.visible_fraction if vis.in_fov else 0.0)
                    # The socket at its nominal pose, seen past the arm in its last configuration.
                    T_true = self.socket.pose(self.data)
                    self.socket.set_pose(self.data, self._socket_prior)
                    mujoco.mj_kinematics(self.model, self.data)
                    sv = self.socket_tracker.visibility.compute(self.data, T_wc, K)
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

    def _first_free_view(self, scored: list) -> tuple[list[NDArray], tuple] | None:
        """The first of the (sorted) ``scored`` views the camera can reach without sweeping
        through the other arm, straight in joint space or through its home posture: its joint
        path and entry, or None."""
        q0 = self.data.qpos[self.ids.sensing_qpos].copy()
        q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
        for entry in scored:
            for path in ([q0, entry[1]], [q0, q_home, entry[1]]):
                if all(self._sensing_path_free(a, b) for a, b in zip(path[:-1], path[1:])):
                    return path, entry
        return None

    def _move_sensing(self, path: list[NDArray]) -> None:
        """Move the sensing arm along joint-space waypoints (minimum-jerk, then settle)."""
        traj = JointTrajectory.plan(np.vstack(path))
        follow(self.model, self.data, traj, self.ids.sensing_qpos, self.ids.sensing_act, None, settle_time=0.2)

    def _sensing_path_free(self, q0: NDArray, q1: NDArray, n: int = 12) -> bool:
        return self._arm_path_free("sensing", q0, q1, n)

    def _arm_path_free(self, arm_name: str, q0: NDArray, q1: NDArray, n: int = 12) -> bool:
        """Whether an arm's straight joint path ``q0 -> q1`` stays clear of the rest of the
        cell (checked on a scratch copy of the state; the held peg moves with the hand)."""
        if not hasattr(self, "_scratch"):
            self._scratch = mujoco.MjData(self.model)
        d = self._scratch
        arm = self.ik.arm_geoms if arm_name == "sensing" else self.manip_ik.arm_geoms
        adr = self.ids.sensing_qpos if arm_name == "sensing" else self.ids.manip_qpos[:7]
        ignore = set(self.ids.object_geoms.tolist()) if arm_name == "manip" else set()
        T_hand_obj = invert(self.T_world_hand()) @ self.T_world_obj()
        q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
        for s in np.linspace(0.0, 1.0, n)[1:]:
            d.qpos[:] = self.data.qpos
            d.qpos[adr] = q0 + s * (q1 - q0)
            if arm_name == "manip":
                mujoco.mj_kinematics(self.model, d)
                b = self._hand_body
                T = make_pose(d.xmat[b].reshape(3, 3), d.xpos[b]) @ T_hand_obj
                a = self.ids.object_qpos
                d.qpos[a: a + 3] = T[:3, 3]
                wxyz = np.zeros(4)
                mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(T[:3, :3]).ravel())
                d.qpos[a + 3: a + 7] = wxyz
            d.mocap_pos[:], d.mocap_quat[:] = self.data.mocap_pos, self.data.mocap_quat
            d.eq_active[:] = self.data.eq_active
            mujoco.mj_forward(self.model, d)
            for i in range(d.ncon):
                c = d.contact[i]
                g1, g2 = int(c.geom1), int(c.geom2)
                if g1 in ignore or g2 in ignore:
                    continue
                if ((g1 in arm) != (g2 in arm)) and c.dist < 0.0:
                    return False
        return True

    def _grasp(self, T_base_obj_est: NDArray) -> dict[str, Any]:
        """Pick the peg from its estimated pose (see the module docstring)."""
        cfg, ids = self.task, self.ids
        T_world_est = self.T_world_base @ T_base_obj_est
        rec: dict[str, Any] = {"ok": False}
        try:
            T_tcp = table_grasp(T_world_est, self.T_world_mbase[:2, 3])
        except ValueError as e:
            rec["reason"] = f"no grasp: {e}"
            return rec
        T_mb_w = invert(self.T_world_mbase)
        q = self.data.qpos.copy()
        path = []
        for dz in (cfg.pregrasp_height, 0.0):
            T = T_tcp.copy()
            T[2, 3] += dz
            res = self.manip_ik.solve(T_mb_w @ T, q)
            if not res.feasible:
                rec["reason"] = f"grasp unreachable ({res.reason})"
                return rec
            q[ids.manip_qpos[:7]] = res.q
            path.append(res.q)
        self._set_gripper(0.08, 0.2)
        self._follow_manip(path[0])
        self._follow_manip(path[1], speed=0.15)
        self._set_gripper(0.0, 0.8)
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
        T_hand_obj = invert(self.T_world_hand()) @ T_w_obj
        e = ids.grasp_weld
        m = self.model
        m.eq_data[e, 0:3] = 0.0
        m.eq_data[e, 3:6] = T_hand_obj[:3, 3]
        mq = np.zeros(4)
        mujoco.mju_mat2Quat(mq, np.ascontiguousarray(T_hand_obj[:3, :3]).ravel())
        m.eq_data[e, 6:10] = mq
        m.eq_data[e, 10] = 1.0
        self.data.eq_active[e] = 1
        T = T_tcp.copy()
        T[2, 3] += cfg.lift_height
        res = self.manip_ik.solve(T_mb_w @ T, self.data.qpos)
        if res.feasible:
            self._follow_manip(res.q, speed=0.3)
        else:
            rec["lift_ik"] = f"{res.reason} {res.contacts}"
        rec["lifted_mm"] = float((self.T_world_obj()[2, 3] - T_w_obj[2, 3]) * 1e3)
        rec["ok"] = rec["lifted_mm"] > 0.5 * cfg.lift_height * 1e3
        if not rec["ok"]:
            rec["reason"] = "the peg did not come up with the hand"
        rec["wrong_pose"] = bool(dt > cfg.grasp_tol[0] or dr > cfg.grasp_tol[1])
        return rec

    # ------------------------------------------------------------------ phase 2
    def _track_both(self) -> tuple[Any, Any]:
        T_wc = self.T_world_tracker_cam()
        K = self.workcell.wrist_intrinsics() if self.tracker_camera == "wrist" else self.world_K
        return (self.peg_tracker.track(self.data, T_wc, K, self._track_rng),
                self.socket_tracker.track(self.data, T_wc, K, self._track_rng))

    def _insert_obs(self, peg, sock) -> dict[str, NDArray]:
        Tb = self.T_base_world
        return {
            "agent_pos": pose_to_vec9(self.T_base_e()),
            "environment_state": np.concatenate([pose_to_vec9(Tb @ peg.pose), [float(peg.valid)]]),
            "socket_state": np.concatenate([pose_to_vec9(Tb @ sock.pose), [float(sock.valid)]]),
            "tcp_pose": pose_to_vec9(Tb @ self.T_world_tcp()),
            "force": np.array([self._last_force]),
        }

    def _start_insertion(self, T_base_est: NDArray) -> tuple[dict, dict]:
        # The trackers start from the estimate as it was handed over (before the pick moves the peg).
        self._record["tracker"] = self.peg_tracker.handover(self.T_world_base @ T_base_est, self.T_world_obj())
        self._record["survey_view"] = self._survey_view(self.T_world_base @ T_base_est)
        grasp = self._grasp(T_base_est)
        self._record["grasp"] = grasp
        if grasp["ok"]:
            T_world_est = self.T_world_base @ T_base_est
            if self.tracker_camera == "wrist":
                # Camera first (the manipulation arm is still over the pick area), carry second.
                # Carry first and choose the view after it if the carry would sweep through the
                # sensing arm, or if the camera-first view sees too little of the socket (the
                # views that would see it can be blocked by the arm still over the pick area);
                # the camera waits where it was, or at home if the carry would hit it there.
                q_keep = self.data.qpos[self.ids.sensing_qpos].copy()
                # before the carry: the nominal distance only (the hover configuration it predicts
                # visibility for is not reached yet; a poor view sends the carry first instead)
                view = self._tracking_view(T_world_est, self.task.tracking_standoffs[:1])
                q_first = self.data.qpos[self.ids.sensing_qpos].copy()
                configs = self._transfer_configs(T_world_est)

                def carry_free() -> bool:
                    return len(configs) >= 2 and all(self._arm_path_free("manip", a, b)
                                                     for a, b in zip(configs[:-1], configs[1:]))

                socket_poor = view["socket_visibility"] < self.task.min_socket_visibility
                was_free = carry_free()
                if was_free and not socket_poor:
                    self._record["carry"] = self._carry(T_world_est)
                else:
                    self._move_sensing([q_first, q_keep])
                    blocked = was_free and not carry_free()  # the camera's start posture is in the carry's way
                    if blocked:
                        q_home = np.asarray(self.workcell.config.sensing_home, dtype=float)
                        if self._sensing_path_free(q_keep, q_home):
                            self._move_sensing([q_keep, q_home])  # park the camera at home for the carry
                            blocked = not carry_free()
                            if blocked:
                                self._move_sensing([q_home, q_keep])
                    if blocked:  # nowhere for the camera to wait: camera first, as before
                        self._move_sensing([q_keep, q_first])
                        self._record["carry"] = self._carry(T_world_est)
                    else:
                        self._record["carry"] = self._carry(T_world_est)
                        first = view
                        view = self._tracking_view(T_world_est)
                        view["order"] = ("carry first" if not was_free else
                                         f"carry first (the camera-first view saw {first['socket_visibility']:.2f} "
                                         "of the socket)")
                self._record["tracking_view"] = view
            else:
                self._record["carry"] = self._carry(T_world_est)
        self.socket_tracker.handover(self._socket_prior, self._T_world_socket)
        self.socket_tracker.last = self._socket_prior.copy()
        self._last_force = 0.0
        peg, sock = self._track_both()
        self._phase = "insert"
        return self._insert_obs(peg, sock), {"peg": peg, "socket": sock}

    def _finish(self, info: dict, cause: str | None) -> None:
        grasp = self._record.get("grasp", {})
        if cause is not None and (not grasp.get("ok", False) or grasp.get("wrong_pose", False)):
            info["insertion_outcome"] = cause
            cause = "wrong grasp pose"  # the root cause: everything after it was doomed
        info["failure_cause"] = cause
        info["is_success"] = cause is None
        self._phase = "done"

    def _episode_info(self) -> dict[str, Any]:
        s = self.seat()
        return {"phase": self._phase, "t": self._t, "peak_force": self._peak_force,
                "seat": {"insertion_mm": s.insertion * 1e3, "lateral_mm": s.lateral * 1e3,
                         "tilt_deg": s.tilt_deg, "yaw_deg": s.yaw_deg},
                "estimation": self._record.get("estimation"), "grasp": self._record.get("grasp"),
                "tracker": self._record.get("tracker"), "tracking_view": self._record.get("tracking_view"),
                "socket_ever_tracked": bool(self.socket_tracker.ever_valid),
                "privileged": {"T_base_obj": self.T_base_obj_true(),
                               "T_base_socket": self.T_base_world @ self.socket.pose(self.data)}}

    def step(self, action):
        if self._phase == "estimate":
            return self._step_estimate(action)
        if self._phase == "insert":
            return self._step_insert(action)
        raise RuntimeError("the episode is over; call reset()")

    def _step_estimate(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if not (terminated or truncated):
            info["phase"] = "estimate"
            return obs, reward, False, False, info
        T_est = vec9_to_pose(np.asarray(action["object_pose"], dtype=float).reshape(-1), strict=True)
        self._record["estimation"] = {"is_success": bool(info["is_success"]), **info["pose_error"],
                                      "nbv_count": int(info["nbv_count"])}
        obs2, _ = self._start_insertion(T_est)
        info2 = self._episode_info()
        info2["ik"], info2["moved"] = info["ik"], info["moved"]
        grasp = self._record["grasp"]
        if not grasp["ok"]:
            self._finish(info2, "wrong grasp pose")
            return obs2, 0.0, True, False, info2
        info2["is_success"] = False
        return obs2, 0.0, False, False, info2

    def _validate_insert_action(self, action) -> tuple[NDArray, NDArray]:
        if not isinstance(action, dict) or not {"camera", "tcp"} <= set(action):
            raise ValueError("in the insert phase the action is a dict {'camera': (9,) sensing flange target, "
                             "'tcp': (9,) manipulation TCP target}, both [x, y, z, r6d] in the sensing base frame")
        out = []
        for k in ("camera", "tcp"):
            try:
                out.append(vec9_to_pose(np.asarray(action[k], dtype=float).reshape(-1), strict=True))
            except ValueError as e:
                raise ValueError(f"action[{k!r}] ([x, y, z, r6d] in the sensing base frame): {e}") from None
        return out[0], out[1]

    def _step_insert(self, action):
        T_be_target, T_bt_target = self._validate_insert_action(action)
        cfg, ids = self.task, self.ids
        rs = self.flange_ik.step_towards(T_be_target, self.data.qpos, self.dt, cfg.sensing_max_velocity,
                                         cfg.ik_iterations)
        if rs.contacts:  # safety: the sensing arm does not drive into the other arm, the peg or the cell
            rs.q = self.data.qpos[ids.sensing_qpos].copy()
            rs.reason = "held (the motion would collide)"
        T_mb_b = invert(self.T_world_mbase) @ self.T_world_base
        # the manipulation arm keeps its links off the table and the cell (a low socket otherwise
        # has link 5 pressed on the table and the peg dragged sideways into a jam), but not off the
        # socket: the hand must come within the clearance of its top to seat the peg (the force
        # guard below watches that contact)
        rm = self.manip_ik.step_towards(T_mb_b @ T_bt_target, self.data.qpos, self.dt, cfg.manip_max_velocity,
                                        cfg.ik_iterations, avoid_collisions=True, may_touch=self.socket.geoms)
        q0s, q0m = self.data.qpos[ids.sensing_qpos].copy(), self.data.qpos[ids.manip_qpos[:7]].copy()
        force = 0.0
        for i in range(1, self.n_substeps + 1):
            s = i / self.n_substeps
            self.data.ctrl[ids.sensing_act] = q0s + s * (rs.q - q0s)
            self.data.ctrl[ids.manip_act[:7]] = q0m + s * (rm.q - q0m)
            mujoco.mj_step(self.model, self.data)
            f = contact_force(self.model, self.data, ids.object_geoms, self.socket.geoms)
            force = max(force, f)
        self._last_force = float(contact_force(self.model, self.data, ids.object_geoms, self.socket.geoms))
        self._peak_force = max(self._peak_force, force)
        self._t += 1
        mujoco.mj_forward(self.model, self.data)
        peg, sock = self._track_both()
        self._invalid_run = 0 if peg.valid else self._invalid_run + 1
        obs = self._insert_obs(peg, sock)
        seat = self.seat()
        self._seated_run = self._seated_run + 1 if seat.seated(cfg.seat) else 0
        cause: str | None = "running"
        if self._peak_force > cfg.seat.max_force:
            cause = "insertion jam"
        elif self._seated_run >= cfg.settle_steps:
            cause = None
        elif self._invalid_run > cfg.max_invalid:
            cause = "pose-loss"
        elif not self.socket_tracker.ever_valid and self._t >= cfg.socket_wait_steps:
            cause = "socket out of view"
        elif self._stalled_in_contact(seat):
            cause = "insertion jam"
        elif self._t >= cfg.max_insert_steps:
            cause = self._timeout_cause(seat)
        info = self._episode_info()
        info.update(pose_valid=peg.valid, socket_valid=sock.valid, force=self._last_force,
                    visible_fraction=peg.visible_fraction,
                    ik={"camera": rs.reason, "tcp": rm.reason})
        terminated = cause != "running"
        if terminated:
            self._finish(info, cause)
        else:
            info["is_success"] = False
        return obs, (1.0 if info["is_success"] else 0.0), terminated, False, info

    def _stalled_in_contact(self, seat) -> bool:
        """Jammed: pressed against the socket (> ``jam_force``) without getting deeper by
        ``jam_progress`` for ``jam_steps`` control steps."""
        cfg = self.task
        self._depth_history.append((seat.insertion, self._last_force))
        h = self._depth_history[-cfg.jam_steps:]
        if len(h) < cfg.jam_steps:
            return False
        return (all(f > cfg.jam_force for _, f in h)
                and max(d for d, _ in h) - h[0][0] < cfg.jam_progress)

    def _timeout_cause(self, seat) -> str:
        if not self.socket_tracker.ever_valid:
            return "socket out of view"
        near = seat.lateral < 0.01 and -0.01 < seat.insertion < 0.03
        if near and (self._last_force > 0.5 or seat.insertion > 0.0):
            return "insertion jam"
        return "timeout"

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        c = self.workcell.config.world_intrinsics
        return self.renderer.render(self.data, self.ids.world_cam, c.width, c.height, rgb=True, depth=False).rgb

    def __getstate__(self):
        return {"kwargs": self._init_kwargs}

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])


class EstimationPhase(gym.Wrapper):
    """Presents phase 1 of ``PegInHole-v0`` with ``Estimation-v0`` semantics: the episode
    "terminates" at the hand-over, so an estimation agent that loops until termination
    drives it unchanged. The phase-2 observation and info are kept in ``handover``."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.handover: tuple[dict, dict, bool] | None = None

    def reset(self, **kwargs):
        self.handover = None
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.env.unwrapped.phase != "estimate":
            self.handover = (obs, info, bool(terminated))
            est = info.get("estimation") or {}
            return obs, reward, True, False, {**info, "is_success": bool(est.get("is_success", False))}
        return obs, reward, terminated, truncated, info


__all__ = ["PegInHoleEnv", "PegInHoleConfig", "PEG_IN_HOLE_WORKCELL", "LyingPlacement", "EstimationPhase", "FAILURE_CAUSES"]
