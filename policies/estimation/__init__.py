"""Active pose estimation agents: ActivePose (paper Alg. 1) and its baselines."""

from .agent import ActivePoseAgent, ActivePoseConfig, EpisodeTrace, NBVAgent, ViewRecord
from .baselines import AGENTS, EMBEDDED_ASSESSOR_VARIANTS, AssessorNBVAgent, EntropyNBVAgent, FixedViewAgent, RandomNBVAgent, make_agent
from .imagination import ImaginationConfig, ImaginedView, RobotImagination

__all__ = ["AGENTS", "EMBEDDED_ASSESSOR_VARIANTS", "ActivePoseAgent", "ActivePoseConfig", "AssessorNBVAgent", "EntropyNBVAgent", "EpisodeTrace",
           "FixedViewAgent", "ImaginationConfig", "ImaginedView", "NBVAgent", "RandomNBVAgent", "RobotImagination",
           "ViewRecord", "make_agent"]
