"""The episode posterior over pose hypotheses and its look-ahead, on real renders and the real
estimator (views of a part on the table from chosen cameras; the table frame is the base frame)."""

import numpy as np
import pytest

from activepose_envs.camera import D435_COLOR_640x480
from activepose_envs.geometry import invert, pose_error
from activepose_envs.objects import make_part
from activepose_envs.perception import RenderCompareEstimator
from activepose_envs.perception.views import ViewSampler
from policies.estimation import ImaginationConfig, RobotImagination
from policies.estimation.posterior import PosePosterior, PosteriorConfig

YAW = 30.0  # the part's yaw on the table in every view of a test (one configuration)


def _right(T, T_true) -> bool:
    dt, dr = pose_error(T, T_true)
    return dt < 0.005 and dr < 5.0


@pytest.fixture(scope="module", params=["bolt_plate", "keyed_shaft"])
def part_setup(request):
    part = make_part(request.param)
    est = RenderCompareEstimator(part)
    sampler = ViewSampler(part)
    yield part, est, sampler
    sampler.close()


def _view(sampler, est, stable, el, az, seed):
    """One real-like view: (observation, T_base_cam, its hypotheses, T_base_obj true)."""
    v = sampler.at(stable, YAW, el, az, 0.4, np.random.default_rng(seed))
    T_base_cam = invert(v.T_cam_table)
    return v, T_base_cam, est.estimate(v.obs), T_base_cam @ v.T_cam_obj


def _posterior(part, est, **kw) -> PosePosterior:
    return PosePosterior(est, float(np.linalg.norm(part.mesh.extents)), PosteriorConfig(**kw))


@pytest.mark.parametrize("part_setup", ["bolt_plate"], indirect=True)
def test_two_views_each_ambiguous_alone_give_the_right_pose_through_the_posterior(part_setup):
    part, est, sampler = part_setup
    # The bolt plate face up, seen from two sides: each view alone leaves the estimator unsure
    # (H 0.44 and 0.30) between its 4-fold / flip alternatives, each unsure about other ones;
    # together they decide.
    a = _view(sampler, est, 0, 20.0, 270.0, 0)
    b = _view(sampler, est, 0, 45.0, 225.0, 2)
    assert a[2].entropy >= 0.25 and b[2].entropy >= 0.25
    post = _posterior(part, est)
    post.add_view(a[0].obs, a[1], a[2])
    post.add_view(b[0].obs, b[1], b[2])
    assert np.allclose(a[3], b[3])  # one configuration
    assert _right(post.best, a[3]) and post.entropy < 0.15
    assert post.entropy < min(a[2].entropy, b[2].entropy)
    # each view's evidence is kept: every hypothesis has a score on both views
    assert post.scores.shape == (len(post.poses), 2) and np.isfinite(post.scores).all()


#: per part: (stable pose, elevation, azimuth, noise seed) of an ambiguous and a resolving view
FALLS_CASES = {"bolt_plate": ((0, 20.0, 270.0, 0), (0, 70.0, 135.0, 0)),  # face up: a low and a steep view
               "keyed_shaft": ((0, 20.0, 0.0, 1), (0, 20.0, 90.0, 2))}  # lying: keyway hidden, then seen


def test_posterior_entropy_falls_when_a_resolving_view_is_added(part_setup):
    part, est, sampler = part_setup
    a, b = FALLS_CASES[part.name]
    amb = _view(sampler, est, *a)
    res = _view(sampler, est, *b)
    assert amb[2].entropy > 0.3 and res[2].entropy < 0.05
    post = _posterior(part, est)
    post.add_view(amb[0].obs, amb[1], amb[2])
    H1 = post.entropy
    assert H1 > 0.3  # one ambiguous view: the posterior is as unsure as the estimator
    post.add_view(res[0].obs, res[1], res[2])
    assert post.entropy < min(0.15, H1 - 0.2)
    assert _right(post.best, amb[3])
    # Order does not matter: the resolving view first, the ambiguous one after, gives the same
    # answer (every view's evidence counts, not the last view's).
    post2 = _posterior(part, est)
    post2.add_view(res[0].obs, res[1], res[2])
    post2.add_view(amb[0].obs, amb[1], amb[2])
    assert _right(post2.best, amb[3]) and post2.entropy < 0.15
    # A view that lost the part (empty mask) adds no evidence and keeps the posterior as it was.
    before = (post.best.copy(), post.entropy)
    lost = amb[0].obs.__class__(amb[0].obs.rgb, np.zeros_like(amb[0].obs.depth), np.zeros_like(amb[0].obs.mask),
                                amb[0].obs.intrinsics)
    assert not post.add_view(lost, amb[1], est.estimate(lost))
    assert np.allclose(post.best, before[0]) and post.entropy == pytest.approx(before[1]) and post.n_lost == 1


