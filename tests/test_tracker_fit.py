"""benchmarks.tracker_fit: the open-loop fit of a tracker to recorded demonstrations."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import vec9_to_pose
from policies.tracking import ScriptedExpert
from policies.tracking.diffusion import DEFAULT_CHECKPOINT

pytest.importorskip("lerobot")


@pytest.mark.skipif(not (DEFAULT_CHECKPOINT / "model.safetensors").is_file(), reason="no shipped checkpoint")
def test_fit_compares_the_predicted_horizon_with_the_recorded_targets(tmp_path):
    from benchmarks import tracker_fit
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from policies.teleop.dataset import TASKS, DemoRecorder

    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=20))
    rec = DemoRecorder(tmp_path / "d", "local/d", image_size=None)
    rec.record_episode(env, ScriptedExpert(env, seed=1), seed=1, task=TASKS["linear"], keep_failed=True)
    rec.finalize()
    env.close()
    res = tracker_fit.fit_errors(str(DEFAULT_CHECKPOINT), "local/d", tmp_path / "d", every=5)
    assert res["windows"] == len(range(4, 20 - 10 + 1, 5)) and res["episodes"] == 1  # t = 4, 9
    # The scale it is compared with: the expert's motion from the flange at t to its target a[t+K-1].
    ds = LeRobotDataset("local/d", root=tmp_path / "d")
    st = np.stack([ds[i]["observation.state"].numpy() for i in range(20)]).astype(float)
    ac = np.stack([ds[i]["action"].numpy() for i in range(20)]).astype(float)
    moves = [np.linalg.norm(vec9_to_pose(ac[t + 9])[:3, 3] - vec9_to_pose(st[t])[:3, 3]) * 1e3 for t in (4, 9)]
    assert res["expert_motion_mm"] == pytest.approx(np.median(moves), rel=1e-4)
    for k in ("pos_first_mm", "pos_last_mm", "rot_first_deg", "rot_last_deg"):
        assert np.isfinite(res[k]) and res[k] >= 0
    assert res["pos_last_p90_mm"] >= res["pos_last_mm"]
    with pytest.raises(ValueError, match="is longer than"):
        tracker_fit.fit_errors(str(DEFAULT_CHECKPOINT), "local/d", tmp_path / "d", episodes=0)
    with pytest.raises(SystemExit):  # not a dataset: an argparse error naming it
        tracker_fit.main(["--dataset-root", str(tmp_path), "--repo-id", "local/x"])
