"""Peg-in-hole physics: the socket fixture in the workcell, contact settings, seat metrics.

The socket (:func:`activepose_envs.objects.library.make_socket`, a 60 x 60 x 40 mm block
with a blind D-shaped hole, 1 mm clearance per side) is a mocap body ``socket`` standing
on the table, so a reset can move it without recompiling. Its collision geometry is the
library's convex prisms *around* the hole plus the floor slab (not the convex hull of a
hole), the peg's is its own convex hull (the D-shaped peg is convex), so the peg can only
enter with its D-flat matching the socket's key.

Contact settings (peg and socket only, :class:`ContactConfig`), and why:

* ``solref = (0.004, 1)``: the stiffest time constant MuJoCo recommends at the Panda's
  2 ms timestep (>= 2 steps); the default 0.02 s lets a 10 N push sink ~1 mm into the
  wall, the size of the whole clearance.
* ``solimp = (0.95, 0.99, 0.0005)``: the impedance reaches its maximum within 0.5 mm of
  penetration, so contacts stay hard at the scale of the clearance.
* ``margin = 0``: a positive margin activates contacts before the surfaces touch, i.e.
  it would eat into the 1 mm clearance.
* ``condim = 3`` (sliding friction, elliptic cones as in the workcell) and friction 0.3
  (dry steel on steel is 0.15-0.6; the workcell's 0.8 is for rubber-padded fingers and
  the wooden table). The socket's geoms get ``priority = 1`` so their friction is the
  one used against the peg (MuJoCo otherwise takes the maximum of the pair).
* multi-point CCD kept on (MuJoCo 4's default; ``multiccd=False`` disables it): several
  contact points per convex-convex pair, so the tip rests flat on the socket floor
  instead of rocking on one point.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from .geometry import invert, make_pose, rotation_angle
from .objects import Part
from .objects.library import PEG, SOCKET, SOCKET_DEPTH, make_socket

#: Name of the socket body in the workcell.
SOCKET_BODY = "socket"
#: Height of the socket frame (its centre) above the table top.
SOCKET_CENTRE_HEIGHT = SOCKET.size[2] / 2.0


@dataclass(frozen=True)
class ContactConfig:
    """Contact parameters of the peg and the socket (see the module docstring)."""

    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.0005, 0.5, 2.0)
    margin: float = 0.0
    condim: int = 3
    friction: tuple[float, float, float] = (0.3, 0.005, 0.0001)
    multiccd: bool = True


@dataclass(frozen=True)
class SeatTolerance:
    """When a peg counts as seated: tip within ``depth`` of the hole floor, axis within
    ``lateral`` of the hole axis and ``tilt_deg`` of it, peak contact force below
    ``max_force`` (N) during the whole insertion."""

    depth: float = 0.002
    lateral: float = 0.0015
    tilt_deg: float = 3.0
    max_force: float = 80.0


@dataclass(frozen=True)
class SeatState:
    """Where the peg is relative to the socket (all from the true poses)."""

    insertion: float  # m: how far the peg tip is below the hole mouth (SOCKET_DEPTH = seated)
    lateral: float  # m: distance of the peg tip from the hole axis
    tilt_deg: float  # angle between the peg axis and the hole axis
    yaw_deg: float  # rotation about the hole axis away from the keyed orientation

    def seated(self, tol: SeatTolerance = SeatTolerance()) -> bool:
        return (self.insertion >= SOCKET_DEPTH - tol.depth and self.lateral <= tol.lateral
                and self.tilt_deg <= tol.tilt_deg)


def seat_state(T_socket_peg: NDArray) -> SeatState:
    """Insertion depth, lateral offset, tilt and key misalignment of a peg pose in the socket frame."""
    T = np.asarray(T_socket_peg, dtype=float)
    tip = T[:3, :3] @ np.array([0.0, 0.0, -PEG.length / 2.0]) + T[:3, 3]
    insertion = SOCKET.size[2] / 2.0 - tip[2]
    lateral = float(np.hypot(tip[0], tip[1]))
    axis = T[:3, 2]
    tilt = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
    y = T[:3, 1]
    yaw = float(np.degrees(np.arctan2(-y[0], y[1])))  # 0 when the flat normal is the socket's +y
    return SeatState(float(insertion), lateral, tilt, yaw)


def add_socket(spec: mujoco.MjSpec, socket: Part | None = None, contact: ContactConfig = ContactConfig()) -> None:
    """Add the socket fixture (mocap body, visual mesh + convex collision pieces) to a workcell
    spec, let the hand's fingers touch the object (a real contact grasp) and apply the peg's
    contact settings to the object's collision geoms."""
    socket = socket or make_socket()
    spec.add_material(name="socket_metal", rgba=[0.35, 0.37, 0.42, 1.0], specular=0.4, shininess=0.4)
    spec.add_mesh(name="socket_visual",
                  uservert=np.asarray(socket.mesh.vertices, dtype=np.float32).ravel().tolist(),
                  userface=np.asarray(socket.mesh.faces, dtype=np.int32).ravel().tolist())
    body = spec.worldbody.add_body(name=SOCKET_BODY, mocap=True, pos=[0.12, -0.25, SOCKET_CENTRE_HEIGHT])
    body.add_geom(name="socket_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="socket_visual",
                  material="socket_metal", contype=0, conaffinity=0, group=0)
    for i, piece in enumerate(socket.collision):
        spec.add_mesh(name=f"socket_col{i}",
                      uservert=np.asarray(piece.vertices, dtype=np.float32).ravel().tolist(),
                      userface=np.asarray(piece.faces, dtype=np.int32).ravel().tolist())
        body.add_geom(name=f"socket_col{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"socket_col{i}",
                      group=3, rgba=[0.3, 0.3, 0.8, 0.5], priority=1, **_contact_kwargs(contact))
    for geom in spec.geoms:
        if geom.name.startswith("object_col"):
            for k, v in _contact_kwargs(contact).items():
                if k != "friction":  # the peg keeps its friction against fingers and table
                    setattr(geom, k, v)
    # The workcell excludes hand-object contacts for its weld-only grasp; here the fingers
    # really close on the part (the weld is switched on only once they hold it).
    for ex in list(spec.excludes):
        if ex.bodyname2 == "object" and ex.bodyname1.endswith(("left_finger", "right_finger")):
            spec.delete(ex)
    bit = int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)  # MuJoCo 4: multi-point CCD is on unless disabled
    spec.option.disableflags = (spec.option.disableflags & ~bit) if contact.multiccd else (spec.option.disableflags | bit)


