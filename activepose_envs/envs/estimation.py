"""``ActivePose/Estimation-v0``: active 6D pose estimation with the wrist camera.

An episode: the object rests on the table (see :mod:`activepose_envs.placement`; the default,
``placement="high_entropy"``, is the paper's premise: an ambiguous first view of a configuration
that some reachable view resolves; ``"random"`` draws any stable pose, ``"hidden_feature"`` one no
reachable view resolves); the wrist camera starts at a view of it. Each step the agent sends

* ``camera_pose`` (9,): the next camera pose ``T_base_cam`` (OpenCV axes) in the sensing
  arm's base frame as ``[x, y, z, r6d]``;
* ``object_pose`` (9,): its current estimate of the object pose ``T_base_obj`` in the same
  base frame (active-perception convention: the env scores the prediction);
* ``stop`` (0/1): 1 ends the episode and the estimate is scored;
* ``ambiguous`` (0/1, optional, default 0): with ``stop``, the agent reports that its
  estimate is ambiguous (it could not resolve the part's symmetry).

Observations: the wrist camera's ``rgb``, ``depth`` (metres, D435 noise unless
``noise=False``) and object ``mask`` at ``image_size`` = (width, height) (default 640x480;
any size up to the D435's 1280x720 mode, checked at construction), its ``intrinsics`` (3x3,
the D435 mode of that size: :func:`activepose_envs.camera.d435_intrinsics`, e.g. 615.6 px
at 640x480, 923.4 px at 1280x720), ``camera_pose``, ``joint_pos`` and ``nbv_remaining``.

A move is IK-checked (:class:`~activepose_envs.kinematics.CameraIK`): a feasible target is
executed by simulating the arm along a minimum-jerk joint trajectory; an infeasible one
leaves the arm where it is and is reported in ``info["ik"]``. The joint path (``motion``):
``"planned"`` (default) checks the path first
(:meth:`~activepose_envs.kinematics.ArmIK.plan_path`): the straight joint path from the current
joints to the IK solution when it is clear, else one through the sensing arm's home
configuration, and when neither is clear the move is refused like an infeasible one (the arm
stays, ``info["motion"]["refused"]`` says why). ``"straight"`` executes the straight joint path
as it is; where it crosses the manipulation arm or the table, MuJoCo's position servos push the
sensing arm through (``info["motion"]["contacts_during_motion"]`` counts those contacts), which a
real arm would not do. Either way ``info["motion_planning"]`` names the mode, so an agent can
check its candidates the same way.
Only executed moves count towards the NBV budget ``L`` (``nbv_budget``). A move requested once the budget is spent
ends the episode and scores the estimate sent with it. ``max_steps`` (default ``2L + 2``)
truncates an agent that keeps requesting infeasible moves.

Reward: 1.0 at termination if the estimate is within 5 mm and 5 deg of the truth, else 0,
minus ``move_cost`` per executed move. ``info["is_success"]`` carries the same judgement,
except under ``placement="hidden_feature"`` (a configuration no set of reachable views resolves):
there success is an estimate right *up to the part's symmetry* (its twin's symmetries, or the
near-symmetries of a CAD file without a twin) that the agent reported ``ambiguous``; an
estimate it did not report ambiguous and that is wrong counts in ``info["confident_wrong"]``.
``info["resolvable"]`` says whether some reachable view resolves the configuration
(:mod:`activepose_envs.resolvability`; judged by the ``high_entropy`` and ``hidden_feature``
placements, and for any placement with ``report_resolvable=True``; else ``None``; under
``hidden_feature`` it is ``False``: not even a set of views resolves it).
``info["privileged"]`` holds the true object pose: it is for evaluation only, an agent that
reads it is cheating.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..camera import CameraIntrinsics, validate_image_size
from ..depth_noise import D435NoiseConfig, apply_d435_noise
from ..geometry import invert, make_pose, pose_error, pose_to_vec9, symmetric_pose_error, vec9_to_pose
from ..kinematics import CameraIK, IKConfig, IKResult
from ..objects import Part, StablePoses, resolve_object
from ..placement import Placement, make_placement
from ..spaces import PoseVectorSpace
from ..rendering import Renderer, RenderOptions, mask_from_segmentation
from ..trajectory import JointTrajectory, follow
from ..workcell import Workcell, WorkcellConfig, compile_workcell

#: ``EstimationEnv(motion=...)``: how a move's joint path is made (module docstring)
MOTION_MODES = ("straight", "planned")
#: The default ``motion``: collision-checked joint paths
DEFAULT_MOTION = "planned"

SUCCESS_TRANS_TOL = 0.005  # metres
SUCCESS_ROT_TOL_DEG = 5.0


def _ik_info(res: IKResult | None) -> dict[str, Any]:
    if res is None:
        return {"requested": False}
    return {
        "requested": True,
        "feasible": bool(res.feasible),
        "reason": res.reason,
        "pos_error_mm": float(res.pos_error * 1e3),
        "rot_error_deg": float(res.rot_error_deg),
        "iterations": int(res.iterations),
        "time_ms": float(res.time_ms),
        "contacts": list(res.contacts),
    }


class EstimationEnv(gym.Env):
    """Active pose estimation in the two-Panda workcell (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        object: str | os.PathLike | Part = "flange",
        placement: str | Placement = "high_entropy",
        nbv_budget: int = 3,
        render_mode: str | None = None,
        noise: bool = True,
        image_size: tuple[int, int] = (640, 480),
        units: str = "auto",
        move_cost: float = 0.0,
        max_steps: int | None = None,
        workcell_config: WorkcellConfig | None = None,
        ik_config: IKConfig | None = None,
        noise_config: D435NoiseConfig | None = None,
        report_resolvable: bool = False,
        motion: str = DEFAULT_MOTION,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        width, height = validate_image_size(image_size)
        if not isinstance(nbv_budget, (int, np.integer)) or nbv_budget < 0:
            raise ValueError(f"nbv_budget must be a non-negative integer, got {nbv_budget!r}")
        self._init_kwargs = dict(
            object=object, placement=placement, nbv_budget=nbv_budget, render_mode=render_mode, noise=noise,
            image_size=image_size, units=units, move_cost=move_cost, max_steps=max_steps,
            workcell_config=workcell_config, ik_config=ik_config, noise_config=noise_config,
            report_resolvable=report_resolvable, motion=motion,
        )
        if motion not in MOTION_MODES:
            raise ValueError(f"motion must be one of {MOTION_MODES}, got {motion!r}")
        self.motion = motion
        self.report_resolvable = bool(report_resolvable)
        self.part: Part = resolve_object(object, units=units)
        if isinstance(placement, str):
            self.placement_name = placement
            self._placement = make_placement(placement)
        elif callable(placement):  # a Placement instance (e.g. HighEntropyPlacement(quantile=0.9))
            self.placement_name = type(placement).__name__
            self._placement = placement
        else:
            raise ValueError(f"placement must be a registered name or a Placement, got {placement!r}")
        self.nbv_budget = int(nbv_budget)
        self.render_mode = render_mode
        self.noise = bool(noise)
        self.noise_config = noise_config or D435NoiseConfig()
        self.move_cost = float(move_cost)
        self.max_steps = int(max_steps) if max_steps is not None else 2 * self.nbv_budget + 2
        self.width, self.height = width, height

        cfg = (workcell_config or WorkcellConfig()).with_offscreen_at_least((width, height))
        self.workcell: Workcell = self._compile_workcell(cfg)
        self.model = self.workcell.model
        self.data = self.workcell.make_data()
        self.ik = CameraIK(self.workcell, ik_config or IKConfig())
        #: Intrinsics of the wrist images (the D435 mode of ``image_size``, see
        #: :meth:`Workcell.image_intrinsics`).
        self.intrinsics: CameraIntrinsics = self.workcell.image_intrinsics("wrist", width, height)
        self.stable_poses = StablePoses.of(self.part.mesh)
        self.T_world_base = self.workcell.T_world_base("sensing")
        self.T_base_world = invert(self.T_world_base)
        self._renderer: Renderer | None = None
        self._estimator = None
        self._placement_sample = None
        self._rest_resolvability: dict[int, Any] = {}
        self._rest_separability: dict[int, Any] = {}
        self._resolvable: bool | None = None

        H, W = self.height, self.width
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
                "depth": spaces.Box(0.0, np.inf, (H, W), np.float32),
                "mask": spaces.Box(0, 1, (H, W), np.uint8),
                "intrinsics": spaces.Box(-np.inf, np.inf, (3, 3), np.float64),
                "camera_pose": spaces.Box(-np.inf, np.inf, (4, 4), np.float64),
                "joint_pos": spaces.Box(-np.inf, np.inf, (7,), np.float64),
                "nbv_remaining": spaces.Box(0, self.nbv_budget, (), np.int64),
            }
        )
        self.action_space = spaces.Dict(
            {
                "camera_pose": PoseVectorSpace(position_bound=2.0),
                "object_pose": PoseVectorSpace(position_bound=2.0),
                "stop": spaces.Discrete(2),
                "ambiguous": spaces.Discrete(2),
            }
        )
        self._nbv_count = 0
        self._steps = 0
        self._noise_rng = np.random.default_rng()
        self._obs: dict[str, NDArray] | None = None
        self._q_home = self.data.qpos.copy()
        #: the sensing arm's home joints: the waypoint of a planned path (``motion="planned"``)
        self.sensing_home = self._q_home[self.workcell.ids.sensing_qpos].copy()
        self._watch = set(self.ik.arm_geoms)

    # ------------------------------------------------------------------ helpers
    def _compile_workcell(self, cfg: WorkcellConfig) -> Workcell:
        """The workcell of this env (subclasses add bodies, e.g. PegInHole-v0's socket)."""
        return compile_workcell(self.part.mesh, self.part.collision, cfg)

    @property
    def estimator(self):
        """The env's own CAD-based estimator (used by placements that need entropies)."""
        if self._estimator is None:
            from ..perception import RenderCompareEstimator

            self._estimator = RenderCompareEstimator(self.part)
        return self._estimator

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.model, RenderOptions(shadows=self.workcell.config.shadows))
        return self._renderer

    def T_base_obj_true(self) -> NDArray[np.float64]:
        """Privileged: the true object pose in the sensing base frame."""
        b = self.workcell.ids.object_body
        T = make_pose(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])
        return self.T_base_world @ T

    def T_base_cam(self) -> NDArray[np.float64]:
        """Current OpenCV camera pose in the sensing base frame (from the simulation)."""
        s = self.workcell.ids.wrist_site
        return self.T_base_world @ make_pose(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def _observe(self) -> dict[str, NDArray]:
        f = self.renderer.render(self.data, self.workcell.ids.wrist_cam, self.width, self.height,
                                 rgb=True, depth=True, segmentation=True, intrinsics=self.intrinsics)
        depth = f.depth
        if self.noise:
            depth = apply_d435_noise(depth, self.intrinsics.fx, self._noise_rng, self.noise_config)
        mask = mask_from_segmentation(f.segmentation, self.workcell.ids.object_geoms).astype(np.uint8)
        obs = {"rgb": f.rgb, "depth": depth.astype(np.float32), "mask": mask, **self._camera_state()}
        self._obs = obs
        return obs

    def _camera_state(self) -> dict[str, NDArray]:
        """The observation's keys besides the images: intrinsics, camera pose, arm joints, budget left."""
        return {
            "intrinsics": self.intrinsics.K,
            "camera_pose": self.T_base_cam(),
            "joint_pos": self.data.qpos[self.workcell.ids.sensing_qpos].copy(),
            "nbv_remaining": np.array(self.nbv_budget - self._nbv_count, dtype=np.int64),
        }

    def _info(self) -> dict[str, Any]:
        return {
            "nbv_count": self._nbv_count,
            "nbv_budget": self.nbv_budget,
            "object_visible_px": int(self._obs["mask"].sum()) if self._obs is not None else 0,
            "placement": self.placement_name,
            "motion_planning": self.motion,
            "resolvable": self._resolvable,
            "privileged": {"T_base_obj": self.T_base_obj_true(), "T_world_base": self.T_world_base.copy()},
        }

    # ------------------------------------------------------------------ resolvability
    def rest_resolvability(self, rest_index: int):
        """Which viewing directions resolve the part in stable pose ``rest_index``
        (:func:`activepose_envs.resolvability.rest_resolvability`, cached on disk)."""
        from ..resolvability import rest_resolvability

        if rest_index not in self._rest_resolvability:
            self._rest_resolvability[rest_index] = rest_resolvability(
                self.part, self.stable_poses.transforms[rest_index])
        return self._rest_resolvability[rest_index]

    def configuration_resolvable(self, T_world_obj: NDArray, rest_index: int, jointly: bool = False) -> bool:
        """Does the sensing arm reach a view that resolves the part resting at ``T_world_obj`` in
        stable pose ``rest_index`` (IK from the home configuration, the part in place)? With
        ``jointly``: views that together tell every near-symmetry apart, each by one of them
        (:func:`activepose_envs.resolvability.configuration_resolvable`)."""
        from ..resolvability import ResolvabilityConfig, configuration_resolvable, rest_separability

        if jointly:
            if rest_index not in self._rest_separability:
                self._rest_separability[rest_index] = rest_separability(
                    self.part, self.stable_poses.transforms[rest_index])
            rest = self._rest_separability[rest_index]
        else:
            rest = self.rest_resolvability(rest_index)
            if not rest.any:
                return False
        q = self._q_home.copy()
        self._set_object_qpos(q, np.asarray(T_world_obj, dtype=float))

        def reachable(T_world_cam: NDArray) -> bool:
            return bool(self.ik.solve(self.T_base_world @ T_world_cam, q).feasible)

        ok, _ = configuration_resolvable(rest, T_world_obj, self.stable_poses.transforms[rest_index],
                                         self.part.mesh.bounds.mean(axis=0), ResolvabilityConfig().reach_standoffs,
                                         reachable, jointly=jointly)
        return ok

    def _set_object_qpos(self, q: NDArray, T_world_obj: NDArray, lift: float = 0.0) -> None:
        """Write the part's free joint in ``q`` (in place) at ``T_world_obj``, ``lift`` metres up."""
        a = self.workcell.ids.object_qpos
        q[a: a + 3] = T_world_obj[:3, 3] + [0, 0, lift]
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, T_world_obj[:3, :3].ravel())
        q[a + 3: a + 7] = wxyz

    def _settle_object(self, T_world_obj: NDArray) -> None:
        self._set_object_qpos(self.data.qpos, T_world_obj, lift=0.002)
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)
        for _ in range(400):  # 0.8 s: the part comes to rest on its collision pieces
            mujoco.mj_step(self.model, self.data)
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)

    def _place_camera(self, view_dir_world: NDArray, standoff: float, rng: np.random.Generator,
                      exact: bool = False) -> bool:
        """Put the arm (kinematically, at reset) at a feasible view of the object: the given
        direction, or (unless ``exact``) a perturbed one if that is unreachable."""
        from ..geometry import look_at

        # Aim at the part's centre (its bounding-box centre), not the body origin.
        b = self.workcell.ids.object_body
        centre = self.part.mesh.bounds.mean(axis=0)
        p = self.data.xpos[b] + self.data.xmat[b].reshape(3, 3) @ centre
        d = np.asarray(view_dir_world, dtype=float)
        for attempt in range(1 if exact else 20):
            if attempt:
                d = d + rng.normal(0, 0.25, 3)
                d[2] = abs(d[2]) + 0.3
            d = d / np.linalg.norm(d)
            T_world_cam = look_at(p + standoff * d, p)
            res = self.ik.solve(self.T_base_world @ T_world_cam, self._q_home)
            if res.feasible:
                self.data.qpos[self.workcell.ids.sensing_qpos] = res.q
                self.data.ctrl[self.workcell.ids.sensing_act] = res.q
                self.data.qvel[:] = 0
                mujoco.mj_forward(self.model, self.data)
                return True
        return False

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self._noise_rng = np.random.default_rng(rng.integers(2**63))
        self._nbv_count = 0
        self._steps = 0
        promised = 0
        for _ in range(50):
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.workcell.ids.key_home)
            sample = self._placement(self, rng)
            if getattr(self._placement, "require", None) is not None and sample.resolvable is None:
                promised += 1
                continue  # the placement found no position/yaw of the kind it promises: draw again
            self._settle_object(sample.T_world_obj)
            if self._place_camera(sample.view_direction, sample.standoff, rng, sample.exact_view):
                self._placement_sample = sample
                break
        else:
            if promised == 50:
                kind = "resolvable" if self._placement.require == "resolvable" else "unresolvable by every reachable view"
                raise RuntimeError(
                    f"placement {self.placement_name!r}: no configuration of {self.part.name!r} drawn in 50 tries was "
                    f"{kind} (activepose_envs.resolvability); this part hardly has such configurations in this "
                    "workcell; use another placement")
            raise RuntimeError(
                f"could not find a reachable first view of {self.part.name!r} after 50 placements; "
                "check the workspace in WorkcellConfig"
            )
        self._resolvable = self._placement_sample.resolvable
        if self._resolvable is None and self.report_resolvable and self._placement_sample.rest_index is not None:
            self._resolvable = self.configuration_resolvable(self._placement_sample.T_world_obj,
                                                             self._placement_sample.rest_index)
        obs = self._observe()
        info = self._info()
        info["initial_view_entropy"] = self._placement_sample.expected_entropy
        return obs, info

    def _validate_action(self, action: dict) -> tuple[NDArray | None, NDArray, bool, bool]:
        if not isinstance(action, dict):
            raise ValueError(
                "action must be a dict with keys 'camera_pose' (9,), 'object_pose' (9,) and 'stop' (0/1); "
                f"got {type(action).__name__}"
            )
        missing = {"camera_pose", "object_pose", "stop"} - set(action)
        if missing:
            raise ValueError(f"action is missing {sorted(missing)}; expected camera_pose, object_pose and stop")
        stop_raw = np.asarray(action["stop"])
        if stop_raw.size != 1 or not np.isfinite(stop_raw).all() or float(stop_raw) not in (0.0, 1.0):
            raise ValueError(f"action['stop'] must be 0 or 1, got {action['stop']!r}")
        stop = bool(int(stop_raw))
        amb_raw = np.asarray(action.get("ambiguous", 0))
        if amb_raw.size != 1 or not np.isfinite(amb_raw).all() or float(amb_raw) not in (0.0, 1.0):
            raise ValueError(f"action['ambiguous'] must be 0 or 1 (or left out), got {action.get('ambiguous')!r}")
        ambiguous = bool(int(amb_raw))
        try:
            T_est = vec9_to_pose(np.asarray(action["object_pose"], dtype=float).reshape(-1), strict=True)
        except ValueError as e:
            raise ValueError(f"action['object_pose'] ([x, y, z, r6d] in the sensing base frame): {e}") from None
        T_cam = None
        if not stop:
            try:
                T_cam = vec9_to_pose(np.asarray(action["camera_pose"], dtype=float).reshape(-1), strict=True)
            except ValueError as e:
                raise ValueError(f"action['camera_pose'] ([x, y, z, r6d] in the sensing base frame): {e}") from None
        return T_cam, T_est, stop, ambiguous

    def symmetries(self) -> NDArray[np.float64]:
        """The rotations (part frame, identity first) the part's pose is judged up to: its
        twin's symmetries, or for a CAD file without a twin its near-symmetries
        (:func:`activepose_envs.resolvability.part_symmetries`)."""
        if self.part.twin is not None or self.placement_name != "hidden_feature":
            return self.part.symmetry_transforms()
        if not hasattr(self, "_near_symmetries"):
            from ..resolvability import part_symmetries

            self._near_symmetries = np.concatenate([np.eye(4)[None], part_symmetries(self.part)])
        return self._near_symmetries

    def _score(self, T_est: NDArray, ambiguous: bool = False) -> dict[str, Any]:
        T_true = self.T_base_obj_true()
        dt, dr = pose_error(T_est, T_true)
        sdt, sdr = symmetric_pose_error(T_est, T_true, self.symmetries())
        ok = dt <= SUCCESS_TRANS_TOL and dr <= SUCCESS_ROT_TOL_DEG
        sym_ok = sdt <= SUCCESS_TRANS_TOL and sdr <= SUCCESS_ROT_TOL_DEG
        hidden = self.placement_name == "hidden_feature"
        return {
            "is_success": bool(sym_ok and ambiguous) if hidden else bool(ok),
            "pose_correct": bool(ok),
            "pose_correct_up_to_symmetry": bool(sym_ok),
            "reported_ambiguous": bool(ambiguous),
            "confident_wrong": bool(not ambiguous and not ok),
            "pose_error": {"trans_mm": dt * 1e3, "rot_deg": dr,
                           "sym_trans_mm": sdt * 1e3, "sym_rot_deg": sdr},
        }

    def step(self, action: dict):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        T_cam, T_est, stop, ambiguous = self._validate_action(action)
        self._steps += 1
        reward = 0.0
        terminated = False
        ik_res: IKResult | None = None
        moved = False
        motion: dict[str, Any] = {}
        if stop or self._nbv_count >= self.nbv_budget:
            terminated = True
        else:
            ik_res = self.ik.solve(T_cam, self.data.qpos)
            ids = self.workcell.ids
            waypoints = None
            if ik_res.feasible and self.motion == "planned":
                waypoints = self.ik.plan_path(self.data.qpos, ik_res.q, via=[self.sensing_home])
                if waypoints is None:
                    motion = {"refused": "no collision-free joint path (straight or through the home pose)"}
            elif ik_res.feasible:
                waypoints = np.vstack([self.data.qpos[ids.sensing_qpos], ik_res.q])
            if waypoints is not None:
                traj = JointTrajectory.plan(waypoints)
                fr = follow(self.model, self.data, traj, ids.sensing_qpos, ids.sensing_act, self._watch)
                moved = True
                self._nbv_count += 1
                reward -= self.move_cost
                motion = {"duration_s": traj.duration, "final_joint_error_rad": fr.final_error,
                          "contacts_during_motion": len(fr.contacts), "waypoints": len(waypoints)}
        obs = self._observe()
        info = self._info()
        info.update({"ik": _ik_info(ik_res), "moved": moved, "motion": motion, "stopped": stop})
        if terminated:
            score = self._score(T_est, ambiguous)
            info.update(score)
            reward += 1.0 if score["is_success"] else 0.0
        else:
            info["is_success"] = False
        truncated = (not terminated) and self._steps >= self.max_steps
        if truncated:
            info.update(self._score(T_est, ambiguous))
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        c = self.workcell.config.world_intrinsics
        return self.renderer.render(self.data, self.workcell.ids.world_cam, c.width, c.height,
                                    rgb=True, depth=False).rgb

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ pickling
    def __getstate__(self):
        return {
            "kwargs": self._init_kwargs,
            "qpos": self.data.qpos.copy(), "qvel": self.data.qvel.copy(), "ctrl": self.data.ctrl.copy(),
            "nbv": self._nbv_count, "steps": self._steps,
            "np_random": self._np_random, "noise_rng": self._noise_rng, "has_obs": self._obs is not None,
        }

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])
        self.data.qpos[:] = state["qpos"]
        self.data.qvel[:] = state["qvel"]
        self.data.ctrl[:] = state["ctrl"]
        mujoco.mj_forward(self.model, self.data)
        self._nbv_count, self._steps = state["nbv"], state["steps"]
        self._np_random = state["np_random"]
        self._noise_rng = state["noise_rng"]
        if state["has_obs"]:
            self._observe()


def action_from_poses(T_base_cam: NDArray, T_base_obj: NDArray, stop: bool, ambiguous: bool = False
                      ) -> dict[str, Any]:
    """Build an ``Estimation-v0`` action from 4x4 poses."""
    return {"camera_pose": pose_to_vec9(T_base_cam), "object_pose": pose_to_vec9(T_base_obj), "stop": int(stop),
            "ambiguous": int(ambiguous)}


__all__ = ["EstimationEnv", "action_from_poses"]
