"""Recording tracking demonstrations as a local LeRobotDataset (format v3, no hub).

Features (LeRobot conventions): ``observation.state`` (9) = ``agent_pos`` (sensing flange
pose, xyz + R6D), ``observation.environment_state`` (10) = tracker object pose + validity,
``action`` (9) = the commanded flange target, and ``observation.images.wrist`` (video,
H x W x 3) rendered offscreen. One LeRobot ``task`` string per scenario.

Nothing is lost on interruption: each finished episode is saved (``save_episode``) before
the next starts; a ``KeyboardInterrupt`` or error mid-episode discards only that episode's
buffer and finalises the dataset, and a later run resumes (appends) where it stopped.
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .perturbation import ActionPerturbation

if TYPE_CHECKING:
    from .dagger import DAggerExecutor

os.environ.setdefault("HF_HUB_OFFLINE", "1")

STATE_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21"]
TASKS = {
    "linear": "keep the part in view while it moves along a long straight line",
    "circular": "keep the part in view while it circles and turns about a point on the table",
    "occlusion": "keep the part in view while an occluder passes in front of it",
    "random": "keep the part in view while it moves unpredictably in 3D",
}


def features(image_size: tuple[int, int] | None = (224, 224)) -> dict[str, dict[str, Any]]:
    """The LeRobot feature spec of a tracking demonstration (``image_size=None``: no wrist video)."""
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": (10,), "names": STATE_NAMES + ["valid"]},
        "action": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
    }
    if image_size is not None:
        w, h = image_size
        feats["observation.images.wrist"] = {"dtype": "video", "shape": (h, w, 3),
                                             "names": ["height", "width", "channels"]}
    return feats


@dataclass
class EpisodeOutcome:
    saved: bool
    success: bool
    frames: int
    seed: int


def _check_resumable(info_file: pathlib.Path, image_size: tuple[int, int] | None) -> None:
    """Refuse to append to an existing dataset whose wrist-video feature does not match
    ``image_size`` (``None`` = state-only): LeRobot would otherwise fail mid-episode or
    silently record frames of another size."""
    import json

    try:
        feats = json.loads(info_file.read_text()).get("features", {})
    except (OSError, ValueError) as e:
        raise ValueError(f"{info_file} is not a readable LeRobot info.json ({e}); choose another root") from e
    root = info_file.parent.parent
    video = feats.get("observation.images.wrist")
    if image_size is None and video is not None:
        raise ValueError(f"{root} has wrist video; record into it with images (drop --state-only / "
                         "image_size=None) or choose another root")
    if image_size is not None and video is None:
        raise ValueError(f"{root} has no wrist video; record into it state-only (--state-only / "
                         "image_size=None) or choose another root")
    if image_size is not None:
        hw = tuple(int(x) for x in video.get("shape", ())[:2])
        if hw and hw != (image_size[1], image_size[0]):
            raise ValueError(f"{root} stores {hw[1]}x{hw[0]} (width x height) wrist frames, not "
                             f"{image_size[0]}x{image_size[1]}; record with its image size or choose another root")


class DemoRecorder:
    """Append tracking episodes to a LeRobotDataset at ``root`` (created or resumed).

    ``image_size=None`` records a state-only dataset (no wrist video; the env may then use
    ``obs_type="state"``), e.g. for quick training runs.  Resuming a dataset whose wrist video
    (present or not, and its frame size) does not match ``image_size`` raises ``ValueError``
    before the dataset is opened.
    """

    def __init__(self, root: str | os.PathLike, repo_id: str = "local/activepose_tracking", fps: int = 10,
                 image_size: tuple[int, int] | None = (224, 224)):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = pathlib.Path(root)
        self.repo_id = repo_id
        self.with_images = image_size is not None
        info_file = self.root / "meta" / "info.json"
        if info_file.is_file():
            _check_resumable(info_file, image_size)
            self.dataset = LeRobotDataset.resume(repo_id, root=self.root)
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise FileExistsError(f"{self.root} exists and is not a LeRobot dataset; choose an empty folder")
            self.dataset = LeRobotDataset.create(repo_id, fps=fps, features=features(image_size), root=self.root,
                                                 robot_type="dual_panda_activepose", use_videos=self.with_images)

    @property
    def num_episodes(self) -> int:
        return int(self.dataset.num_episodes)

    def record_episode(self, env, policy, seed: int, task: str,
                       keep_failed: bool = False, on_step: Callable[[int], None] | None = None,
                       perturbation: ActionPerturbation | None = None,
                       executor: DAggerExecutor | None = None,
                       max_steps: int | None = None) -> EpisodeOutcome:
        """Run one episode of ``policy`` in ``env`` (``obs_type="pixels_state"``) and save it.

        Failed episodes (pose-loss) are discarded unless ``keep_failed``. With ``perturbation``
        (DART, :mod:`policies.teleop.perturbation`) the env executes the policy's target
        disturbed by it, while the recorded ``action`` is the policy's own target. With ``executor``
        (DAgger, :mod:`policies.teleop.dagger`; ``policy`` is then the expert that labels) the env
        executes what the executor chooses (the learner's target, or the expert's when it takes
        over) and the recorded ``action`` is ``policy``'s label for the visited state.
        With ``max_steps`` only the first ``max_steps`` control steps of the scenario's motion
        are recorded (the motion itself is the full episode's); the episode then counts as
        successful when the part was not lost by then.
        """
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 (or None for the whole episode), got {max_steps}")
        if perturbation is not None and executor is not None:
            raise ValueError("use either a DART perturbation or a DAgger executor, not both")
        obs, info = env.reset(seed=seed)
        if perturbation is not None:
            perturbation.reset(seed)
        if self.with_images and "pixels" not in obs:
            raise ValueError("record with obs_type='pixels_state' so the wrist images are stored "
                             "(or create the recorder with image_size=None for a state-only dataset)")
        policy.reset(obs, info)
        if executor is not None:
            executor.reset(obs, info, seed)
        n = 0
        try:
            while True:
                action = np.asarray(policy.act(obs), dtype=np.float32)
                frame = {
                    "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
                    "observation.environment_state": np.asarray(obs["environment_state"], dtype=np.float32),
                    "action": action,
                    "task": task,
                }
                if self.with_images:
                    frame["observation.images.wrist"] = obs["pixels"]["wrist"]
                self.dataset.add_frame(frame)
                n += 1
                if executor is not None:
                    executed = executor.executed(action, obs, info)
                elif perturbation is not None:
                    executed = perturbation.executed(action)
                else:
                    executed = action
                obs, _, terminated, truncated, info = env.step(executed)
                if on_step:
                    on_step(n)
                if terminated or truncated:
                    break
                if max_steps is not None and n >= max_steps:
                    info = {**info, "is_success": True}  # the part is still tracked at the cut
                    break
        except BaseException:
            self.dataset.clear_episode_buffer()
            raise
        success = bool(info.get("is_success", False))
        if success or keep_failed:
            self.dataset.save_episode()
            return EpisodeOutcome(True, success, n, seed)
        self.dataset.clear_episode_buffer()
        return EpisodeOutcome(False, success, n, seed)

    def finalize(self) -> None:
        self.dataset.finalize()
