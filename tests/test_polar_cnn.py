"""The optional polar CNN of the embedded assessor: invariance, learning, persistence, input checks."""

import dataclasses

import numpy as np
import pytest

from benchmarks.metrics import auroc
from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig, fit_from_crops
from policies.assessors.polar_cnn import PolarCNNConfig, train_polar_cnn

QUICK = PolarCNNConfig(epochs=12)


def _disk_crops(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Grey disks on a dark background; label 1: a small bright notch at a random angle on the rim."""
    yy, xx = np.mgrid[0:224, 0:224] - 111.5
    crops, labels = [], []
    for i in range(n):
        img = np.full((224, 224), 30.0) + rng.normal(0, 4, (224, 224))
        r0 = rng.uniform(70, 95)
        img[np.hypot(xx, yy) < r0] = 120 + rng.normal(0, 4)
        lab = i % 2
        if lab:
            a = rng.uniform(0, 2 * np.pi)
            cx, cy = 0.8 * r0 * np.cos(a), 0.8 * r0 * np.sin(a)
            img[np.hypot(xx - cx, yy - cy) < 12] = 230
        crops.append(np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2))
        labels.append(lab)
    return np.stack(crops), np.asarray(labels, float)


@pytest.fixture(scope="module")
def disk_model():
    crops, labels = _disk_crops(96, np.random.default_rng(0))
    return train_polar_cnn(crops, labels, QUICK, seed=0)


def test_learns_an_image_feature_at_any_roll(disk_model):
    crops, labels = _disk_crops(40, np.random.default_rng(1))
    z = disk_model.decision(crops)
    assert z.shape == (40,) and np.all(np.isfinite(z))
    assert auroc(z[labels > 0], z[labels < 1]) > 0.9


def test_a_quarter_turn_gives_the_same_logit(disk_model):
    crops, _ = _disk_crops(6, np.random.default_rng(2))
    z = disk_model.decision(crops)
    for k in (1, 2, 3):
        np.testing.assert_allclose(disk_model.decision(np.ascontiguousarray(np.rot90(crops, k, axes=(1, 2)))), z,
                                   atol=1e-4)


def test_training_is_seeded():
    crops, labels = _disk_crops(24, np.random.default_rng(3))
    cfg = PolarCNNConfig(epochs=2)
    a, b = (train_polar_cnn(crops, labels, cfg, seed=5).state_arrays() for _ in range(2))
    assert all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("kwargs", [dict(angles=48), dict(angles=62), dict(radii=8), dict(channels=()),
                                    dict(epochs=0), dict(dropout=1.0)])
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError):
        PolarCNNConfig(**kwargs)


def test_mismatched_targets_raise():
    crops, _ = _disk_crops(4, np.random.default_rng(4))
    with pytest.raises(ValueError, match="targets"):
        train_polar_cnn(crops, np.zeros(3))


def test_stacked_assessor_saves_loads_and_stays_roll_invariant(tmp_path):
    """An assessor with the CNN stacked on the hand features: calibrated output in [0, 1], the
    same after a save/load round trip, quarter-turn invariant; a damaged CNN entry is a cache miss."""
    crops, labels = _disk_crops(80, np.random.default_rng(5))
    H = np.where(labels > 0, 0.6, 0.02)
    cfg = EmbeddedConfig(cnn=QUICK)
    m = fit_from_crops(crops, H, cfg, seed=0)
    assert m.cnn is not None and m.info["stack_crops"] + m.info["cnn_train_crops"] == len(crops)
    test, tl = _disk_crops(20, np.random.default_rng(6))
    p = m.assess(test)
    assert p.shape == (20,) and np.all((p >= 0) & (p <= 1)) and auroc(p[tl > 0], p[tl < 1]) > 0.9
    for k in (1, 2, 3):
        np.testing.assert_allclose(m.assess(np.ascontiguousarray(np.rot90(test, k, axes=(1, 2)))), p, atol=1e-4)
    path = tmp_path / "m.npz"
    m.save(path)
    again = EmbeddedAssessor.load(path, cfg)
    assert again is not None and again.cnn is not None and again.cnn_weight == m.cnn_weight
    np.testing.assert_allclose(again.assess(test), p, atol=1e-9)
    # the hand-feature model alone (the default) has no CNN and gives another answer
    hand = fit_from_crops(crops, H, dataclasses.replace(cfg, cnn=None), seed=0)
    assert hand.cnn is None and not np.allclose(hand.assess(test), p)
    # a damaged entry (weights of another network size) is not loaded: the caller retrains
    z = dict(np.load(path))
    z["cnn_config"] = np.array('{"radii": 32, "angles": 64, "channels": [4, 8, 16, 32], "epochs": 12, "batch": 32, '
                               '"lr": 0.003, "weight_decay": 0.001, "dropout": 0.3}')
    np.savez(tmp_path / "bad.npz", **z)
    assert EmbeddedAssessor.load(tmp_path / "bad.npz", cfg) is None


def test_default_config_key_is_unchanged_by_the_option():
    """The CNN is opt-in and has its own key; the default model's key is pinned, so that users
    retrain only when the defaults change on purpose, and the hand-feature model alone keeps the
    key it had before the CNN and the geometry stage existed (its cached models stay valid)."""
    assert EmbeddedConfig().cnn is None
    # change only with a deliberate change of the defaults (2026-12-18: the geometry stage, view_state);
    # the hand-feature model alone keeps the key it always had
    assert EmbeddedConfig().digest() == "5068c26d5039e671"
    assert EmbeddedConfig(view_state=False).digest() == "24ac29c8dbd253a3"
    assert EmbeddedConfig(cnn=PolarCNNConfig()).digest() != EmbeddedConfig().digest()


def test_cnn_geometry_stage_and_hand_model_stack_together(tmp_path):
    """With view states given, the CNN variant stacks three logits (hand features, geometry stage,
    CNN) on the CNN's held-out fold, and all three survive a save/load round trip."""
    crops, labels = _disk_crops(80, np.random.default_rng(7))
    H = np.where(labels > 0, 0.6, 0.02)
    # a state the image shows: "rest pose" 1 when the notch is there (its size: feature pixels)
    states = np.column_stack([labels, labels, 400 * labels, np.full(80, 20000.0), np.linspace(10, 85, 80),
                              np.full(80, 0.4)])
    cfg = EmbeddedConfig(cnn=QUICK)
    m = fit_from_crops(crops, H, cfg, seed=0, states=states)
    assert m.cnn is not None and m.state is not None, m.info
    assert m.info["state_weight"] == m.state_weight and m.info["cnn_weight"] == m.cnn_weight
    test, tl = _disk_crops(20, np.random.default_rng(8))
    p = m.assess(test)
    assert np.all((p >= 0) & (p <= 1)) and auroc(p[tl > 0], p[tl < 1]) > 0.9
    m.save(tmp_path / "m.npz")
    again = EmbeddedAssessor.load(tmp_path / "m.npz", cfg)
    assert again is not None and again.state is not None and again.cnn is not None
    np.testing.assert_allclose(again.assess(test), p, atol=1e-9)
