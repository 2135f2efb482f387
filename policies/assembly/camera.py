"""Sensing-arm policies for the insertion phase: keep the peg *and* the socket in view.

Any tracking policy of :mod:`policies.tracking` (``reset(obs, info)`` / ``act(obs)`` on the
``agent_pos`` + ``environment_state`` observation: Pose-Servo, the diffusion tracker) is
pointed at a *virtual target*: the midpoint of the tracked peg and socket, with a fixed
orientation, so the camera keeps both in its field of view at a standoff that fits them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import invert, make_pose, pose_to_vec9, vec9_to_pose
from policies.tracking import PoseServoConfig, PoseServoPolicy
from policies.tracking.base import T_C_E


@dataclass(frozen=True)
class BothInViewConfig:
    #: m from the camera to the aim point; None keeps the hand-over view's distance (the env
    #: chose that view for its visibility of the peg past the hand)
    standoff: float | None = None
    weight_socket: float = 0.4  # where between peg (0) and socket (1) the camera aims (as the env's view)


def virtual_target(obs: dict[str, Any], weight_socket: float = 0.5) -> NDArray:
    """The tracking observation's ``environment_state`` for the virtual target (10,)."""
    es, ss = np.asarray(obs["environment_state"], float), np.asarray(obs["socket_state"], float)
    if weight_socket == 0.0:  # the peg itself, orientation included (what a learned tracker was trained on)
        return es.copy()
    p = (1 - weight_socket) * vec9_to_pose(es[:9])[:3, 3] + weight_socket * vec9_to_pose(ss[:9])[:3, 3]
    valid = es[9] > 0.5  # the peg's validity gates the servo (the socket may still be unseen)
    return np.concatenate([pose_to_vec9(make_pose(np.eye(3), p)), [1.0 if valid else 0.0]])


class BothInView:
    """A tracking policy aimed at the peg-socket midpoint (see the module docstring)."""

    def __init__(self, tracker: Any | None = None, config: BothInViewConfig = BothInViewConfig()):
        self.tracker = tracker if tracker is not None else PoseServoPolicy(PoseServoConfig())
        self.config = config

    def _obs(self, obs: dict[str, Any]) -> dict[str, Any]:
        return {"agent_pos": np.asarray(obs["agent_pos"], float),
                "environment_state": virtual_target(obs, self.config.weight_socket)}

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        o = self._obs(obs)
        self.tracker.reset(o, info)
        if isinstance(self.tracker, PoseServoPolicy):  # the standoff that fits both
            T_be = vec9_to_pose(o["agent_pos"])
            T_bo = vec9_to_pose(o["environment_state"][:9])
            T_co = invert(T_be @ invert(T_C_E)) @ T_bo
            dist = float(np.linalg.norm(T_co[:3, 3])) if self.config.standoff is None else self.config.standoff
            T_co[:3, 3] = [0.0, 0.0, dist]
            self.tracker.T_c_o_des = T_co

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        return self.tracker.act(self._obs(obs))


class HoldCamera:
    """The World-Camera baseline's sensing arm: it stays where it is."""

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self._hold = np.asarray(obs["agent_pos"], float).copy()

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        return self._hold.copy()
