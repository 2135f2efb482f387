"""The embedded (offline, per-object) ambiguity assessor: output, cache, signal, input checks."""

import dataclasses

import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.objects import make_part
from activepose_envs.perception import RenderCompareEstimator
from activepose_envs.perception.crops import object_crop
from activepose_envs.perception.views import ViewSampler
from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig, cache_path

SMALL = EmbeddedConfig(n_views=60, canonical_K=8, seed=0)


def _trained_in_own_cache(tmp_path_factory, name: str, config: EmbeddedConfig):
    """(monkeypatch holding a fresh cache dir, part, estimator, model trained now for ``name``)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path_factory.mktemp(f"cache_{name}")))
    part = make_part(name)
    est = RenderCompareEstimator(part)
    before = EmbeddedAssessor.trainings
    model = EmbeddedAssessor.for_part(part, est, config)
    assert EmbeddedAssessor.trainings == before + 1 and not model.from_cache
    return mp, part, est, model


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    mp, part, est, model = _trained_in_own_cache(tmp_path_factory, "peg", SMALL)
    yield part, est, model
    mp.undo()


@pytest.fixture(scope="module")
def labelled_views(trained):
    """A few feature-hidden and feature-visible held-out views (seed disjoint from training)."""
    part = trained[0]
    rng = np.random.default_rng(4242)
    hidden, visible = [], []
    with ViewSampler(part) as vs:
        for _ in range(80):
            v = vs.sample(rng)
            if v.mask_pixels < 50:
                continue
            crop = object_crop(v.obs.rgb, v.obs.mask)
            (visible if v.feature_visible else hidden).append(crop)
            if len(hidden) >= 5 and len(visible) >= 5:
                break
    assert len(hidden) >= 3 and len(visible) >= 3
    return np.stack(hidden), np.stack(visible)


def test_output_shape_range_and_latency(trained, labelled_views):
    model = trained[2]
    crops = np.concatenate(labelled_views)[:12]
    p = model.assess(list(crops))
    assert p.shape == (len(crops),) and p.dtype == np.float64
    assert np.all((p >= 0) & (p <= 1)) and np.all(np.isfinite(p))
    assert model.last_latency_s > 0
    np.testing.assert_allclose(model.assess(crops), p)  # an array batch gives the same
    assert model.assess([]).shape == (0,)


def test_cache_hit_and_invalidation(trained):
    part, est, model = trained
    n = EmbeddedAssessor.trainings
    again = EmbeddedAssessor.for_part(part, est, SMALL)
    assert again.from_cache and EmbeddedAssessor.trainings == n
    assert again.cache_path == cache_path(part, SMALL, est) and again.cache_path.is_file()
    x = np.random.default_rng(0).integers(0, 256, (3, 224, 224, 3), dtype=np.uint8)
    np.testing.assert_allclose(again.assess(x), model.assess(x))
    # a changed config is a different key: trained anew (the 2+2 exemplar ablation: cheap)
    other_cfg = dataclasses.replace(SMALL, exemplars="canonical")
    other = EmbeddedAssessor.for_part(part, est, other_cfg)
    assert not other.from_cache and EmbeddedAssessor.trainings == n + 1
    assert cache_path(part, other_cfg, est) != cache_path(part, SMALL, est)
    assert other.info["n_crops"] == 4
    # labels are the estimator's entropies: another estimator config is another model
    from activepose_envs.perception import EstimatorConfig

    assert cache_path(part, SMALL, RenderCompareEstimator(part, EstimatorConfig(final_polish_top=0))) \
        != cache_path(part, SMALL, est)
    p = other.assess(x)
    assert p.shape == (3,) and np.all((p >= 0) & (p <= 1))


def test_random_exemplar_ablation_trains_on_four_crops(trained):
    part, est, _ = trained
    m = EmbeddedAssessor.for_part(part, est, dataclasses.replace(SMALL, exemplars="random"))
    assert m.info["n_crops"] == 4


def test_feature_hidden_views_score_higher(trained, labelled_views):
    model = trained[2]
    hidden, visible = labelled_views
    assert model.assess(hidden).mean() > model.assess(visible).mean()


@pytest.mark.parametrize("bad", [
    np.zeros((2, 100, 100, 3), np.uint8),
    np.zeros((2, 224, 224, 3), np.float32),
    np.zeros((224, 224, 3), np.uint8),
    [np.zeros((224, 224), np.uint8)],
    [np.zeros((224, 224, 4), np.uint8)],
])
def test_bad_input_raises(trained, bad):
    with pytest.raises(ValueError):
        trained[2].assess(bad)


def test_judgement_does_not_depend_on_a_quarter_turn_of_the_camera(trained, labelled_views):
    """The camera roll is random, so p_amb must not depend on it: a 90/180/270-degree roll of
    the crop gives the same p_amb.  The features are invariant to quarter turns up to float
    rounding and the pixel grid of the polar orientation histogram (its bins move by <= 2 % of
    their spread across the training crops); the geometry stage's perception weighs them more than
    the hand-feature model does, so p_amb agrees to 1e-3 (measured: <= 2.2e-4), not to 1e-4."""
    model = trained[2]
    crops = np.concatenate(labelled_views)[:6]
    p = model.assess(crops)
    for k in (1, 2, 3):
        np.testing.assert_allclose(model.assess(np.ascontiguousarray(np.rot90(crops, k, axes=(1, 2)))), p, atol=1e-3)


@pytest.fixture(scope="module")
def flange_geometry(tmp_path_factory):
    """A flange model with the geometry stage (enough views to fit it), and held-out views with their state."""
    from policies.assessors.view_state import state_row

    mp, part, est, model = _trained_in_own_cache(tmp_path_factory, "flange",
                                                 EmbeddedConfig(n_views=160, canonical_K=8, seed=0))
    rng = np.random.default_rng(777)
    crops, states = [], []
    with ViewSampler(part) as vs:
        for _ in range(40):
            v = vs.sample(rng)
            if v.mask_pixels >= 50:
                crops.append(object_crop(v.obs.rgb, v.obs.mask))
                states.append(state_row(v))
    yield part, est, model, np.stack(crops), np.stack(states)
    mp.undo()


def test_geometry_stage_reads_the_view_state(flange_geometry):
    """The geometry stage is fitted by default, and on views it was not trained on its perception
    recovers what the renderer knows: the camera's elevation and whether the notch shows."""
    from benchmarks.metrics import auroc

    part, est, model, crops, states = flange_geometry
    assert model.state is not None and model.state_weight > 0, model.info
    assert model.info["state_views"] >= 100 and "feature_visible" in model.state.names
    read = model.predicted_state(crops)
    assert np.corrcoef(read["elevation"] * 90.0, states[:, 4])[0, 1] > 0.9
    vis = states[:, 1] > 0.5
    assert 0 < vis.sum() < len(vis)
    assert auroc(read["feature_visible"][vis], read["feature_visible"][~vis]) > 0.8
    # the stacked judgement survives the cache (same p_amb after a reload), and quarter turns
    again = EmbeddedAssessor.for_part(part, est, EmbeddedConfig(n_views=160, canonical_K=8, seed=0))
    assert again.from_cache and again.state is not None
    np.testing.assert_allclose(again.assess(crops), model.assess(crops))
    np.testing.assert_allclose(model.assess(np.ascontiguousarray(np.rot90(crops[:4], 1, axes=(1, 2)))),
                               model.assess(crops[:4]), atol=1e-3)
    # off: the hand-feature model alone, under its own cache key
    off = dataclasses.replace(EmbeddedConfig(n_views=160, canonical_K=8, seed=0), view_state=False)
    assert cache_path(part, off, est) != again.cache_path


