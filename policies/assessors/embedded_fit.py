"""Fitting the embedded assessor: render and label training views, fit and calibrate the model.

:func:`fit_part` renders a part's training views (:mod:`policies.assessors.labelling`), labels
them with the estimator's entropy and fits the model (:func:`fit_from_crops`); both return a
:class:`FittedAssessor`, which :class:`~policies.assessors.embedded.EmbeddedAssessor` wraps.
The procedure is described in :mod:`policies.assessors.embedded`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from activepose_envs.perception.crops import CROP_SIZE

from .crop_features import crop_features, feature_columns
from .embedded_config import EmbeddedConfig
from .logistic import _balanced_weights, _fit_logreg, _platt, _platt_targets, _sigmoid
from .polar_cnn import PolarCNN, train_polar_cnn
from .view_state import STATE_COLUMNS, ViewStateModel, empty_states, fit_view_state


@dataclass
class FittedAssessor:
    """What fitting the assessor produces: the arguments of
    :class:`~policies.assessors.embedded.EmbeddedAssessor` (see it for their meaning)."""

    mean: NDArray[np.float64]
    scale: NDArray[np.float64]
    coef: NDArray[np.float64]
    platt: tuple[float, float]
    config: EmbeddedConfig
    info: dict = field(default_factory=dict)
    constant: float | None = None
    columns: NDArray[np.int64] | None = None
    cnn: PolarCNN | None = None
    cnn_weight: float = 0.0
    state: ViewStateModel | None = None
    state_weight: float = 0.0


@dataclass
class TrainingData:
    """The labelled crops a model was trained on (kept in memory, not cached)."""

    crops: NDArray[np.uint8]
    entropies: NDArray[np.float64]
    source: NDArray[np.int64]  # 0 = random view, 1 = canonical view
    #: (n, 6) rendered view state (:data:`~policies.assessors.view_state.STATE_COLUMNS`; NaN: canonical view)
    states: NDArray[np.float64] | None = None


def _sampler_settings(config: EmbeddedConfig):
    from .labelling import SamplerSettings

    return SamplerSettings(tuple(config.standoff_m), tuple(config.elevation_deg), tuple(config.error_tol))


def _stack(crops: list) -> NDArray[np.uint8]:
    return np.stack(crops) if crops else np.zeros((0, CROP_SIZE, CROP_SIZE, 3), np.uint8)


def render_labelled_views(part, estimator, n: int, seed: int, config: EmbeddedConfig = EmbeddedConfig(),
                          keep_views: bool = False):
    """``n`` random ViewSampler views drawn one after another from ``default_rng(seed)`` (the
    benchmarks' held-out sets) -> (crops (n', 224, 224, 3), entropies, [(view, hypotheses)] or
    None). Views with an empty mask or an invalid estimate are dropped."""
    from .labelling import iter_labelled

    crops, H, views = [], [], []
    for _, crop, h, _, v, hyp in iter_labelled(part, estimator, range(n), seed, _sampler_settings(config),
                                               sequential=True):
        crops.append(crop)
        H.append(h)
        if keep_views:
            views.append((v, hyp))
    return _stack(crops), np.asarray(H, dtype=float), (views if keep_views else None)


def render_training_views(part, estimator, n: int, seed: int, config: EmbeddedConfig = EmbeddedConfig()):
    """``n`` random training views -> (crops, entropies, top-1 wrong (bool)), labelled in
    ``config.label_workers`` processes; view ``i`` is drawn from ``default_rng([seed, i])``
    (:func:`~policies.assessors.labelling.view_rng`), so the set does not depend on the worker count."""
    from .labelling import label_training_views

    res = label_training_views(part, estimator, n, seed, _sampler_settings(config), workers=config.label_workers)
    return res.crops, res.entropy, res.wrong


def _rot90_augment(crops: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.concatenate([np.rot90(crops, k, axes=(1, 2)) for k in range(4)], axis=0)


def fit_from_crops(crops: NDArray[np.uint8], entropies: NDArray, config: EmbeddedConfig = EmbeddedConfig(),
                   seed: int = 0, states: NDArray[np.float64] | None = None) -> FittedAssessor:
    """Fit the logistic model + Platt scaling on labelled crops (labels: ``H >= label_threshold``,
    soft targets per ``config.label_softness``).

    ``states`` (n, 6): each crop's rendered view state (:func:`~policies.assessors.view_state.state_row`;
    NaN rows: unknown, e.g. canonical views).  With ``config.view_state`` and enough views of known
    state (:data:`~policies.assessors.view_state.MIN_VIEWS`) the geometry stage is fitted and stacked
    with the hand-feature model; without ``states`` the model is the hand-feature one alone."""
    Hs = np.asarray(entropies, dtype=float)
    if states is not None:
        states = np.asarray(states, dtype=float)
        if states.shape != (len(Hs), len(STATE_COLUMNS)):
            raise ValueError(f"states must be (n, {len(STATE_COLUMNS)}) rows of view state {STATE_COLUMNS} for the "
                             f"n = {len(Hs)} crops, got {states.shape}")
    y0 = (Hs >= config.label_threshold).astype(float)
    if config.label_softness > 0:
        t0 = _sigmoid((Hs - config.label_threshold) / config.label_softness)
    else:
        t0 = y0
    n = len(y0)
    info: dict = {"n_crops": int(n), "n_ambiguous": int(y0.sum())}
    if n == 0 or y0.sum() == 0 or y0.sum() == n:
        prior = (y0.sum() + 1) / (n + 2)  # Laplace: no contrast to learn from
        info["degenerate"] = True
        return FittedAssessor(np.zeros(1), np.ones(1), np.zeros(2), (1.0, 0.0), config, info, constant=float(prior))
    groups = np.arange(n)
    X0 = crop_features(crops)
    if config.augment_rot90:
        X_all = np.concatenate([X0] + [crop_features(np.ascontiguousarray(np.rot90(crops, k, axes=(1, 2))))
                                       for k in (1, 2, 3)])
        y, t = np.tile(y0, 4), np.tile(t0, 4)
        groups = np.tile(groups, 4)
    else:
        X_all, y, t = X0, y0, t0
    small = min(y0.sum(), n - y0.sum()) < config.calib_folds or n < 20
    if small:
        # ablations (2+2 exemplars): strong L2, no held-out data to calibrate on
        cols = feature_columns(config.feature_sets[0])
        X = X_all[:, cols]
        mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-6
        l2 = 30.0
        coef = _fit_logreg((X - mean) / scale, y, l2, _balanced_weights(y))
        info.update(l2=l2, feature_set=config.feature_sets[0], platt="none (too few crops)")
        return FittedAssessor(mean, scale, coef, (1.0, 0.0), config, info, columns=cols)
    # out-of-fold decisions, folds stratified over the original views (augmented copies stay together)
    rng = np.random.default_rng(seed)
    fold = np.empty(n, dtype=int)
    for cls_ in (0.0, 1.0):
        idx = rng.permutation(np.flatnonzero(y0 == cls_))
        fold[idx] = np.arange(len(idx)) % config.calib_folds
    fold_x = fold[groups]
    best = None
    for fs in config.feature_sets:
        cols = feature_columns(fs)
        X = X_all[:, cols]
        for l2 in config.l2_grid:
            z = np.empty(len(y))
            for k in range(config.calib_folds):
                tr, te = fold_x != k, fold_x == k
                mu, sd = X[tr].mean(axis=0), X[tr].std(axis=0) + 1e-6
                c = _fit_logreg((X[tr] - mu) / sd, t[tr], l2, _balanced_weights(y[tr]))
                z[te] = ((X[te] - mu) / sd) @ c[:-1] + c[-1]
            a, b = _platt(z, y)
            p = np.clip(_sigmoid(a * z + b), 1e-6, 1 - 1e-6)
            ll = -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))
            if best is None or ll < best[0]:
                best = (ll, fs, l2, a, b, z)
    ll, fs, l2, a, b, z = best
    cols = feature_columns(fs)
    X = X_all[:, cols]
    mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-6
    coef = _fit_logreg((X - mean) / scale, t, l2, _balanced_weights(y))
    info.update(feature_set=fs, l2=l2, oof_logloss=float(ll), platt=[a, b])
    zh_all = z[:n]  # the original crops' out-of-fold decisions (augmented copies follow them)
    state, state_weight, zs_all = None, 0.0, None
    if config.view_state and states is not None:
        t_state = time.perf_counter()
        Xs0 = (X_all[:n, cols] - mean) / scale  # the original crops (augmented copies carry no new state)
        fitted = fit_view_state(Xs0, states, t0, y0, fold, *config.state_l2)
        if fitted is not None:
            state, zs_all = fitted
            info.update(state_targets=list(state.names), state_fit_s=time.perf_counter() - t_state,
                        state_views=int((~np.isnan(states[:, 0])).sum()))
            # stack the two out-of-fold decisions (replaces the hand model's Platt scaling); with
            # the CNN, the three are stacked on its held-out fold below
            ah, as_, bs = _fit_logreg(np.column_stack([zh_all, zs_all]), _platt_targets(y0), 1.0)
            if as_ <= 0:  # the geometry stage adds nothing the hand model lacks (e.g. almost no positives)
                info.update(state_dropped=f"non-positive stacking weight {as_:.3f}")
                state, zs_all = None, None
            elif config.cnn is None:
                a, b, state_weight = float(ah), float(bs), float(as_)
                info.update(platt=[a, b], state_weight=state_weight)
    cnn, cnn_weight = None, 0.0
    if config.cnn is not None:
        # The CNN learns from the views of folds 1.. and is stacked with the hand model on fold 0:
        # both models' decisions there are out-of-sample (the hand model's fold-0 decision came from
        # its model fitted on the same folds 1..), so one logistic fit of the label on the two
        # decisions calibrates the sum (it replaces the hand model's Platt scaling).
        t_cnn = time.perf_counter()
        held = fold == 0
        cnn = train_polar_cnn(crops[~held], t0[~held], config.cnn, seed=seed)
        zc = cnn.decision(crops[held])
        cols_ = [zh_all[held], zc] if state is None else [zh_all[held], zs_all[held], zc]
        w_ = _fit_logreg(np.column_stack(cols_), _platt_targets(y0[held]), 1.0)
        a, cnn_weight, b = float(w_[0]), float(w_[-2]), float(w_[-1])
        if state is not None:
            state_weight = float(w_[1])
            info.update(state_weight=state_weight)
        info.update(platt=[a, b], cnn_weight=cnn_weight, cnn_fit_s=time.perf_counter() - t_cnn,
                    cnn_train_crops=int((~held).sum()), stack_crops=int(held.sum()))
    return FittedAssessor(mean, scale, coef, (a, b), config, info, columns=cols, cnn=cnn, cnn_weight=cnn_weight,
                            state=state, state_weight=state_weight)


def fit_part(part, estimator, config: EmbeddedConfig = EmbeddedConfig()) -> tuple[FittedAssessor, TrainingData]:
    """Render, label (estimator entropy) and fit the assessor of ``part`` (no cache): the fitted
    model and the labelled crops it learnt from (``info`` holds the training summary)."""
    from activepose_envs.perception.canonical import CanonicalConfig, canonical_views

    t0 = time.perf_counter()
    cv = canonical_views(part, estimator, CanonicalConfig(K=config.canonical_K))
    rng = np.random.default_rng(config.seed)
    wrong = np.zeros(0, dtype=bool)
    states = None
    if config.exemplars == "canonical":
        idx = np.r_[cv.U, cv.A]
        crops, H = cv.crops[idx], np.r_[np.zeros(len(cv.U)), np.ones(len(cv.A))]
        src = np.ones(len(idx), dtype=np.int64)
    elif config.exemplars == "random":
        order = np.argsort(cv.entropies, kind="stable")
        half = len(order) // 2
        lo = rng.choice(order[:half], len(cv.U), replace=False)
        hi = rng.choice(order[half:], len(cv.A), replace=False)
        idx = np.r_[lo, hi]
        crops, H = cv.crops[idx], np.r_[np.zeros(len(lo)), np.ones(len(hi))]
        src = np.ones(len(idx), dtype=np.int64)
    else:
        from .labelling import label_training_views

        res = label_training_views(part, estimator, config.n_views, config.seed, _sampler_settings(config),
                                   workers=config.label_workers)
        crops, H, wrong, states = res.crops, res.entropy, res.wrong, res.state
        if config.error_label:
            # a missed pose is labelled ambiguous (just above the threshold when its H is lower)
            H = np.where(wrong, np.maximum(H, config.label_threshold + 2 * config.label_softness + 0.05), H)
        src = np.zeros(len(H), dtype=np.int64)
        if config.include_canonical:
            ok = cv.crops.reshape(len(cv.crops), -1).max(axis=1) > 0
            crops = np.concatenate([crops, cv.crops[ok]])
            H = np.r_[H, cv.entropies[ok]]
            src = np.r_[src, np.ones(int(ok.sum()), dtype=np.int64)]
            states = np.concatenate([states, empty_states(int(ok.sum()))])
            # (A is labelled ambiguous, U unambiguous, even where the threshold would disagree)
            Hc = cv.entropies.astype(float).copy()
            Hc[cv.A] = np.maximum(Hc[cv.A], config.label_threshold)
            Hc[cv.U] = np.minimum(Hc[cv.U], 0.0)
            H[len(H) - int(ok.sum()):] = Hc[ok]
    t_fit = time.perf_counter()
    fitted = fit_from_crops(crops, H, config, seed=config.seed, states=states)
    fitted.info.update(part=getattr(part, "name", "?"), train_s=time.perf_counter() - t0,
                       fit_s=time.perf_counter() - t_fit, n_wrong=int(wrong.sum()) if config.exemplars == "all" else 0,
                       canonical_from_cache=bool(cv.from_cache), n_canonical=int((src == 1).sum()))
    return fitted, TrainingData(crops, H, src, states)


__all__ = ["FittedAssessor", "TrainingData", "fit_from_crops", "fit_part", "render_labelled_views",
           "render_training_views"]
