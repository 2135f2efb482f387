"""Logging a compiled MuJoCo workcell to rerun: bodies, cameras and object poses.

Everything spatial is logged in the world (table) frame, z up:

* ``world/bodies/<body name>`` — one :class:`rerun.Mesh3D` per body (static, logged once):
  its visual geoms (MuJoCo groups 0-2) merged, mesh geoms from ``model.mesh_vert`` /
  ``model.mesh_face`` and boxes, spheres, ellipsoids, cylinders, capsules and planes
  triangulated, coloured by material (or ``geom_rgba``). Bodies welded to the world get a
  static :class:`rerun.Transform3D`; moving bodies (arms, object, occluder) get one per step
  (:meth:`SceneLogger.log_bodies`). Body names keep MuJoCo's prefixes, so the sensing arm's
  links are ``world/bodies/sensing/link0`` ... and the manipulation arm's ``world/bodies/manip/...``.
* ``world/cameras/<name>`` — the camera's OpenCV pose (``T_world_cam``);
  ``world/cameras/<name>/image`` — its :class:`rerun.Pinhole` (``camera_xyz=RDF``) with the
  images ``rgb`` (JPEG), ``depth`` (uint16 millimetres, lossless PNG) and ``mask`` (segmentation,
  1 = object).
* Object poses (:meth:`SceneLogger.log_object`): the object's own mesh at any pose and colour,
  e.g. the agent's estimate at ``world/object/estimate`` next to the true pose (the ``object``
  body, coloured :data:`TRUE_COLOR`).

Large meshes (the Panda's visual meshes have ~770k vertices) are simplified by vertex
clustering on a ``mesh_cell`` grid; the object's mesh is always logged exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np
import rerun as rr
import trimesh
from numpy.typing import NDArray

from ..camera import CameraIntrinsics, camera_intrinsics
from ..geometry import make_pose, mujoco_cam_to_opencv, quat_wxyz_to_matrix

#: Colours (RGBA, 0-255) used across the recordings.
TRUE_COLOR = (60, 200, 110, 255)  # the object at its true pose
ESTIMATE_COLOR = (255, 140, 0, 255)  # the agent's / tracker's estimate
INVALID_COLOR = (220, 40, 40, 255)  # an estimate flagged invalid, an infeasible request
CAMERA_COLOR = (80, 160, 255, 255)

#: Class ids of the ``mask`` segmentation images.
MASK_CLASSES = ((0, "background", (0, 0, 0, 0)), (1, "object", TRUE_COLOR))


@dataclass(frozen=True)
class SceneConfig:
    """How the static geometry is logged.

    ``mesh_cell``: vertex-clustering grid (metres) applied to every mesh geom (0: log them
    exactly; the MuJoCo meshes are unwelded, so even a tiny cell halves their size).
    ``geom_groups``: the MuJoCo geom
    groups to show (0-2 are visual by convention, 3 is the Panda's collision geometry).
    ``plane_half_size``: extent used for infinite planes (size 0). ``jpeg_quality``: of the
    logged RGB images. ``image_plane_distance``: frustum depth drawn in 3D (metres).
    """

    mesh_cell: float = 0.004
    geom_groups: tuple[int, ...] = (0, 1, 2)
    plane_half_size: float = 1.5
    jpeg_quality: int = 80
    image_plane_distance: float = 0.08


# ----------------------------------------------------------------------------- entity paths
def entity_path(*parts: str) -> str:
    """Join name parts into an entity path, escaping each piece (MuJoCo '/' prefixes nest)."""
    out: list[str] = []
    for p in parts:
        out.extend(rr.escape_entity_path_part(s) for s in str(p).split("/") if s)
    return "/".join(out)


def body_path(model: mujoco.MjModel, body: int) -> str:
    """``world/bodies/<body name>`` (``body_<id>`` for unnamed bodies)."""
    name = model.body(body).name or f"body_{body}"
    return entity_path("world", "bodies", name)


def camera_path(name: str) -> str:
    """``world/cameras/<name>``: the camera's pose; its pinhole and images are under ``/image``."""
    return entity_path("world", "cameras", name)


def image_path(name: str) -> str:
    return camera_path(name) + "/image"


# ----------------------------------------------------------------------------- geometry
def grow_trajectory(rec: rr.RecordingStream, path: str, points: list[NDArray], p: NDArray,
                    color: Sequence[int]) -> None:
    """Append ``p`` to ``points`` (a trajectory's positions so far) and log them at ``path``:
    a line strip, or a point until there are two."""
    points.append(np.asarray(p, dtype=float).copy())
    pts = np.array(points)
    rec.log(path, rr.LineStrips3D([pts], colors=[color], radii=0.0015) if len(pts) >= 2
            else rr.Points3D(pts, colors=[color], radii=0.003))


def simplify_mesh(vertices: NDArray, faces: NDArray, cell: float) -> tuple[NDArray, NDArray]:
    """Vertex clustering: merge the vertices in each ``cell``-sized voxel, drop collapsed faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if cell <= 0 or len(v) == 0:
        return v, f
    key = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    dims = key.max(axis=0) + 1
    lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    merged = np.zeros((counts.size, 3))
    np.add.at(merged, inv, v)
    merged /= counts[:, None]
    nf = inv[f]
    keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[keep]
    _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)  # duplicate faces
    return merged, nf[np.sort(first)]


def vertex_normals(vertices: NDArray, faces: NDArray) -> NDArray[np.float32]:
    """Area-weighted vertex normals (rerun shades meshes with them)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def geom_color(model: mujoco.MjModel, geom: int) -> NDArray[np.uint8]:
    """RGBA 0-255 of a geom: its material's colour if it has one, else ``geom_rgba``."""
    mat = int(model.geom_matid[geom])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[geom]
    return np.clip(np.round(np.asarray(rgba) * 255), 0, 255).astype(np.uint8)


def geom_local_mesh(model: mujoco.MjModel, geom: int, config: SceneConfig) -> tuple[NDArray, NDArray] | None:
    """Vertices and faces of one geom in its own frame, or ``None`` for unsupported types."""
    t = int(model.geom_type[geom])
    size = model.geom_size[geom]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_MESH:
        mid = int(model.geom_dataid[geom])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        v, f = model.mesh_vert[va: va + vn], model.mesh_face[fa: fa + fn]
        return simplify_mesh(v, f, config.mesh_cell)
    if t == G.mjGEOM_BOX:
        m = trimesh.creation.box(extents=2 * size)
    elif t == G.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    elif t == G.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(size)
    elif t == G.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=float(size[0]), height=2 * float(size[1]), sections=24)
    elif t == G.mjGEOM_CAPSULE:
        m = trimesh.creation.capsule(height=2 * float(size[1]), radius=float(size[0]), count=[12, 12])
    elif t == G.mjGEOM_PLANE:
        hx = float(size[0]) or config.plane_half_size
        hy = float(size[1]) or config.plane_half_size
        v = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
        return v, np.array([[0, 1, 2], [0, 2, 3]])
    else:  # height fields, SDFs, lines: not drawn
        return None
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@dataclass
class BodyMesh:
    """The merged visual geometry of one body, in the body frame."""

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    colors: NDArray[np.uint8]  # per vertex RGBA

    def archetype(self, color: tuple[int, int, int, int] | None = None) -> rr.Mesh3D:
        normals = vertex_normals(self.vertices, self.faces)
        if color is not None:
            return rr.Mesh3D(vertex_positions=self.vertices.astype(np.float32), triangle_indices=self.faces,
                             vertex_normals=normals, albedo_factor=color)
        return rr.Mesh3D(vertex_positions=self.vertices.astype(np.float32), triangle_indices=self.faces,
                         vertex_normals=normals, vertex_colors=self.colors)


