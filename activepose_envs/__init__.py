"""ActivePose Gym: MuJoCo environments for active 6D pose estimation and tracking.

Importing this package selects an offscreen OpenGL backend (``MUJOCO_GL``: egl, then osmesa,
unless already set) and registers the environments::

    import gymnasium as gym
    import activepose_envs  # noqa: F401
    env = gym.make("ActivePose/Estimation-v0", object="flange")
"""

from __future__ import annotations

from . import rendering as _rendering  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)

__version__ = "0.1.0"

#: Every registered environment id and its entry point.
ENV_IDS: dict[str, tuple[str, dict]] = {
    "ActivePose/Estimation-v0": ("activepose_envs.envs.estimation:EstimationEnv", {}),
    "ActivePose/TrackLinear-v0": ("activepose_envs.envs.tracking:TrackingEnv", {"scenario": "linear"}),
    "ActivePose/TrackCircular-v0": ("activepose_envs.envs.tracking:TrackingEnv", {"scenario": "circular"}),
    "ActivePose/TrackOcclusion-v0": ("activepose_envs.envs.tracking:TrackingEnv", {"scenario": "occlusion"}),
    "ActivePose/TrackRandom-v0": ("activepose_envs.envs.tracking:TrackingEnv", {"scenario": "random"}),
    "ActivePose/PegInHole-v0": ("activepose_envs.envs.peg_in_hole:PegInHoleEnv", {}),
}


def register_envs() -> None:
    """Register all ActivePose environments with gymnasium (idempotent)."""
    import gymnasium as gym

    for env_id, (entry_point, kwargs) in ENV_IDS.items():
        if env_id not in gym.registry:
            max_steps = None if ("Estimation" in env_id or "PegInHole" in env_id) else 200
            gym.register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs), max_episode_steps=max_steps)


register_envs()

__all__ = ["ENV_IDS", "register_envs", "__version__"]
