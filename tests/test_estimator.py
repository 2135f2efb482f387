"""The render-and-compare pose-hypothesis estimator (activepose_envs.perception)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import activepose_envs  # noqa: F401  (selects the offscreen GL backend)
from activepose_envs.camera import D435_COLOR_640x480, CameraIntrinsics
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_error
from activepose_envs.objects import make_part
from activepose_envs.perception import (
    EstimatorConfig,
    Observation,
    PoseEstimator,
    PoseHypotheses,
    RenderCompareEstimator,
    ViewSampler,
    normalized_entropy,
)
from activepose_envs.perception.model import estimator_cache_dir, model_data_for

FLANGE_NOTCH_UP = 0  # stable pose of the flange resting on its plain face (notch on top)
FLANGE_NOTCH_DOWN = 1  # resting on the notched face: the notch is against the table


@pytest.fixture(scope="module", autouse=True)
def _private_cache(tmp_path_factory):
    """Per-part data go to a fresh cache directory (exercises the disk cache)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path_factory.mktemp("apcache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def flange():
    return make_part("flange")


@pytest.fixture(scope="module")
def flange_estimator(flange):
    return RenderCompareEstimator(flange)


@pytest.fixture(scope="module")
def flange_views(flange):
    """Noisy 640x480 views of the flange with the notch up (visible) and down (hidden)."""
    rng = np.random.default_rng(7)
    with ViewSampler(flange) as vs:
        visible = vs.at(FLANGE_NOTCH_UP, yaw_deg=20.0, elevation_deg=60.0, azimuth_deg=30.0, standoff=0.38, rng=rng)
        hidden = vs.at(FLANGE_NOTCH_DOWN, yaw_deg=20.0, elevation_deg=60.0, azimuth_deg=30.0, standoff=0.38,
                       rng=rng)
    return visible, hidden


def _success(T, T_true, trans=0.005, rot=5.0) -> bool:
    dt, dr = pose_error(T, T_true)
    return dt <= trans and dr <= rot


def test_estimator_satisfies_the_protocol(flange_estimator):
    assert isinstance(flange_estimator, PoseEstimator)


def test_feature_visible_view_is_recovered_within_5mm_5deg(flange_estimator, flange_views):
    visible, _ = flange_views
    assert visible.feature_visible
    hyp = flange_estimator.estimate(visible.obs)
    assert hyp.valid and hyp.reason == ""
    assert _success(hyp.best, visible.T_cam_obj), pose_error(hyp.best, visible.T_cam_obj)


def test_hidden_feature_view_has_higher_entropy_than_visible(flange_estimator, flange_views):
    visible, hidden = flange_views
    assert visible.feature_visible and hidden.feature_visible is False
    h_vis = flange_estimator.estimate(visible.obs).entropy
    h_hid = flange_estimator.estimate(hidden.obs).entropy
    assert h_hid > h_vis + 0.2, (h_vis, h_hid)
    # with the notch hidden, the best pose is still right up to the twin's symmetry
    from activepose_envs.geometry import symmetric_pose_error

    hyp = flange_estimator.estimate(hidden.obs)
    dt, dr = symmetric_pose_error(hyp.best, hidden.T_cam_obj, make_part("flange").symmetry_transforms())
    assert dt <= 0.005 and dr <= 5.0


def test_hypotheses_are_a_sorted_distribution(flange_estimator, flange_views):
    hyp = flange_estimator.estimate(flange_views[1].obs)
    n = flange_estimator.config.top_n
    assert hyp.poses.shape == (n, 4, 4) and hyp.weights.shape == (n,) and hyp.scores.shape == (n,)
    assert np.all(hyp.weights >= 0) and hyp.weights.sum() == pytest.approx(1.0)
    assert np.all(np.diff(hyp.scores) <= 1e-12), "scores must be best-first"
    assert np.all(np.diff(hyp.weights) <= 1e-12)
    assert 0.0 <= hyp.entropy <= 1.0
    R = hyp.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    assert {"total", "screen", "icp", "rescore"} <= set(hyp.timings_ms)


def test_normalized_entropy_edge_cases():
    assert normalized_entropy([1.0]) == 0.0
    assert normalized_entropy([1.0, 0.0, 0.0]) == 0.0
    assert normalized_entropy([0.25] * 4) == pytest.approx(1.0)
    assert normalized_entropy([2.0, 2.0]) == pytest.approx(1.0)  # normalised first
    h = normalized_entropy([0.7, 0.2, 0.1])
    assert 0.0 < h < 1.0
    assert h == pytest.approx(-(0.7 * np.log(0.7) + 0.2 * np.log(0.2) + 0.1 * np.log(0.1)) / np.log(3))
    for bad in ([], [0.0, 0.0], [-0.1, 1.1], [np.nan, 1.0]):
        with pytest.raises(ValueError):
            normalized_entropy(bad)


def test_empty_mask_and_missing_depth_give_invalid_hypotheses(flange_estimator, flange_views):
    obs = flange_views[0].obs
    empty = Observation(obs.rgb, obs.depth, np.zeros_like(obs.mask), obs.intrinsics)
    no_depth = Observation(obs.rgb, np.zeros_like(obs.depth), obs.mask, obs.intrinsics)
    for o, reason in ((empty, "empty mask"), (no_depth, "no valid depth in mask")):
        hyp = flange_estimator.estimate(o)
        assert isinstance(hyp, PoseHypotheses)
        assert hyp.valid is False and hyp.reason == reason
        assert hyp.entropy == 1.0 and len(hyp) == 0
        with pytest.raises(ValueError):
            _ = hyp.best
    nan_depth = Observation(None, np.full_like(obs.depth, np.nan), obs.mask, obs.intrinsics)
    assert flange_estimator.estimate(nan_depth).reason == "no valid depth in mask"
    tr = flange_estimator.track(flange_views[0].T_cam_obj, empty)
    assert tr.valid is False and tr.reason == "empty mask"


def test_wrong_shapes_raise_value_error_saying_what_to_fix(flange_estimator, flange_views):
    obs = flange_views[0].obs
    K = obs.intrinsics
    with pytest.raises(ValueError, match="mask"):
        Observation(obs.rgb, obs.depth, obs.mask[:-1], K)
    with pytest.raises(ValueError, match="rgb"):
        Observation(obs.rgb[..., :2], obs.depth, obs.mask, K)
    with pytest.raises(ValueError, match="depth"):
        Observation(None, np.stack([obs.depth] * 2, -1), obs.mask, K)
    with pytest.raises(ValueError, match="scaled"):
        Observation(None, obs.depth, obs.mask, K.scaled(320, 240))
    with pytest.raises(ValueError, match="float"):
        Observation(None, (obs.depth * 1000).astype(np.uint16), obs.mask, K)
    with pytest.raises(ValueError, match="3x3"):
        Observation.from_arrays(None, obs.depth, obs.mask, np.eye(4))
    with pytest.raises(ValueError, match="Observation"):
        flange_estimator.estimate({"depth": obs.depth})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="previous_pose"):
        flange_estimator.track(np.eye(3), obs)
    # the env's dict observation (3x3 K) converts
    env_obs = {"rgb": obs.rgb, "depth": obs.depth, "mask": obs.mask.astype(np.uint8), "intrinsics": K.K}
    assert Observation.from_env(env_obs).intrinsics == K


