"""An object-only scene for rendering a part from arbitrary camera poses.

Used for the offline canonical views (paper Sec. IV-A), estimator calibration, and the
"robot imagination" of NBV scoring: the CAD model at a given pose ``T_cam_obj`` in front of
a camera with given intrinsics, optionally resting on a table plane (so the depth image
looks like the real one, with the support surface around the part).

The scene is small (one mesh, one plane, one light), so renders are cheap. It looks like
the workcell's wrist view (same headlight, the part's ``object_metal`` material, the table
colour, and the key light ``KEY_LIGHT_HEIGHT`` above the table shining straight down, placed
in the table's frame at every render because here the camera is fixed and the scene moves):
the RGB crops of canonical views, assessor training views and imagined views must come from
the same image distribution as the real crops the assessor judges.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh
from numpy.typing import NDArray

from .camera import CameraIntrinsics
from .depth_noise import D435NoiseConfig, apply_d435_noise
from .geometry import R_MJCAM_CVCAM, matrix_to_quat_wxyz
from .rendering import Frame, Renderer
from .workcell import KEY_LIGHT_HEIGHT


@dataclass(frozen=True)
class ObjectSceneConfig:
    with_table: bool = True
    table_rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.36, 1.0)
    object_rgba: tuple[float, float, float, float] = (0.62, 0.64, 0.68, 1.0)
    object_specular: float = 0.6  # the workcell's ``object_metal`` material
    object_shininess: float = 0.5
    max_size: tuple[int, int] = (640, 480)


class ObjectScene:
    """Render ``mesh`` at ``T_cam_obj`` (OpenCV camera) with any pinhole intrinsics.

    With ``with_table``, the table plane is placed under the object: pass ``T_cam_table``
    (the pose of a z-up plane frame whose z = 0 is the table top) or leave it None to put
    the plane just under the object's lowest point along the world direction ``up_cam``.
    """

    def __init__(self, mesh: trimesh.Trimesh, config: ObjectSceneConfig = ObjectSceneConfig()):
        self.mesh = mesh
        self.config = config
        spec = mujoco.MjSpec()
        spec.visual.global_.offwidth = config.max_size[0]
        spec.visual.global_.offheight = config.max_size[1]
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
        spec.visual.map.znear = 0.005
        spec.visual.map.zfar = 50.0
        spec.stat.extent = 1.0
        spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
        spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
        spec.visual.headlight.specular = [0.1, 0.1, 0.1]
        # pos/dir are set per render from the table frame (see render()).
        spec.worldbody.add_light(name="key", pos=[0, 0, KEY_LIGHT_HEIGHT], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6],
                                 specular=[0.2, 0.2, 0.2], castshadow=False, mode=mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
        spec.add_mesh(
            name="part",
            uservert=np.asarray(mesh.vertices, dtype=np.float32).ravel().tolist(),
            userface=np.asarray(mesh.faces, dtype=np.int32).ravel().tolist(),
        )
        obj = spec.worldbody.add_body(name="object", mocap=True)
        spec.add_material(name="object_metal", rgba=list(config.object_rgba), specular=config.object_specular,
                          shininess=config.object_shininess)
        obj.add_geom(name="object", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="part",
                     material="object_metal", contype=0, conaffinity=0)
        table = spec.worldbody.add_body(name="table", mocap=True)
        table.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[1.0, 1.0, 0.01], pos=[0, 0, -0.01],
                       rgba=list(config.table_rgba), contype=0, conaffinity=0)
        spec.worldbody.add_camera(name="cam", pos=[0, 0, 0], quat=[1, 0, 0, 0], resolution=list(config.max_size),
                                  sensor_size=[1.0, 1.0], focal_pixel=[500.0, 500.0], principal_pixel=[0, 0])
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._obj_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "object")
        self._table_mocap = 1
        self._renderer: Renderer | None = None

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.model)
        return self._renderer

    def _set_intrinsics(self, K: CameraIntrinsics) -> None:
        m = self.model
        # Sensor of W x H "pixels" of 1 unit each: focal and principal offsets are in pixels.
        m.cam_sensorsize[0] = [K.width, K.height]
        m.cam_resolution[0] = [K.width, K.height]
        m.cam_intrinsic[0] = [K.fx, K.fy, -(K.cx - K.width / 2.0), -(K.cy - K.height / 2.0)]

    def render(
        self,
        T_cam_obj: NDArray,
        intrinsics: CameraIntrinsics,
        *,
        T_cam_table: NDArray | None = None,
        rgb: bool = True,
        noise: D435NoiseConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> tuple[Frame, NDArray[np.bool_]]:
        """Render the part; returns the frame and the object mask (H, W) bool.

        The camera sits at the world origin; the object and table are moved instead.
        ``noise`` applies the D435 depth model (then ``rng`` is required).
        """
        if intrinsics.width > self.config.max_size[0] or intrinsics.height > self.config.max_size[1]:
            raise ValueError(f"intrinsics {intrinsics.width}x{intrinsics.height} exceed the scene's max_size")
        self._set_intrinsics(intrinsics)
        T_world_cvcam = np.eye(4)
        # MuJoCo camera at the origin with OpenCV -> MuJoCo axis flip.
        self.model.cam_quat[0] = matrix_to_quat_wxyz(R_MJCAM_CVCAM)
        self.model.cam_pos[0] = 0.0
        T_world_obj = T_world_cvcam @ np.asarray(T_cam_obj, dtype=float)
        self.data.mocap_pos[0] = T_world_obj[:3, 3]
        self.data.mocap_quat[0] = matrix_to_quat_wxyz(T_world_obj[:3, :3])
        if self.config.with_table:
            if T_cam_table is None:
                raise ValueError("with_table=True needs T_cam_table (the table-top frame in the camera frame)")
            T_world_table = T_world_cvcam @ np.asarray(T_cam_table, dtype=float)
            self.data.mocap_pos[1] = T_world_table[:3, 3]
            self.data.mocap_quat[1] = matrix_to_quat_wxyz(T_world_table[:3, :3])
            # The key light hangs above the table and shines along -up, as in the workcell.
            up = T_world_table[:3, 2]
            self.model.light_pos[0] = T_world_table[:3, 3] + KEY_LIGHT_HEIGHT * up
            self.model.light_dir[0] = -up
        else:
            self.data.mocap_pos[1] = [0.0, 0.0, -1e3]
        mujoco.mj_forward(self.model, self.data)
        f = self.renderer.render(self.data, 0, intrinsics.width, intrinsics.height, rgb=rgb, depth=True,
                                 segmentation=True)
        mask = f.segmentation == self._obj_geom
        if noise is not None:
            if rng is None:
                raise ValueError("noise needs an rng")
            f.depth = apply_d435_noise(f.depth, intrinsics.fx, rng, noise)
        return f, mask

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def table_frame_under(T_cam_obj: NDArray, mesh: trimesh.Trimesh, up_obj: NDArray) -> NDArray:
    """Table-top frame (in the camera frame) under an object whose "up" is ``up_obj``.

    ``up_obj`` is the world z axis expressed in the object frame; the table plane touches
    the mesh's lowest vertex along it.
    """
    up = np.asarray(up_obj, dtype=float)
    up = up / np.linalg.norm(up)
    lowest = float(np.min(mesh.vertices @ up))
    # Orthonormal frame with z = up (in the object frame), origin on the plane below the part.
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, up)
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    T_obj_table = np.eye(4)
    T_obj_table[:3, :3] = np.column_stack([x, y, up])
    T_obj_table[:3, 3] = lowest * up
    return np.asarray(T_cam_obj) @ T_obj_table


__all__ = ["ObjectScene", "ObjectSceneConfig", "table_frame_under"]
