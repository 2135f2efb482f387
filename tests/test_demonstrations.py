"""Teleop demonstrations -> LeRobotDataset v3: round trip, interruption, keyboard path."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from policies.teleop.dataset import TASKS, DemoRecorder
from policies.teleop.keyboard import KEY_A, KEY_SPACE, KEY_W, KeyboardTeleop
from policies.tracking import ScriptedExpert

pytest.importorskip("lerobot")
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

SHORT = TrackingConfig(n_steps=12)


@pytest.fixture(scope="module")
def env():
    e = gym.make("ActivePose/TrackLinear-v0", obs_type="pixels_state", config=SHORT)
    yield e
    e.close()


def test_recorded_dataset_round_trips(env, tmp_path):
    root = tmp_path / "ds"
    rec = DemoRecorder(root)
    outs = [rec.record_episode(env, ScriptedExpert(env, seed=s), seed=s, task=TASKS["linear"]) for s in (0, 1)]
    rec.finalize()
    assert all(o.saved and o.success for o in outs)
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == sum(o.frames for o in outs) == 24
    assert ds.fps == 10
    item = ds[3]
    assert tuple(item["observation.state"].shape) == (9,)
    assert tuple(item["observation.environment_state"].shape) == (10,)
    assert tuple(item["action"].shape) == (9,)
    assert tuple(item["observation.images.wrist"].shape) == (3, 224, 224)
    assert item["task"] == TASKS["linear"]
    # The stored state is what the env observed: replaying seed 0 gives the same first frame.
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(ds[0]["observation.state"].numpy(), obs["agent_pos"], atol=1e-5)
    assert (root / "meta" / "info.json").is_file() and any((root / "videos").rglob("*.mp4"))
    # appending frames of another size (or none) is refused before the dataset is opened
    with pytest.raises(ValueError, match="224x224"):
        DemoRecorder(root, image_size=(128, 96))
    with pytest.raises(ValueError, match="has wrist video"):
        DemoRecorder(root, image_size=None)


def test_interrupted_recording_keeps_finished_episodes_and_resumes(env, tmp_path):
    root = tmp_path / "ds"
    rec = DemoRecorder(root)
    rec.record_episode(env, ScriptedExpert(env, seed=0), seed=0, task=TASKS["linear"])

    def interrupt(n):
        if n == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        rec.record_episode(env, ScriptedExpert(env, seed=1), seed=1, task=TASKS["linear"], on_step=interrupt)
    rec.finalize()
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 12  # the half episode is gone, the first is whole
    # A new recorder resumes and appends.
    rec2 = DemoRecorder(root)
    rec2.record_episode(env, ScriptedExpert(env, seed=2), seed=2, task=TASKS["linear"])
    rec2.finalize()
    ds2 = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds2.num_episodes == 2 and ds2.num_frames == 24


def test_keyboard_teleop_records_the_same_way(env, tmp_path):
    teleop = KeyboardTeleop()
    presses = {1: [KEY_W, KEY_W], 4: [KEY_A], 8: [KEY_SPACE]}

    class Scripted:
        """Feeds key events as the MuJoCo viewer's key_callback would."""

        def __init__(self):
            self.k = 0

        def reset(self, obs, info):
            teleop.reset(obs, info)

        def act(self, obs):
            for key in presses.get(self.k, []):
                teleop.handle_key(key)
            self.k += 1
            return teleop.act(obs)

    rec = DemoRecorder(tmp_path / "kb")
    out = rec.record_episode(env, Scripted(), seed=3, task=TASKS["linear"], keep_failed=True)
    rec.finalize()
    ds = LeRobotDataset("local/activepose_tracking", root=tmp_path / "kb")
    assert ds.num_episodes == 1 and ds.num_frames == out.frames
    actions = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
    steps = np.linalg.norm(np.diff(actions[:, :3], axis=0), axis=1)
    # W W: 2 cm per step forward from frame 1; SPACE at frame 8 stops the motion.
    assert steps[1] == pytest.approx(0.02, abs=1e-4)
    assert steps[9:].max() < 1e-6


def test_recorder_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        DemoRecorder(tmp_path / "x")


def test_record_command_builds_a_state_only_multi_part_dataset(tmp_path):
    """``policies.teleop.record --state-only`` for two parts into one root: one dataset, progress
    kept per (part, scenario), so a rerun appends nothing; a video flag mismatch is refused."""
    import json

    from policies.teleop import record

    root = tmp_path / "multi"
    for obj, seed in (("flange", 0), ("peg", 3)):
        assert record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear",
                            "--episodes", "1", "--object", obj, "--seed", str(seed), "--state-only"]) == 0
    progress = json.loads((tmp_path / "multi.progress.json").read_text())
    assert set(progress) == {"flange/linear", "peg/linear"}
    assert all(v["saved"] == 1 for v in progress.values())
    assert progress["peg/linear"]["next_seed"] > 3000  # the part's own seed range
    ds = LeRobotDataset("local/multi", root=root)
    assert ds.num_episodes == 2 and "observation.images.wrist" not in ds.features
    # resuming: both parts are complete, nothing is appended
    assert record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear",
                        "--episodes", "1", "--object", "peg", "--seed", "3", "--state-only"]) == 0
    assert LeRobotDataset("local/multi", root=root).num_episodes == 2
    with pytest.raises(SystemExit):  # argparse error: this root has no video to append to
        record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear", "--object", "peg"])
    # the library refuses the same mismatch (not only the command), before opening the dataset
    with pytest.raises(ValueError, match="has no wrist video"):
        DemoRecorder(root, "local/multi", image_size=(224, 224))
    assert DemoRecorder(root, "local/multi", image_size=None).num_episodes == 2
