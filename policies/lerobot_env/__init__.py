"""``lerobot-eval`` support: the ActivePose tracking environments as a LeRobot ``EnvConfig``.

    lerobot-eval --env.discover_packages_path=policies.lerobot_env --env.type=activepose \\
        --env.task=TrackLinear-v0 --policy.path=checkpoints/diffusion_tracker/pretrained_model \\
        --policy.device=cpu --eval.n_episodes=4 --eval.batch_size=1

``--env.discover_packages_path`` makes LeRobot import this module, which registers the
``activepose`` env type (and, through :mod:`activepose_envs`, the gymnasium ids). The env's
``agent_pos`` maps to ``observation.state`` and ``environment_state`` to
``observation.environment_state``, the dataset features of the recorded demonstrations;
``info["is_success"]`` is LeRobot's success signal. The env postprocessor projects each
action's R6D part onto a rotation (Gram-Schmidt), since the env rejects non-orthonormal
targets and a network's raw R6D output is not exactly orthonormal. It also registers the
``activepose_diffusion`` policy type (:mod:`policies.tracking.lerobot_policy`), whose
``select_action`` executes the paper's last ``k_h`` poses, time-parameterised from the current
pose, as :class:`policies.tracking.diffusion.DiffusionTracker` does (a stock LeRobot
``diffusion`` checkpoint runs the LeRobot way: the first ``n_action_steps`` of each horizon).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.pipeline import ActionProcessorStep, ProcessorStepRegistry

import activepose_envs  # noqa: F401  (registers the ActivePose/* gymnasium ids)
import policies.tracking.lerobot_policy  # noqa: F401  (registers the activepose_diffusion policy type)

TASKS = ("TrackLinear-v0", "TrackCircular-v0", "TrackOcclusion-v0", "TrackRandom-v0")


@dataclass
@ProcessorStepRegistry.register(name="activepose_r6d_to_rotation")
class R6DToRotationStep(ActionProcessorStep):
    """Replace the R6D part of ``[x, y, z, r6d]`` actions by the nearest valid one (Gram-Schmidt)."""

    def action(self, action: torch.Tensor) -> torch.Tensor:
        if action.shape[-1] != 9:
            raise ValueError(f"ActivePose tracking actions are [x, y, z, r6d] (9,), got shape {tuple(action.shape)}")
        c0 = torch.nn.functional.normalize(action[..., 3:6], dim=-1)
        c1 = action[..., 6:9] - (c0 * action[..., 6:9]).sum(-1, keepdim=True) * c0
        c1 = torch.nn.functional.normalize(c1, dim=-1)
        return torch.cat([action[..., :3], c0, c1], dim=-1)

    def transform_features(self, features):
        return features


@EnvConfig.register_subclass("activepose")
@dataclass
class ActivePoseTrackingEnv(EnvConfig):
    """One ActivePose tracking scenario (``task``) with one part (``object``), state observations."""

    task: str | None = "TrackLinear-v0"
    fps: int = 10
    episode_length: int = 200
    object: str = "flange"
    tracker: str = "fast"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(9,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(9,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(10,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            "action": "action",
            "agent_pos": "observation.state",
            "environment_state": "observation.environment_state",
        }
    )

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"--env.task must be one of {TASKS}, got {self.task!r}")

    @property
    def package_name(self) -> str:
        return "activepose_envs"

    @property
    def gym_id(self) -> str:
        return f"ActivePose/{self.task}"

    def get_env_processors(self):
        return PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[R6DToRotationStep()])

    @property
    def gym_kwargs(self) -> dict:
        return {"object": self.object, "tracker": self.tracker, "obs_type": "state",
                "max_episode_steps": self.episode_length}


__all__ = ["ActivePoseTrackingEnv", "R6DToRotationStep", "TASKS"]