def _moved(T: np.ndarray, dt=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), deg=0.0) -> np.ndarray:
    M = make_pose(axis_angle_to_matrix(axis, np.radians(deg)), dt)
    out = T.copy()
    out[:3, :3] = M[:3, :3] @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + M[:3, 3]
    return out


def test_redraw_noise_changes_only_the_depth_noise(flange):
    """The benchmark's sensor-noise ceiling re-estimates a view on fresh depth-noise draws: the
    colour image, mask and pose must be identical, the depth noise different, the geometry the same."""
    rng = np.random.default_rng(11)
    with ViewSampler(flange) as vs:
        view = vs.sample(rng)
        again = vs.redraw_noise(view, np.random.default_rng(12))
    assert view.T_cam_table is not None
    np.testing.assert_array_equal(again.T_cam_obj, view.T_cam_obj)
    np.testing.assert_array_equal(again.obs.rgb, view.obs.rgb)
    np.testing.assert_array_equal(again.obs.mask, view.obs.mask)
    both = view.obs.mask & (view.obs.depth > 0) & (again.obs.depth > 0)
    diff = again.obs.depth[both] - view.obs.depth[both]
    assert np.mean(np.abs(diff) > 1e-6) > 0.3  # a different noise draw ...
    assert abs(float(np.median(diff))) < 0.002  # ... of the same surface
    assert again.stable_index == view.stable_index and again.standoff == view.standoff
    with ViewSampler(flange, noise=None) as clean:
        with pytest.raises(ValueError, match="noise"):
            clean.redraw_noise(view, rng)


