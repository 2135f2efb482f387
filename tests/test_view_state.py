"""The embedded assessor's geometry stage: perception of the view state, nonlinear judgement, persistence."""

import numpy as np
import pytest

from benchmarks.metrics import auroc
from policies.assessors.logistic import _balanced_weights, _fit_logreg
from policies.assessors.view_state import (STATE_COLUMNS, ViewStateModel, empty_states, fit_view_state,
                                           state_targets)


def _synthetic(n: int, rng: np.random.Generator):
    """Standardised 'image features' from which the state can be read, and a label that is an
    interaction of two state variables (ambiguous: resting on face 1 XOR seen from above 45 deg),
    which no linear model on the features can represent."""
    X = rng.normal(size=(n, 12))
    pose = (X[:, 0] > 0).astype(float)
    el = 45.0 + 20.0 * X[:, 1]
    states = np.column_stack([pose, np.full(n, np.nan), np.zeros(n), 5000.0 * np.exp(0.1 * X[:, 2]), el,
                              0.4 + 0.02 * X[:, 3]])
    y = ((pose > 0.5) ^ (el > 45.0)).astype(float)
    return X, states, y


def test_the_judgement_learns_an_interaction_a_linear_model_cannot():
    X, S, y = _synthetic(600, np.random.default_rng(0))
    fold = np.arange(600) % 4
    model, z_oof = fit_view_state(X, S, y, y, fold)
    assert auroc(z_oof[y > 0], z_oof[y < 1]) > 0.9  # out-of-fold, as the assessor stacks it
    Xt, St, yt = _synthetic(300, np.random.default_rng(1))
    z = model.decision(Xt)
    assert auroc(z[yt > 0], z[yt < 1]) > 0.9
    b = _fit_logreg(X, y, 10.0, _balanced_weights(y))  # the hand-feature model's kind
    zl = Xt @ b[:-1] + b[-1]
    assert auroc(zl[yt > 0], zl[yt < 1]) < 0.7
    # and the perception reads the state it was taught
    P = model.predict_state(Xt)
    names = list(model.names)
    assert "feature_visible" not in names  # no twin (NaN visibility): no feature variables
    assert auroc(P[St[:, 0] > 0.5, names.index("pose_1")], P[St[:, 0] < 0.5, names.index("pose_1")]) > 0.95
    assert np.corrcoef(P[:, names.index("elevation")] * 90.0, St[:, 4])[0, 1] > 0.95


def test_rows_of_unknown_state_are_judged_but_teach_no_perception():
    X, S, y = _synthetic(400, np.random.default_rng(2))
    S2 = S.copy()
    S2[300:] = empty_states(100)  # e.g. the canonical views
    model, z = fit_view_state(X, S2, y, y, np.arange(400) % 4)
    assert np.all(np.isfinite(z)) and len(z) == 400
    assert auroc(z[300:][y[300:] > 0], z[300:][y[300:] < 1]) > 0.85
    # too few rows of known state, or labels without contrast: no stage
    assert fit_view_state(X[:30], S[:30], y[:30], y[:30], np.arange(30) % 4) is None
    assert fit_view_state(X, S, np.zeros(400), np.zeros(400), np.arange(400) % 4) is None


def test_targets_frequent_poses_and_the_twin_variables():
    n = 200
    S = np.column_stack([np.r_[np.zeros(120), np.ones(75), np.full(5, 2)], np.r_[np.ones(100), np.zeros(100)],
                         np.linspace(0, 300, n), np.full(n, 4000.0), np.linspace(10, 85, n), np.full(n, 0.4)])
    T, binary, names = state_targets(S)
    # pose 2 (2.5 % of the views) is too rare to learn; the constant standoff and mask size carry nothing
    assert names == ("pose_0", "pose_1", "feature_visible", "log_feature_pixels", "feature_share", "elevation")
    assert binary.tolist() == [True, True, True, False, False, False] and T.shape == (n, 6)
    assert len(STATE_COLUMNS) == S.shape[1]


def test_arrays_round_trip_and_inconsistent_arrays_raise():
    X, S, y = _synthetic(300, np.random.default_rng(3))
    model, _ = fit_view_state(X, S, y, y, np.arange(300) % 4)
    again = ViewStateModel.from_arrays(model.arrays())
    np.testing.assert_array_equal(again.decision(X), model.decision(X))
    bad = model.arrays()
    bad["coef"] = bad["coef"][:-1]
    with pytest.raises(ValueError, match="inconsistent"):
        ViewStateModel.from_arrays(bad)