def body_mesh(model: mujoco.MjModel, body: int, config: SceneConfig,
              geoms: list[int] | None = None) -> BodyMesh | None:
    """Merge a body's visual geoms (or the given ``geoms``) into one mesh in the body frame."""
    if geoms is None:
        geoms = [g for g in range(model.ngeom)
                 if model.geom_bodyid[g] == body and int(model.geom_group[g]) in config.geom_groups
                 and model.geom_rgba[g][3] > 0]
    vs, fs, cs = [], [], []
    n = 0
    for g in geoms:
        local = geom_local_mesh(model, g, config)
        if local is None:
            continue
        v, f = local
        T = make_pose(quat_wxyz_to_matrix(model.geom_quat[g]), model.geom_pos[g])
        vs.append(v @ T[:3, :3].T + T[:3, 3])
        fs.append(f + n)
        cs.append(np.tile(geom_color(model, g), (len(v), 1)))
        n += len(v)
    if not vs:
        return None
    return BodyMesh(np.vstack(vs), np.vstack(fs), np.vstack(cs))


def is_fixed_body(model: mujoco.MjModel, body: int) -> bool:
    """Welded to the world (no joint on the way, not a mocap body)."""
    return int(model.body_weldid[body]) == 0 and int(model.body_mocapid[body]) < 0


