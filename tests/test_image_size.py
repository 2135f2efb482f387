"""Image sizes of the envs: D435 modes up to 1280x720, their intrinsics, and bad sizes.

Each env id renders at 1280x720 and 848x480 with the D435 intrinsics of that mode; the
check projects points sampled on the part's surface (true pose) with the observation's
intrinsics: nothing may be rendered behind a surface point at the pixel it lands on. The
640x480 frustum stretched to 16:9 (what the camera modelled at 640x480 gives on its own)
fails that check, so the test tells the two apart.
"""

import gymnasium as gym
import numpy as np
import pytest
import trimesh
from scipy.ndimage import minimum_filter

from activepose_envs import ENV_IDS
from activepose_envs.camera import D435_COLOR_640x480, CameraIntrinsics, d435_intrinsics, validate_image_size
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import invert, symmetric_pose_error
from activepose_envs.rendering import Renderer

SIZES = [(1280, 720), (848, 480)]
TRACKING = [i for i in ENV_IDS if "/Track" in i]
BAD_SIZES = [(-64, 48), (0, 480), (1281, 720), (640, 721), (640,), (640, 480, 3), "640x480", (640.0, 480.0),
             (640, 480.5), None]


def _kwargs(env_id: str, size) -> dict:
    kw = {"image_size": size, "noise": False}
    if "/Track" in env_id:
        kw["obs_type"] = "pixels_state"
    if "Estimation" in env_id:
        kw["placement"] = "random"  # the image sizes, not the placement, are under test
    return kw


@pytest.fixture(scope="module")
def made():
    """``made(env_id, size)`` -> (env, obs, info) after ``reset(seed=0)``, built once per module."""
    cache: dict = {}

    def get(env_id: str, size: tuple[int, int], **extra):
        key = (env_id, size, tuple(sorted(extra.items())))
        if key not in cache:
            env = gym.make(env_id, **{**_kwargs(env_id, size), **extra})
            obs, info = env.reset(seed=0)
            cache[key] = (env, obs, info)
        return cache[key]

    yield get
    for env, _, _ in cache.values():
        env.close()


def _surface_points(mesh: trimesh.Trimesh, n: int = 3000) -> np.ndarray:
    return trimesh.sample.sample_surface(mesh, n, seed=0)[0]


