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


def test_holdout_predictability_fits_on_the_other_episodes_and_scores_per_task(tmp_path, capsys):
    """--ridge-holdout N fits on every episode but each N-th and scores on those (per task): the
    held-out windows are exactly the held-out episodes', and too few episodes are refused."""
    from benchmarks import tracker_fit
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from policies.teleop.dataset import TASKS, DemoRecorder

    rec = DemoRecorder(tmp_path / "d", "local/d", image_size=None)
    for scenario, env_id in (("linear", "ActivePose/TrackLinear-v0"), ("circular", "ActivePose/TrackCircular-v0")):
        env = gym.make(env_id, config=TrackingConfig(n_steps=40))
        for seed in (1, 2):
            rec.record_episode(env, ScriptedExpert(env, seed=seed), seed=seed, task=TASKS[scenario], keep_failed=True)
        env.close()
    rec.finalize()
    lengths = np.bincount(np.asarray(LeRobotDataset("local/d", root=tmp_path / "d").hf_dataset["episode_index"]))
    assert len(lengths) == 4
    res = tracker_fit.predictability_holdout(("local/d", tmp_path / "d"), holdout=2, every=3)
    # episodes 1 and 3 (one linear, one circular) held out; windows start at H - 1 = 4, end K - 1 = 9 early
    assert res["test_episodes"] == 2 and res["train_episodes"] == 2
    assert res["train_windows"] == sum(len(range(4, n - 10 + 1)) for n in lengths[[0, 2]])
    assert res["windows"] == sum(len(range(4, n - 10 + 1, 3)) for n in lengths[[1, 3]])
    assert set(res["by_task"]) == {TASKS["linear"], TASKS["circular"]}
    assert sum(b["windows"] for b in res["by_task"].values()) == res["windows"]
    for b in [res, *res["by_task"].values()]:
        assert b["hold"]["pos_last_p90_mm"] >= b["hold"]["pos_last_mm"] > 0
        assert np.isfinite(b["ridge"]["pos_last_mm"]) and b["ridge"]["pos_last_p90_mm"] >= b["ridge"]["pos_last_mm"]
    with pytest.raises(ValueError, match="too few"):
        tracker_fit.predictability_holdout(("local/d", tmp_path / "d"), holdout=5)
    with pytest.raises(ValueError, match="N >= 2"):
        tracker_fit.predictability_holdout(("local/d", tmp_path / "d"), holdout=1)
    assert tracker_fit.main(["--dataset-root", str(tmp_path / "d"), "--repo-id", "local/d", "--ridge-holdout", "2",
                             "--every", "3"]) == 0
    out = capsys.readouterr().out
    assert "scored on the 2 held out (every 2-th episode)" in out and f"| {TASKS['circular']} |" in out
    with pytest.raises(SystemExit):  # both ways of fitting at once
        tracker_fit.main(["--dataset-root", str(tmp_path / "d"), "--repo-id", "local/d", "--ridge-holdout", "2",
                          "--ridge-train-root", str(tmp_path / "d"), "--ridge-train-repo-id", "local/d"])
