"""ActivePose/Track*-v0: API conformance, pose-loss rules, the occluder, the baselines."""


import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TRACKING_IDS, TrackingConfig
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9, vec9_to_pose
from policies.tracking import PoseServoPolicy, ScriptedExpert, WorldCameraPolicy

SHORT = TrackingConfig(n_steps=30)


@pytest.mark.parametrize("env_id", sorted(TRACKING_IDS))
def test_pixels_and_the_tracked_pose_in_the_first_observation(env_id):
    """(check_env, determinism and pickling of every id: tests/test_envs.py)"""
    env = gym.make(env_id, obs_type="pixels_state", config=SHORT)
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["pixels"]["wrist"].shape == (224, 224, 3)
        assert info["pose_valid"] and info["in_fov"]
        # environment_state is the object pose in the base frame (Eq. 3) + validity.
        T_est = vec9_to_pose(obs["environment_state"][:9])
        T_true = info["privileged"]["T_base_obj"]
        assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.015
        assert obs["environment_state"][9] == 1.0
    finally:
        env.close()


@pytest.mark.parametrize("env_id", sorted(TRACKING_IDS))
def test_same_seed_same_episode(env_id):
    env = gym.make(env_id, config=SHORT)
    pol = PoseServoPolicy()

    def roll(seed):
        obs, info = env.reset(seed=seed)
        pol.reset(obs, info)
        out = [obs["environment_state"].copy()]
        for _ in range(10):
            obs, r, term, trunc, info = env.step(pol.act(obs))
            out.append(np.r_[obs["agent_pos"], obs["environment_state"], r])
            assert np.all(np.isfinite(out[-1]))
            if term or trunc:
                break
        return np.concatenate(out)

    a, b, c = roll(3), roll(3), roll(4)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    env.close()


def test_pose_loss_fires_exactly_at_the_11th_invalid_frame():
    # A visibility threshold above 1 makes every frame invalid while the part stays in view.
    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=50, min_visible_fraction=1.01))
    obs, info = env.reset(seed=1)
    assert not info["pose_valid"]
    for k in range(1, 12):
        obs, r, term, trunc, info = env.step(obs["agent_pos"])
        assert info["in_fov"]
        assert info["invalid_run"] == k + 0  # the reset frame does not count
        if k <= 10:
            assert not term and not info["pose_loss"], k
    assert term and info["pose_loss"] and not info["is_success"]
    env.close()


def test_pose_loss_on_leaving_the_field_of_view():
    env = gym.make("ActivePose/TrackLinear-v0", config=SHORT)
    obs, info = env.reset(seed=2)
    T = vec9_to_pose(obs["agent_pos"])
    away = T @ make_pose(axis_angle_to_matrix([1, 0, 0], np.radians(80)))  # tilt the camera far off
    term = False
    for _ in range(15):
        obs, r, term, trunc, info = env.step(pose_to_vec9(away))
        if term:
            break
    assert term and info["pose_loss"] and not info["in_fov"]
    assert info["invalid_run"] <= 10  # it was the field of view, not the invalid-frame rule
    env.close()


def test_occluder_hides_the_part_for_at_most_one_second():
    env = gym.make("ActivePose/TrackOcclusion-v0")
    u = env.unwrapped
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        expert = ScriptedExpert(env, seed=seed)
        expert.reset(obs, info)
        start, dur, _, _ = u._occlusion
        hidden = []
        for k in range(200):
            obs, r, term, trunc, info = env.step(expert.act(obs))
            # Frames where the occluder itself hides the part (makes the tracker invalid).
            if info["occluded_by_occluder"]:
                hidden.append(k + 1)
                assert not info["pose_valid"]
            if term or trunc:
                break
        assert hidden, f"the occluder must really hide the part (seed {seed}, start {start:.1f}, k {k})"
        # Hidden frames lie in the occluder's window and last no longer than 1 s (10 frames).
        assert len(hidden) <= 10
        assert min(hidden) >= start - 2 and max(hidden) <= start + dur + 2
    env.close()