def test_track_is_valid_after_a_small_motion(flange_estimator, flange_views):
    view = flange_views[0]
    previous = _moved(view.T_cam_obj, dt=(0.006, -0.004, 0.005), axis=(0.3, 1.0, 0.2), deg=4.0)
    tr = flange_estimator.track(previous, view.obs)
    assert tr.valid, tr.reason
    assert tr.visible_fraction > 0.8 and tr.fitness > 0.8
    assert _success(tr.pose, view.T_cam_obj, 0.002, 2.0), pose_error(tr.pose, view.T_cam_obj)


def test_track_is_invalid_when_the_part_is_mostly_out_of_view(flange, flange_estimator):
    K = D435_COLOR_640x480
    T = make_pose(axis_angle_to_matrix([1, 0, 0], np.radians(150)), [0.0, 0.0, 0.4])
    z = T[2, 3]
    T[0, 3] = (K.width - K.cx) / K.fx * z + 0.032  # centre 32 mm beyond the right image border
    with ViewSampler(flange, noise=None) as vs:
        view = vs.render(T, None)
    assert 0 < view.mask_pixels < 0.25 * 12000
    tr = flange_estimator.track(T, view.obs)
    assert tr.valid is False and tr.reason
    assert tr.visible_fraction < flange_estimator.config.track_min_visible or "valid mask pixels" in tr.reason


def test_works_on_224x224_renders_with_scaled_intrinsics(flange, flange_estimator):
    K = D435_COLOR_640x480.scaled(224, 224)  # non-square pixels
    rng = np.random.default_rng(3)
    with ViewSampler(flange, K) as vs:
        view = vs.at(FLANGE_NOTCH_UP, yaw_deg=-50.0, elevation_deg=70.0, azimuth_deg=100.0, standoff=0.33, rng=rng)
    assert view.feature_visible
    hyp = flange_estimator.estimate(view.obs)
    assert hyp.valid and _success(hyp.best, view.T_cam_obj), pose_error(hyp.best, view.T_cam_obj)


def test_any_cad_mesh_without_tuning(tmp_path):
    """An unequal-leg L-bracket with one hole (the benchmark's unseen part), from an STL in mm."""
    from activepose_envs.objects import load_cad
    from benchmarks.unseen_parts import write_bracket

    path = write_bracket(tmp_path / "bracket_mm.stl")
    mesh = trimesh.load(path, force="mesh")  # the raw mesh, in metres and centred by hand
    mesh.apply_scale(1e-3)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    est = RenderCompareEstimator(mesh)
    part = load_cad(path)
    rng = np.random.default_rng(11)
    with ViewSampler(part) as vs:
        view = vs.at(0, yaw_deg=35.0, elevation_deg=55.0, azimuth_deg=-60.0, standoff=0.35, rng=rng)
    assert view.feature_visible is None  # user CAD has no twin
    hyp = RenderCompareEstimator(part).estimate(view.obs)
    assert hyp.valid and _success(hyp.best, view.T_cam_obj), pose_error(hyp.best, view.T_cam_obj)
    assert est.model.diameter == pytest.approx(part.diameter, rel=1e-6)


