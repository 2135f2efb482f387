"""Pose-based insertion controller: drives the manipulation TCP from the *perceived* relative
pose between the peg and the socket.

The paper uses the pose-guided imitation-learning policy of Sun et al. (2025). We use an
analytic position-based servo with a force guard instead: it needs no demonstrations, it is
deterministic (so Table V compares perception, not policy variance), and it consumes exactly
what that policy consumes, the tracked peg and socket poses. Each 0.1 s step:

0. Transfer by via points at a safe height (reorient the peg upright, travel over the
   socket, come down to the hover pose), each approached at most ``max_step`` /
   ``max_rot_step`` per step.
1. The grasp offset ``T_tcp_peg`` (peg in the hand, as perceived: ``inv(T_base_tcp) @
   T_base_peg``) and the socket pose are averaged over all valid frames (both are rigid).
2. The desired peg pose is ``T_base_socket @ peg_pose_in_socket(d)``, with ``d`` the
   insertion depth: ``-hover`` (tip above the mouth) while transferring and aligning, then
   increased by ``descend_step`` per step up to ``SOCKET_DEPTH + press`` once the peg is
   aligned within ``align_tol``. The TCP target is ``T_base_peg_des @ inv(T_tcp_peg)``,
   approached at most ``max_step`` / ``max_rot_step`` per step.
3. Force guard: while the measured contact force exceeds ``force_guard`` the depth is not
   increased (the arm presses no harder; a jammed peg stays jammed and the env reports it).
4. Without a valid peg frame the TCP holds -- except once the commanded tip is more than
   ``blind_depth`` inside the hole: there the socket's walls hide the peg from any viewpoint
   and guide it, so the descent goes on from the averaged grasp offset and socket pose (a peg
   lost before it entered still holds). Without any socket frame it goes to the hover pose over
   the socket's nominal (prior) pose and waits there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import (axis_angle_to_matrix, invert, make_pose, pose_to_vec9, rotation_angle,
                                      rotation_log, vec9_to_pose)
from activepose_envs.objects.library import SOCKET_DEPTH, peg_pose_in_socket


@dataclass(frozen=True)
class InsertionConfig:
    hover: float = 0.02  # m, tip above the hole mouth before the descent
    approach_clearance: float = 0.05  # m extra height while the socket has not been seen
    align_tol: tuple[float, float] = (0.0006, 1.0)  # (m, deg) to start the descent
    descend_step: float = 0.0015  # m per 0.1 s step (15 mm/s)
    press: float = 0.0005  # m commanded past the floor
    force_guard: float = 20.0  # N
    max_step: float = 0.025  # m per step
    max_rot_step: float = 0.3  # rad per step
    safe_height: float = 0.08  # m above the hover pose while turning the peg and travelling
    #: the env's hand-over carries the peg upright over the socket: start with the final approach
    start_stage: str = "transfer"
    via_tol: float = 0.01  # m: a via point counts as reached
    #: m the commanded tip must be inside the hole before the descent continues without a peg frame
    blind_depth: float = 0.005


class _RunningPose:
    """Mean of rigid poses (translation mean, rotation by the projected mean matrix)."""

    def __init__(self) -> None:
        self.n = 0
        self._t = np.zeros(3)
        self._R = np.zeros((3, 3))

    def add(self, T: NDArray) -> None:
        self.n += 1
        self._t += T[:3, 3]
        self._R += T[:3, :3]

    def mean(self) -> NDArray:
        U, _, Vt = np.linalg.svd(self._R / self.n)
        R = U @ Vt
        if np.linalg.det(R) < 0:
            U[:, -1] *= -1
            R = U @ Vt
        return make_pose(R, self._t / self.n)


class PoseInsertionController:
    """``reset(obs, info)`` at the hand-over, then ``act(obs) -> T_base_tcp target (9,)``."""

    #: reorient -> travel -> transfer (down to the hover pose, align) -> insert
    STAGES = ("reorient", "travel", "transfer", "insert")

    def __init__(self, config: InsertionConfig = InsertionConfig()):
        self.config = config
        self.stage = "reorient"

    def reset(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> None:
        self._grasp = _RunningPose()
        self._socket = _RunningPose()
        self._prior = vec9_to_pose(np.asarray(obs["socket_state"])[:9])
        self.depth = -self.config.hover
        self.stage = self.config.start_stage
        self._hold = vec9_to_pose(obs["tcp_pose"])

    def _update(self, obs: dict[str, Any]) -> tuple[bool, bool]:
        T_bt = vec9_to_pose(obs["tcp_pose"])
        es, ss = np.asarray(obs["environment_state"]), np.asarray(obs["socket_state"])
        peg_ok, sock_ok = bool(es[9] > 0.5), bool(ss[9] > 0.5)
        if peg_ok:
            self._grasp.add(invert(T_bt) @ vec9_to_pose(es[:9]))
        if sock_ok:
            self._socket.add(vec9_to_pose(ss[:9]))
        return peg_ok, sock_ok

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        cfg = self.config
        peg_ok, _ = self._update(obs)
        T_bt = vec9_to_pose(obs["tcp_pose"])
        inside = self.stage == "insert" and self.depth > cfg.blind_depth
        if self._grasp.n == 0 or not peg_ok and self.stage == "insert" and not inside:
            return pose_to_vec9(self._hold)  # no measurement of the peg (and not guided by the hole): hold
        T_tp = self._grasp.mean()
        seen = self._socket.n > 0
        T_bs = self._socket.mean() if seen else self._prior
        if self.stage == "insert":
            if float(np.asarray(obs["force"]).reshape(-1)[0]) < cfg.force_guard:
                self.depth = min(self.depth + cfg.descend_step, SOCKET_DEPTH + cfg.press)
        lift = 0.0 if seen else cfg.approach_clearance
        T_bp_des = T_bs @ peg_pose_in_socket(self.depth - lift)
        T_bt_des = T_bp_des @ invert(T_tp)
        if self.stage in ("reorient", "travel", "transfer"):
            # Via points at a safe height: turn the peg upright where it is, travel over the
            # socket, then come down to the hover pose (a straight SE(3) line from the pick
            # would sweep the peg through the table).
            up = self._up(T_bs)
            z_safe = T_bt_des[:3, 3] @ up + cfg.safe_height
            if self.stage == "reorient":
                via = make_pose(T_bt_des[:3, :3], T_bt[:3, 3] + (z_safe - T_bt[:3, 3] @ up) * up)
            elif self.stage == "travel":
                via = make_pose(T_bt_des[:3, :3], T_bt_des[:3, 3] + cfg.safe_height * up)
            else:
                via = T_bt_des
            target = _step_towards(T_bt, via, cfg)
            dp, dr = _distance(T_bt, via)
            tol = cfg.align_tol if self.stage == "transfer" else (cfg.via_tol, 3.0)
            if dp <= tol[0] and dr <= tol[1]:
                if self.stage == "transfer" and seen:
                    self.stage = "insert"
                elif self.stage == "travel":
                    self.stage = "transfer"
                elif self.stage == "reorient":
                    self.stage = "travel"
        else:
            target = T_bt_des
        self._hold = target
        return pose_to_vec9(target)

    @staticmethod
    def _up(T_bs: NDArray) -> NDArray:
        return T_bs[:3, 2] / np.linalg.norm(T_bs[:3, 2])


def _distance(T: NDArray, T_des: NDArray) -> tuple[float, float]:
    return (float(np.linalg.norm(T_des[:3, 3] - T[:3, 3])),
            float(np.degrees(rotation_angle(T[:3, :3].T @ T_des[:3, :3]))))


def _step_towards(T: NDArray, T_des: NDArray, cfg: InsertionConfig) -> NDArray:
    dp = T_des[:3, 3] - T[:3, 3]
    w = rotation_log(T[:3, :3].T @ T_des[:3, :3])
    n = np.linalg.norm(dp)
    if n > cfg.max_step:
        dp *= cfg.max_step / n
    a = np.linalg.norm(w)
    if a > cfg.max_rot_step:
        w *= cfg.max_rot_step / a
    if n < 0.005 and a < 0.05:  # close: go straight to the target (no asymptotic crawl)
        return T_des
    a = float(np.linalg.norm(w))
    return make_pose(T[:3, :3] @ axis_angle_to_matrix(w, a) if a > 0 else T[:3, :3], T[:3, 3] + dp)