def _consistent_fraction(depth: np.ndarray, K: CameraIntrinsics, P_cam: np.ndarray, tol: float = 0.002
                         ) -> tuple[float, float]:
    """(share of in-image surface points with no rendered surface behind them at their pixel
    (3x3 neighbourhood, ``tol`` metres), share seen at their own depth)."""
    d = minimum_filter(np.where(depth > 0, depth, np.inf), size=3)
    uv = K.project(P_cam)
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (P_cam[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < K.width) & (v < K.height)
    assert inside.sum() > 100, "the part should be in view"
    dz = d[v[inside], u[inside]] - P_cam[inside, 2]
    return float(np.mean(dz <= tol)), float(np.mean(np.abs(dz) <= tol))


def _check_depth_matches(depth: np.ndarray, K: CameraIntrinsics, T_cam_obj: np.ndarray, mesh, sampled: CameraIntrinsics):
    pts = _surface_points(mesh)
    P = pts @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    behind_free, seen = _consistent_fraction(depth, K, P)
    assert behind_free == 1.0
    assert seen > 0.2  # a good share of the part faces the camera and lands on its own depth
    # The 640x480 frustum stretched to this size would put the silhouette elsewhere.
    assert _consistent_fraction(depth, sampled, P)[0] < 0.9


# ---------------------------------------------------------------------------- intrinsics rule
def test_d435_intrinsics_keep_640x480_and_follow_the_16_9_modes():
    assert d435_intrinsics(640, 480) == D435_COLOR_640x480
    assert d435_intrinsics(320, 240) == D435_COLOR_640x480.scaled(320, 240)
    assert d435_intrinsics(224, 224) == D435_COLOR_640x480.scaled(224, 224)  # non-4:3, non-16:9: resampled
    for w, h in [(1280, 720), (848, 480), (640, 360), (424, 240)]:
        K = d435_intrinsics(w, h)
        assert K.fx == K.fy == pytest.approx(615.6 * h / 480)
        assert (K.cx, K.cy) == (w / 2, h / 2)
        assert K.fovy_deg == pytest.approx(42.6, abs=0.05)  # the colour sensor's full height
    K = d435_intrinsics(1280, 720)
    assert np.degrees(2 * np.arctan(K.width / (2 * K.fx))) == pytest.approx(69.4, abs=0.1)


# ---------------------------------------------------------------------------- bad sizes
@pytest.mark.parametrize("bad", BAD_SIZES, ids=repr)
def test_validate_image_size_names_the_allowed_range(bad):
    with pytest.raises(ValueError, match=r"1 <= width <= 1280 and 1 <= height <= 720"):
        validate_image_size(bad)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
@pytest.mark.parametrize("bad", [b for b in BAD_SIZES if b is not None], ids=repr)
def test_bad_image_size_fails_at_construction(env_id, bad):
    with pytest.raises(ValueError, match=r"image_size must be .*1 <= width <= 1280 and 1 <= height <= 720"):
        gym.make(env_id, image_size=bad)


def test_bad_tracking_config_sizes_fail_at_construction():
    with pytest.raises(ValueError, match=r"TrackingConfig.image_size .*1280"):
        gym.make(TRACKING[0], config=TrackingConfig(image_size=(1281, 720)))
    with pytest.raises(ValueError, match=r"TrackingConfig.estimator_image_size .*720"):
        gym.make(TRACKING[0], config=TrackingConfig(estimator_image_size=(640, 0)))


def test_renderer_refuses_a_size_beyond_its_buffer_and_mismatched_intrinsics(box_workcell):
    r = Renderer(box_workcell.model)  # the default workcell's buffer is 640x480
    try:
        data = box_workcell.make_data()
        with pytest.raises(ValueError, match="offscreen buffer 640x480"):
            r.render(data, "sensing/wrist_cam", 1280, 720)
        with pytest.raises(ValueError, match="intrinsics are for 640x480"):
            r.render(data, "sensing/wrist_cam", 320, 240, intrinsics=D435_COLOR_640x480)
    finally:
        r.close()


# ---------------------------------------------------------------------------- D435 modes
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("env_id", ["ActivePose/Estimation-v0", "ActivePose/PegInHole-v0"])
def test_estimation_observations_at_d435_modes(made, env_id, size):
    env, obs, info = made(env_id, size)
    u = env.unwrapped
    w, h = size
    assert obs["rgb"].shape == (h, w, 3) and obs["depth"].shape == (h, w) and obs["mask"].shape == (h, w)
    assert env.observation_space.contains(obs)
    assert (u.model.vis.global_.offwidth, u.model.vis.global_.offheight) == (w, h)
    K = u.intrinsics
    assert K.matches(d435_intrinsics(w, h))
    np.testing.assert_allclose(obs["intrinsics"], K.K)
    T_cam_obj = invert(obs["camera_pose"]) @ info["privileged"]["T_base_obj"]
    _check_depth_matches(obs["depth"], K, T_cam_obj, u.part.mesh, u.workcell.wrist_intrinsics(w, h))


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("env_id", TRACKING)
def test_tracking_pixels_at_d435_modes(made, env_id, size):
    env, obs, _ = made(env_id, size)
    u = env.unwrapped
    w, h = size
    assert obs["pixels"]["wrist"].shape == (h, w, 3)
    assert env.observation_space.contains(obs)
    K = u.wrist_K_small
    assert K.matches(d435_intrinsics(w, h))
    # The observed image is the wrist camera rendered with these intrinsics ...
    f = u.renderer.render(u.data, u.ids.wrist_cam, w, h, rgb=True, depth=True, intrinsics=K)
    np.testing.assert_array_equal(f.rgb, obs["pixels"]["wrist"])
    # ... and its depth agrees with them.
    T_cam_obj = invert(u.T_world_cam("wrist")) @ u.T_world_obj_true()
    _check_depth_matches(f.depth, K, T_cam_obj, u.part.mesh, u.workcell.wrist_intrinsics(w, h))


def test_tracking_image_size_kwarg_survives_pickling(made):
    import pickle

    env, _, _ = made(TRACKING[0], (848, 480))
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    try:
        assert clone.config.image_size == (848, 480)
        assert clone.observation_space["pixels"]["wrist"].shape == (480, 848, 3)
    finally:
        clone.close()


def test_estimator_runs_on_a_1280x720_observation():
    from activepose_envs.perception import Observation, RenderCompareEstimator

    env = gym.make("ActivePose/Estimation-v0", object="flange", image_size=(1280, 720), placement="random")  # with D435 noise
    try:
        obs, info = env.reset(seed=0)
        u = env.unwrapped
        hyp = RenderCompareEstimator(u.part).estimate(Observation.from_env(obs))
        assert hyp.valid, hyp.reason
        T_cam_obj = invert(obs["camera_pose"]) @ info["privileged"]["T_base_obj"]
        dt, dr = symmetric_pose_error(hyp.poses[0], T_cam_obj, u.part.symmetry_transforms())
        assert dt < 0.005 and dr < 5.0
    finally:
        env.close()
