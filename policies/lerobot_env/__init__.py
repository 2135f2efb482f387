"""``lerobot-eval`` support: the ActivePose tracking environments as a LeRobot ``EnvConfig``.

    lerobot-eval --env.discover_packages_path=policies.lerobot_env --env.type=activepose \\
        --env.task=TrackLinear-v0 --policy.path=policies/tracking/pretrained/diffusion_tracker/pretrained_model \\
        --policy.device=cpu --eval.n_episodes=4 --eval.batch_size=1

``--env.discover_packages_path`` makes LeRobot import this module, which registers the
``activepose`` env type (and, through :mod:`activepose_envs`, the gymnasium ids). The env's
``agent_pos`` maps to ``observation.state`` and ``environment_state`` to
``observation.environment_state``, the dataset features of the recorded demonstrations;
``info["is_success"]`` is LeRobot's success signal. ``--env.episode_length`` (control steps,
10 Hz; 200 = the benchmark's 20 s) is the length of the scenario itself: its motion is planned over
the episode (as ``python -m activepose_apps.inspect --steps``), so a shorter episode is the same
kind of motion, faster, and succeeds when the part is still tracked at its end (the occluder of
``TrackOcclusion-v0`` passes 6-12 s in, so that task needs 130 steps or more). The videos
``lerobot-eval`` writes (``<output_dir>/videos/<env type>_0/eval_episode_<i>.mp4``, the first 10
episodes) are the env's ``rgb_array`` render: the fixed world camera, 640x480, at 10 fps, encoded
with PyAV (libx264; no system FFmpeg needed), one frame per control step; ``eval_info.json``'s
``per_task[0]["metrics"]`` holds each episode's ``successes`` and ``sum_rewards`` (1 per step the
part stays tracked, so a success has ``episode_length``). Every sub-environment carries ``task`` and
``task_description`` (:class:`TaskAttributes`): LeRobot asks each env for both, and with
``--eval.batch_size`` > 1 (worker processes, ``--eval.use_async_envs``, the default) a missing one
stops the workers. The env postprocessor projects each
action's R6D part onto a rotation (Gram-Schmidt), since the env rejects non-orthonormal
targets and a network's raw R6D output is not exactly orthonormal. It also registers the
``activepose_diffusion`` policy type (:mod:`policies.tracking.lerobot_policy`), whose
``select_action`` executes the paper's last ``k_h`` poses, time-parameterised from the current
pose, as :class:`policies.tracking.diffusion.DiffusionTracker` does (a stock LeRobot
``diffusion`` checkpoint runs the LeRobot way: the first ``n_action_steps`` of each horizon).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gymnasium as gym
import torch
from gymnasium.vector import AutoresetMode
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.pipeline import ActionProcessorStep, ProcessorStepRegistry

import activepose_envs  # noqa: F401  (registers the ActivePose/* gymnasium ids)
from activepose_envs.envs.tracking import TrackingConfig
import policies.tracking.lerobot_policy  # noqa: F401  (registers the activepose_diffusion policy type)

TASKS = ("TrackLinear-v0", "TrackCircular-v0", "TrackOcclusion-v0", "TrackRandom-v0")
_MOTIONS = {"TrackLinear-v0": "along a straight line", "TrackCircular-v0": "around a circle",
            "TrackOcclusion-v0": "along a path that a passing board hides from the camera",
            "TrackRandom-v0": "along a random path"}


class TaskAttributes(gym.Wrapper):
    """Give an env the ``task`` and ``task_description`` attributes that ``lerobot-eval`` asks every env for.

    ``lerobot-eval`` reads both from its sub-environments (language-conditioned policies get
    ``task_description`` as ``observation["task"]``); a missing attribute shuts an
    ``AsyncVectorEnv`` worker down (``--eval.batch_size`` > 1).
    """

    def __init__(self, env: gym.Env, task: str, task_description: str):
        super().__init__(env)
        self.task = task
        self.task_description = task_description


def make_tracking_env(gym_id: str, gym_kwargs: dict[str, Any], task: str, task_description: str,
                      disable_env_checker: bool = True) -> gym.Env:
    """``gym.make(gym_id, **gym_kwargs)`` wrapped in :class:`TaskAttributes` (one ``lerobot-eval`` sub-environment)."""
    env = gym.make(gym_id, disable_env_checker=disable_env_checker, **gym_kwargs)
    return TaskAttributes(env, task, task_description)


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
        if not isinstance(self.episode_length, int) or self.episode_length < 1:
            raise ValueError(f"--env.episode_length is the episode's number of control steps (10 Hz; 200 = 20 s, "
                             f"the benchmark's): a positive integer, got {self.episode_length!r}")

    @property
    def package_name(self) -> str:
        return "activepose_envs"

    @property
    def gym_id(self) -> str:
        return f"ActivePose/{self.task}"

    def get_env_processors(self):
        return PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[R6DToRotationStep()])

    @property
    def task_description(self) -> str:
        """The task in words (``lerobot-eval`` passes it to the policy as ``observation["task"]``)."""
        return (f"keep the {self.object} in view of the sensing arm's wrist camera while the manipulation arm "
                f"carries it {_MOTIONS[self.task]}")

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{"activepose": {0: VectorEnv}}`` of ``n_envs`` copies of the task, as LeRobot's default does
        (same-step autoreset; worker processes started by forkserver when ``use_async_envs`` and
        ``n_envs`` > 1), each sub-environment wrapped in :class:`TaskAttributes`."""
        if n_envs < 1:
            raise ValueError(f"--eval.batch_size (the number of environments run together) must be >= 1, got {n_envs}")
        factory = partial(make_tracking_env, self.gym_id, self.gym_kwargs, self.task, self.task_description,
                          self.disable_env_checker)
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv([factory] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP,
                                            context="forkserver")
        else:
            vec = gym.vector.SyncVectorEnv([factory] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}

    @property
    def gym_kwargs(self) -> dict:
        # render_mode: lerobot-eval always renders its first episodes into videos.
        return {"object": self.object, "tracker": self.tracker, "obs_type": "state", "render_mode": "rgb_array",
                "config": TrackingConfig(n_steps=self.episode_length), "max_episode_steps": self.episode_length}


__all__ = ["ActivePoseTrackingEnv", "R6DToRotationStep", "TASKS", "TaskAttributes", "make_tracking_env"]