def body_transform(data: mujoco.MjData, body: int) -> rr.Transform3D:
    return rr.Transform3D(translation=data.xpos[body].copy(), mat3x3=data.xmat[body].reshape(3, 3).copy())


def pose_transform(T: NDArray) -> rr.Transform3D:
    """A 4x4 pose (child in parent) as a rerun transform."""
    T = np.asarray(T, dtype=float)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def mujoco_camera_pose(model: mujoco.MjModel, data: mujoco.MjData, camera: int) -> NDArray[np.float64]:
    """``T_world_cam`` of a MuJoCo camera with OpenCV axes (x right, y down, z forward)."""
    return mujoco_cam_to_opencv(make_pose(data.cam_xmat[camera].reshape(3, 3), data.cam_xpos[camera]))


def depth_to_mm(depth: NDArray) -> NDArray[np.uint16]:
    """Metres (0 = no return) to uint16 millimetres: lossless within 1 mm, half the bytes."""
    return np.clip(np.round(np.asarray(depth, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)


# ----------------------------------------------------------------------------- logger
class SceneLogger:
    """Logs one compiled model to a :class:`rerun.RecordingStream` (see the module docstring).

    ``object_body`` (optional) is drawn in :data:`TRUE_COLOR` and its exact mesh is kept for
    :meth:`log_object`. ``skip_bodies`` are not drawn at all (e.g. bodies whose poses a replay
    does not know).
    """

    def __init__(self, rec: rr.RecordingStream, model: mujoco.MjModel, config: SceneConfig = SceneConfig(),
                 object_body: int | None = None, object_geoms: list[int] | None = None,
                 skip_bodies: Sequence[int] = ()):
        self.rec = rec
        self.model = model
        self.config = config
        self.object_body = object_body
        self._meshes: dict[int, BodyMesh] = {}
        self._object_mesh: BodyMesh | None = None
        self._object_paths: set[str] = set()
        exact = SceneConfig(mesh_cell=0.0, geom_groups=config.geom_groups)
        for b in range(model.nbody):
            cfg = exact if b == object_body else config
            geoms = object_geoms if (b == object_body and object_geoms is not None) else None
            mesh = body_mesh(model, b, cfg, geoms)
            if mesh is not None:
                self._meshes[b] = mesh
        if object_body is not None:
            self._object_mesh = self._meshes.get(object_body)
        for b in skip_bodies:  # not drawn as bodies (their poses are unknown); the object mesh stays usable
            self._meshes.pop(int(b), None)
        self.moving_bodies = [b for b in self._meshes if not is_fixed_body(model, b)]

    @property
    def body_paths(self) -> list[str]:
        """Entity paths of the bodies that have geometry."""
        return [body_path(self.model, b) for b in self._meshes]

    def log_static(self, data: mujoco.MjData) -> None:
        """Meshes of every body and the transforms of fixed bodies (once, static)."""
        rr_ = self.rec
        rr_.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rr_.log("world/cameras", rr.AnnotationContext(list(MASK_CLASSES)), static=True)
        for b, mesh in self._meshes.items():
            path = body_path(self.model, b)
            color = TRUE_COLOR if b == self.object_body else None
            rr_.log(path, mesh.archetype(color), static=True)
            if is_fixed_body(self.model, b):
                rr_.log(path, body_transform(data, b), static=True)

    def log_bodies(self, data: mujoco.MjData) -> None:
        """Current pose of every moving body (at the recording's current time)."""
        for b in self.moving_bodies:
            self.rec.log(body_path(self.model, b), body_transform(data, b))

    def log_object(self, path: str, T_world_obj: NDArray, color: tuple[int, int, int, int] = ESTIMATE_COLOR,
                   label: str | None = None) -> None:
        """The object's mesh at ``T_world_obj`` under ``path``.

        The geometry is logged when the entity (re)appears — first use, or after
        :meth:`clear` — and every call logs the transform and colour (``albedo_factor``), so
        an estimate can be updated each step and change colour (valid / invalid, hypothesis
        weight) for a few bytes. The geometry is temporal, not static, because rerun cannot
        clear static data: a cleared hypothesis would otherwise stay at the world origin.
        """
        if self._object_mesh is None:
            raise ValueError("SceneLogger was created without an object body")
        if path not in self._object_paths:
            self.rec.log(path, self._object_mesh.archetype(color))
            self._object_paths.add(path)
        self.rec.log(path, pose_transform(T_world_obj), rr.Mesh3D.from_fields(albedo_factor=color))
        if label is not None:
            self.rec.log(path + "/label", rr.Points3D([[0.0, 0.0, 0.0]], labels=[label], colors=[color], radii=0.001))

    def clear(self, path: str) -> None:
        """Clear ``path`` and everything below it from now on (temporal data only)."""
        self.rec.log(path, rr.Clear(recursive=True))
        prefix = path.rstrip("/") + "/"
        self._object_paths = {p for p in self._object_paths if p != path and not p.startswith(prefix)}

    def log_frustum(self, path: str, T_world_cam: NDArray, K: CameraIntrinsics, *,
                    color: tuple[int, int, int, int] = CAMERA_COLOR, line_width: float | None = None,
                    distance: float | None = None, label: str | None = None) -> str:
        """A camera pose at ``path`` with its pinhole frustum at ``<path>/image``; returns the latter."""
        img = path + "/image"
        self.rec.log(path, pose_transform(T_world_cam))
        self.rec.log(img, rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height],
                                     camera_xyz=rr.ViewCoordinates.RDF, color=color, line_width=line_width,
                                     image_plane_distance=distance or self.config.image_plane_distance))
        if label is not None:
            self.rec.log(path + "/label", rr.Points3D([[0.0, 0.0, 0.0]], labels=[label], colors=[color], radii=0.002))
        return img

    def log_camera(self, name: str, T_world_cam: NDArray, K: CameraIntrinsics, *,
                   rgb: NDArray | None = None, depth: NDArray | None = None, mask: NDArray | None = None,
                   color: tuple[int, int, int, int] = CAMERA_COLOR, compress_depth: bool = True) -> None:
        """Pose, pinhole and (any of) the images of one camera under ``world/cameras/<name>``.

        RGB is JPEG-compressed (``SceneConfig.jpeg_quality``); depth is uint16 millimetres,
        as a lossless PNG (:class:`rerun.EncodedDepthImage`) with ``compress_depth`` or a raw
        :class:`rerun.DepthImage` buffer without."""
        img = self.log_frustum(camera_path(name), T_world_cam, K, color=color)
        if rgb is not None:
            jpeg = rr.Image(np.ascontiguousarray(rgb)).compress(jpeg_quality=self.config.jpeg_quality)
            self.rec.log(img + "/rgb", jpeg)
        if depth is not None:
            d = rr.DepthImage(depth_to_mm(depth), meter=1000.0)
            self.rec.log(img + "/depth", d.compress() if compress_depth else d)
        if mask is not None:
            self.rec.log(img + "/mask", rr.SegmentationImage(np.asarray(mask, dtype=np.uint8), opacity=0.4))


