"""Pose inverse kinematics for one Panda of the workcell, with mink.

:class:`ArmIK` moves the seven joints of one arm to put one of its sites at a target pose;
every other DoF (the other arm, the fingers, the object) is frozen with
``mink.DofFreezingTask`` as an equality constraint. The QP carries a posture regulariser,
joint-position and joint-velocity limits; mink's ``CollisionAvoidanceLimit`` (the arm vs the
table, the other arm and the object) is added when a first, cheaper solve ends in contact.
:class:`CameraIK` is the sensing arm's wrist-camera IK (targets are OpenCV camera poses).

A solution is ``feasible`` only when all of these hold on a final ``mj_forward`` check:
position error <= 1 mm, orientation error <= 0.5 deg, joints within limits, and no contact
between the arm (with its camera or hand) and anything else, itself included. Unreachable
targets are detected by stall detection (no progress over a window of iterations), not an
iteration cap.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from .contacts import contact_arrays, geom_mask
from .geometry import invert, pose_error
from .workcell import ARM_JOINTS, MANIP, SENSING, Workcell


@dataclass(frozen=True)
class IKConfig:
    """Solver settings (units: metres, degrees, seconds)."""

    pos_tol: float = 1e-3
    rot_tol_deg: float = 0.5
    dt: float = 0.05  # virtual integration step of the differential IK
    max_joint_velocity: float = 4.0  # rad/s in the virtual time of the solve -> 0.2 rad per iteration
    posture_cost: float = 1e-3
    damping: float = 1e-4
    max_iterations: int = 300
    max_iterations_collision: int = 80  # second solve with collision avoidance in the QP
    min_camera_height: float = 0.02  # the lens must be this far above the table top
    stall_window: int = 30
    stall_improvement: float = 1e-5  # required decrease of the weighted error over the window...
    stall_relative: float = 0.02  # ...or this fraction of the current error, whichever is larger
    min_collision_distance: float = 0.005
    collision_detection_distance: float = 0.05
    joint_limit_margin: float = 1e-4


@dataclass
class IKResult:
    """Outcome of one camera-pose IK solve."""

    q: NDArray[np.float64]  # 7 sensing-arm joint positions
    feasible: bool
    converged: bool
    pos_error: float  # metres
    rot_error_deg: float
    iterations: int
    #: "ok", "stalled", "max_iterations", "collision", "joint_limits", "invalid_target",
    #: "target_below_table", "target_inside_object", "qp_infeasible", "clipped" (step_towards)
    reason: str
    contacts: list[tuple[str, str]] = field(default_factory=list)
    time_ms: float = 0.0


class ArmIK:
    """Solve for one arm's joints that put ``site`` at a target pose in that arm's base frame.

    ``arm`` is ``"sensing"`` or ``"manip"``; ``ignore_geoms`` are obstacles the arm may touch
    (e.g. a grasped object). ``solve`` never modifies the caller's ``MjData``.
    """

    def __init__(self, workcell: Workcell, arm: str, site: str, config: IKConfig = IKConfig(),
                 ignore_geoms: set[int] | None = None):
        if arm not in ("sensing", "manip"):
            raise ValueError(f"arm must be 'sensing' or 'manip', got {arm!r}")
        self.wc = workcell
        self.arm = arm
        self.config = config
        model = workcell.model
        self.model = model
        self.configuration = mink.Configuration(model)
        self._data = self.configuration.data
        ids = workcell.ids
        prefix = SENSING if arm == "sensing" else MANIP
        self._qadr = ids.sensing_qpos if arm == "sensing" else ids.manip_qpos[:7]
        dofs = ids.sensing_dof if arm == "sensing" else ids.manip_dof[:7]
        frozen = [d for d in range(model.nv) if d not in set(dofs.tolist())]
        self._freeze = mink.DofFreezingTask(model, dof_indices=frozen)
        site_name = site if site.startswith(prefix) else prefix + site
        self._site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
        if self._site < 0:
            raise ValueError(f"site {site_name!r} does not exist in the workcell")
        self._frame = mink.FrameTask(
            frame_name=site_name, frame_type="site", position_cost=1.0, orientation_cost=1.0
        )
        self._posture = mink.PostureTask(model, cost=config.posture_cost)
        vel = {prefix + j: config.max_joint_velocity for j in ARM_JOINTS}
        self._limits_basic = [mink.ConfigurationLimit(model), mink.VelocityLimit(model, vel)]
        arm_geoms = self._arm_collision_geoms()
        self._ignore = set(ignore_geoms or ())
        others = [g for g in self._obstacle_geoms(arm_geoms) if g not in self._ignore]
        #: Collision geoms of the moving arm (with its camera or hand).
        self.arm_geoms: set[int] = set(arm_geoms)
        self._contact_masks: tuple[NDArray[np.bool_], NDArray[np.bool_]] | None = None  # (arm, ignored)
        self._arm_geom_list = list(arm_geoms)
        self._collision_limit = mink.CollisionAvoidanceLimit(
            model,
            geom_pairs=[(arm_geoms, others)],
            minimum_distance_from_collisions=config.min_collision_distance,
            collision_detection_distance=config.collision_detection_distance,
        )
        other_base = ids.manip_base_body if arm == "sensing" else ids.sensing_base_body
        other_arm = set(mink.get_subtree_geom_ids(model, other_base))
        #: step_towards(avoid_collisions=True): the table and the cell only (the other arm moves
        #: and keeps clear of this one itself)
        self._static_geoms = [g for g in others if g not in other_arm]
        #: one CollisionAvoidanceLimit per set of static geoms a step may touch
        self._static_collision_limits: dict[frozenset[int], mink.CollisionAvoidanceLimit] = {}
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + j) for j in ARM_JOINTS]
        self.joint_lower = model.jnt_range[jids, 0].copy()
        self.joint_upper = model.jnt_range[jids, 1].copy()
        self._T_world_base = workcell.T_world_base(arm)
        self._step_limits: tuple[float, list] | None = None

    # ------------------------------------------------------------------ geometry sets
    def _arm_collision_geoms(self) -> list[int]:
        m = self.model
        base = self.wc.ids.sensing_base_body if self.arm == "sensing" else self.wc.ids.manip_base_body
        geoms = mink.get_subtree_geom_ids(m, base)
        # Collision geoms: those that take part in contacts (the Panda's visual meshes do not).
        return [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]

    def _obstacle_geoms(self, sensing: list[int]) -> list[int]:
        m = self.model
        s = set(sensing)
        return [
            g
            for g in range(m.ngeom)
            if g not in s
            and (m.geom_contype[g] or m.geom_conaffinity[g])
            and m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE
        ]

    # ------------------------------------------------------------------ API
    def site_pose(self, qpos: NDArray[np.float64]) -> NDArray[np.float64]:
        """``T_base_site`` for a full qpos vector (forward kinematics)."""
        self.configuration.update(np.asarray(qpos, dtype=float))
        return invert(self._T_world_base) @ self._site_pose()

    def _site_pose(self) -> NDArray[np.float64]:
        d = self._data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self._site].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self._site]
        return T

    def solve(self, T_base_cam: NDArray[np.float64], qpos_start: NDArray[np.float64],
              stall_window: int | None = None) -> IKResult:
        """Solve for the site pose ``T_base_cam`` (base frame), from the full ``qpos_start``.

        Other DoFs (the other arm, fingers, object) stay exactly at their ``qpos_start`` values.
        ``stall_window`` overrides :attr:`IKConfig.stall_window` for this solve (a screening
        solve that gives up sooner on an unreachable target).
        """
        if stall_window is not None and stall_window < 1:
            raise ValueError(f"stall_window must be >= 1 iteration, got {stall_window}")
        t0 = time.perf_counter()
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        if T_base_cam.shape != (4, 4) or not np.all(np.isfinite(T_base_cam)):
            return IKResult(np.asarray(qpos_start)[self._qadr].copy(), False, False, np.inf, np.inf, 0,
                            "invalid_target", time_ms=0.0)
        T_world_target = self._T_world_base @ T_base_cam
        blocked = self._target_blocked(T_world_target, qpos_start)
        if blocked:
            q = np.asarray(qpos_start)[self._qadr].copy()
            return IKResult(q, False, False, np.inf, np.inf, 0, blocked, time_ms=(time.perf_counter() - t0) * 1e3)
        self._frame.set_target(mink.SE3.from_matrix(T_world_target))
        q0 = np.asarray(qpos_start, dtype=float).copy()
        self._posture.set_target(q0)
        res = self._run(q0, T_world_target, self._limits_basic, stall_window=stall_window)
        if res.reason == "collision":
            # Re-solve from the start with collision avoidance active in the QP.
            res2 = self._run(q0, T_world_target, self._limits_basic + [self._collision_limit],
                             self.config.max_iterations_collision, stall_window=stall_window)
            res2.iterations += res.iterations
            res = res2
        res.time_ms = (time.perf_counter() - t0) * 1e3
        return res

    def _target_blocked(self, T_world_target: NDArray, qpos: NDArray) -> str:
        """Cheap geometric rejection: a lens under the table top or inside the object."""
        p = T_world_target[:3, 3]
        if p[2] < self.config.min_camera_height:
            return "target_below_table"
        a = self.wc.ids.object_qpos
        r = float(np.linalg.norm(self.wc.object_mesh.extents)) / 2
        if self.wc.ids.object_geoms[0] not in self._ignore and np.linalg.norm(p - np.asarray(qpos)[a: a + 3]) < r:
            return "target_inside_object"
        return ""

    def step_towards(
        self, T_base_site: NDArray[np.float64], qpos: NDArray[np.float64], period: float,
        max_velocity: float = 2.0, iterations: int = 3, avoid_collisions: bool = False,
        may_touch: Iterable[int] = (),
    ) -> IKResult:
        """The nearest motion towards a target that one control ``period`` allows.

        Runs ``iterations`` differential-IK steps whose joint speed is capped at
        ``max_velocity`` (rad/s) over ``period`` seconds in total, starting from ``qpos``. The
        result's ``converged`` says whether the target was reached; otherwise the motion is
        the clipped, feasible part of it (``reason == "clipped"``). ``avoid_collisions`` adds
        mink's ``CollisionAvoidanceLimit`` between the arm and the *static* geometry (the table
        and the cell; not the other arm, which moves and keeps clear of this one itself) to every
        step's QP: a redundant arm then uses its null space to keep its links
        ``min_collision_distance`` clear instead of driving one into the table. ``may_touch``
        (geom ids) leaves static geoms out of that set: the target of a contact task, e.g. the
        socket an insertion pushes the grasped part into, which the arm must be allowed to
        approach closer than the clearance (the caller watches that contact itself).
        """
        t0 = time.perf_counter()
        T_base_site = np.asarray(T_base_site, dtype=float)
        q0 = np.asarray(qpos, dtype=float).copy()
        if T_base_site.shape != (4, 4) or not np.all(np.isfinite(T_base_site)):
            raise ValueError("step_towards: the target must be a finite 4x4 pose")
        T_world_target = self._T_world_base @ T_base_site
        self._frame.set_target(mink.SE3.from_matrix(T_world_target))
        self._posture.set_target(q0)
        if self._step_limits is None or self._step_limits[0] != max_velocity:
            prefix = SENSING if self.arm == "sensing" else MANIP
            vel = {prefix + j: max_velocity for j in ARM_JOINTS}
            self._step_limits = (max_velocity, [mink.ConfigurationLimit(self.model), mink.VelocityLimit(self.model, vel)])
        limits = self._step_limits[1] + ([self._static_collision_limit(may_touch)] if avoid_collisions else [])
        res = self._run(q0, T_world_target, limits, iterations, dt=period / iterations, stall=False)
        if not res.converged:
            res.reason = "clipped"
        res.time_ms = (time.perf_counter() - t0) * 1e3
        return res

    def _static_collision_limit(self, may_touch: Iterable[int]) -> mink.CollisionAvoidanceLimit:
        key = frozenset(int(g) for g in may_touch)
        limit = self._static_collision_limits.get(key)
        if limit is None:
            unknown = key - set(self._static_geoms)
            if unknown:
                raise ValueError(f"may_touch: geoms {sorted(unknown)} are not static obstacles of the "
                                 f"{self.arm} arm (its own links, the other arm and ignored geoms are "
                                 "never avoided by step_towards)")
            cfg = self.config
            limit = mink.CollisionAvoidanceLimit(
                self.model,
                geom_pairs=[(self._arm_geom_list, [g for g in self._static_geoms if g not in key])],
                minimum_distance_from_collisions=cfg.min_collision_distance,
                collision_detection_distance=cfg.collision_detection_distance,
            )
            self._static_collision_limits[key] = limit
        return limit

    def _run(self, q0, T_world_target, limits, max_iterations: int | None = None, dt: float | None = None,
             stall: bool = True, stall_window: int | None = None) -> IKResult:
        cfg = self.config
        dt = cfg.dt if dt is None else dt
        conf = self.configuration
        # Physics can leave a joint a hair past its limit; mink's limit constraints would then
        # make the QP infeasible, so the solve starts from the clamped configuration.
        q0 = np.asarray(q0, dtype=float).copy()
        q0[self._qadr] = np.clip(q0[self._qadr], self.joint_lower + 1e-6, self.joint_upper - 1e-6)
        conf.update(q0)
        tasks = [self._frame, self._posture]
        history: list[float] = []
        converged = False
        it = 0
        reason = "max_iterations"
        for it in range(1, (max_iterations or cfg.max_iterations) + 1):
            try:
                vel = mink.solve_ik(
                    conf, tasks, dt, solver="daqp", damping=cfg.damping, limits=limits, constraints=[self._freeze]
                )
            except mink.NoSolutionFound:
                reason = "qp_infeasible"
                break
            conf.integrate_inplace(vel, dt)
            dp, dr = pose_error(self._site_pose(), T_world_target)
            if dp <= cfg.pos_tol and dr <= cfg.rot_tol_deg:
                converged = True
                reason = "ok"
                break
            err = dp + np.radians(dr) * 0.1  # metres + 10 cm per radian
            history.append(err)
            # Stalled: the best error of the last window is no better than the best before it
            # (robust to oscillation near a constraint).
            W = cfg.stall_window if stall_window is None else stall_window
            if stall and len(history) > W:
                best_recent, best_before = min(history[-W:]), min(history[:-W])
                if best_before - best_recent < max(cfg.stall_improvement, cfg.stall_relative * best_recent):
                    reason = "stalled"
                    break
        q_full = conf.q.copy()
        # Final check on a forward pass (positions, limits, contacts).
        mujoco.mj_forward(self.model, self._data)
        dp, dr = pose_error(self._site_pose(), T_world_target)
        q_arm = q_full[self._qadr]
        within = bool(
            np.all(q_arm >= self.joint_lower - self.config.joint_limit_margin)
            and np.all(q_arm <= self.joint_upper + self.config.joint_limit_margin)
        )
        contacts = self._arm_contacts()
        feasible = converged and within and not contacts
        if converged and not within:
            reason = "joint_limits"
        elif converged and contacts:
            reason = "collision"
        return IKResult(q_arm.copy(), feasible, converged, dp, dr, it, reason, contacts)

    def path_contacts(self, qpos_start: NDArray[np.float64], q_target: NDArray[np.float64], steps: int = 16
                      ) -> list[tuple[str, str]]:
        """Contacts of the arm along the straight joint-space path from ``qpos_start`` (full qpos;
        its arm joints are the start) to the arm joints ``q_target`` -- the path
        :class:`~activepose_envs.trajectory.JointTrajectory` executes -- checked at ``steps``
        evenly spaced configurations; empty when the path is clear. The other DoFs stay at
        their ``qpos_start`` values."""
        m = self.model
        if getattr(self, "_path_data", None) is None:
            self._path_data = mujoco.MjData(m)  # its own state: the IK's data stays untouched
        d = self._path_data
        q0 = np.asarray(qpos_start, dtype=float)
        a0 = q0[self._qadr].copy()
        a1 = np.asarray(q_target, dtype=float)
        for s in np.linspace(0.0, 1.0, max(2, int(steps)))[1:]:
            d.qpos[:] = q0
            d.qpos[self._qadr] = a0 + s * (a1 - a0)
            # contacts need the geoms' poses only: kinematics and collision, not the rest of
            # mj_fwdPosition (inertia, constraints), which cost ~3x as much here
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            contacts = self._arm_contacts(d)
            if contacts:
                return contacts
        return []

    def plan_path(self, qpos_start: NDArray[np.float64], q_target: NDArray[np.float64],
                  via: Sequence[NDArray[np.float64]] = (), steps: int = 16) -> NDArray[np.float64] | None:
        """A collision-checked joint path from ``qpos_start`` (full qpos; its arm joints are the
        start) to the arm joints ``q_target``: the arm waypoints ``(K, 7)``, start and target
        included, that :class:`~activepose_envs.trajectory.JointTrajectory` executes. The straight
        path when :meth:`path_contacts` finds it clear, else the first of the arm configurations
        ``via`` (e.g. the home pose) that both straight segments reach without contact; ``None``
        when neither is clear (the other DoFs stay at their ``qpos_start`` values)."""
        q0 = np.asarray(qpos_start, dtype=float)
        a0, a1 = q0[self._qadr].copy(), np.asarray(q_target, dtype=float)
        if not self.path_contacts(q0, a1, steps):
            return np.vstack([a0, a1])
        for v in via:
            v = np.asarray(v, dtype=float)
            if self.path_contacts(q0, v, steps):
                continue
            qv = q0.copy()
            qv[self._qadr] = v
            if not self.path_contacts(qv, a1, steps):
                return np.vstack([a0, v, a1])
        return None

    def _arm_contacts(self, d: mujoco.MjData | None = None) -> list[tuple[str, str]]:
        d, m = (self._data if d is None else d), self.model
        if not d.ncon:
            return []
        if self._contact_masks is None:
            self._contact_masks = (geom_mask(m, self.arm_geoms), geom_mask(m, self._ignore))
        arm, ignore = self._contact_masks
        g1, g2, dist = contact_arrays(d)
        # The arm against anything else, and against itself (MuJoCo already filters
        # parent-child pairs and the Menagerie's explicit excludes).
        hit = (arm[g1] | arm[g2]) & ~(ignore[g1] | ignore[g2]) & (dist < 0)
        return [(_geom_label(m, a), _geom_label(m, b)) for a, b in zip(g1[hit].tolist(), g2[hit].tolist())]


def _geom_label(model: mujoco.MjModel, g: int) -> str:
    """A geom's name, or ``<body>/geom<id>`` for an unnamed one (the labels of ``IKResult.contacts``)."""
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    if name:
        return name
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g]))
    return f"{body}/geom{g}"


class CameraIK(ArmIK):
    """The sensing arm's wrist-camera IK: targets are OpenCV camera poses ``T_base_cam``."""

    def __init__(self, workcell: Workcell, config: IKConfig = IKConfig()):
        super().__init__(workcell, "sensing", "wrist_cam_optical", config)

    def camera_pose(self, qpos: NDArray[np.float64]) -> NDArray[np.float64]:
        """``T_base_cam`` (OpenCV) for a full qpos vector (forward kinematics)."""
        return self.site_pose(qpos)
