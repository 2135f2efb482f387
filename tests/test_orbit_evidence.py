"""Orbit evidence: a part's symmetric twins told apart by the pixels where they differ, on real
renders of the flange (6-fold with a flip, one notch) and the real estimator; the table frame is
the base frame, as in test_posterior.py."""

import numpy as np
import pytest
import trimesh

from activepose_envs.geometry import axis_angle_to_matrix, invert, pose_error
from activepose_envs.objects import make_part
from activepose_envs.perception import RenderCompareEstimator
from activepose_envs.perception.protocol import PoseHypotheses
from activepose_envs.perception.views import ViewSampler
from activepose_envs.resolvability import ResolvabilityConfig
from policies.estimation import ImaginationConfig, RobotImagination
from policies.estimation.orbit_evidence import (
    OrbitEvidenceConfig,
    orbit_log_evidence,
    orbit_members,
    orbit_symmetries,
    refine_symmetry,
    view_log_evidence,
)
from policies.estimation.posterior import PosePosterior, PosteriorConfig

YAW = 30.0
STABLE = 1  # the flange on the resting pose whose notch only some views show
RESOLVING = (45.0, 0.0)  # elevation, azimuth: the notch in view (twin rule: 110 differing pixels)
BLIND = (20.0, 90.0)  # no twin differs from the truth on a single pixel


def _right(T, T_true) -> bool:
    dt, dr = pose_error(T, T_true)
    return dt < 0.005 and dr < 5.0


@pytest.fixture(scope="module")
def flange():
    part = make_part("flange")
    est = RenderCompareEstimator(part)
    sampler = ViewSampler(part)
    S = orbit_symmetries(part)
    im = None

    def view(el, az, seed=0):
        v = sampler.at(STABLE, YAW, el, az, 0.4, np.random.default_rng(seed))
        return v, invert(v.T_cam_table), invert(v.T_cam_table) @ v.T_cam_obj

    def imagination(intr):
        nonlocal im
        if im is None:
            im = RobotImagination(part.mesh, intr, np.eye(4), ImaginationConfig())
        return im

    yield part, est, S, view, imagination
    sampler.close()
    if im is not None:
        im.close()


def _posterior(part, est, S, im, **kw) -> PosePosterior:
    post = PosePosterior(est, float(np.linalg.norm(part.mesh.extents)), PosteriorConfig(**kw), symmetries=S)
    post.attach_renderer(im)
    return post


def test_view_evidence_counts_only_pixels_a_view_can_tell_apart():
    z = np.full((40, 40), 0.40)
    Z = np.stack([z, z, z])
    M = np.ones((3, 40, 40), dtype=bool)
    Z[1, :10, :10] = 0.39  # member 1 differs on 100 pixels (a feature 10 mm proud)
    Z[2, :3, :3] = 0.39  # member 2 on 9 pixels only: below the twin rule's 30
    cfg = OrbitEvidenceConfig()
    obs = Z[0].copy()
    e = view_log_evidence(obs, Z, M, cfg)
    assert e[0] == 0.0 and e[1] == -cfg.log_odds * cfg.cap  # 100 pixels against it: capped
    assert e[2] == 0.0  # 9 pixels decide nothing, however clearly they disagree
    # the observation shows member 1's feature: member 1 is the view's best, 0 loses
    obs1 = Z[1].copy()
    e1 = view_log_evidence(obs1, Z, M, cfg)
    assert e1[1] == 0.0 and e1[0] < 0
    # an occluder in front of the feature (the other arm) and missing depth count for nobody
    occluded = obs1.copy()
    occluded[:10, :10] = 0.20
    assert np.all(view_log_evidence(occluded, Z, M, cfg) == 0.0)
    holes = obs1.copy()
    holes[:10, :10] = 0.0
    assert np.all(view_log_evidence(holes, Z, M, cfg) == 0.0)
    with pytest.raises(ValueError, match="log_odds"):
        OrbitEvidenceConfig(log_odds=0.0)


