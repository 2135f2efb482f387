"""How much of the object a camera sees, without rendering an image.

Surface points sampled on the part (with outward normals) are tested every frame:
front-facing (normal towards the camera), inside the image with a margin and within the
depth range, and unoccluded — a ray from the camera centre (``mj_multiRay``, visual geom
groups) must hit the object itself, not something in front of it. The visible fraction is
the share of front-facing points that pass. This mirrors what makes a FoundationPose-style
tracker lose the object (occlusion, leaving the field of view) at a cost of ~0.1 ms, so the
tracking envs need not render a 640x480 image every step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np
import trimesh
from numpy.typing import NDArray

from .camera import CameraIntrinsics


@dataclass(frozen=True)
class VisibilityConfig:
    n_points: int = 96
    image_margin_px: float = 4.0
    min_depth: float = 0.17  # D435 min-Z
    max_depth: float = 2.0
    hit_tolerance: float = 0.004  # a hit this close to the point counts as the point itself
    seed: int = 0
    #: geom groups the rays test: the visual groups (the default; what a camera sees), or e.g.
    #: ``(0, 3)``: the cell and the Panda's collision geoms (coarser, several times faster to ray cast)
    geom_groups: tuple[int, ...] = (0, 1, 2)


@dataclass
class Visibility:
    visible_fraction: float  # unoccluded, in-image share of the front-facing surface samples
    in_fov: bool  # the object's centre projects inside the image, in the depth range
    n_front: int
    n_visible: int
    #: body id -> number of front-facing samples it hides (occluders in front of the part)
    blocked_by: dict[int, int] = field(default_factory=dict)


class VisibilityModel:
    """Visibility of one body's mesh from a camera in a MuJoCo scene."""

    def __init__(self, model: mujoco.MjModel, mesh: trimesh.Trimesh, body: int,
                 config: VisibilityConfig = VisibilityConfig(), exclude_body: int = -1):
        """``exclude_body``: a body whose geoms the rays pass through (MuJoCo's ``bodyexclude``),
        e.g. the one the camera is mounted on: a camera does not see its own housing, and an eye
        placed near the camera (a planner's look-ahead) must not start inside it."""
        if not -1 <= exclude_body < model.nbody:
            raise ValueError(f"exclude_body must be a body id of the model (0..{model.nbody - 1}) or -1, got {exclude_body}")
        self.model = model
        self.body = body
        self.config = config
        self.exclude_body = int(exclude_body)
        # Even (Poisson-disk) sampling may return a few points fewer than asked; that is fine.
        trimesh_log = logging.getLogger("trimesh")
        level = trimesh_log.level
        trimesh_log.setLevel(logging.ERROR)
        try:
            pts, faces = trimesh.sample.sample_surface_even(mesh, config.n_points, seed=config.seed)
        finally:
            trimesh_log.setLevel(level)
        if len(pts) < config.n_points // 2:
            pts, faces = trimesh.sample.sample_surface(mesh, config.n_points, seed=config.seed)
        self.points = np.asarray(pts, dtype=float)
        self.normals = np.asarray(mesh.face_normals[faces], dtype=float)
        self.centre = np.asarray(mesh.bounds.mean(axis=0), dtype=float)
        self._geomgroup = np.array([int(g in config.geom_groups) for g in range(6)], dtype=np.uint8)
        n = len(self.points)
        self._geomid = np.zeros(n, dtype=np.int32)
        self._dist = np.zeros(n, dtype=np.float64)

    def compute(self, data: mujoco.MjData, T_world_cam: NDArray, intrinsics: CameraIntrinsics) -> Visibility:
        """Visibility of the body from an OpenCV camera at ``T_world_cam``."""
        R_wo = data.xmat[self.body].reshape(3, 3)
        p_wo = data.xpos[self.body]
        pts_w = self.points @ R_wo.T + p_wo
        nrm_w = self.normals @ R_wo.T
        cam = T_world_cam[:3, 3]
        R_wc = T_world_cam[:3, :3]
        to_cam = cam - pts_w
        front = np.einsum("ij,ij->i", nrm_w, to_cam) > 0
        centre_c = R_wc.T @ (R_wo @ self.centre + p_wo - cam)
        in_fov = bool(self._in_image(centre_c[None], intrinsics)[0])
        n_front = int(front.sum())
        if n_front == 0:
            return Visibility(0.0, in_fov, 0, 0)
        pc = (pts_w[front] - cam) @ R_wc
        ok = self._in_image(pc, intrinsics)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return Visibility(0.0, in_fov, n_front, 0)
        blocked, hit_body = self._blocked(data, cam, pts_w[front][idx] - cam, static=True)
        n_vis = int((~blocked).sum())
        bodies, counts = np.unique(hit_body[blocked], return_counts=True)
        return Visibility(n_vis / n_front, in_fov, n_front, n_vis, dict(zip(bodies.tolist(), counts.tolist())))

    def _blocked(self, data: mujoco.MjData, eye: NDArray, vec: NDArray, static: bool
                 ) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
        """Ray cast from ``eye`` along ``vec`` (K, 3) (eye -> surface point): ``(blocked (K,), the
        body each ray hit, -1 for none)``. A ray that hits another body clearly in front of its
        point (by more than ``hit_tolerance``) is blocked; one that hits the part itself, nothing,
        or something at or behind the point is not."""
        cfg = self.config
        dist_pts = np.linalg.norm(vec, axis=1)
        unit = vec / dist_pts[:, None]
        k = len(vec)
        geomid, dist = self._geomid[:k], self._dist[:k]
        # geoms beyond the farthest point cannot block any ray (a hit behind its point does not count)
        mujoco.mj_multiRay(self.model, data, np.asarray(eye, dtype=np.float64), np.ascontiguousarray(unit).ravel(),
                           self._geomgroup, static, self.exclude_body, geomid, dist, None, k, float(dist_pts.max()))
        hit_body = np.where(geomid >= 0, self.model.geom_bodyid[np.maximum(geomid, 0)], -1)
        return (hit_body != self.body) & (geomid >= 0) & (dist < dist_pts - cfg.hit_tolerance), hit_body

    def visible_fractions(self, data: mujoco.MjData, eyes: NDArray, target: NDArray,
                          intrinsics: CameraIntrinsics, static: bool = True) -> NDArray[np.float64]:
        """Visible fraction of the body from each of ``eyes`` (N, 3), every camera looking at
        ``target`` with an upright image (:func:`~activepose_envs.geometry.look_at`); 0 where the
        body's centre is outside the image. The same test as :meth:`compute`, vectorised over the
        cameras (one ray batch per camera): for planners that weigh many views of one scene.
        ``static=False`` leaves the static geoms (table, cell) out of the ray test (cheaper, for a
        part carried above the table)."""
        eyes = np.atleast_2d(np.asarray(eyes, dtype=float))
        R_wo = data.xmat[self.body].reshape(3, 3)
        p_wo = data.xpos[self.body]
        pts_w = self.points @ R_wo.T + p_wo  # (P, 3)
        nrm_w = self.normals @ R_wo.T
        z = np.asarray(target, dtype=float)[None] - eyes  # (N, 3) optical axes
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        x = np.cross(z, [0.0, 0.0, 1.0])
        small = np.linalg.norm(x, axis=1) < 1e-6
        x[small] = np.cross(z[small], [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=2)  # (N, 3, 3): columns x, y, z of each camera
        vec = pts_w[None] - eyes[:, None]  # (N, P, 3) camera -> point
        front = np.einsum("pj,npj->np", nrm_w, -vec) > 0
        pc = np.einsum("npj,njk->npk", vec, R)  # in each camera's frame
        centre = np.einsum("nj,njk->nk", (R_wo @ self.centre + p_wo)[None] - eyes, R)
        in_fov = self._in_image(centre, intrinsics)
        out = np.zeros(len(eyes))
        for n in np.flatnonzero(in_fov):
            nf = int(front[n].sum())
            if nf == 0:
                continue
            idx = np.flatnonzero(front[n] & self._in_image(pc[n], intrinsics))
            if len(idx) == 0:
                continue
            blocked, _ = self._blocked(data, eyes[n], vec[n, idx], static)
            out[n] = float((~blocked).sum()) / nf
        return out

    def _in_image(self, pc: NDArray, K: CameraIntrinsics) -> NDArray[np.bool_]:
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * pc[:, 0] / z + K.cx
            v = K.fy * pc[:, 1] / z + K.cy
        m = self.config.image_margin_px
        return (z > self.config.min_depth) & (z < self.config.max_depth) & (u >= m) & (u <= K.width - m) & (
            v >= m) & (v <= K.height - m)