def render_camera(renderer, model: mujoco.MjModel, data: mujoco.MjData, camera: int, size: tuple[int, int],
                  object_geoms: NDArray | None, *, depth: bool = True, mask: bool = True
                  ) -> tuple[CameraIntrinsics, NDArray, NDArray | None, NDArray | None]:
    """Render one MuJoCo camera: intrinsics, RGB, depth (m) and the object mask (or ``None``)."""
    from ..rendering import mask_from_segmentation

    w, h = int(size[0]), int(size[1])
    want_mask = mask and object_geoms is not None
    f = renderer.render(data, camera, w, h, rgb=True, depth=depth, segmentation=want_mask)
    m = mask_from_segmentation(f.segmentation, object_geoms).astype(np.uint8) if want_mask else None
    return camera_intrinsics(model, camera, w, h), f.rgb, f.depth, m


__all__ = [
    "SceneConfig", "SceneLogger", "BodyMesh", "body_mesh", "body_path", "camera_path", "image_path",
    "entity_path", "grow_trajectory", "simplify_mesh", "vertex_normals", "mujoco_camera_pose", "pose_transform", "render_camera",
    "depth_to_mm", "is_fixed_body", "TRUE_COLOR", "ESTIMATE_COLOR", "INVALID_COLOR", "CAMERA_COLOR", "MASK_CLASSES",
]