def test_orbit_symmetries_are_exact_and_only_finite():
    flange = make_part("flange")
    S = orbit_symmetries(flange)
    assert S.shape == (11, 4, 4)  # 6-fold with a flip, identity excluded
    assert orbit_members(np.eye(4), S).shape == (12, 4, 4)
    assert orbit_symmetries(make_part("peg")).shape == (0, 4, 4)  # a continuous axis: no finite orbit
    # a near-symmetry 1.5 degrees off is made exact on the symmetric surface
    box = trimesh.creation.box((0.06, 0.04, 0.02))
    exact = np.eye(4)
    exact[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi)
    off = exact.copy()
    off[:3, :3] = axis_angle_to_matrix(np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0]),
                                       np.radians(1.5)) @ exact[:3, :3]
    fixed = refine_symmetry(box, off, n_points=1500, n_reference=20000, iters=30)
    assert pose_error(fixed, exact)[1] < 0.3 < pose_error(off, exact)[1]


def test_a_view_that_shows_the_feature_turns_a_wrong_twin_into_the_truth(flange):
    part, est, S, view, imagination = flange
    v, T_base_cam, T_true = view(*RESOLVING)
    im = imagination(v.obs.intrinsics)
    twin = T_true @ S[0]  # a 60-degree twin: every surface but the notch in the same place
    assert not _right(twin, T_true)
    hyp = PoseHypotheses((invert(T_base_cam) @ twin)[None], np.ones(1), np.ones(1))
    post = _posterior(part, est, S, im)
    post.add_view(v.obs, T_base_cam, hyp)
    assert _right(post.best, T_true) and post.entropy < 0.05
    assert post.orbit is not None and post.orbit.deciding_views.max() == 1
    # without orbit evidence the same single hypothesis stays what it was: wrong and sure
    plain = _posterior(part, est, S, im, orbit=False)
    plain.add_view(v.obs, T_base_cam, hyp)
    assert not _right(plain.best, T_true) and plain.entropy == 0.0


def _blind_posterior(flange):
    """The posterior after the view that hides the notch, with what the tests need beside it."""
    part, est, S, view, imagination = flange
    v, T_base_cam, T_true = view(*BLIND)
    im = imagination(v.obs.intrinsics)
    post = _posterior(part, est, S, im)
    post.add_view(v.obs, T_base_cam, est.estimate(v.obs))
    return post, im, v, T_base_cam, T_true


def test_a_view_that_hides_the_feature_leaves_the_twins_that_hide_it_tied(flange):
    post, im, v, T_base_cam, T_true = _blind_posterior(flange)
    ev = post.orbit
    # twins that would show their notch where the view sees plain surface are ruled out; those
    # that hide it as the truth does stay tied, the truth among them
    tied = np.flatnonzero(ev.log_evidence == 0.0)
    assert len(tied) >= 2 and any(_right(ev.members[i], T_true) for i in tied)
    assert np.all(ev.log_evidence[ev.deciding_views == 0] == 0.0)
    assert post.entropy > 0.3  # reported as ambiguous, not a confident guess among the tied twins
    H = post.entropy
    # the same view again is no new evidence
    post.add_view(v.obs, T_base_cam, None)
    assert post.entropy > 0.3 and abs(post.entropy - H) < 0.1


def test_orbit_lookahead_ranks_views_by_what_they_will_tell_apart(flange):
    est, view = flange[1], flange[3]
    post, im, v, T_base_cam, T_true = _blind_posterior(flange)
    H_blind = post.entropy
    # the view the posterior already has tells nothing new
    assert post.predict(im, T_base_cam).entropy > 0.9 * H_blind
    others = [(45.0, 0.0), (20.0, 270.0), (70.0, 180.0)]
    pred = [post.predict(im, view(el, az)[1]) for el, az in others]
    best = int(np.argmin([p.entropy for p in pred]))
    assert pred[best].entropy < 0.5 * H_blind
    # the look-ahead keeps the assessor's truths: the k heaviest, their weights summing to 1
    assert len(pred[best].views) == len(pred[best].truth_weights) <= 3
    assert np.isclose(pred[best].truth_weights.sum(), 1.0)
    # taken for real, the view it ranks first rules out the twins it said it would (near its
    # prediction), the truth among those left
    w, T_cam, _ = view(*others[best], seed=3)
    post.add_view(w.obs, T_cam, est.estimate(w.obs))
    top = np.flatnonzero(post.weights > 0.9 * post.weights.max())
    assert any(_right(post.poses[i], T_true) for i in top)
    assert post.entropy < min(0.5 * H_blind, pred[best].entropy + 0.2)
