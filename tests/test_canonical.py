"""Canonical views, exemplars, the entropy map, the cache, and the high-entropy placement."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import trimesh

import activepose_envs  # noqa: F401
from activepose_envs.objects import make_part
from activepose_envs.objects.part import Part, Symmetry, mesh_content_hash
from activepose_envs.perception import Observation, RenderCompareEstimator
from activepose_envs.perception.canonical import CanonicalConfig, canonical_views, hemisphere_directions
from activepose_envs.perception.crops import object_crop
from activepose_envs.placement import HighEntropyPlacement

SMALL = CanonicalConfig(K=8, noise=False)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def flange_est():
    part = make_part("flange")
    return part, RenderCompareEstimator(part)


def test_hemisphere_directions_cover_the_cap():
    d = hemisphere_directions(48, 15.0)
    assert d.shape == (48, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert d[:, 2].min() >= np.sin(np.radians(15.0)) - 1e-9
    # Spread: every direction's nearest neighbour is within ~25 degrees.
    cos = np.clip(d @ d.T, -1, 1) - 2 * np.eye(48)
    assert np.degrees(np.arccos(cos.max(axis=1))).max() < 25


def test_exemplars_are_the_entropy_extremes_and_the_cache_works(flange_est, cache):
    part, est = flange_est
    cv = canonical_views(part, est, SMALL)
    assert not cv.from_cache
    order = np.argsort(cv.entropies)
    assert set(cv.U) == set(order[:2]) and set(cv.A) == set(order[-2:])
    assert cv.entropies[cv.U].max() <= cv.entropies[cv.A].min()
    assert cv.crops.shape == (8, 224, 224, 3) and cv.crops[cv.A[0]].std() > 1
    assert cv.render_path(0).is_file()
    # Hit: the same part and config load from disk, identical.
    again = canonical_views(part, est, SMALL)
    assert again.from_cache
    np.testing.assert_array_equal(again.entropies, cv.entropies)
    # Miss on a changed config.
    other = canonical_views(part, est, dataclasses.replace(SMALL, standoff=0.35))
    assert not other.from_cache and other.key != cv.key


def test_changed_mesh_invalidates_the_cache(cache):
    mesh = trimesh.creation.box([0.05, 0.03, 0.02])
    def part_of(m):
        return Part("box", m, None, "", Symmetry.none(), (m,), "test", mesh_content_hash(m))
    est = RenderCompareEstimator(mesh)
    a = canonical_views(part_of(mesh), est, dataclasses.replace(SMALL, K=4))
    m2 = trimesh.creation.box([0.05, 0.03, 0.021])
    b = canonical_views(part_of(m2), RenderCompareEstimator(m2), dataclasses.replace(SMALL, K=4))
    assert a.key != b.key and not b.from_cache


def test_entropy_map_reproduces_the_canonical_views(flange_est, cache):
    part, est = flange_est
    cv = canonical_views(part, est, SMALL)
    m = cv.entropy_map
    np.testing.assert_allclose(m(cv.directions), cv.entropies, atol=1e-2)
    hi = m.high_entropy_directions(0.75)
    assert len(hi) >= 2 and min(m(hi)) >= np.quantile(cv.entropies, 0.75) - 1e-2


def test_crop_is_object_centred():
    rgb = np.zeros((480, 640, 3), np.uint8)
    mask = np.zeros((480, 640), bool)
    mask[100:140, 300:380] = True
    rgb[mask] = 255
    c = object_crop(rgb, mask)
    assert c.shape == (224, 224, 3)
    white = c[..., 0] > 128
    vs, us = np.nonzero(white)
    assert abs(us.mean() - 111.5) < 3 and abs(vs.mean() - 111.5) < 3
    with pytest.raises(ValueError, match="empty"):
        object_crop(rgb, np.zeros_like(mask))


def test_high_entropy_placement_starts_at_an_ambiguous_reachable_view(cache):
    placement = HighEntropyPlacement(config=CanonicalConfig(K=16))
    env = gym.make("ActivePose/Estimation-v0", object="flange", placement=placement)
    u = env.unwrapped
    views, chosen = placement.viewpoints(u)
    all_H = np.concatenate([v.entropies for v in views])
    obs, info = env.reset(seed=3)
    assert info["initial_view_entropy"] >= np.quantile(all_H, 0.75) - 1e-9
    assert obs["mask"].sum() > 300  # the camera really looks at the part
    # The first view is that canonical direction: the estimator finds it ambiguous too.
    hyp = u.estimator.estimate(Observation.from_env(obs))
    assert hyp.entropy > 0.1
    # Deterministic under the seed.
    obs2, info2 = env.reset(seed=3)
    np.testing.assert_array_equal(obs["camera_pose"], obs2["camera_pose"])
    np.testing.assert_array_equal(info["privileged"]["T_base_obj"], info2["privileged"]["T_base_obj"])


def test_a_delegating_wrapper_shares_the_estimators_cache_key(flange_est):
    """A memo/timing wrapper that declares ``behaves_as`` keys caches like the estimator it wraps
    (no recomputation of canonical views or assessors); one that does not is a different estimator."""
    from activepose_envs.perception.canonical import estimator_digest
    from benchmarks.estimation import MemoEstimator

    _, est = flange_est
    assert estimator_digest(MemoEstimator(est)) == estimator_digest(est) == estimator_digest(None)

    class Opaque:
        def __init__(self, inner):
            self.inner, self.config = inner, inner.config

    assert estimator_digest(Opaque(est)) != estimator_digest(est)
    other = RenderCompareEstimator(flange_est[0], dataclasses.replace(est.config, temperature=0.01))
    assert estimator_digest(MemoEstimator(other)) != estimator_digest(est)
