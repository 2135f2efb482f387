"""Resampling demonstrations to twice the control rate, so that Alg. 2's tail runs on time."""

from __future__ import annotations

import os
import pathlib
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9, rotation_angle, vec9_to_pose
from policies.teleop.resample import resample_episode

REPO = pathlib.Path(__file__).resolve().parents[1]


def _episode(N: int = 6):
    """A flange turning 4 deg and moving 10 mm per frame; targets one frame ahead; a part pose invalid at frame 3."""
    T = [make_pose(axis_angle_to_matrix([0, 0, 1], np.radians(4.0 * t)), [0.3 + 0.01 * t, 0.0, 0.5]) for t in range(N + 1)]
    state = np.stack([pose_to_vec9(x) for x in T[:N]])
    action = np.stack([pose_to_vec9(x) for x in T[1:N + 1]])
    env = np.hstack([state + np.r_[0.0, 0.0, -0.3, [0.0] * 6], np.ones((N, 1))])
    env[3, :9], env[3, 9] = env[2, :9], 0.0  # invalid: the last valid pose is held
    return state, env, action


def test_resampled_episode_keeps_the_recorded_frames_and_halves_the_step():
    state, env, action = _episode()
    r = resample_episode(state, env, action, 2)
    S, E, A = (r[k].astype(float) for k in ("observation.state", "observation.environment_state", "action"))
    assert S.shape == (11, 9) and E.shape == (11, 10) and A.shape == (11, 9)
    np.testing.assert_allclose(S[::2], state, atol=1e-6)  # recorded frames unchanged
    np.testing.assert_allclose(E[::2], env, atol=1e-6)
    # half-way frames: 5 mm and 2 deg on from the frame before (geodesic, not a blend of R6D)
    T = vec9_to_pose(S)
    for f in range(1, 11, 2):
        assert np.linalg.norm(T[f, :3, 3] - T[f - 1, :3, 3]) == pytest.approx(0.005, abs=1e-6)
        assert np.degrees(rotation_angle(T[f - 1, :3, :3].T @ T[f, :3, :3])) == pytest.approx(2.0, abs=1e-3)
    # the action of a frame is where the flange is to be one new period later: the next frame here
    np.testing.assert_allclose(A[:-1], S[1:], atol=1e-6)
    np.testing.assert_allclose(A[1::2], action[:-1], atol=1e-6)  # ... = the recorded target at a recorded instant
    assert A[-1][0] == pytest.approx(0.355, abs=1e-6)  # the last frame's: half-way to the last recorded target
    # around the invalid frame 3: frames 2.5 and 3.5 hold the earlier pose, invalid
    assert E[5, 9] == 0.0 and E[7, 9] == 0.0 and E[6, 9] == 0.0 and E[4, 9] == 1.0
    np.testing.assert_allclose(E[5, :9], env[2, :9], atol=1e-6)
    np.testing.assert_allclose(E[7, :9], env[3, :9], atol=1e-6)
    assert E[3, 9] == 1.0  # between two valid frames: interpolated and valid
    with pytest.raises(ValueError, match="episode needs"):
        resample_episode(state[:1], env[:1], action[:1], 2)
    with pytest.raises(ValueError, match="episode needs"):
        resample_episode(state, env[:, :9], action, 2)


def test_observation_stride_conditions_on_control_rate_frames_of_a_faster_dataset():
    from policies.tracking.lerobot_policy import ActivePoseDiffusionConfig

    c = ActivePoseDiffusionConfig(observation_stride=2)
    assert c.observation_delta_indices == [-8, -6, -4, -2, 0]  # H = 5 frames, one control period apart
    assert c.action_delta_indices == list(range(-4, 10))  # the horizon at the dataset's rate
    assert ActivePoseDiffusionConfig().observation_delta_indices == [-4, -3, -2, -1, 0]
    with pytest.raises(ValueError, match="observation_stride"):
        ActivePoseDiffusionConfig(observation_stride=0)


def test_a_resampled_dataset_trains_and_its_tracker_takes_the_poses_at_the_control_instants(tmp_path):
    """record -> resample --factor 2 -> lerobot-train --policy.observation_stride=2 -> DiffusionTracker."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from policies.teleop.dataset import DemoRecorder
    from policies.teleop.resample import main as resample_main
    from policies.tracking import PoseServoPolicy
    from policies.tracking.diffusion import DiffusionTracker, DiffusionTrackerConfig

    env = gym.make("ActivePose/TrackLinear-v0", object="flange", config=TrackingConfig(n_steps=20))
    root = tmp_path / "demos"
    rec = DemoRecorder(root, repo_id="local/tiny", image_size=None)
    rec.record_episode(env, PoseServoPolicy(), seed=0, task="track", keep_failed=True)
    rec.finalize()
    dst = tmp_path / "demos20"
    assert resample_main(["--src", str(root), "--dst", str(dst), "--repo-id", "local/tiny"]) == 0
    ds = LeRobotDataset("local/tiny", root=dst)
    assert ds.meta.fps == 20 and ds.num_frames == 2 * rec.dataset.num_frames - 1
    assert resample_main(["--src", str(root), "--dst", str(dst), "--repo-id", "local/tiny"]) == 2  # never overwrites
    out = tmp_path / "train"
    envvars = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    res = subprocess.run([str(REPO / "scripts" / "train_tracker.sh"), str(out), "1", str(dst), "--dataset.repo_id=local/tiny",
                          "--batch_size=4", "--num_workers=0", "--policy.observation_stride=2"], cwd=REPO, env=envvars,
                         capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    pre = DiffusionTracker(ckpt, DiffusionTrackerConfig(execute="prefix", replan_every=None))
    assert pre.observation_stride == 2
    obs, info = env.reset(seed=1)
    pre.reset(obs, info)
    acts = np.stack([pre.act(obs) for _ in range(5)])
    np.testing.assert_allclose(acts, pre.last_horizon[1::2], atol=1e-9)  # the poses 1, 2, ... periods ahead
    assert pre.n_calls == 1
    with pytest.raises(ValueError, match="need K >= 12"):
        DiffusionTracker(ckpt, DiffusionTrackerConfig(execute="prefix", executed_tail=6))
