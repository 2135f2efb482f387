"""The learned tracker's relative representation: deltas, flange-frame part pose, the dataset
conversion and the env wrapper lerobot-eval runs a relative checkpoint in."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import axis_angle_to_matrix, invert, make_pose, pose_to_vec9, vec9_to_pose
from policies.tracking.representation import (RelativeTrackingWrapper, absolute_target, compose_deltas,
                                              relative_action, relative_dataset, relative_env_state)


def _pose(rng):
    return make_pose(axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-0.5, 0.5, 3))


def test_delta_actions_round_trip_and_compose_into_the_future_poses():
    rng = np.random.default_rng(0)
    T = [_pose(rng)]
    for _ in range(10):  # a trajectory of small steps
        T.append(T[-1] @ make_pose(axis_angle_to_matrix(rng.normal(size=3), 0.1), rng.normal(0, 0.02, 3)))
    states = np.stack([pose_to_vec9(X) for X in T[:-1]])
    targets = np.stack([pose_to_vec9(X) for X in T[1:]])  # each target is reached at the next step
    deltas = relative_action(states, targets)
    assert np.linalg.norm(deltas[:, :3], axis=1).max() < 0.1  # small, unlike base-frame targets
    np.testing.assert_allclose(absolute_target(states[3], deltas[3]), targets[3], atol=1e-12)
    future = compose_deltas(T[0], deltas)
    np.testing.assert_allclose(vec9_to_pose(future), np.stack(T[1:]), atol=1e-9)
    with pytest.raises(ValueError, match="NaN"):
        compose_deltas(T[0], np.full((3, 9), np.nan))


def test_env_state_adds_the_part_pose_in_the_flange_frame():
    rng = np.random.default_rng(1)
    T_be, T_bo = _pose(rng), _pose(rng)
    es = np.r_[pose_to_vec9(T_bo), 1.0]
    out = relative_env_state(pose_to_vec9(T_be), es)
    assert out.shape == (19,)
    np.testing.assert_array_equal(out[:10], es)  # the recorded base-frame part pose + validity unchanged
    np.testing.assert_allclose(vec9_to_pose(out[10:]), invert(T_be) @ T_bo, atol=1e-12)
    with pytest.raises(ValueError, match="environment_state"):
        relative_env_state(pose_to_vec9(T_be), es[:9])


def test_wrapper_holds_on_a_zero_delta_and_rejects_a_nan_action():
    env = RelativeTrackingWrapper(gym.make("ActivePose/TrackLinear-v0", object="flange",
                                           config=TrackingConfig(n_steps=10)))
    assert env.observation_space["environment_state"].shape == (19,)
    obs, info = env.reset(seed=0)
    assert obs["environment_state"].shape == (19,)
    identity = pose_to_vec9(np.eye(4))
    p0 = obs["agent_pos"][:3].copy()
    for _ in range(3):
        obs, *_ = env.step(identity)
    assert np.linalg.norm(obs["agent_pos"][:3] - p0) < 2e-3  # "stay where you are"
    np.testing.assert_allclose(vec9_to_pose(obs["environment_state"][10:]),
                               invert(vec9_to_pose(obs["agent_pos"])) @ vec9_to_pose(obs["environment_state"][:9]),
                               atol=1e-9)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(9, np.nan))
    env.close()


def test_dataset_conversion_keeps_every_frame_and_decodes_to_the_recorded_targets(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from policies.teleop.dataset import DemoRecorder
    from policies.tracking import PoseServoPolicy

    src = tmp_path / "demos"
    rec = DemoRecorder(src, repo_id="local/t", image_size=None)
    env = gym.make("ActivePose/TrackLinear-v0", object="flange", config=TrackingConfig(n_steps=12))
    for seed in (0, 1):
        rec.record_episode(env, PoseServoPolicy(), seed=seed, task="track", keep_failed=True)
    rec.finalize()
    dst = tmp_path / "rel"
    info = relative_dataset(src, dst, "local/t_rel", "local/t")
    a, b = LeRobotDataset("local/t", root=src), LeRobotDataset("local/t_rel", root=dst)
    assert info["episodes"] == a.meta.total_episodes == b.meta.total_episodes
    assert len(a) == len(b) == info["frames"]
    ha, hb = a.hf_dataset.with_format("numpy"), b.hf_dataset.with_format("numpy")
    S, A = np.asarray(ha["observation.state"], float), np.asarray(ha["action"], float)
    np.testing.assert_allclose(np.asarray(hb["observation.state"], float), S)
    dec = np.stack([absolute_target(s, d) for s, d in zip(S, np.asarray(hb["action"], float))])
    np.testing.assert_allclose(dec[:, :3], A[:, :3], atol=1e-5)  # float32 storage
    with pytest.raises(FileExistsError):
        relative_dataset(src, dst, "local/t_rel", "local/t")
