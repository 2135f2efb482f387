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
    # The shipped checkpoint predicts at twice the control rate (observation_stride 2): it is
    # compared with the demonstrations at that rate, and a 10 Hz dataset is refused.
    import json

    from policies.teleop.resample import resample_dataset

    stride = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text()).get("observation_stride", 1)
    root = tmp_path / "d"
    if stride > 1:
        with pytest.raises(ValueError, match=f"at {stride} x the 10 Hz control rate"):
            tracker_fit.fit_errors(str(DEFAULT_CHECKPOINT), "local/d", root, every=5)
        root = tmp_path / "d_fast"
        resample_dataset(tmp_path / "d", root, stride, "local/d")
    res = tracker_fit.fit_errors(str(DEFAULT_CHECKPOINT), "local/d", root, every=5)
    n = 19 * stride + 1  # frames
    starts = list(range(4 * stride, n - 10 + 1, 5 * stride))  # t = 4, 9 (10 Hz) or 8, 18, 28 (20 Hz)
    assert res["windows"] == len(starts) and res["episodes"] == 1
    # The scale it is compared with: the expert's motion from the flange at t to its target a[t+K-1].
    ds = LeRobotDataset("local/d", root=root)
    st = np.stack([ds[i]["observation.state"].numpy() for i in range(n)]).astype(float)
    ac = np.stack([ds[i]["action"].numpy() for i in range(n)]).astype(float)
    moves = [np.linalg.norm(vec9_to_pose(ac[t + 9])[:3, 3] - vec9_to_pose(st[t])[:3, 3]) * 1e3 for t in starts]
    assert res["expert_motion_mm"] == pytest.approx(np.median(moves), rel=1e-4)
    for k in ("pos_first_mm", "pos_last_mm", "rot_first_deg", "rot_last_deg"):
        assert np.isfinite(res[k]) and res[k] >= 0
    assert res["pos_last_p90_mm"] >= res["pos_last_mm"]
    # per task: the one recorded task, the same windows and expert motion
    assert list(res["by_task"]) == [TASKS["linear"]]
    b = res["by_task"][TASKS["linear"]]
    assert b["windows"] == res["windows"] and b["expert_motion_mm"] == pytest.approx(res["expert_motion_mm"])
    assert np.isfinite(b["gain"]) and b["model_motion_mm"] >= 0
    with pytest.raises(ValueError, match="is longer than"):
        tracker_fit.fit_errors(str(DEFAULT_CHECKPOINT), "local/d", root, episodes=0)
    with pytest.raises(SystemExit):  # not a dataset: an argparse error naming it
        tracker_fit.main(["--dataset-root", str(tmp_path), "--repo-id", "local/x"])


def test_predictability_scores_hold_and_a_regression_on_the_same_windows(tmp_path):
    """"hold" at t+K is the expert's motion over the horizon (as fit_errors reports it); the ridge
    regression, fitted on the dataset it is scored on, fits its targets no worse than hold."""
    from benchmarks import tracker_fit
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from policies.teleop.dataset import TASKS, DemoRecorder

    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=60))
    rec = DemoRecorder(tmp_path / "d", "local/d", image_size=None)
    for seed in (1, 2):
        rec.record_episode(env, ScriptedExpert(env, seed=seed), seed=seed, task=TASKS["linear"], keep_failed=True)
    rec.finalize()
    env.close()
    res = tracker_fit.predictability(("local/d", tmp_path / "d"), ("local/d", tmp_path / "d"), every=2)
    ds = LeRobotDataset("local/d", root=tmp_path / "d")
    lengths = np.bincount(np.asarray(ds.hf_dataset["episode_index"]))
    assert res["windows"] == res["train_windows"] == sum(len(range(4, n - 10 + 1, 2)) for n in lengths)
    n0 = int(lengths[0])
    st = np.stack([ds[i]["observation.state"].numpy() for i in range(n0)]).astype(float)
    ac = np.stack([ds[i]["action"].numpy() for i in range(n0)]).astype(float)
    moves = [np.linalg.norm(vec9_to_pose(ac[t + 9])[:3, 3] - vec9_to_pose(st[t])[:3, 3]) * 1e3
             for t in range(4, n0 - 9, 2)]
    assert res["hold"]["pos_last_p90_mm"] >= res["hold"]["pos_last_mm"] > 0
    assert res["ridge"]["mse_mm2"] <= res["hold"]["mse_mm2"]
    assert np.isfinite(res["ridge"]["pos_first_mm"])
    # the first episode's windows alone: hold at t+K is its expert motion
    single = tracker_fit._windows(tmp_path / "d", "local/d", 5, 10, 2)[1][:len(moves)]
    np.testing.assert_allclose(np.linalg.norm(single[:, -1, :3], axis=-1) * 1e3, moves, rtol=1e-4, atol=1e-3)