def test_geometry_stage_input_checks(flange_geometry, tmp_path):
    from policies.assessors.embedded import fit_from_crops

    part, est, model, crops, states = flange_geometry
    H = np.linspace(0.0, 0.5, len(crops))
    with pytest.raises(ValueError, match="states must be"):
        fit_from_crops(crops, H, EmbeddedConfig(), states=states[:, :4])
    # a cache entry whose geometry stage does not match its features is not loaded (retrain)
    model.save(tmp_path / "m.npz")
    z = dict(np.load(tmp_path / "m.npz"))
    z["state/W"] = z["state/W"][:-3]
    np.savez(tmp_path / "bad.npz", **z)
    assert EmbeddedAssessor.load(tmp_path / "bad.npz", model.config) is None
    assert EmbeddedAssessor.load(tmp_path / "m.npz", model.config) is not None


@pytest.mark.parametrize("kwargs", [dict(exemplars="nope"), dict(n_views=-1), dict(label_softness=-0.1),
                                    dict(feature_sets=("hog",)), dict(feature_sets=()), dict(state_l2=(1.0,)),
                                    dict(state_l2=(0.0, 10.0))])
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError):
        EmbeddedConfig(**kwargs)


def test_benchmark_noise_ceiling_columns():
    """benchmarks.ambiguity's sensor-noise columns: redraws identical to the first draw mean no label
    flips and a perfect ceiling; redraws that flip half the labels halve the agreement; the
    bootstrap interval brackets the AUROC."""
    from benchmarks.ambiguity import noise_columns
    from benchmarks.metrics import auroc, bootstrap_auroc

    rng = np.random.default_rng(0)
    H0 = np.r_[rng.uniform(0.0, 0.1, 20), rng.uniform(0.3, 0.6, 20)]
    W0 = np.r_[np.zeros(25), np.ones(15)]
    p = H0 + rng.normal(0, 0.1, 40)
    same = noise_columns(p, H0, W0, np.column_stack([H0, H0]), np.column_stack([W0, W0]), H0, W0, 0.15)
    assert same["flips"] == 0.0 and same["ceil_ent"] == 1.0
    assert same["auroc_ent_avg"] == pytest.approx(auroc(p[H0 >= 0.15], p[H0 < 0.15]))
    assert same["auroc_ent_clean"] == same["auroc_ent_avg"]
    flipped = H0.copy()
    flipped[::2] = 0.45 - flipped[::2]  # every other view's label flips in the redraw
    half = noise_columns(p, H0, W0, flipped[:, None], W0[:, None], flipped, W0, 0.15)
    assert half["flips"] == pytest.approx(0.5) and half["ceil_ent"] < 0.75
    nan_draw = noise_columns(p, H0, W0, np.full((40, 1), np.nan), np.full((40, 1), np.nan), H0, W0, 0.15)
    assert np.isnan(nan_draw["ceil_ent"])  # no valid redraw: undefined, not 0 or 1
    assert np.isnan(nan_draw["oracle_wrong"])
    # the image-only oracle scores each view by its own label rate over the redraws: redraws that
    # repeat the first draw make it perfect; a view that is wrong in one redraw of two ranks between
    assert same["oracle_ent"] == 1.0 and same["oracle_wrong"] == 1.0
    W1 = W0.copy()
    W1[:5] = 1.0  # five right views are wrong in the second redraw: rate 0.5, below the wrong views' 1
    mixed = noise_columns(p, H0, W0, np.column_stack([H0, H0]), np.column_stack([W0, W1]), H0, W0, 0.15)
    assert mixed["oracle_wrong"] == 1.0  # still ranks every wrong view above every right one
    W2 = np.zeros(40)
    W2[:5] = 1.0  # every wrong view right in both redraws, five right views wrong in one
    worse = noise_columns(p, H0, W0, np.column_stack([H0, H0]), np.column_stack([np.zeros(40), W2]), H0, W0, 0.15)
    assert worse["oracle_wrong"] == pytest.approx(0.5 * 20 / 25)  # the wrong views tie with the 20 never wrong
    lo, hi = bootstrap_auroc(p, H0 >= 0.15)
    assert lo <= auroc(p[H0 >= 0.15], p[H0 < 0.15]) <= hi and hi - lo < 0.3
    assert np.isnan(bootstrap_auroc(p, np.zeros(40, bool))[0])


