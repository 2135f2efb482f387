"""Recording on the learner's own states: DAgger with expert take-over (Ross et al., AISTATS 2011;
the gated variant of HG-DAgger, Kelly et al., ICRA 2019).

A tracker cloned from the expert's demonstrations makes small errors of its own (the viewing
distance creeps, the viewing direction wanders) that take it to states no demonstration
visited; DART noise (:mod:`policies.teleop.perturbation`) only covers a small random ball around
the expert's path. Here the *learner* (a trained :class:`~policies.tracking.DiffusionTracker`)
drives the camera, and every frame is labelled with what the scripted expert would command from
that state. When the learner is about to lose the part -- too little of it visible, the
tracker invalid, the viewing distance or the off-axis angle too far from the expert's -- the
expert takes over for ``hold_steps`` steps and shows the recovery, then hands back. So the
episodes last, and the data concentrate where the learner goes wrong.

While the learner drives, the expert is told to correct *from where the camera is*
(:meth:`~policies.tracking.ScriptedExpert.follow_camera`): its labels must not steer back to
an intended viewing direction that the learner cannot observe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import vec9_to_pose
from policies.tracking.base import T_E_C
from policies.tracking.expert import ExpertConfig


@dataclass(frozen=True)
class TakeoverConfig:
    """When the expert takes the camera from the learner, and for how long.

    ``standoff`` is the viewing distance the expert keeps (``ExpertConfig.standoff``); the
    learner keeps control while ``|distance - standoff| <= max_distance_error``, the part's
    centre is within ``max_off_axis_deg`` of the optical axis, at least ``min_visible`` of it is
    visible and the tracker is valid.
    """

    min_visible: float = 0.5
    max_distance_error: float = 0.06  # m
    max_off_axis_deg: float = 15.0
    hold_steps: int = 10
    standoff: float = ExpertConfig.standoff

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_visible <= 1.0:
            raise ValueError(f"min_visible must be in [0, 1], got {self.min_visible}")
        for name in ("max_distance_error", "max_off_axis_deg", "standoff"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite value > 0, got {v}")
        if self.hold_steps < 1:
            raise ValueError(f"hold_steps must be >= 1, got {self.hold_steps}")


@dataclass
class TakeoverStats:
    """Per episode: steps driven by the learner and by the expert, and how often it took over."""

    learner_steps: int = 0
    expert_steps: int = 0
    takeovers: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    @property
    def expert_fraction(self) -> float:
        n = self.learner_steps + self.expert_steps
        return self.expert_steps / n if n else 0.0


def takeover_reason(obs: dict[str, Any], info: dict[str, Any], config: TakeoverConfig) -> str:
    """Why the expert must take over at this state ("" when the learner may keep driving).

    Uses the env's privileged ground truth (``info["privileged"]``, visibility): this is the
    teacher's decision, never an input of the learner."""
    if not info.get("pose_valid", True):
        return "invalid"
    if float(info.get("visible_fraction", 1.0)) < config.min_visible:
        return "hidden"
    T_bc = vec9_to_pose(np.asarray(obs["agent_pos"], dtype=float)) @ T_E_C
    T_bo = np.asarray(info["privileged"]["T_base_obj"], dtype=float)
    p_c = T_bc[:3, :3].T @ (T_bo[:3, 3] - T_bc[:3, 3])  # part centre in the camera frame
    dist = float(np.linalg.norm(p_c))
    if abs(dist - config.standoff) > config.max_distance_error:
        return "distance"
    if math.degrees(math.acos(float(np.clip(p_c[2] / max(dist, 1e-9), -1.0, 1.0)))) > config.max_off_axis_deg:
        return "off_axis"
    return ""


class DAggerExecutor:
    """Chooses, each step, whether the learner's or the expert's target is executed.

    ``reset(obs, info, seed)`` at the start of an episode; ``executed(label, obs, info)`` with
    the expert's ``label`` for the current state returns the target to send to the env (and
    calls the learner every step, so its history and receding horizon stay current).
    ``stats`` describes the episode so far.
    """

    def __init__(self, learner, expert, config: TakeoverConfig = TakeoverConfig()):
        self.learner = learner
        self.expert = expert
        self.config = config
        self.stats = TakeoverStats()
        self._expert_left = 0

    def reset(self, obs: dict[str, Any], info: dict[str, Any], seed: int | None = None) -> None:
        if seed is not None and hasattr(self.learner, "seed"):
            self.learner.seed(seed)
        self.learner.reset(obs, info)
        self.stats = TakeoverStats()
        self._expert_left = 0

    def executed(self, label: NDArray, obs: dict[str, Any], info: dict[str, Any]) -> NDArray[np.float64]:
        learner_action = np.asarray(self.learner.act(obs), dtype=float)
        if not np.all(np.isfinite(learner_action)):
            raise ValueError(f"the learner returned a non-finite target {learner_action}")
        if self._expert_left == 0:
            reason = takeover_reason(obs, info, self.config)
            if reason:
                self._expert_left = self.config.hold_steps
                self.stats.takeovers += 1
                self.stats.reasons[reason] = self.stats.reasons.get(reason, 0) + 1
        if self._expert_left > 0:
            self._expert_left -= 1
            self.stats.expert_steps += 1
            return np.asarray(label, dtype=float)
        self.stats.learner_steps += 1
        self.expert.follow_camera()  # the next label corrects from where the learner took the camera
        return learner_action


__all__ = ["DAggerExecutor", "TakeoverConfig", "TakeoverStats", "takeover_reason"]
