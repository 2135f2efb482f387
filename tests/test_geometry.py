import numpy as np
import pytest

from activepose_envs import geometry as g


def random_rotation(rng):
    q = rng.normal(size=4)
    return g.quat_wxyz_to_matrix(q)


def test_r6d_round_trip(rng):
    for _ in range(50):
        T = g.make_pose(random_rotation(rng), rng.normal(size=3))
        v = g.pose_to_vec9(T)
        assert v.shape == (9,)
        np.testing.assert_allclose(g.vec9_to_pose(v, strict=True), T, atol=1e-12)


def test_r6d_gram_schmidt_repairs_noise_but_strict_rejects(rng):
    R = random_rotation(rng)
    r6 = g.matrix_to_r6d(R) + 0.05
    R2 = g.r6d_to_matrix(r6)
    np.testing.assert_allclose(R2.T @ R2, np.eye(3), atol=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not orthonormal"):
        g.r6d_to_matrix(r6, strict=True)


@pytest.mark.parametrize("bad", [np.full(9, np.nan), np.zeros(8), np.r_[0, 0, 0, 0, 0, 0, 1, 0, 0.0]])
def test_vec9_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        g.vec9_to_pose(bad, strict=True)


def test_quaternion_round_trip(rng):
    for _ in range(50):
        R = random_rotation(rng)
        np.testing.assert_allclose(g.quat_wxyz_to_matrix(g.matrix_to_quat_wxyz(R)), R, atol=1e-10)


def test_invert(rng):
    T = g.make_pose(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(g.invert(T) @ T, np.eye(4), atol=1e-12)


def test_look_at_is_opencv():
    T = g.look_at([1.0, 0, 0], [0, 0, 0])
    R = T[:3, :3]
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-12)  # z forward, towards the target
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # y down
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Straight down still gives a proper rotation.
    R2 = g.look_at([0, 0, 1.0], [0, 0, 0])[:3, :3]
    np.testing.assert_allclose(R2.T @ R2, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError):
        g.look_at([0, 0, 0], [0, 0, 0])


def test_mujoco_opencv_conversion_is_involution(rng):
    T = g.make_pose(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(g.opencv_cam_to_mujoco(g.mujoco_cam_to_opencv(T)), T, atol=1e-12)
    # MuJoCo cameras look down -z: OpenCV z must be the negated MuJoCo z.
    np.testing.assert_allclose(g.mujoco_cam_to_opencv(T)[:3, 2], -T[:3, 2])


def test_pose_error_and_symmetry():
    T = np.eye(4)
    R = g.axis_angle_to_matrix([0, 0, 1], np.radians(60))
    T2 = g.make_pose(R, [0.003, 0, 0])
    dt, dr = g.pose_error(T2, T)
    assert dt == pytest.approx(0.003)
    assert dr == pytest.approx(60.0)
    assert not g.is_pose_success(T2, T)
    sym = np.stack([g.make_pose(g.axis_angle_to_matrix([0, 0, 1], k * np.pi / 3)) for k in range(6)])
    sdt, sdr = g.symmetric_pose_error(T2, T, sym)
    assert sdr == pytest.approx(0.0, abs=1e-6)
    assert sdt == pytest.approx(0.003)


def test_rotation_log_round_trip(rng):
    np.testing.assert_array_equal(g.rotation_log(np.eye(3)), np.zeros(3))
    for _ in range(20):
        w = rng.normal(size=3)
        w *= rng.uniform(0.01, 3.0) / np.linalg.norm(w)
        R = g.axis_angle_to_matrix(w, float(np.linalg.norm(w)))
        np.testing.assert_allclose(g.rotation_log(R), w, atol=1e-9)


def test_cross3_is_numpys_cross_bit_for_bit(rng):
    """Planners' inner loops use cross3; their decisions must not depend on which one ran."""
    for scale in (1e-6, 1.0, 1e3):
        for _ in range(500):
            a, b = rng.normal(size=3) * scale, rng.normal(size=3)
            assert np.array_equal(g.cross3(a, b), np.cross(a, b))
    assert np.array_equal(g.cross3([1, 0, 0], [0, 1, 0]), [0.0, 0.0, 1.0])
