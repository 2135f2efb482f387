"""Active pose tracking: ``ActivePose/TrackLinear-v0``, ``TrackCircular-v0``,
``TrackOcclusion-v0`` and ``TrackRandom-v0`` (paper Alg. 2, Sec. V-B).

The manipulation arm holds the part (welded in the closed gripper) and carries it along
the scenario's motion (:mod:`activepose_envs.scenarios`), its joint path planned with mink
IK at reset and streamed to its position servos, so its own links can hide the part. The
sensing arm moves its wrist camera to keep the part in view.

* Action (9,): the absolute target pose of the sensing end-effector (flange, ``e``) in the
  sensing base frame, ``[x, y, z, r6d]``. Each 0.1 s control step runs three
  velocity-limited differential-IK iterations towards it (the nearest feasible motion in one
  period) and streams the joint motion to the servos over 50 physics steps; a target it
  cannot reach is clipped to that motion and reported (``info["action_clipped"]``).
* Observation (LeRobot conventions): ``agent_pos`` (9,) = ``T_base_e`` as xyz + R6D;
  ``environment_state`` (10,) = the tracker's ``T_base_obj`` (paper Eq. 3,
  ``T_base_e @ T_e_c @ T_c_obj``) as xyz + R6D plus its validity flag (the last valid pose
  is held while invalid); with ``obs_type="pixels_state"`` also ``pixels = {"wrist": HxWx3}``
  at ``image_size`` (``TrackingConfig.image_size``, default 224x224, up to 1280x720; its
  intrinsics are ``env.wrist_K_small``, the D435 mode of that size).
* Tracker (``tracker=``): ``"fast"`` (default; used by the benchmarks) = the true pose plus
  Gaussian noise calibrated to our estimator's tracking error, valid only when enough of
  the part is visible (:mod:`activepose_envs.visibility`). ``"estimator"`` = our CAD-based
  estimator's ``track()`` on a rendered, noisy depth + mask image every step (320x240 by
  default; ~10x slower), initialised with the true pose as if handed over by active
  estimation; valid when ``track()`` says so. ``tracker_camera="world"`` tracks
  from the fixed world camera instead (the World-Camera baseline).
* Pose-loss (paper): more than ``max_invalid`` (10) consecutive invalid frames, or the part's
  centre leaving the camera's field of view. It terminates the episode; success = all ``N``
  (200) steps without pose-loss.
* Info: ``pose_valid``, ``in_fov``, ``visible_fraction`` (of the part's camera-facing surface),
  ``hidden_by`` (body name -> the share of that surface it hides, e.g. ``{"manip/link7": 0.42}``:
  what blocks the view, largest first), ``occluded_by_occluder``, ``invalid_run``, ``pose_loss``,
  ``action_clipped``, ``t``, ``is_success``, ``ik`` (the step's IK result) and ``privileged``
  (the true ``T_base_obj``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..camera import validate_image_size
from ..geometry import (invert, look_at, make_pose, mujoco_cam_to_opencv, pose_to_vec9,
                        vec9_to_pose)
from ..grasp import HAND_TO_TCP, grasp_for
from ..kinematics import ArmIK, CameraIK
from ..objects import Part, resolve_object
from ..rendering import Renderer, RenderOptions
from ..scenarios import MotionBounds, object_motion, scenario_names
from ..spaces import PoseVectorSpace
from ..tracker_noise import TrackerNoise
from ..visibility import VisibilityConfig, VisibilityModel
from ..workcell import OCCLUDER_HALF_SIZE, Workcell, WorkcellConfig, compile_workcell

R_DOWN = np.diag([1.0, -1.0, -1.0])  # TCP z pointing down


@dataclass(frozen=True)
class TrackingConfig:
    n_steps: int = 200
    control_hz: float = 10.0
    max_invalid: int = 10
    min_visible_fraction: float = 0.3
    image_size: tuple[int, int] = (224, 224)  # (width, height) of obs["pixels"]["wrist"], up to 1280x720
    estimator_image_size: tuple[int, int] = (320, 240)  # depth + mask render for tracker="estimator"
    sensing_max_velocity: float = 2.0  # rad/s per joint (Panda: 2.175-2.61)
    ik_iterations: int = 3
    occlusion_duration: tuple[float, float] = (0.6, 1.0)  # seconds the occluder covers the line of sight
    occlusion_start: tuple[float, float] = (6.0, 12.0)
    initial_standoff: tuple[float, float] = (0.32, 0.42)


class TrackingEnv(gym.Env):
    """One tracking scenario (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "linear",
        object: str | os.PathLike | Part = "flange",
        obs_type: str = "state",
        render_mode: str | None = None,
        tracker: str = "fast",
        tracker_camera: str = "wrist",
        noise: bool = True,
        units: str = "auto",
        config: TrackingConfig | None = None,
        tracker_noise: TrackerNoise | None = None,
        workcell_config: WorkcellConfig | None = None,
        bounds: MotionBounds | None = None,
        image_size: tuple[int, int] | None = None,
    ):
        config = config or TrackingConfig()
        if image_size is not None:  # shorthand for config=TrackingConfig(image_size=...)
            config = replace(config, image_size=validate_image_size(image_size))
        image_wh = validate_image_size(config.image_size, "TrackingConfig.image_size")
        est_wh = validate_image_size(config.estimator_image_size, "TrackingConfig.estimator_image_size")
        if scenario not in scenario_names():
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {scenario_names()} "
                             "(activepose_envs.scenarios.register_scenario adds one)")
        if obs_type not in ("state", "pixels_state"):
            raise ValueError(f"obs_type must be 'state' or 'pixels_state', got {obs_type!r}")
        if tracker not in ("fast", "estimator"):
            raise ValueError(
                "tracker must be 'fast' (true pose + calibrated noise, gated by visibility) or 'estimator' "
                f"(our estimator's track() on a rendered wrist depth image each step), got {tracker!r}"
            )
        if tracker_camera not in ("wrist", "world"):
            raise ValueError(f"tracker_camera must be 'wrist' or 'world', got {tracker_camera!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self._init_kwargs = dict(scenario=scenario, object=object, obs_type=obs_type, render_mode=render_mode,
                                 tracker=tracker, tracker_camera=tracker_camera, noise=noise, units=units,
                                 config=config, tracker_noise=tracker_noise, workcell_config=workcell_config,
                                 bounds=bounds)
        # (``image_size`` is folded into ``config`` above, so pickling rebuilds the same env.)
        self.scenario = scenario
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.tracker = tracker
        self.tracker_camera = tracker_camera
        self.noise = bool(noise)
        self.config = config
        self.tracker_noise = tracker_noise or TrackerNoise()
        self.bounds = bounds or MotionBounds()
        self.part: Part = resolve_object(object, units=units)
        self.grasp = grasp_for(self.part.mesh)
        wc_cfg = (workcell_config or WorkcellConfig()).with_offscreen_at_least(image_wh, est_wh)
        self.workcell: Workcell = compile_workcell(self.part.mesh, self.part.collision, wc_cfg)
        self.model = self.workcell.model
        self.data = self.workcell.make_data()
        ids = self.workcell.ids
        self.ids = ids
        self.T_world_base = self.workcell.T_world_base("sensing")
        self.T_base_world = invert(self.T_world_base)
        self.T_world_mbase = self.workcell.T_world_base("manip")
        self.sensing_ik = ArmIK(self.workcell, "sensing", "flange")
        self.camera_ik = CameraIK(self.workcell)
        self.manip_ik = ArmIK(self.workcell, "manip", "tcp", ignore_geoms=set(ids.object_geoms.tolist()))
        self.visibility = VisibilityModel(self.model, self.part.mesh, ids.object_body, VisibilityConfig())
        self.wrist_K_full = self.workcell.wrist_intrinsics()
        self.world_K = self.workcell.world_intrinsics()
        W, H = image_wh
        #: Intrinsics of ``obs["pixels"]["wrist"]`` (the D435 mode of ``config.image_size``).
        self.wrist_K_small = self.workcell.image_intrinsics("wrist", W, H)
        self._renderer: Renderer | None = None
        self._estimator = None
        self.dt = 1.0 / self.config.control_hz
        self.n_substeps = int(round(self.dt / self.model.opt.timestep))
        # T_hand_obj for the weld: hand -> tcp -> object.
        T_hand_tcp = make_pose(np.eye(3), [0.0, 0.0, HAND_TO_TCP])
        self.T_hand_obj = T_hand_tcp @ self.grasp.T_tcp_obj
        self._occluder_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "occluder")

        obs_spaces: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (9,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (10,), np.float64),
        }
        if obs_type == "pixels_state":
            obs_spaces["pixels"] = spaces.Dict({"wrist": spaces.Box(0, 255, (H, W, 3), np.uint8)})
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = PoseVectorSpace(position_bound=1.5)
        self._reset_state()

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self._t = 0
        self._invalid_run = 0
        self._last_pose = np.eye(4)
        self._last_valid = False
        self._motion: NDArray | None = None
        self._q_manip: NDArray | None = None
        self._occlusion: tuple[int, int, NDArray, NDArray] | None = None
        self._started = False

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.model, RenderOptions())
        return self._renderer

    def T_world_obj_true(self) -> NDArray:
        b = self.ids.object_body
        return make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def T_base_e(self) -> NDArray:
        s = self.ids.sensing_flange_site
        return self.T_base_world @ make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_cam(self, camera: str | None = None) -> NDArray:
        cam = camera or self.tracker_camera
        if cam == "wrist":
            s = self.ids.wrist_site
            return make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])
        c = self.ids.world_cam
        return mujoco_cam_to_opencv(make_pose(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c]))

    # ------------------------------------------------------------------ planning
    def _plan_manip(self, rng: np.random.Generator) -> bool:
        motion = object_motion(self.scenario, rng, self.config.n_steps, self.config.control_hz, self.bounds)
        T_mbase_world = invert(self.T_world_mbase)
        q = self.data.qpos.copy()
        path = np.empty((len(motion), 7))
        for k, T_carry in enumerate(motion):
            T_world_tcp = make_pose(T_carry[:3, :3] @ R_DOWN, T_carry[:3, 3])
            res = self.manip_ik.solve(T_mbase_world @ T_world_tcp, q)
            if not res.feasible:
                return False
            path[k] = res.q
            q[self.ids.manip_qpos[:7]] = res.q
        self._motion = motion
        self._q_manip = path
        return True

    def _place_object_in_hand(self) -> None:
        ids = self.ids
        d, m = self.data, self.model
        d.qpos[ids.manip_qpos[:7]] = self._q_manip[0]
        d.ctrl[ids.manip_act[:7]] = self._q_manip[0]
        finger = min(0.04, self.grasp.width / 2)
        d.qpos[ids.manip_qpos[7:]] = finger
        if len(ids.manip_act) > 7:
            d.ctrl[ids.manip_act[7]] = 255.0 * finger / 0.04
        mujoco.mj_forward(m, d)
        self.put_object_in_hand()
        e = ids.grasp_weld
        m.eq_data[e, 0:3] = 0.0  # anchor in the object frame
        m.eq_data[e, 3:6] = self.T_hand_obj[:3, 3]  # object pose in the hand frame
        mq = np.zeros(4)
        mujoco.mju_mat2Quat(mq, self.T_hand_obj[:3, :3].ravel())
        m.eq_data[e, 6:10] = mq
        m.eq_data[e, 10] = 1.0
        d.eq_active[e] = 1
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)

    def put_object_in_hand(self, data: mujoco.MjData | None = None) -> NDArray:
        """Write the part's free-joint qpos where the hand (its pose in ``data``, as last computed;
        default the env's own state) holds it (``T_hand_obj``); returns that world pose.  The caller
        recomputes the kinematics."""
        d, ids = (self.data if data is None else data), self.ids
        hand = self.model.site_bodyid[ids.tcp_site]
        T_world_obj = make_pose(d.xmat[hand].reshape(3, 3), d.xpos[hand]) @ self.T_hand_obj
        a = ids.object_qpos
        d.qpos[a: a + 3] = T_world_obj[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, T_world_obj[:3, :3].ravel())
        d.qpos[a + 3: a + 7] = q
        return T_world_obj

    def _place_camera(self, rng: np.random.Generator) -> bool:
        """A feasible first view that sees most of the part (not hidden by the hand)."""
        p = self.data.xpos[self.ids.object_body].copy()
        q_home = self.data.qpos[self.ids.sensing_qpos].copy()
        for _ in range(40):
            el = np.radians(rng.uniform(35, 75))
            az = rng.uniform(-np.pi, np.pi)
            dvec = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            r = rng.uniform(*self.config.initial_standoff)
            res = self.camera_ik.solve(self.T_base_world @ look_at(p + r * dvec, p), self.data.qpos)
            if not res.feasible:
                continue
            self.data.qpos[self.ids.sensing_qpos] = res.q
            mujoco.mj_forward(self.model, self.data)
            vis = self.visibility.compute(self.data, self.T_world_cam("wrist"), self.wrist_K_full)
            if vis.in_fov and vis.visible_fraction >= 0.7:
                self.data.ctrl[self.ids.sensing_act] = res.q
                return True
            self.data.qpos[self.ids.sensing_qpos] = q_home
        mujoco.mj_forward(self.model, self.data)
        return False

    def _plan_occluder(self, rng: np.random.Generator) -> None:
        """Draw when the occluder passes (start, in control steps), how long it covers the
        line of sight (<= 1 s), from which side and where along the line of sight."""
        if self.scenario != "occlusion":
            self._occlusion = None
            return
        cfg = self.config
        start = float(rng.uniform(*cfg.occlusion_start) * cfg.control_hz)
        dur = float(rng.uniform(*cfg.occlusion_duration) * cfg.control_hz)
        side = rng.normal(size=3)
        frac = float(rng.uniform(0.45, 0.65))
        self._occlusion = (start, dur, side, frac)

    def _update_occluder(self, t_step: float, data: mujoco.MjData | None = None) -> None:
        """Sweep the board across the current camera-object line of sight at constant speed.

        Its centre is within one board half-width of the line of sight for ``dur`` control
        steps (the covering phase); it enters and leaves from two half-widths further out and
        is parked under the floor otherwise. ``data``: the state to move it in (default the env's;
        a planner's copy, positions as last computed).
        """
        data = self.data if data is None else data
        mid = self.ids.occluder_mocap
        if self._occlusion is None:
            data.mocap_pos[mid] = [0.0, 0.0, -5.0]
            return
        start, dur, side, frac = self._occlusion
        half_w = OCCLUDER_HALF_SIZE[0]
        speed = 2.0 * half_w / dur  # metres per control step
        x = (t_step - (start + dur / 2.0)) * speed
        if abs(x) > 3.0 * half_w:
            data.mocap_pos[mid] = [0.0, 0.0, -5.0]
            return
        cam = data.site_xpos[self.ids.wrist_site].copy()
        los = data.xpos[self.ids.object_body] - cam
        L = float(np.linalg.norm(los))
        u = los / L
        sdir = side - (side @ u) * u
        sdir /= np.linalg.norm(sdir)
        centre = cam + u * L * frac + sdir * x
        R = look_at(centre - u, centre)[:3, :3]  # the board faces the camera
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, R.ravel())
        data.mocap_pos[mid] = centre
        data.mocap_quat[mid] = q

    # ------------------------------------------------------------------ tracker
    @property
    def estimator(self):
        if self._estimator is None:
            from ..perception import RenderCompareEstimator

            self._estimator = RenderCompareEstimator(self.part)
        return self._estimator

    def _track_with_estimator(self, T_wc: NDArray) -> tuple[NDArray, bool]:
        """Our estimator's track() on a rendered (noisy) depth + mask of the tracker camera."""
        from ..depth_noise import apply_d435_noise
        from ..perception import Observation
        from ..rendering import mask_from_segmentation

        W, H = self.config.estimator_image_size
        cam = self.ids.wrist_cam if self.tracker_camera == "wrist" else self.ids.world_cam
        K = self.workcell.image_intrinsics(self.tracker_camera, W, H)
        f = self.renderer.render(self.data, cam, W, H, rgb=False, depth=True, segmentation=True, intrinsics=K)
        depth = apply_d435_noise(f.depth, K.fx, self._rng) if self.noise else f.depth
        mask = mask_from_segmentation(f.segmentation, self.ids.object_geoms)
        T_co_prev = invert(T_wc) @ self.T_world_base @ self._last_pose
        res = self.estimator.track(T_co_prev, Observation(rgb=None, depth=depth, mask=mask, intrinsics=K))
        return self.T_base_world @ T_wc @ res.pose, bool(res.valid)

    def _track(self) -> tuple[NDArray, bool, dict[str, Any]]:
        T_wc = self.T_world_cam()
        K = self.wrist_K_full if self.tracker_camera == "wrist" else self.world_K
        vis = self.visibility.compute(self.data, T_wc, K)
        valid = vis.in_fov and vis.visible_fraction >= self.config.min_visible_fraction
        hidden = self._hidden_by(vis)
        T_wo = self.T_world_obj_true()
        if self.tracker == "estimator":
            if not self._last_valid:  # start from the true pose: the disambiguated result of active estimation
                self._last_pose = self.T_base_world @ T_wo
            T_bo, est_valid = self._track_with_estimator(T_wc)
            return T_bo, bool(est_valid and vis.in_fov), {"visible_fraction": vis.visible_fraction,
                                                          "in_fov": vis.in_fov, "hidden_by": hidden,
                                                          "occluded_by_occluder": False}
        if self.noise:
            T_wo = self.tracker_noise.perturb(T_wo, self._rng)
        # The occluder is to blame when the part would be valid without it.
        freed = (vis.n_visible + vis.blocked_by.get(self._occluder_body, 0)) / max(vis.n_front, 1)
        by_occluder = (not valid) and vis.in_fov and freed >= self.config.min_visible_fraction
        return self.T_base_world @ T_wo, bool(valid), {"visible_fraction": vis.visible_fraction,
                                                        "in_fov": vis.in_fov, "hidden_by": hidden,
                                                        "occluded_by_occluder": bool(by_occluder)}

    def _hidden_by(self, vis) -> dict[str, float]:
        """Body name -> the share of the part's camera-facing surface samples it hides, largest first."""
        n = max(vis.n_front, 1)
        items = sorted(((c, b) for b, c in vis.blocked_by.items() if c > 0), reverse=True)
        return {(mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, int(b)) or f"body{int(b)}"): c / n
                for c, b in items}

    def _observe(self, T_base_obj: NDArray, valid: bool) -> dict[str, Any]:
        if valid:
            self._last_pose = T_base_obj
            self._last_valid = True
        env_state = np.concatenate([pose_to_vec9(self._last_pose), [1.0 if valid else 0.0]])
        obs: dict[str, Any] = {"agent_pos": pose_to_vec9(self.T_base_e()), "environment_state": env_state}
        if self.obs_type == "pixels_state":
            K = self.wrist_K_small
            obs["pixels"] = {"wrist": self.renderer.render(self.data, self.ids.wrist_cam, K.width, K.height,
                                                           rgb=True, depth=False, intrinsics=K).rgb}
        return obs

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self._rng = np.random.default_rng(rng.integers(2**63))
        self._reset_state()
        for attempt in range(30):
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.ids.key_home)
            self.data.eq_active[self.ids.grasp_weld] = 0
            if not self._plan_manip(rng):
                continue
            self._place_object_in_hand()
            if self._place_camera(rng):
                break
        else:
            raise RuntimeError(f"no reachable {self.scenario} motion found for {self.part.name!r} in 30 tries")
        self._plan_occluder(rng)
        self._update_occluder(0)
        mujoco.mj_forward(self.model, self.data)
        T, valid, tinfo = self._track()
        self._started = True
        obs = self._observe(T, valid)
        return obs, self._info(valid, tinfo, False, False)

    def _info(self, valid: bool, tinfo: dict, pose_loss: bool, clipped: bool, **extra) -> dict[str, Any]:
        info = {
            "pose_valid": bool(valid),
            "in_fov": bool(tinfo["in_fov"]),
            "visible_fraction": float(tinfo["visible_fraction"]),
            "hidden_by": tinfo["hidden_by"],
            "occluded_by_occluder": tinfo["occluded_by_occluder"],
            "invalid_run": self._invalid_run,
            "pose_loss": bool(pose_loss),
            "action_clipped": bool(clipped),
            "t": self._t,
            "is_success": bool(self._t >= self.config.n_steps and not pose_loss),
            "privileged": {"T_base_obj": self.T_base_world @ self.T_world_obj_true()},
        }
        info.update(extra)
        return info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=float).reshape(-1)
        try:
            T_target = vec9_to_pose(a, strict=True)
        except ValueError as e:
            raise ValueError(f"action ([x, y, z, r6d] target of the sensing flange in its base frame): {e}") from None
        res = self.sensing_ik.step_towards(T_target, self.data.qpos, self.dt, self.config.sensing_max_velocity,
                                           self.config.ik_iterations)
        q0_s = self.data.qpos[self.ids.sensing_qpos].copy()
        self.advance(self.data, res.q, self._t)
        self._t += 1
        T, valid, tinfo = self._track()
        self._invalid_run = 0 if valid else self._invalid_run + 1
        pose_loss = (self._invalid_run > self.config.max_invalid) or not tinfo["in_fov"]
        terminated = bool(pose_loss)
        truncated = (not terminated) and self._t >= self.config.n_steps
        obs = self._observe(T, valid)
        err = float(np.linalg.norm(res.q - q0_s))
        info = self._info(valid, tinfo, pose_loss, res.reason == "clipped",
                          ik={"reason": res.reason, "pos_error_mm": res.pos_error * 1e3,
                              "rot_error_deg": res.rot_error_deg, "joint_step_rad": err})
        if truncated:
            info["is_success"] = True
        reward = 0.0 if pose_loss else 1.0
        return obs, reward, terminated, truncated, info

    def advance(self, data: mujoco.MjData, q_sensing: NDArray, k: int, occluder: bool = True,
                q_manip: tuple[NDArray, NDArray] | None = None) -> None:
        """One control step of physics on ``data`` (the env's own state, or a planner's copy of it,
        ``mujoco.mj_copyData``): the sensing arm's servos are streamed from where its joints are to
        ``q_sensing`` and the manipulation arm's from its planned joints at step ``k`` to ``k + 1``,
        over ``n_substeps`` physics steps, the occlusion board sweeping as it does and placed for step
        ``k + 1`` at the end (``occluder=False``: it stays where it is, e.g. parked by a look-ahead),
        then ``mj_forward``. ``q_manip``: the manipulation arm's servo targets from / to instead of
        its plan's (a planner that predicts the arm's motion rather than reading the plan)."""
        ids = self.ids
        q0_s = data.qpos[ids.sensing_qpos].copy()
        q1_s = np.asarray(q_sensing, dtype=float)
        if q_manip is None:
            q0_m, q1_m = (self._q_manip[min(k, len(self._q_manip) - 1)],
                          self._q_manip[min(k + 1, len(self._q_manip) - 1)])
        else:
            q0_m, q1_m = (np.asarray(q, dtype=float) for q in q_manip)
        n = self.n_substeps
        # the servo set-points of every substep at once (the same arithmetic as one at a time)
        s = (np.arange(1, n + 1) / n)[:, None]
        ctrl = np.repeat(data.ctrl[None], n, axis=0)
        ctrl[:, ids.sensing_act] = q0_s + s * (q1_s - q0_s)
        ctrl[:, ids.manip_act[:7]] = q0_m + s * (q1_m - q0_m)
        board = occluder and self._occlusion is not None
        m = self.model
        for i in range(1, n + 1):
            data.ctrl[:] = ctrl[i - 1]
            if board and i % 10 == 0:
                self._update_occluder(k + i / n, data)
            mujoco.mj_step(m, data)
        if occluder:
            self._update_occluder(k + 1, data)
        mujoco.mj_forward(self.model, data)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        K = self.world_K
        return self.renderer.render(self.data, self.ids.world_cam, K.width, K.height, rgb=True, depth=False).rgb

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        return {"kwargs": self._init_kwargs}

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])


#: Registered ids and their scenarios.
TRACKING_IDS = {
    "ActivePose/TrackLinear-v0": "linear",
    "ActivePose/TrackCircular-v0": "circular",
    "ActivePose/TrackOcclusion-v0": "occlusion",
    "ActivePose/TrackRandom-v0": "random",
}

#: Scenario name -> registered id (the inverse of TRACKING_IDS).
SCENARIO_ENV_IDS = {scenario: env_id for env_id, scenario in TRACKING_IDS.items()}
