"""Common interface of the camera trackers."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import invert, vec9_to_pose
from activepose_envs.workcell import T_FLANGE_CAM

#: eTc: the wrist camera (OpenCV) in the sensing flange frame; cTe its inverse.
T_E_C = T_FLANGE_CAM
T_C_E = invert(T_FLANGE_CAM)


class TrackingPolicy(Protocol):
    """``reset(obs, info)`` at the start of an episode, then ``act(obs) -> action (9,)``."""

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None: ...

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]: ...


def split_observation(obs: dict[str, Any]) -> tuple[NDArray, NDArray, bool]:
    """``(T_base_e, T_base_obj, valid)`` from a tracking observation."""
    T_be = vec9_to_pose(obs["agent_pos"])
    es = np.asarray(obs["environment_state"], dtype=float)
    return T_be, vec9_to_pose(es[:9]), bool(es[9] > 0.5)


@dataclass
class EpisodeResult:
    """One tracking episode: success, length, pose-loss cause and where the time went."""

    success: bool
    steps: int
    cause: str  # "" (success), "left_fov" or "invalid>10"
    policy_s: float  # wall-clock seconds inside policy.act
    wall_s: float  # wall-clock seconds of the whole loop
    info: dict[str, Any]


def run_episode(env, policy: TrackingPolicy, seed: int | None = None) -> EpisodeResult:
    """Reset ``env``, run ``policy`` until the episode ends, and report it."""
    obs, info = env.reset(seed=seed)
    policy.reset(obs, info)
    t0 = time.perf_counter()
    steps, policy_s = 0, 0.0
    while True:
        ta = time.perf_counter()
        action = policy.act(obs)
        policy_s += time.perf_counter() - ta
        obs, _, term, trunc, info = env.step(action)
        steps += 1
        if term or trunc:
            break
    success = bool(info["is_success"])
    cause = "" if success else ("left_fov" if not info["in_fov"] else "invalid>10")
    return EpisodeResult(success, steps, cause, policy_s, time.perf_counter() - t0, info)