def test_per_part_data_are_cached_on_disk(flange, tmp_path, monkeypatch):
    from activepose_envs.perception import model as model_mod

    # Hermetic: a fresh cache folder and an empty in-memory cache (other tests fill both).
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path))
    model_mod._MEMORY.clear()
    cfg = EstimatorConfig()
    path = estimator_cache_dir()
    assert str(path).startswith(str(tmp_path))
    data = model_data_for(flange.mesh, flange.content_hash, cfg.model)
    files = list(path.glob(f"{flange.content_hash[:24]}-*.npz"))
    assert len(files) == 1
    model_mod._MEMORY.clear()
    again = model_data_for(flange.mesh, flange.content_hash, cfg.model)
    assert again is not data
    np.testing.assert_array_equal(again.grid_index, data.grid_index)
    np.testing.assert_array_equal(again.points, data.points)


def test_config_validation():
    with pytest.raises(ValueError, match="temperature"):
        EstimatorConfig(temperature=0.0)
    with pytest.raises(ValueError, match="top_n"):
        EstimatorConfig(top_n=0)
    with pytest.raises(ValueError, match="Part"):
        RenderCompareEstimator(42)  # type: ignore[arg-type]


def test_intrinsics_type_is_checked():
    with pytest.raises(ValueError, match="CameraIntrinsics"):
        Observation(None, np.zeros((4, 4), np.float32), np.zeros((4, 4), bool), np.eye(3))  # type: ignore[arg-type]
    K = CameraIntrinsics(4, 4, 0.0, 1.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="focal"):
        Observation(None, np.zeros((4, 4), np.float32), np.zeros((4, 4), bool), K)


def test_open_mesh_is_handled_two_sided():
    """A non-watertight mesh (inconsistent normals possible) still gives a valid estimate."""
    box = trimesh.creation.box([0.05, 0.03, 0.02])
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)  # one side left open
    assert not open_box.is_watertight
    est = RenderCompareEstimator(open_box)
    assert est.model.two_sided
    T = make_pose(axis_angle_to_matrix([1.0, 0.4, 0.0], np.radians(40)), [0.01, -0.01, 0.35])
    from activepose_envs.object_scene import ObjectScene, ObjectSceneConfig

    scene = ObjectScene(open_box, ObjectSceneConfig(with_table=False))
    try:
        frame, mask = scene.render(T, D435_COLOR_640x480)
    finally:
        scene.close()
    hyp = est.estimate(Observation(frame.rgb, frame.depth, mask, D435_COLOR_640x480))
    assert hyp.valid and np.isfinite(hyp.scores).all()
    dt, _ = pose_error(hyp.best, T)
    assert dt < 0.01


def test_track_is_invalid_when_the_part_is_mostly_occluded(flange_estimator, flange_views):
    view = flange_views[0]
    obs = view.obs
    cols = np.nonzero(obs.mask.any(axis=0))[0]
    cut = cols[0] + int(0.85 * (cols[-1] - cols[0]))  # an occluder in front of the left 85 %
    occluded = np.zeros_like(obs.mask)
    occluded[:, :cut] = True
    depth = obs.depth.copy()
    depth[occluded & obs.mask] = obs.depth[obs.mask].min() - 0.05
    mask = obs.mask & ~occluded
    tr = flange_estimator.track(view.T_cam_obj, Observation(obs.rgb, depth, mask, obs.intrinsics))
    assert tr.valid is False
    assert tr.visible_fraction < flange_estimator.config.track_min_visible
    # the unoccluded view of the same pose tracks fine
    assert flange_estimator.track(view.T_cam_obj, obs).valid
