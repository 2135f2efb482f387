"""The two-Panda workcell, built with ``mujoco.MjSpec``.

World frame = table frame: origin at the centre of the table top, z up, x away from the
robots' edge of the table. Both Pandas stand on the near edge (x < 0), side by side, yawed
towards the table centre, like the paper's dual-arm set-up:

* ``sensing/``: Panda without hand; a RealSense D435 in a housing on the flange. Its wrist
  camera ``sensing/wrist_cam`` (MuJoCo) and the site ``sensing/wrist_cam_optical`` (OpenCV
  axes: z forward through the lens, x right, y down) share one frame.
* ``manip/``: Panda with its hand.

A fixed, calibrated ``world_cam`` looks down at the workspace from above the far edge.
The object is a free body ``object`` (visual mesh + convex collision pieces). One combined
keyframe ``home`` holds both arms and the object.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field, replace
from typing import Callable

import mujoco
import numpy as np
import trimesh
from numpy.typing import NDArray

from . import assets
from .camera import D435_COLOR_640x480, D435_SENSOR_SIZE, CameraIntrinsics, camera_intrinsics, d435_intrinsics
from .geometry import R_MJCAM_CVCAM, make_pose, matrix_to_quat_wxyz

SENSING = "sensing/"
MANIP = "manip/"

#: Seven arm joints (without the prefix).
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))

#: Camera housing: D435 body is 90 x 25 x 25 mm; the optical centre sits at its front face.
HOUSING_SIZE = (0.045, 0.0125, 0.0125)  # half sizes (x along the flange x axis)
MOUNT_LENGTH = 0.02  # bracket between the flange and the housing
#: Half sizes of the occluder board (thin along its local z).
OCCLUDER_HALF_SIZE = (0.09, 0.07, 0.004)
#: Flange -> camera optical frame (OpenCV axes aligned with the flange, lens 2*half+mount ahead).
T_FLANGE_CAM = make_pose(np.eye(3), [0.0, 0.0, MOUNT_LENGTH + 2 * HOUSING_SIZE[2] + 0.001])


#: Height of the workcell's key light above the table top (the object-only scenes of
#: :mod:`activepose_envs.object_scene` place theirs the same way).
KEY_LIGHT_HEIGHT = 2.2


@dataclass(frozen=True)
class WorkcellConfig:
    """Geometry of the workcell. Distances in metres, angles in radians."""

    table_size: tuple[float, float] = (1.4, 1.0)  # x, y extent of the top
    table_thickness: float = 0.04
    table_height: float = 0.75  # top surface height above the floor (world z = 0 at the top)
    sensing_base: tuple[float, float, float] = (-0.40, 0.30, 0.0)  # x, y, yaw
    manip_base: tuple[float, float, float] = (-0.40, -0.30, 0.0)
    #: Workspace on the table top where objects are placed (x_min, x_max, y_min, y_max).
    workspace: tuple[float, float, float, float] = (-0.05, 0.15, -0.12, 0.12)
    sensing_home: tuple[float, ...] = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)
    manip_home: tuple[float, ...] = (0.0, -0.6, 0.0, -2.6, 0.0, 2.0, 0.785)
    wrist_intrinsics: CameraIntrinsics = D435_COLOR_640x480
    world_cam_eye: tuple[float, float, float] = (0.65, 0.0, 1.05)
    world_cam_target: tuple[float, float, float] = (0.08, 0.0, 0.0)
    world_intrinsics: CameraIntrinsics = D435_COLOR_640x480
    timestep: float = 0.002
    #: Smallest offscreen buffer (width, height); the model's buffer also covers both cameras'
    #: configured sizes. Images up to this size can be rendered.
    offscreen_size: tuple[int, int] = (640, 480)
    shadows: bool = False
    msaa_samples: int = 0

    def with_offscreen_at_least(self, *sizes: tuple[int, int]) -> "WorkcellConfig":
        """This config with an offscreen buffer that holds every ``(width, height)`` in ``sizes``."""
        w = max([self.offscreen_size[0], *(s[0] for s in sizes)])
        h = max([self.offscreen_size[1], *(s[1] for s in sizes)])
        if (w, h) == tuple(self.offscreen_size):
            return self
        return replace(self, offscreen_size=(int(w), int(h)))


@dataclass
class WorkcellIds:
    """Indices into the compiled model that the rest of the code needs."""

    sensing_qpos: NDArray[np.int64]
    sensing_dof: NDArray[np.int64]
    sensing_act: NDArray[np.int64]
    manip_qpos: NDArray[np.int64]
    manip_dof: NDArray[np.int64]
    manip_act: NDArray[np.int64]
    object_body: int
    object_qpos: int  # start of the 7 free-joint qpos
    object_dof: int
    object_geoms: NDArray[np.int64]
    object_visual_geom: int
    wrist_cam: int
    world_cam: int
    wrist_site: int
    sensing_flange_site: int
    manip_flange_site: int
    sensing_base_body: int
    manip_base_body: int
    table_geom: int
    key_home: int
    grasp_weld: int
    occluder_mocap: int
    tcp_site: int
    hand_geoms: NDArray[np.int64]


@dataclass
class Workcell:
    """A compiled workcell: model, its ids and the spec it came from."""

    model: mujoco.MjModel
    ids: WorkcellIds
    config: WorkcellConfig
    object_mesh: trimesh.Trimesh
    T_flange_cam: NDArray[np.float64] = field(default_factory=lambda: T_FLANGE_CAM.copy())

    def make_data(self) -> mujoco.MjData:
        """Fresh data at the ``home`` keyframe, forward kinematics done."""
        data = mujoco.MjData(self.model)
        mujoco.mj_resetDataKeyframe(self.model, data, self.ids.key_home)
        mujoco.mj_forward(self.model, data)
        return data

    def T_world_base(self, arm: str = "sensing") -> NDArray[np.float64]:
        """Pose of an arm's base (``link0``) in the world. Fixed: read from the model."""
        b = self.ids.sensing_base_body if arm == "sensing" else self.ids.manip_base_body
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, self.model.body_quat[b])
        return make_pose(R.reshape(3, 3), self.model.body_pos[b])

    def wrist_intrinsics(self, width: int | None = None, height: int | None = None) -> CameraIntrinsics:
        c = self.config.wrist_intrinsics
        return camera_intrinsics(self.model, self.ids.wrist_cam, width or c.width, height or c.height)

    def world_intrinsics(self, width: int | None = None, height: int | None = None) -> CameraIntrinsics:
        c = self.config.world_intrinsics
        return camera_intrinsics(self.model, self.ids.world_cam, width or c.width, height or c.height)

    def image_intrinsics(self, camera: str, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of a ``width x height`` image of the ``"wrist"`` or ``"world"`` camera.

        A camera configured as the D435 (:data:`~activepose_envs.camera.D435_COLOR_640x480`,
        the default) gets the D435 mode of that size (:func:`~activepose_envs.camera.d435_intrinsics`:
        the 640x480 frustum at 4:3 and other aspect ratios, the wider 16:9 colour modes up to
        1280x720); any other configured camera its own frustum sampled at that size. Render
        such an image with ``Renderer.render(..., intrinsics=K)``.
        """
        if camera not in ("wrist", "world"):
            raise ValueError(f"camera must be 'wrist' or 'world', got {camera!r}")
        configured = self.config.wrist_intrinsics if camera == "wrist" else self.config.world_intrinsics
        cam_id = self.ids.wrist_cam if camera == "wrist" else self.ids.world_cam
        sampled = camera_intrinsics(self.model, cam_id, width, height)
        if configured != D435_COLOR_640x480:
            return sampled
        mode = d435_intrinsics(width, height)
        return sampled if sampled.matches(mode) else mode


def _yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _load_panda(with_hand: bool, parent_option: mujoco.MjOption | None = None) -> mujoco.MjSpec:
    xml = assets.panda_xml(with_hand)
    child = mujoco.MjSpec.from_file(str(xml))
    # Absolute mesh paths so the combined spec can be written with to_xml() and reloaded.
    meshdir = pathlib.Path(xml).parent / (child.meshdir or "")
    for mesh in child.meshes:
        if mesh.file and not pathlib.Path(mesh.file).is_absolute():
            mesh.file = str(meshdir / mesh.file)
    child.meshdir = ""
    # Drop the model's own world light (the scene adds its own) and keyframe (we add one).
    for light in list(child.lights):
        child.delete(light)
    for key in list(child.keys):
        child.delete(key)
    # The Franka controller compensates gravity; without this the position servos sag by
    # several millimetres at the flange.
    for body in child.bodies:
        body.gravcomp = 1.0
    return child


def _add_camera(body: mujoco.MjsBody, name: str, T_body_cvcam: NDArray, intr: CameraIntrinsics) -> None:
    R_mj = T_body_cvcam[:3, :3] @ R_MJCAM_CVCAM
    body.add_camera(
        name=name,
        pos=T_body_cvcam[:3, 3].tolist(),
        quat=matrix_to_quat_wxyz(R_mj).tolist(),
        resolution=[intr.width, intr.height],
        sensor_size=list(D435_SENSOR_SIZE),
        focal_pixel=[intr.fx, intr.fy],
        # MuJoCo's principal point is an offset from the image centre, in the direction
        # opposite to OpenCV's pixel axes (see camera.PRINCIPAL_SIGN).
        principal_pixel=[intr.width / 2.0 - intr.cx, intr.height / 2.0 - intr.cy],
    )


def _add_object(spec: mujoco.MjSpec, mesh: trimesh.Trimesh, collision: tuple[trimesh.Trimesh, ...], pos) -> None:
    spec.add_material(name="object_metal", rgba=[0.62, 0.64, 0.68, 1.0], specular=0.6, shininess=0.5)
    spec.add_mesh(
        name="object_visual",
        uservert=np.asarray(mesh.vertices, dtype=np.float32).ravel().tolist(),
        userface=np.asarray(mesh.faces, dtype=np.int32).ravel().tolist(),
    )
    body = spec.worldbody.add_body(name="object", pos=list(pos))
    body.add_freejoint(name="object_free")
    body.add_geom(
        name="object_visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname="object_visual",
        material="object_metal",
        contype=0,
        conaffinity=0,
        group=0,
        density=7800.0,
    )
    for i, piece in enumerate(collision):
        spec.add_mesh(
            name=f"object_col{i}",
            uservert=np.asarray(piece.vertices, dtype=np.float32).ravel().tolist(),
            userface=np.asarray(piece.faces, dtype=np.int32).ravel().tolist(),
        )
        body.add_geom(
            name=f"object_col{i}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"object_col{i}",
            group=3,
            rgba=[0.8, 0.3, 0.3, 0.5],
            density=0.0,  # mass comes from the exact visual mesh
            friction=[0.8, 0.02, 0.001],
            solref=[0.004, 1.0],
        )


def build_spec(
    object_mesh: trimesh.Trimesh,
    object_collision: tuple[trimesh.Trimesh, ...] | None = None,
    config: WorkcellConfig = WorkcellConfig(),
) -> mujoco.MjSpec:
    """Assemble the workcell spec (uncompiled) around one object mesh (metres, part frame)."""
    if object_collision is None or len(object_collision) == 0:
        object_collision = (object_mesh.convex_hull,)
    spec = mujoco.MjSpec()
    spec.modelname = "activepose_workcell"
    spec.compiler.degree = False
    # Match the Panda's options so attaching does not warn.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.impratio = 10.0
    spec.option.timestep = config.timestep
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.visual.global_.offwidth = max(config.offscreen_size[0], config.wrist_intrinsics.width,
                                       config.world_intrinsics.width)
    spec.visual.global_.offheight = max(config.offscreen_size[1], config.wrist_intrinsics.height,
                                        config.world_intrinsics.height)
    spec.visual.quality.shadowsize = 2048 if config.shadows else 0
    spec.visual.quality.offsamples = config.msaa_samples
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.visual.headlight.specular = [0.1, 0.1, 0.1]
    spec.visual.map.znear = 0.005
    spec.visual.map.zfar = 50.0
    spec.stat.extent = 2.0
    spec.stat.center = [0.0, 0.0, 0.3]

    wb = spec.worldbody
    # Lighting: the headlight plus one key light from above (each light costs ~20% of the
    # software-rendering frame rate); shadows only when asked.
    wb.add_light(name="key", pos=[0.2, 0.0, KEY_LIGHT_HEIGHT], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6],
                 specular=[0.2, 0.2, 0.2], castshadow=config.shadows)

    # Floor and table (world z = 0 at the table top).
    spec.add_material(name="floor", rgba=[0.35, 0.36, 0.38, 1])
    spec.add_material(name="table", rgba=[0.55, 0.45, 0.36, 1])
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05],
                pos=[0, 0, -config.table_height], material="floor")
    tx, ty = config.table_size
    wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[tx / 2, ty / 2, config.table_thickness / 2],
                pos=[0, 0, -config.table_thickness / 2], material="table", friction=[0.8, 0.02, 0.001])
    leg_h = config.table_height - config.table_thickness
    for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        wb.add_geom(name=f"table_leg{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, leg_h / 2],
                    pos=[sx * (tx / 2 - 0.05), sy * (ty / 2 - 0.05), -config.table_thickness - leg_h / 2],
                    material="table", contype=0, conaffinity=0)

    # Sensing arm: Panda without hand, camera on the flange.
    sensing = _load_panda(with_hand=False)
    flange = sensing.body("attachment")
    flange.add_site(name="flange", pos=[0, 0, 0], size=[0.005, 0.005, 0.005], group=4)
    sensing.add_material(name="housing", rgba=[0.12, 0.12, 0.13, 1.0])
    flange.add_geom(name="cam_mount", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.02, MOUNT_LENGTH / 2, 0],
                    pos=[0, 0, MOUNT_LENGTH / 2], material="housing", mass=0.05)
    flange.add_geom(name="cam_housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HOUSING_SIZE),
                    pos=[0, 0, MOUNT_LENGTH + HOUSING_SIZE[2]], material="housing", mass=0.07)
    flange.add_site(name="wrist_cam_optical", pos=T_FLANGE_CAM[:3, 3].tolist(),
                    quat=matrix_to_quat_wxyz(T_FLANGE_CAM[:3, :3]).tolist(), size=[0.004, 0.004, 0.004], group=4)
    _add_camera(flange, "wrist_cam", T_FLANGE_CAM, config.wrist_intrinsics)

    manip = _load_panda(with_hand=True)
    hand = manip.body("hand")
    hand.add_site(name="flange", pos=[0, 0, 0], size=[0.005, 0.005, 0.005], group=4)
    hand.add_site(name="tcp", pos=[0, 0, 0.1034], size=[0.005, 0.005, 0.005], group=4)

    for child, prefix, (x, y, yaw) in ((sensing, SENSING, config.sensing_base), (manip, MANIP, config.manip_base)):
        frame = wb.add_frame(pos=[x, y, 0.0], quat=_yaw_quat(yaw))
        spec.attach(child, prefix=prefix, frame=frame)

    # World camera: fixed, calibrated, looking at the workspace.
    from .geometry import look_at

    T_world_cam = look_at(config.world_cam_eye, config.world_cam_target)
    _add_camera(wb, "world_cam", T_world_cam, config.world_intrinsics)

    x0, x1, y0, y1 = config.workspace
    _add_object(spec, object_mesh, tuple(object_collision), [(x0 + x1) / 2, (y0 + y1) / 2, 0.1])

    # Grasp: a weld between the hand and the object, inactive until an env activates it
    # (the tracking envs start with the part in the closed gripper). While it is active the
    # hand's collision geoms and the object do not collide (the fingers hold it by the weld).
    spec.add_equality(name="grasp", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                      name1=MANIP + "hand", name2="object", active=False, solref=[0.005, 1.0])
    for part in ("hand", "left_finger", "right_finger"):
        spec.add_exclude(bodyname1=MANIP + part, bodyname2="object")
    # Occluder for the temporary-occlusion scenario: a mocap board, parked under the floor.
    spec.add_material(name="occluder", rgba=[0.15, 0.25, 0.55, 1.0])
    occ = wb.add_body(name="occluder", mocap=True, pos=[0.0, 0.0, -5.0])
    occ.add_geom(name="occluder", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(OCCLUDER_HALF_SIZE),
                 material="occluder", contype=0, conaffinity=0)

    # Contacts the arm links make with their own base are excluded by the Menagerie already.
    return spec


def compile_workcell(
    object_mesh: trimesh.Trimesh,
    object_collision: tuple[trimesh.Trimesh, ...] | None = None,
    config: WorkcellConfig = WorkcellConfig(),
    customize: "Callable[[mujoco.MjSpec], None] | None" = None,
) -> Workcell:
    """Build and compile the workcell; add the combined ``home`` keyframe.

    ``customize(spec)``, if given, edits the spec before compilation (e.g. the peg-in-hole
    env adds its socket); it must not add degrees of freedom (the keyframe assumes none).
    """
    spec = build_spec(object_mesh, object_collision, config)
    if customize is not None:
        customize(spec)
    model = spec.compile()
    ids = _collect_ids(model)
    # Combined keyframe: both arms at home, object resting in the middle of the workspace.
    qpos = model.qpos0.copy()
    qpos[ids.sensing_qpos] = config.sensing_home
    qpos[ids.manip_qpos[:7]] = config.manip_home
    qpos[ids.manip_qpos[7:]] = 0.04  # open fingers
    x0, x1, y0, y1 = config.workspace
    z_rest = -float(object_mesh.bounds[0, 2]) + 1e-4
    qpos[ids.object_qpos: ids.object_qpos + 7] = [(x0 + x1) / 2, (y0 + y1) / 2, z_rest, 1, 0, 0, 0]
    ctrl = np.zeros(model.nu)
    ctrl[ids.sensing_act] = config.sensing_home
    ctrl[ids.manip_act[:7]] = config.manip_home
    if len(ids.manip_act) > 7:
        ctrl[ids.manip_act[7]] = 255.0
    spec.add_key(name="home", qpos=qpos.tolist(), ctrl=ctrl.tolist())
    model = spec.compile()
    ids = _collect_ids(model)
    return Workcell(model=model, ids=ids, config=config, object_mesh=object_mesh)


def _subtree_geoms(model: mujoco.MjModel, body: int) -> list[int]:
    bodies = {body}
    for b in range(body + 1, model.nbody):
        if model.body_parentid[b] in bodies:
            bodies.add(b)
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies]


def _collect_ids(model: mujoco.MjModel) -> WorkcellIds:
    def jid(name: str) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise KeyError(f"joint {name!r} missing from the workcell")
        return i

    def named(obj: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(model, obj, name)
        if i < 0:
            raise KeyError(f"{name!r} missing from the workcell")
        return i

    s_j = [jid(SENSING + j) for j in ARM_JOINTS]
    m_j = [jid(MANIP + j) for j in ARM_JOINTS] + [jid(MANIP + "finger_joint1"), jid(MANIP + "finger_joint2")]
    act_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
    s_act = [a for a, n in enumerate(act_names) if n.startswith(SENSING)]
    m_act = [a for a, n in enumerate(act_names) if n.startswith(MANIP)]
    obj_body = named(mujoco.mjtObj.mjOBJ_BODY, "object")
    free = jid("object_free")
    obj_geoms = np.flatnonzero(model.geom_bodyid == obj_body)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    return WorkcellIds(
        sensing_qpos=model.jnt_qposadr[s_j].astype(np.int64),
        sensing_dof=model.jnt_dofadr[s_j].astype(np.int64),
        sensing_act=np.array(s_act, dtype=np.int64),
        manip_qpos=model.jnt_qposadr[m_j].astype(np.int64),
        manip_dof=model.jnt_dofadr[m_j].astype(np.int64),
        manip_act=np.array(m_act, dtype=np.int64),
        object_body=obj_body,
        object_qpos=int(model.jnt_qposadr[free]),
        object_dof=int(model.jnt_dofadr[free]),
        object_geoms=obj_geoms.astype(np.int64),
        object_visual_geom=named(mujoco.mjtObj.mjOBJ_GEOM, "object_visual"),
        wrist_cam=named(mujoco.mjtObj.mjOBJ_CAMERA, SENSING + "wrist_cam"),
        world_cam=named(mujoco.mjtObj.mjOBJ_CAMERA, "world_cam"),
        wrist_site=named(mujoco.mjtObj.mjOBJ_SITE, SENSING + "wrist_cam_optical"),
        sensing_flange_site=named(mujoco.mjtObj.mjOBJ_SITE, SENSING + "flange"),
        manip_flange_site=named(mujoco.mjtObj.mjOBJ_SITE, MANIP + "flange"),
        sensing_base_body=named(mujoco.mjtObj.mjOBJ_BODY, SENSING + "link0"),
        manip_base_body=named(mujoco.mjtObj.mjOBJ_BODY, MANIP + "link0"),
        table_geom=named(mujoco.mjtObj.mjOBJ_GEOM, "table"),
        key_home=int(key),
        grasp_weld=named(mujoco.mjtObj.mjOBJ_EQUALITY, "grasp"),
        occluder_mocap=int(model.body_mocapid[named(mujoco.mjtObj.mjOBJ_BODY, "occluder")]),
        tcp_site=named(mujoco.mjtObj.mjOBJ_SITE, MANIP + "tcp"),
        hand_geoms=np.array(_subtree_geoms(model, named(mujoco.mjtObj.mjOBJ_BODY, MANIP + "hand")), dtype=np.int64),
    )