@pytest.mark.parametrize("part_setup", ["keyed_shaft"], indirect=True)
@pytest.mark.parametrize("model", ["score", "twin"])
def test_candidate_scoring_prefers_a_view_that_separates_two_hypotheses(part_setup, model):
    part, est, sampler = part_setup
    from activepose_envs.geometry import axis_angle_to_matrix, make_pose
    from activepose_envs.object_scene import ObjectScene
    from activepose_envs.perception.protocol import PoseHypotheses
    from activepose_envs.resolvability import view_resolves

    # Two hypotheses the first view cannot tell apart: the truth and the shaft rolled 90 degrees
    # about its axis (the keyway moved round), both scored on that view.
    amb = _view(sampler, est, 0, 20.0, 0.0, 3)
    S = make_pose(axis_angle_to_matrix([0.0, 0.0, 1.0], np.pi / 2))
    T_cam_obj = amb[0].T_cam_obj
    poses = np.stack([T_cam_obj, T_cam_obj @ S])
    scores = est.score_poses(amb[0].obs, poses, polish_iters=3)
    post = _posterior(part, est)
    post.add_view(amb[0].obs, amb[1], PoseHypotheses(poses, np.full(2, 0.5), scores))
    assert len(post.poses) == 2 and post.entropy > 0.8
    # Candidates all round the part: the look-ahead's expected entropy must be low exactly where
    # the geometry (part vs rolled part, depth beyond the noise) separates the two.
    im = RobotImagination(part.mesh, D435_COLOR_640x480, np.eye(4), ImaginationConfig())
    scene = ObjectScene(part.mesh)
    sep, not_sep = [], []
    try:
        for az in range(0, 360, 45):
            v = sampler.at(0, YAW, 35.0, float(az), 0.4, np.random.default_rng(az))
            T_base_cam = invert(v.T_cam_table)
            separates, _ = view_resolves(scene, v.T_cam_obj, v.T_cam_table, S[None], D435_COLOR_640x480)
            pred = post.predict(im, T_base_cam, k=2, model=model)
            assert pred.visible.all() and pred.truth_weights.sum() == pytest.approx(1.0)
            (sep if separates else not_sep).append(pred.entropy)
    finally:
        im.close()
        scene.close()
    assert sep and not_sep, (sep, not_sep)
    assert max(sep) < min(not_sep), (sep, not_sep)
    if model == "twin":  # the geometry decides outright: separated -> certain, not -> as unsure as before
        assert max(sep) == 0.0 and min(not_sep) > 0.8
    with pytest.raises(ValueError, match="model"):
        post.predict(im, T_base_cam, k=2, model="vote")
    with pytest.raises(ValueError, match="truths"):
        post.predict(im, T_base_cam, k=2, truths="max")


def test_score_poses_reproduces_the_estimators_own_scores(part_setup):
    part, est, sampler = part_setup
    v, _, hyp, _ = _view(sampler, est, 0, 45.0, 30.0, 7)
    assert np.allclose(est.score_poses(v.obs, hyp.poses), hyp.scores, atol=1e-9)
    # polishing never lowers a score; an empty view gives no evidence
    assert np.all(est.score_poses(v.obs, hyp.poses, polish_iters=3) >= hyp.scores - 1e-12)
    empty = v.obs.__class__(v.obs.rgb, v.obs.depth, np.zeros_like(v.obs.mask), v.obs.intrinsics)
    assert np.isnan(est.score_poses(empty, hyp.poses)).all()
    with pytest.raises(ValueError, match=r"\(P, 4, 4\)"):
        est.score_poses(v.obs, hyp.poses[0])


def test_posterior_config_and_estimator_checks():
    with pytest.raises(ValueError, match="combine"):
        PosteriorConfig(combine="product")
    with pytest.raises(ValueError, match="max_hypotheses"):
        PosteriorConfig(max_hypotheses=0)

    class NoScoring:
        def estimate(self, obs):  # pragma: no cover
            raise AssertionError

    with pytest.raises(TypeError, match="score_poses"):
        PosePosterior(NoScoring(), 0.1)


@pytest.mark.parametrize("part_setup", ["bolt_plate"], indirect=True)
def test_refine_climbs_a_hypothesis_a_few_degrees_off_onto_the_pose_the_view_shows(part_setup):
    from activepose_envs.geometry import axis_angle_to_matrix
    from activepose_envs.perception.protocol import PoseHypotheses

    part, est, sampler = part_setup
    v = sampler.at(0, YAW, 45.0, 135.0, 0.4, np.random.default_rng(0))
    T_base_cam = invert(v.T_cam_table)
    T_true = T_base_cam @ v.T_cam_obj
    # The only hypothesis: tilted 6 deg about the plate's x axis and 3 mm off. With the
    # posterior's ICP polish off, only the local search can bring it back.
    T = v.T_cam_obj.copy()
    T[:3, :3] = T[:3, :3] @ axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.radians(6.0))
    T[:3, 3] += [0.003, 0.0, 0.0]
    post = PosePosterior(est, float(np.linalg.norm(part.mesh.extents)), PosteriorConfig(polish_iters=0),
                         centre=part.mesh.bounds.mean(axis=0))
    post.add_view(v.obs, T_base_cam, PoseHypotheses(T[None], np.ones(1), est.score_poses(v.obs, T[None])))
    before_t, before_r = pose_error(post.best, T_true)
    score_before = post.total_scores.max()
    assert before_r > 5.0 and before_t > 0.0025
    assert post.refine() == 1
    after_t, after_r = pose_error(post.best, T_true)
    assert after_r < 1.5 and after_t < 0.001
    assert post.total_scores.max() > score_before
    # nothing left to climb: a second search moves nothing
    assert post.refine() == 0


def test_refine_settings_are_checked_and_an_empty_posterior_is_left_alone():
    with pytest.raises(ValueError, match="refine_hypotheses"):
        PosteriorConfig(refine_levels=0)
    with pytest.raises(ValueError, match="refine_rot_deg"):
        PosteriorConfig(refine_trans=0.0)

    class Scores:
        def score_poses(self, obs, poses):  # pragma: no cover - never called without views
            raise AssertionError

    assert PosePosterior(Scores(), 0.1).refine() == 0