def _contact_kwargs(c: ContactConfig) -> dict:
    return {"solref": list(c.solref), "solimp": list(c.solimp), "margin": c.margin, "condim": c.condim,
            "friction": list(c.friction)}


class SocketFixture:
    """Ids and pose access of the socket in a compiled workcell."""

    def __init__(self, model: mujoco.MjModel):
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SOCKET_BODY)
        if self.body < 0:
            raise KeyError("the workcell has no socket; build it with add_socket()")
        self.mocap = int(model.body_mocapid[self.body])
        self.geoms = np.flatnonzero((model.geom_bodyid == self.body) & (model.geom_contype > 0))

    def set_pose(self, data: mujoco.MjData, T_world_socket: NDArray) -> None:
        data.mocap_pos[self.mocap] = T_world_socket[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T_world_socket[:3, :3]).ravel())
        data.mocap_quat[self.mocap] = q

    def pose(self, data: mujoco.MjData) -> NDArray:
        return make_pose(data.xmat[self.body].reshape(3, 3), data.xpos[self.body])


def contact_force(model: mujoco.MjModel, data: mujoco.MjData, geoms_a: NDArray, geoms_b: NDArray) -> float:
    """Magnitude (N) of the summed contact force between two sets of geoms."""
    a, b = set(np.asarray(geoms_a).tolist()), set(np.asarray(geoms_b).tolist())
    total = np.zeros(3)
    f = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if (g1 in a and g2 in b) or (g1 in b and g2 in a):
            mujoco.mj_contactForce(model, data, i, f)
            frame = np.asarray(c.frame).reshape(3, 3)  # rows: normal, tangent1, tangent2
            total += frame.T @ f[:3] * (1.0 if g1 in a else -1.0)
    return float(np.linalg.norm(total))


def relative_error(T_a: NDArray, T_b: NDArray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``inv(T_a) @ T_b``."""
    D = invert(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(rotation_angle(D[:3, :3])))


__all__ = ["ContactConfig", "SeatTolerance", "SeatState", "seat_state", "add_socket", "SocketFixture",
           "contact_force", "relative_error", "SOCKET_BODY", "SOCKET_CENTRE_HEIGHT", "SOCKET_DEPTH"]


def table_grasp(T_world_peg: NDArray, manip_base_xy: NDArray, back_offset: float = 0.018,
                min_tcp_height: float = 0.010) -> NDArray:
    """Top-down grasp ``T_world_tcp`` of a peg lying on the table, planned from its (estimated) pose.

    The fingers close horizontally across the peg, ``back_offset`` from its back (+z) end so
    the chamfered tip stays free for the insertion; the tool-centre point sits at the
    peg's axis height (at least ``min_tcp_height`` so the finger pads clear the table).
    Of the two equivalent finger orientations, the one whose x axis points away from the
    manipulation arm's base is taken (less wrist rotation).
    """
    T = np.asarray(T_world_peg, dtype=float)
    axis = T[:3, 2]
    p = T[:3, 3] + axis * (PEG.length / 2.0 - back_offset)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, axis)
    n = np.linalg.norm(y)
    if n < 0.3:
        raise ValueError("table_grasp: the peg must lie on the table (its axis within ~70 deg of horizontal)")
    y /= n
    x = np.cross(y, z)
    out = np.asarray(p[:2]) - np.asarray(manip_base_xy, dtype=float)
    if x[:2] @ out < 0:
        x, y = -x, -y
    return make_pose(np.column_stack([x, y, z]), [p[0], p[1], max(p[2], min_tcp_height)])
