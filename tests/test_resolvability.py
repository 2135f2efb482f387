"""Resolvability by geometry, and the estimation placements that promise it (or its absence)."""

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.geometry import axis_angle_to_matrix, make_pose
from activepose_envs.objects import make_part
from activepose_envs.objects import StablePoses
from activepose_envs.placement import available_placements, make_placement
from activepose_envs.resolvability import (
    RestResolvability,
    configuration_resolvable,
    near_symmetries,
    part_symmetries,
    rest_resolvability,
)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


def test_a_feature_facing_the_table_is_unresolvable_and_facing_up_is_resolvable(cache):
    part = make_part("bolt_plate")
    stable = StablePoses.of(part.mesh)
    up = [i for i, T in enumerate(stable.transforms[:2]) if T[2, 2] > 0.9]  # part +z up: the fifth hole shows
    down = [i for i, T in enumerate(stable.transforms[:2]) if T[2, 2] < -0.9]  # the hole on the table
    assert len(up) == 1 and len(down) == 1
    r_up = rest_resolvability(part, stable.transforms[up[0]])
    r_down = rest_resolvability(part, stable.transforms[down[0]])
    assert r_up.n_symmetries == 7  # 4-fold about z x flip, identity left out
    assert r_up.share > 0.9 and not r_down.any
    # cached on disk: a second call reads the same answer
    again = rest_resolvability(part, stable.transforms[down[0]])
    assert np.array_equal(again.resolves, r_down.resolves)


def test_near_symmetries_of_a_cad_file_without_a_twin():
    import trimesh

    # a hexagonal prism has 12 symmetries (11 without the identity); a box with unequal sides 4 (3)
    hexa = trimesh.creation.cylinder(radius=0.02, height=0.06, sections=6)
    S = near_symmetries(hexa)
    assert len(S) == 11
    from scipy.spatial import cKDTree

    ref = cKDTree(trimesh.sample.sample_surface(hexa, 6000, seed=0)[0])
    pts = trimesh.sample.sample_surface(hexa, 300, seed=1)[0]
    for T in S:  # each maps the surface onto itself (within the samples' spacing)
        assert ref.query(pts @ T[:3, :3].T + T[:3, 3])[0].mean() < 1.5e-3
    box = trimesh.creation.box([0.06, 0.04, 0.02])
    assert len(near_symmetries(box)) == 3
    # an L-bracket with one hole has none: every view of it resolves
    base = trimesh.creation.box([0.06, 0.03, 0.006], transform=make_pose(translation=[0, 0, -0.012]))
    wall = trimesh.creation.box([0.006, 0.03, 0.03], transform=make_pose(translation=[-0.027, 0, 0]))
    bracket = trimesh.boolean.union([base, wall], engine="manifold")
    assert len(near_symmetries(bracket)) == 0


def test_placements_produce_what_they_claim(cache):
    assert {"random", "high_entropy", "hidden_feature"} <= set(available_placements())
    with pytest.raises(ValueError, match="hidden_feature"):
        make_placement("bogus")  # the error lists every placement, lazily registered ones too
    env = gym.make("ActivePose/Estimation-v0", object="bolt_plate", placement="high_entropy",
                   disable_env_checker=True)
    hidden = gym.make("ActivePose/Estimation-v0", object="bolt_plate", placement="hidden_feature",
                      disable_env_checker=True)
    try:
        for seed in range(3):
            _, info = env.reset(seed=seed)
            s = env.unwrapped._placement_sample
            assert info["resolvable"] is True and info["initial_view_entropy"] is not None
            assert env.unwrapped.rest_resolvability(s.rest_index).any
            _, info = hidden.reset(seed=seed)
            s = hidden.unwrapped._placement_sample
            assert info["resolvable"] is False
            # not even a set of views resolves it: some twin no reachable view tells apart
            assert not hidden.unwrapped.configuration_resolvable(s.T_world_obj, s.rest_index, jointly=True)
            T = hidden.unwrapped.stable_poses.transforms[s.rest_index]
            assert T[2, 2] < -0.9  # the bolt plate lies on the face its fifth hole opens on
        # hidden_feature judges "right up to the symmetry and reported ambiguous"
        from activepose_envs.envs import action_from_poses

        obs, info = hidden.reset(seed=0)
        T_true = info["privileged"]["T_base_obj"]
        twin = T_true @ make_pose(axis_angle_to_matrix([0, 0, 1], np.pi / 2))  # a 90-degree twin of the truth
        _, _, term, _, info = hidden.step(action_from_poses(obs["camera_pose"], twin, True, ambiguous=True))
        assert term and info["is_success"] and not info["pose_correct"] and info["pose_correct_up_to_symmetry"]
        hidden.reset(seed=0)
        _, _, _, _, info = hidden.step(action_from_poses(obs["camera_pose"], twin, True, ambiguous=False))
        assert not info["is_success"] and info["confident_wrong"]
    finally:
        env.close()
        hidden.close()


def test_hidden_feature_of_a_part_without_near_symmetries_says_so(cache, tmp_path):
    import trimesh

    base = trimesh.creation.box([60.0, 30.0, 6.0], transform=make_pose(translation=[0, 0, -12.0]))
    wall = trimesh.creation.box([6.0, 30.0, 30.0], transform=make_pose(translation=[-27.0, 0, 0]))
    path = tmp_path / "bracket_mm.stl"
    trimesh.boolean.union([base, wall], engine="manifold").export(path)
    env = gym.make("ActivePose/Estimation-v0", object=str(path), placement="hidden_feature", disable_env_checker=True)
    with pytest.raises(RuntimeError, match="no resting pose"):
        env.reset(seed=0)
    env.close()
    assert len(part_symmetries(env.unwrapped.part)) == 0


def test_a_set_of_views_can_resolve_what_no_single_view_does():
    # three directions, two twins: the first view tells twin 0 apart, the second twin 1, the third
    # neither; no single view resolves the pose, the first two together do
    dirs = np.array([[1.0, 0, 1], [0, 1.0, 1], [-1.0, 0, 1]]) / np.sqrt(2)
    sep = np.array([[True, False], [False, True], [False, False]])
    rest = RestResolvability(dirs, sep.all(axis=1), np.zeros(3, dtype=np.int64), 2, sep)
    I = np.eye(4)

    def reach(allowed):
        return lambda T_world_cam: any(np.allclose(T_world_cam[:3, 3], 0.3 * dirs[k]) for k in allowed)

    args = (rest, I, I, np.zeros(3), (0.3,))
    assert configuration_resolvable(*args, reach([0, 1, 2]))[0] is False  # no single view resolves
    assert configuration_resolvable(*args, reach([0, 1, 2]), jointly=True)[0] is True
    assert configuration_resolvable(*args, reach([0, 2]), jointly=True)[0] is False  # twin 1 never told apart
    with pytest.raises(ValueError, match="rest_separability"):
        configuration_resolvable(RestResolvability(dirs, sep.all(axis=1), np.zeros(3, dtype=np.int64), 2), I, I,
                                 np.zeros(3), (0.3,), reach([0]), jointly=True)
