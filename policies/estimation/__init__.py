"""Active pose estimation agents: ActivePose (paper Alg. 1) and its baselines."""

from .agent import ActivePoseAgent, ActivePoseConfig, EpisodeTrace, NBVAgent, ViewRecord
from .baselines import AGENTS, AssessorNBVAgent, EntropyNBVAgent, FixedViewAgent, RandomNBVAgent, make_agent
from .imagination import ImaginationConfig, ImaginedView, RobotImagination

__all__ = ["AGENTS", "ActivePoseAgent", "ActivePoseConfig", "AssessorNBVAgent", "EntropyNBVAgent", "EpisodeTrace",
           "FixedViewAgent", "ImaginationConfig", "ImaginedView", "NBVAgent", "RandomNBVAgent", "RobotImagination",
           "ViewRecord", "make_agent"]