def test_bad_actions_are_explained():
    env = gym.make("ActivePose/TrackRandom-v0", config=SHORT)
    env.reset(seed=0)
    u = env.unwrapped
    with pytest.raises(ValueError, match="NaN"):
        u.step(np.full(9, np.nan))
    with pytest.raises(ValueError, match="9 entries"):
        u.step(np.zeros(7))
    with pytest.raises(ValueError, match="orthonormal"):
        u.step(np.r_[0.3, 0, 0.4, 1, 0, 0, 1, 0, 0])
    env.close()


def test_unreachable_target_is_clipped_not_teleported():
    env = gym.make("ActivePose/TrackLinear-v0", config=SHORT)
    obs, info = env.reset(seed=0)
    p0 = obs["agent_pos"][:3].copy()
    target = obs["agent_pos"].copy()
    target[:3] = [2.0, 0.0, 0.5]  # far out of reach
    obs, r, term, trunc, info = env.step(target)
    assert info["action_clipped"]
    # One 0.1 s step moves the flange a few centimetres at most.
    assert np.linalg.norm(obs["agent_pos"][:3] - p0) < 0.15
    env.close()


def test_step_before_reset_and_bad_kwargs():
    with pytest.raises(ValueError, match="scenario"):
        gym.make("ActivePose/TrackLinear-v0", scenario="zigzag")
    with pytest.raises(ValueError, match="obs_type"):
        gym.make("ActivePose/TrackLinear-v0", obs_type="rgb")
    e = gym.make("ActivePose/TrackLinear-v0").unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        e.step(np.r_[0.3, 0, 0.4, 1, 0, 0, 0, 1, 0.0])


def test_world_camera_baseline_keeps_the_arm_still():
    env = gym.make("ActivePose/TrackLinear-v0", tracker_camera="world", config=SHORT)
    obs, info = env.reset(seed=0)
    pol = WorldCameraPolicy()
    pol.reset(obs, info)
    p0 = obs["agent_pos"].copy()
    for _ in range(10):
        obs, r, term, trunc, info = env.step(pol.act(obs))
    np.testing.assert_allclose(obs["agent_pos"][:3], p0[:3], atol=2e-3)


def test_pose_servo_follows_the_part():
    """Pose-Servo moves the camera with the part: the camera-object distance stays close to
    its initial value while the part travels."""
    env = gym.make("ActivePose/TrackLinear-v0")
    obs, info = env.reset(seed=4)
    pol = PoseServoPolicy()
    pol.reset(obs, info)
    u = env.unwrapped
    d0 = np.linalg.norm(u.T_world_cam()[:3, 3] - u.data.xpos[u.ids.object_body])
    p_start = u.data.xpos[u.ids.object_body].copy()
    for _ in range(120):
        obs, r, term, trunc, info = env.step(pol.act(obs))
        if term:
            break
    moved = np.linalg.norm(u.data.xpos[u.ids.object_body] - p_start)
    d1 = np.linalg.norm(u.T_world_cam()[:3, 3] - u.data.xpos[u.ids.object_body])
    assert moved > 0.1
    assert abs(d1 - d0) < 0.08


def test_estimator_tracker_follows_the_part_and_loses_it_out_of_view():
    env = gym.make("ActivePose/TrackLinear-v0", tracker="estimator", config=SHORT)
    obs, info = env.reset(seed=0)
    expert = ScriptedExpert(env)
    expert.reset(obs, info)
    for _ in range(8):
        obs, r, term, trunc, info = env.step(expert.act(obs))
        assert obs["environment_state"][9] == 1.0
        T = vec9_to_pose(obs["environment_state"][:9])
        assert np.linalg.norm(T[:3, 3] - info["privileged"]["T_base_obj"][:3, 3]) < 0.005
    away = vec9_to_pose(obs["agent_pos"]) @ make_pose(axis_angle_to_matrix([1, 0, 0], np.radians(80)))
    for _ in range(15):
        obs, r, term, trunc, info = env.step(pose_to_vec9(away))
        if term:
            break
    assert term and obs["environment_state"][9] == 0.0