def test_benchmark_per_view_table(tmp_path):
    """benchmarks.ambiguity's ambiguity_views.csv: one row per held-out view with the assessor's
    p_amb, the first draw's labels, the view's rendered state and its noise-redraw rates (NaN
    without redraws), so a later analysis needs no rerun."""
    import csv

    from activepose_envs.objects import resolve_object
    from activepose_envs.perception.views import ViewSampler
    from benchmarks.ambiguity import VIEW_COLUMNS, per_view_rows, write_view_table

    part = resolve_object("bolt_plate")
    with ViewSampler(part) as vs:
        rng = np.random.default_rng(0)
        views = [(vs.sample(rng), None) for _ in range(3)]
    p, H, wrong = np.array([0.9, 0.2, 0.6]), np.array([0.4, 0.01, 0.15]), np.array([True, False, False])
    Hr = np.array([[0.5, 0.0], [0.0, np.nan], [0.1, 0.1]])
    Wr = np.array([[1.0, 0.0], [0.0, np.nan], [0.0, 0.0]])
    rows = per_view_rows("bolt_plate", views, p, H, wrong, Hr, Wr, np.array([0.3, 0.0, np.nan]), 0.15)
    assert [len(r) for r in rows] == [len(VIEW_COLUMNS)] * 3
    col = {c: [r[i] for r in rows] for i, c in enumerate(VIEW_COLUMNS)}
    assert col["p_amb"] == [0.9, 0.2, 0.6] and col["ambiguous"] == [True, False, True]
    assert col["top1_wrong"] == [True, False, False]
    assert col["redraw_ambiguous_rate"][:2] == [0.5, 0.0] and col["redraw_ambiguous_rate"][2] == 0.0
    assert col["redraw_wrong_rate"][:2] == [0.5, 0.0]  # a view's invalid redraw is left out of its rate
    assert col["stable_index"] == [v.stable_index for v, _ in views]
    assert col["feature_visible"] == [bool(v.feature_visible) for v, _ in views]
    none = per_view_rows("bolt_plate", views, p, H, wrong, np.zeros((3, 0)), np.zeros((3, 0)), np.full(3, np.nan), 0.15)
    assert all(np.isnan(r[VIEW_COLUMNS.index("redraw_ambiguous_rate")]) for r in none)
    write_view_table(rows, tmp_path / "views.csv")
    with open(tmp_path / "views.csv") as f:
        back = list(csv.reader(f))
    assert tuple(back[0]) == VIEW_COLUMNS and len(back) == 4 and back[1][0] == "bolt_plate"
