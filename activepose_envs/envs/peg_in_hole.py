"""``ActivePose/PegInHole-v0``: the paper's end-to-end case study (Table V) in simulation.

One episode has two phases; ``obs["phase"]`` says which (0 estimate, 1 insert, 2 done).

**1. Estimate** (exactly ``ActivePose/Estimation-v0``, inherited from
:class:`~activepose_envs.envs.estimation.EstimationEnv`): the D-peg lies on the table in a
random resting pose (lying poses only: it must be picked from above; ``placement=
"lying_high_entropy"`` starts the camera at one of the lying poses' high-entropy canonical views
instead, the paper's ambiguous start), the wrist camera views it; the action's
``camera_pose``, ``object_pose``, ``stop`` (and optional ``ambiguous``) drive it as in
``Estimation-v0``. An estimation agent drives this phase unchanged (wrap the env in
:class:`EstimationPhase` if the agent expects the episode to end at ``stop``).

**Hand-over and grasp** (scripted, inside the ``stop`` step, by
:class:`~activepose_envs.handover.HandoverPlanner`): the manipulation arm plans a top-down
grasp from the *estimated* peg pose (:func:`~activepose_envs.insertion.table_grasp`),
approaches, closes its fingers on the peg with real finger contacts, and once they hold
it switches on the hand-object weld at the relative pose the fingers produced (the
Franka hand's 70 N grip does not slip at insertion forces; soft-contact friction grips
in MuJoCo creep, which would add an artefact the real task does not have), then lifts.
The wrist camera first moves out of the way to a survey view of the peg and the socket (along
a clear joint path, straight or through its home posture; where the grasp's or the lift's IK
still ends on it, it is parked at home first); after the lift it moves (along a
collision-free joint path) to the view that best sees the peg past the hand and the
socket at the hover pose, and the arm carries the peg upright to that hover pose over the
socket's *nominal* pose (open loop, planned from the estimate; the insertion closes the
loop). The trackers are handed over from the estimate (:mod:`activepose_envs.assembly_tracker`):
a flipped estimate gives a flipped grasp *and* a tracker locked on the flipped pose.

**2. Insert**: each 0.1 s step the action's ``camera`` (9,) and ``tcp`` (9,) are the sensing
flange target (as in the tracking envs) and the manipulation TCP target, both in the
sensing-arm base frame as ``[x, y, z, r6d]``, executed by velocity-limited differential IK
over 50 physics steps (a camera motion that would end in contact is not executed: the
sensing arm holds, ``info["ik"]["camera"]`` says so). The trackers run on the wrist camera,
or the world camera with ``tracker_camera="world"``.

**Spaces** (fixed for the whole episode). The action space is one ``Dict`` of both phases'
keys (``camera_pose``, ``object_pose``, ``stop``, ``ambiguous``; ``camera``, ``tcp``): a step
reads the current phase's keys and ignores the others, so a dict of only that phase's keys
works too (a missing key of the current phase, or a NaN / non-orthonormal pose, is an error
that says so). The observation is one ``Dict``:

* ``phase``: 0 estimate, 1 insert, 2 done (the step that ended the episode);
* the wrist camera's ``rgb``, ``depth``, ``mask``, ``intrinsics``, ``camera_pose``,
  ``joint_pos``, ``nbv_remaining`` (``Estimation-v0``'s): live in the estimate phase. In the
  insert and done phases ``camera_pose``, ``joint_pos``, ``intrinsics`` stay live and
  ``nbv_remaining`` keeps its value at the hand-over; ``rgb``, ``depth`` and ``mask`` are
  zeros there (``phase`` tells them apart from a real view) unless ``insert_wrist_images=True``
  renders them live every step. Rendering them costs ~100 ms per step at 640x480 (EGL on
  Mesa llvmpipe, 2 cores) on top of the ~30 ms an insert step takes without them, i.e. +75-85 %
  on a whole episode; the insertion's trackers and controllers do not read them;
* ``agent_pos`` (9, the sensing flange ``T_base_e``), ``tcp_pose`` (9, the manipulation TCP),
  both live in every phase; ``environment_state`` (10, tracked peg pose + validity, the
  tracking envs' convention; in the estimate phase no peg is tracked yet: the identity pose,
  validity 0), ``socket_state`` (10, tracked socket pose + validity; until the first valid
  frame, and throughout the estimate phase, the socket's nominal pose from the cell layout,
  ``socket_prior_sigma`` off, validity 0), ``force`` (1, the peg's contact force with the
  socket, as a wrist F/T sensor reads it; 0 in the estimate phase).

All poses are in the sensing-arm base frame.

The episode ends when the peg is seated (success: tip within ``SeatTolerance.depth`` of
the hole floor, aligned, peak contact force below ``SeatTolerance.max_force``), on excessive
force, on pose-loss (more than ``max_invalid`` consecutive invalid peg frames), when the
socket has not been tracked after ``socket_wait_steps``, when the peg is pressed against the
socket without progress for ``jam_steps``, or after ``max_insert_steps``.
``info["failure_cause"]`` names the cause of a failure:
``"wrong grasp pose"`` (the peg sits in the hand more than ``grasp_tol`` off the planned
grasp, or the grasp missed or was unreachable), ``"pose-loss"``, ``"insertion jam"`` (stuck
in contact short of the floor, or excessive force), ``"socket out of view"`` (the socket
was never tracked), ``"timeout"``. A step after the episode ended returns its last
observation again (``terminated=True``, reward 0, the action ignored); ``reset()`` starts the
next one. The env pickles mid-episode (the copy continues the same episode).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..assembly_tracker import BasinConfig, HandoverTracker, TrackResult
from ..camera import validate_image_size
from ..geometry import axis_angle_to_matrix, invert, make_pose, mujoco_cam_to_opencv, pose_to_vec9, vec9_to_pose
from ..handover import HandoverPlanner, stalled_in_contact, timeout_cause
from ..insertion import ContactConfig, SeatState, SeatTolerance, SocketFixture, add_socket, seat_state
from ..kinematics import ArmIK, IKConfig
from ..objects import Part, StablePoses
from ..objects.library import make_socket
from ..placement import PlacementSample, RandomPlacement
from ..spaces import PoseVectorSpace
from ..tracker_noise import TrackerNoise
from ..visibility import VisibilityConfig, VisibilityModel
from ..workcell import Workcell, WorkcellConfig, compile_workcell
from .estimation import EstimationEnv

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
    #: samples the survey view's sampled camera routes may draw over all its candidate views together
    #: (each at most ``handover.ROUTE_SAMPLES``): a camera boxed in everywhere stays within seconds
    survey_sample_budget: int = 1200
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
        if self.survey_sample_budget < 0:
            raise ValueError(f"survey_sample_budget must be >= 0 samples (0: straight or via-home routes only), "
                             f"got {self.survey_sample_budget}")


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


#: ``obs["phase"]`` values, by :attr:`PegInHoleEnv.phase` name.
PHASES = {"estimate": 0, "insert": 1, "done": 2}
#: The action keys each phase reads (the action space holds all of them).
ESTIMATE_ACTION_KEYS = ("camera_pose", "object_pose", "stop", "ambiguous")
INSERT_ACTION_KEYS = ("camera", "tcp")
#: The observation keys of the wrist images (rendered live, or zeros, in the insert phase).
WRIST_IMAGE_KEYS = ("rgb", "depth", "mask")


class PegInHoleEnv(EstimationEnv):
    """Estimate, grasp and insert the D-peg (see the module docstring).

    A thin env: the scripted hand-over (grasp, path checks, view scoring, carry) and the
    insertion's arm motion are :class:`~activepose_envs.handover.HandoverPlanner`'s
    (``self.planner``); the env keeps the episode (phases, trackers, termination, spaces).
    """

    def __init__(self, placement: str | Any = "lying", tracker_camera: str = "wrist",
                 config: PegInHoleConfig | None = None, tracker_noise: TrackerNoise | None = None,
                 workcell_config: WorkcellConfig | None = None, insert_wrist_images: bool = False, **kwargs):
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
            from ..placement import HighEntropyPlacement

            place = HighEntropyPlacement(max_axis_tilt_deg=LyingPlacement.max_axis_tilt_deg, require=None)
        else:
            place = placement
        wc = workcell_config or PEG_IN_HOLE_WORKCELL
        super().__init__(object="peg", placement=place, workcell_config=wc, **kwargs)
        self._init_kwargs.update(placement=placement, tracker_camera=tracker_camera, config=config,
                                 tracker_noise=tracker_noise, workcell_config=workcell_config,
                                 insert_wrist_images=insert_wrist_images)
        #: whether the insert phase renders the wrist images (else zeros; see the module docstring)
        self.insert_wrist_images = bool(insert_wrist_images)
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
        self.planner = HandoverPlanner(self.workcell, self.data, self.ik, self.flange_ik, self.manip_ik, self.socket,
                                       self.peg_tracker.visibility, self.socket_tracker.visibility, self.task)
        self.dt = 1.0 / self.task.control_hz
        self.n_substeps = int(round(self.dt / self.model.opt.timestep))
        #: the estimate phase's observation space (``Estimation-v0``'s) and action keys
        self.estimate_observation_space = self.observation_space
        est_action = self.action_space
        self.observation_space = spaces.Dict({
            **self.estimate_observation_space.spaces,
            "agent_pos": spaces.Box(-np.inf, np.inf, (9,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (10,), np.float64),
            "socket_state": spaces.Box(-np.inf, np.inf, (10,), np.float64),
            "tcp_pose": spaces.Box(-np.inf, np.inf, (9,), np.float64),
            "force": spaces.Box(0.0, np.inf, (1,), np.float64),
            "phase": spaces.Discrete(len(PHASES)),
        })
        self.action_space = spaces.Dict({**est_action.spaces,
                                         "camera": PoseVectorSpace(position_bound=1.5),
                                         "tcp": PoseVectorSpace(position_bound=1.5)})
        self._phase = "estimate"
        self._episode_started = False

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
        """Privileged: the true peg pose (world frame)."""
        return self.planner.T_world_obj()

    def T_world_tcp(self) -> NDArray:
        return self.planner.T_world_tcp()

    def T_world_hand(self) -> NDArray:
        return self.planner.T_world_hand()

    def T_base_e(self) -> NDArray:
        """The sensing flange in the sensing base frame."""
        s = self.ids.sensing_flange_site
        return self.T_base_world @ make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_tracker_cam(self) -> NDArray:
        """The tracking camera (wrist or world, OpenCV axes) in the world frame."""
        if self.tracker_camera == "wrist":
            s = self.ids.wrist_site
            return make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])
        c = self.ids.world_cam
        return mujoco_cam_to_opencv(make_pose(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c]))

    def seat(self) -> SeatState:
        """Privileged: the true peg pose relative to the socket (:class:`SeatState`)."""
        return seat_state(invert(self.socket.pose(self.data)) @ self.T_world_obj())

    @property
    def world_K(self):
        return self.workcell.world_intrinsics()

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        for attempt in range(20):
            obs, info = super().reset(seed=seed if attempt == 0 else None, options=options)
            T_ws = self.planner.sample_socket(self.np_random)
            if T_ws is not None:
                self._T_world_socket = T_ws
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
        self._last_force = 0.0
        self._t = 0
        self._invalid_run = 0
        self._seated_run = 0
        self._depth_history: list[tuple[float, float]] = []
        self._final: tuple[dict, dict] | None = None
        self._episode_started = True
        mujoco.mj_forward(self.model, self.data)
        wrist = self._observe()  # the socket now in its place
        info = self._info()
        info["phase"] = "estimate"
        info["socket_in_world_view"] = self._socket_in_world_view()
        return self._observation(wrist, self._estimate_state()), info

    def _socket_in_world_view(self) -> bool:
        c = self.ids.world_cam
        T = mujoco_cam_to_opencv(make_pose(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c]))
        vis = self.socket_tracker.visibility.compute(self.data, T, self.world_K)
        return bool(vis.in_fov and vis.visible_fraction >= self.task.socket_min_visible_fraction)

    # ------------------------------------------------------------------ observations
    def _observation(self, wrist: dict[str, NDArray], state: dict[str, NDArray]) -> dict[str, Any]:
        """The full observation: the wrist part (``Estimation-v0``'s keys), the insertion
        state and the phase (a fresh copy of every array)."""
        obs = {k: np.array(v, copy=True) for k, v in wrist.items()}
        obs.update({k: np.array(v, copy=True) for k, v in state.items()})
        obs["phase"] = np.int64(PHASES[self._phase])
        return obs

    def _estimate_state(self) -> dict[str, NDArray]:
        """The insertion keys in the estimate phase: live flange and TCP poses, no peg pose yet
        (the identity, validity 0), the socket's nominal pose (validity 0), no force."""
        Tb = self.T_base_world
        return {
            "agent_pos": pose_to_vec9(self.T_base_e()),
            "environment_state": np.concatenate([pose_to_vec9(np.eye(4)), [0.0]]),
            "socket_state": np.concatenate([pose_to_vec9(Tb @ self._socket_prior), [0.0]]),
            "tcp_pose": pose_to_vec9(Tb @ self.T_world_tcp()),
            "force": np.zeros(1),
        }

    def _insert_state(self, peg: TrackResult, sock: TrackResult) -> dict[str, NDArray]:
        Tb = self.T_base_world
        return {
            "agent_pos": pose_to_vec9(self.T_base_e()),
            "environment_state": np.concatenate([pose_to_vec9(Tb @ peg.pose), [float(peg.valid)]]),
            "socket_state": np.concatenate([pose_to_vec9(Tb @ sock.pose), [float(sock.valid)]]),
            "tcp_pose": pose_to_vec9(Tb @ self.T_world_tcp()),
            "force": np.array([self._last_force]),
        }

    def _insert_wrist(self) -> dict[str, NDArray]:
        """The wrist keys in the insert phase (live render, or zero images; see the module docstring)."""
        if self.insert_wrist_images:
            return self._observe()
        H, W = self.height, self.width
        return {"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.zeros((H, W), np.float32),
                "mask": np.zeros((H, W), np.uint8), **self._camera_state()}

    def _track_both(self) -> tuple[TrackResult, TrackResult]:
        T_wc = self.T_world_tracker_cam()
        K = self.workcell.wrist_intrinsics() if self.tracker_camera == "wrist" else self.world_K
        return (self.peg_tracker.track(self.data, T_wc, K, self._track_rng),
                self.socket_tracker.track(self.data, T_wc, K, self._track_rng))

    # ------------------------------------------------------------------ the hand-over
    def _start_insertion(self, T_base_est: NDArray) -> tuple[TrackResult, TrackResult]:
        T_world_est = self.T_world_base @ T_base_est
        # The trackers start from the estimate as it was handed over (before the pick moves the peg).
        self._record["tracker"] = self.peg_tracker.handover(T_world_est, self.T_world_obj())
        self._record.update(self.planner.hand_over(T_world_est, self._socket_prior,
                                                   wrist_camera=self.tracker_camera == "wrist"))
        self.socket_tracker.handover(self._socket_prior, self._T_world_socket)
        self.socket_tracker.last = self._socket_prior.copy()
        self._last_force = 0.0
        peg, sock = self._track_both()
        self._phase = "insert"
        return peg, sock

    def _finish(self, info: dict, cause: str | None) -> None:
        grasp = self._record.get("grasp", {})
        if cause is not None and (not grasp.get("ok", False) or grasp.get("wrong_pose", False)):
            info["insertion_outcome"] = cause
            cause = "wrong grasp pose"  # the root cause: everything after it was doomed
        info["failure_cause"] = cause
        info["is_success"] = cause is None
        self._phase = "done"
        info["phase"] = "done"

    def _episode_info(self) -> dict[str, Any]:
        s = self.seat()
        rec = copy.deepcopy(self._record)
        return {"phase": self._phase, "t": self._t, "peak_force": self._peak_force,
                "seat": {"insertion_mm": s.insertion * 1e3, "lateral_mm": s.lateral * 1e3,
                         "tilt_deg": s.tilt_deg, "yaw_deg": s.yaw_deg},
                "estimation": rec.get("estimation"), "grasp": rec.get("grasp"),
                "tracker": rec.get("tracker"), "tracking_view": rec.get("tracking_view"),
                "socket_ever_tracked": bool(self.socket_tracker.ever_valid),
                "privileged": {"T_base_obj": self.T_base_obj_true(),
                               "T_base_socket": self.T_base_world @ self.socket.pose(self.data)}}

    # ------------------------------------------------------------------ step
    def step(self, action):
        if not self._episode_started:
            raise RuntimeError("call reset() before step()")
        if self._phase == "estimate":
            return self._step_estimate(action)
        if self._phase == "insert":
            return self._step_insert(action)
        obs, info = copy.deepcopy(self._final)  # the episode is over: its last step again
        return obs, 0.0, True, False, info

    def _done(self, obs: dict, reward: float, terminated: bool, info: dict):
        obs["phase"] = np.int64(PHASES[self._phase])
        if terminated:
            self._final = copy.deepcopy((obs, info))
        return obs, reward, terminated, False, info

    def _step_estimate(self, action):
        wrist, reward, terminated, truncated, info = super().step(action)
        if not (terminated or truncated):
            info["phase"] = "estimate"
            return self._observation(wrist, self._estimate_state()), reward, False, False, info
        T_est = vec9_to_pose(np.asarray(action["object_pose"], dtype=float).reshape(-1), strict=True)
        self._record["estimation"] = {"is_success": bool(info["is_success"]), **info["pose_error"],
                                      "nbv_count": int(info["nbv_count"])}
        peg, sock = self._start_insertion(T_est)
        obs = self._observation(self._insert_wrist(), self._insert_state(peg, sock))
        info2 = self._episode_info()
        info2["ik"], info2["moved"] = info["ik"], info["moved"]
        if not self._record["grasp"]["ok"]:
            self._finish(info2, "wrong grasp pose")
            return self._done(obs, 0.0, True, info2)
        info2["is_success"] = False
        return self._done(obs, 0.0, False, info2)

    def _validate_insert_action(self, action) -> tuple[NDArray, NDArray]:
        if not isinstance(action, dict) or not set(INSERT_ACTION_KEYS) <= set(action):
            raise ValueError("in the insert phase the action is a dict {'camera': (9,) sensing flange target, "
                             "'tcp': (9,) manipulation TCP target}, both [x, y, z, r6d] in the sensing base frame "
                             "(other keys are ignored)")
        out = []
        for k in INSERT_ACTION_KEYS:
            try:
                out.append(vec9_to_pose(np.asarray(action[k], dtype=float).reshape(-1), strict=True))
            except ValueError as e:
                raise ValueError(f"action[{k!r}] ([x, y, z, r6d] in the sensing base frame): {e}") from None
        return out[0], out[1]

    def _step_insert(self, action):
        T_be_target, T_bt_target = self._validate_insert_action(action)
        cfg = self.task
        arms = self.planner.drive_arms(T_be_target, T_bt_target, self.dt, self.n_substeps)
        self._last_force = arms.force
        self._peak_force = max(self._peak_force, arms.peak_force)
        self._t += 1
        peg, sock = self._track_both()
        self._invalid_run = 0 if peg.valid else self._invalid_run + 1
        state = self._insert_state(peg, sock)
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
        elif stalled_in_contact(self._depth_history, seat.insertion, self._last_force, cfg):
            cause = "insertion jam"
        elif self._t >= cfg.max_insert_steps:
            cause = timeout_cause(seat, bool(self.socket_tracker.ever_valid), self._last_force)
        info = self._episode_info()
        info.update(pose_valid=peg.valid, socket_valid=sock.valid, force=self._last_force,
                    visible_fraction=peg.visible_fraction,
                    ik={"camera": arms.camera.reason, "tcp": arms.tcp.reason})
        terminated = cause != "running"
        if terminated:
            self._finish(info, cause)
        else:
            info["is_success"] = False
        obs = self._observation(self._insert_wrist(), state)
        return self._done(obs, (1.0 if info["is_success"] else 0.0), terminated, info)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        c = self.workcell.config.world_intrinsics
        return self.renderer.render(self.data, self.ids.world_cam, c.width, c.height, rgb=True, depth=False).rgb

    # ------------------------------------------------------------------ pickling
    _EPISODE_FIELDS = ("_phase", "_record", "_peak_force", "_last_force", "_t", "_invalid_run", "_seated_run",
                       "_depth_history", "_final", "_socket_prior", "_T_world_socket", "_track_rng", "_nbv_count",
                       "_steps", "_noise_rng", "_np_random", "_np_random_seed", "_obs", "_placement_sample",
                       "_resolvable", "_episode_started")

    def __getstate__(self):
        """The construction kwargs and the whole episode: the simulation's integration state,
        the grasp weld, the trackers, the counters and every random generator, so a copy
        takes the same next step."""
        spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        mj = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, mj, spec)
        trackers = [{k: copy.deepcopy(getattr(t, k)) for k in ("offset", "locked", "last", "ever_valid")}
                    for t in (self.peg_tracker, self.socket_tracker)]
        return {"kwargs": self._init_kwargs, "mj_state": mj,
                "weld": self.model.eq_data[self.ids.grasp_weld].copy(), "trackers": trackers,
                "episode": {k: copy.deepcopy(getattr(self, k)) for k in self._EPISODE_FIELDS if hasattr(self, k)}}

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])
        self.model.eq_data[self.ids.grasp_weld] = state["weld"]
        mujoco.mj_setState(self.model, self.data, state["mj_state"], int(mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_forward(self.model, self.data)
        for t, s in zip((self.peg_tracker, self.socket_tracker), state["trackers"]):
            for k, v in s.items():
                setattr(t, k, v)
        for k, v in state["episode"].items():
            setattr(self, k, v)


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


__all__ = ["PegInHoleEnv", "PegInHoleConfig", "PEG_IN_HOLE_WORKCELL", "LyingPlacement", "EstimationPhase",
           "FAILURE_CAUSES", "PHASES", "ESTIMATE_ACTION_KEYS", "INSERT_ACTION_KEYS", "WRIST_IMAGE_KEYS"]
