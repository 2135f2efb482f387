"""Camera trackers for the ActivePose/Track*-v0 environments."""

from .base import TrackingPolicy
from .pose_servo import PoseServoConfig, PoseServoPolicy
from .world_camera import WorldCameraPolicy
from .expert import ExpertConfig, ScriptedExpert
from .diffusion import DiffusionTracker, DiffusionTrackerConfig  # torch/lerobot load on first use

__all__ = ["TrackingPolicy", "PoseServoPolicy", "PoseServoConfig", "WorldCameraPolicy", "ScriptedExpert",
           "ExpertConfig", "DiffusionTracker", "DiffusionTrackerConfig"]
