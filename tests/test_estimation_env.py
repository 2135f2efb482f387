"""ActivePose/Estimation-v0 through the public gymnasium API."""

import pickle

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs
from activepose_envs.candidates import CandidateGenerator
from activepose_envs.envs import action_from_poses
from activepose_envs.geometry import look_at, make_pose, pose_to_vec9


@pytest.fixture(scope="module")
def env():
    e = gym.make("ActivePose/Estimation-v0", object="flange", render_mode="rgb_array", placement="random")
    yield e
    e.close()


def test_registered_ids():
    assert "ActivePose/Estimation-v0" in gym.registry
    assert set(activepose_envs.ENV_IDS) <= set(gym.registry)


def test_default_placement_is_the_papers_ambiguous_start():
    e = gym.make("ActivePose/Estimation-v0", object="bolt_plate").unwrapped
    assert e.placement_name == "high_entropy"
    e.close()


def test_observation_contents(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["mask"].sum() > 500, "the first view must show the object"
    K = obs["intrinsics"]
    assert K[0, 0] == pytest.approx(615.6, rel=1e-3)
    # The mask's depth agrees with the true object pose: median depth ~ object distance.
    T_cam_obj = np.linalg.inv(obs["camera_pose"]) @ info["privileged"]["T_base_obj"]
    d = obs["depth"][obs["mask"] > 0]
    d = d[d > 0]
    assert abs(np.median(d) - T_cam_obj[2, 3]) < 0.03
    # Noise on: the depth is quantised to 1 mm.
    np.testing.assert_allclose(d * 1000, np.round(d * 1000), atol=1e-3)
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8


def _rollout(env, seed):
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    T_obj = info["privileged"]["T_base_obj"]
    G = CandidateGenerator(u.ik)
    cs = G.generate(obs["camera_pose"], T_obj[:3, 3], u.data.qpos, np.random.default_rng(seed))
    trace = [obs["depth"].copy(), obs["rgb"].copy()]
    obs, r, term, trunc, info = env.step(action_from_poses(cs.candidates[0].T_base_cam, T_obj, False))
    trace += [obs["depth"].copy(), obs["camera_pose"].copy(), info["ik"]["reason"]]
    return trace


def test_same_seed_is_deterministic(env):
    a = _rollout(env, 11)
    b = _rollout(env, 11)
    for x, y in zip(a, b):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
            assert np.all(np.isfinite(x))
        else:
            assert x == y
    c = _rollout(env, 12)
    assert not np.array_equal(a[0], c[0])


def test_perfect_estimate_succeeds_and_wrong_one_fails(env):
    obs, info = env.reset(seed=5)
    T = info["privileged"]["T_base_obj"]
    _, r, term, _, info2 = env.step(action_from_poses(obs["camera_pose"], T, True))
    assert term and info2["is_success"] and r == 1.0
    obs, info = env.reset(seed=5)
    off = T.copy()
    off[:3, 3] += [0.006, 0, 0]
    _, r, term, _, info3 = env.step(action_from_poses(obs["camera_pose"], off, True))
    assert term and not info3["is_success"] and r == 0.0
    assert info3["pose_error"]["trans_mm"] == pytest.approx(6.0, abs=0.01)


def test_nbv_budget_and_infeasible_moves(env):
    obs, info = env.reset(seed=7)
    u = env.unwrapped
    T_obj = info["privileged"]["T_base_obj"]
    # An unreachable target leaves the arm where it is and says so.
    far = u.T_base_world @ look_at([1.5, 0.0, 0.5], [0.1, 0.0, 0.0])
    q_before = obs["joint_pos"].copy()
    obs, _, term, trunc, info = env.step(action_from_poses(far, T_obj, False))
    assert not term and not info["moved"] and not info["ik"]["feasible"]
    np.testing.assert_allclose(obs["joint_pos"], q_before, atol=1e-6)
    assert info["nbv_count"] == 0
    G = CandidateGenerator(u.ik)
    for k in range(u.nbv_budget):
        cs = G.generate(obs["camera_pose"], T_obj[:3, 3], u.data.qpos, np.random.default_rng(k))
        obs, _, term, trunc, info = env.step(action_from_poses(cs.candidates[0].T_base_cam, T_obj, False))
        assert info["moved"] and info["nbv_count"] == k + 1 and not term
        assert int(obs["nbv_remaining"]) == u.nbv_budget - k - 1
        np.testing.assert_allclose(obs["camera_pose"][:3, 3], cs.candidates[0].T_base_cam[:3, 3], atol=3e-3)
    # Budget spent: the next move request ends the episode and scores the estimate.
    obs, r, term, trunc, info = env.step(action_from_poses(obs["camera_pose"], T_obj, False))
    assert term and not info["moved"] and info["is_success"]


@pytest.mark.parametrize(
    "action, match",
    [
        ({"camera_pose": np.full(9, np.nan), "object_pose": pose_to_vec9(np.eye(4)), "stop": 0}, "NaN"),
        ({"camera_pose": np.zeros(7), "object_pose": pose_to_vec9(np.eye(4)), "stop": 0}, "9 entries"),
        ({"camera_pose": pose_to_vec9(np.eye(4)), "object_pose": np.r_[0, 0, 0, 1, 0, 0, 1, 0, 0.0], "stop": 1},
         "orthonormal"),
        ({"camera_pose": pose_to_vec9(np.eye(4)), "object_pose": pose_to_vec9(np.eye(4)), "stop": 2}, "0 or 1"),
        ({"camera_pose": pose_to_vec9(np.eye(4))}, "missing"),
        (np.zeros(19), "must be a dict"),
    ],
)
def test_bad_actions_get_clear_errors(env, action, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.unwrapped.step(action)


def test_step_before_reset_is_an_error():
    e = gym.make("ActivePose/Estimation-v0", object="bolt_plate").unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        e.step(action_from_poses(np.eye(4), np.eye(4), True))
    e.close()


def test_pickle_round_trip(env):
    obs, info = env.reset(seed=21)
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    try:
        np.testing.assert_allclose(clone.data.qpos, env.unwrapped.data.qpos)
        T = info["privileged"]["T_base_obj"]
        a = action_from_poses(obs["camera_pose"], T, True)
        _, r1, *_ = env.step(a)
        _, r2, *_ = clone.step(a)
        assert r1 == r2 == 1.0
    finally:
        clone.close()


def test_random_placement_rests_stably_on_the_table(env):
    u = env.unwrapped
    for seed in range(4):
        _, info = env.reset(seed=seed)
        T_world_obj = u.T_world_base @ info["privileged"]["T_base_obj"]
        lowest = (T_world_obj[:3, :3] @ u.part.mesh.vertices.T).T[:, 2] + T_world_obj[2, 3]
        assert abs(lowest.min()) < 2e-3  # resting on the table top (z = 0)
        x0, x1, y0, y1 = u.workcell.config.workspace
        assert x0 - 0.03 <= T_world_obj[0, 3] <= x1 + 0.03 and y0 - 0.03 <= T_world_obj[1, 3] <= y1 + 0.03


def test_unknown_placement_and_object_are_explained():
    with pytest.raises(ValueError, match="available"):
        gym.make("ActivePose/Estimation-v0", placement="nowhere")
    with pytest.raises(Exception, match="flange"):
        gym.make("ActivePose/Estimation-v0", object="no_such_part")


def test_planned_motion_goes_around_the_other_arm_or_refuses():
    """``motion="planned"`` (the default): a move whose straight joint path crosses something goes
    through the home pose when that path is clear (no contact on the way, the camera arrives), and
    is refused when neither is; ``motion="straight"`` pushes through and reports the contacts."""
    from activepose_envs.candidates import CandidateConfig

    planned = gym.make("ActivePose/Estimation-v0", object="flange", placement="random")
    straight = gym.make("ActivePose/Estimation-v0", object="flange", placement="random", motion="straight")
    u = planned.unwrapped
    obs, info = planned.reset(seed=1)
    straight.reset(seed=1)
    assert info["motion_planning"] == "planned"
    T_obj = info["privileged"]["T_base_obj"]
    G = CandidateGenerator(u.ik, CandidateConfig(M=24, sampling="hemisphere"))
    cs = G.generate(obs["camera_pose"], T_obj[:3, 3], u.data.qpos, np.random.default_rng(0))
    around = refused = None
    for c in cs.candidates:
        if not u.ik.path_contacts(u.data.qpos, c.q):
            continue
        path = u.ik.plan_path(u.data.qpos, c.q, via=[u.sensing_home])
        if path is None and refused is None:
            refused = c
        elif path is not None and around is None:
            around = c
            assert len(path) == 3 and np.allclose(path[1], u.sensing_home)
            q_via = u.data.qpos.copy()
            q_via[u.workcell.ids.sensing_qpos] = path[1]
            assert not u.ik.path_contacts(u.data.qpos, path[1]) and not u.ik.path_contacts(q_via, path[2])
    assert around is not None and refused is not None, "seed 1's candidates no longer include both cases"

    q_before = obs["joint_pos"].copy()
    obs, _, term, _, info = planned.step(action_from_poses(refused.T_base_cam, T_obj, False))
    assert not info["moved"] and "refused" in info["motion"] and info["nbv_count"] == 0 and not term
    np.testing.assert_allclose(obs["joint_pos"], q_before, atol=1e-6)

    obs, _, _, _, info = planned.step(action_from_poses(around.T_base_cam, T_obj, False))
    assert info["moved"] and info["motion"]["waypoints"] == 3 and info["motion"]["contacts_during_motion"] == 0
    np.testing.assert_allclose(obs["camera_pose"][:3, 3], around.T_base_cam[:3, 3], atol=3e-3)
    _, _, _, _, info = straight.step(action_from_poses(around.T_base_cam, T_obj, False))
    assert info["moved"] and info["motion"]["waypoints"] == 2 and info["motion"]["contacts_during_motion"] > 0
    planned.close()
    straight.close()


def test_unknown_motion_mode_is_explained():
    with pytest.raises(ValueError, match="motion must be one of"):
        gym.make("ActivePose/Estimation-v0", object="flange", motion="teleport")
