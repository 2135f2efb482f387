"""The embedded assessor's geometry stage: perceive the view's state, then judge ambiguity from it.

The renderer that makes the embedded assessor's training views knows more about each view than
its label: which stable pose the part rests in, whether its symmetry-breaking feature shows
(the :class:`~activepose_envs.perception.views.ViewSampler` twin rule), how many depth pixels
of the feature differ from the symmetric twin's, how large the part appears, the camera's
elevation above the table and its distance.  Whether the estimator's pose is ambiguous is a
*nonlinear* function of that state (e.g. the bolt plate's blind fifth hole stops resolving
in depth below some elevation, but only when it faces up), which a linear model on image
features cannot represent, while the state itself is easy to read from the same features
(bolt plate: the rest face at AUROC 0.98, the twin-rule visibility at 0.98, the elevation at
r = 0.996; 150 validation views).  So, still self-supervised (no human labels; the renderer's
ground truth of each training view):

1. **Perception** -- one L2-regularised linear model per state variable on the standardised
   image features (:func:`~policies.assessors.crop_features.crop_features`): logistic for the
   binary ones (each frequent rest pose, the feature's visibility), ridge for the continuous
   ones (log feature pixels, feature share of the mask, elevation / 90 deg, standoff, log mask
   pixels).  Parts without a twin (a user's CAD file) skip the feature variables.
2. **Judgement** -- a logistic regression on the *predicted* state, standardised, with all its
   pairwise products and squares (the nonlinearity), fitted to the same soft targets as the
   hand-feature model.  It is trained on out-of-fold state predictions, so it learns how
   reliable the perception is.

:class:`ViewStateModel` holds both and gives one logit per crop; the assessor stacks it with
its hand-feature logit by a logistic fit on out-of-fold decisions (``EmbeddedConfig.view_state``).
It adds two matrix products per call (well under a millisecond for M = 12).

State columns, in order (:data:`STATE_COLUMNS`; NaN where a view has no such state):
``stable_index, feature_visible, feature_pixels, mask_pixels, elevation_deg, standoff_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .logistic import _balanced_weights, _fit_logreg, _sigmoid

#: the columns of a view-state row (:func:`state_row`)
STATE_COLUMNS = ("stable_index", "feature_visible", "feature_pixels", "mask_pixels", "elevation_deg", "standoff_m")
#: a rest pose becomes a perception target when at least this share of the training views rest in it
MIN_POSE_SHARE = 0.05
#: fewer state-labelled views than this, or no contrast in the labels: no geometry stage
MIN_VIEWS = 40


def state_row(view) -> NDArray[np.float64]:
    """The state row of a :class:`~activepose_envs.perception.views.SyntheticView` (renderer ground truth)."""
    el = float(np.degrees(np.arcsin(np.clip(view.view_dir_rest[2], -1.0, 1.0))))
    fv = np.nan if view.feature_visible is None else float(bool(view.feature_visible))
    return np.array([view.stable_index, fv, view.feature_pixels, view.mask_pixels, el, view.standoff], dtype=float)


def empty_states(n: int) -> NDArray[np.float64]:
    """``n`` rows of unknown state (e.g. the canonical views, rendered without a table)."""
    return np.full((n, len(STATE_COLUMNS)), np.nan)


def _quad(Z: NDArray) -> NDArray:
    iu, ju = np.triu_indices(Z.shape[1])
    return np.concatenate([Z, Z[:, iu] * Z[:, ju]], axis=1)


@dataclass
class ViewStateModel:
    """Perception (image features -> state) and judgement (state -> logit) of the module docstring.

    Attributes:
        W: (F + 1, J) perception coefficients on the standardised features (last row: bias).
        binary: (J,) which targets are binary (their prediction goes through a sigmoid).
        names: (J,) the targets' names (``pose_<k>``, ``feature_visible``, ...).
        mu, sd: (J,) standardisation of the predicted state (from the out-of-fold predictions).
        coef: (J + J (J + 1) / 2 + 1,) judgement logistic on the standardised prediction and its products.
    """

    W: NDArray[np.float64]
    binary: NDArray[np.bool_]
    names: tuple[str, ...]
    mu: NDArray[np.float64]
    sd: NDArray[np.float64]
    coef: NDArray[np.float64]

    def predict_state(self, Xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """(M, J) predicted state from standardised features ``Xs`` (M, F)."""
        return _perceive(self.W, self.binary, Xs)

    def decision(self, Xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """(M,) the judgement's logit from standardised features ``Xs``."""
        Q = _quad((self.predict_state(Xs) - self.mu) / self.sd)
        return Q @ self.coef[:-1] + self.coef[-1]

    def arrays(self) -> dict[str, NDArray]:
        """The arrays that :meth:`from_arrays` restores (for the assessor's cache file)."""
        return {"W": self.W, "binary": self.binary, "names": np.array(self.names), "mu": self.mu, "sd": self.sd,
                "coef": self.coef}

    @classmethod
    def from_arrays(cls, a: dict[str, NDArray]) -> "ViewStateModel":
        m = cls(np.asarray(a["W"], float), np.asarray(a["binary"], bool), tuple(str(s) for s in a["names"]),
                np.asarray(a["mu"], float), np.asarray(a["sd"], float), np.asarray(a["coef"], float))
        J = len(m.names)
        if m.W.shape[1] != J or m.binary.shape != (J,) or m.coef.shape != (J + J * (J + 1) // 2 + 1,):
            raise ValueError("inconsistent view-state arrays")
        return m


def state_targets(states: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_], tuple[str, ...]]:
    """The perception targets of state rows (all rows known): (T (n, J), binary (J,), names)."""
    S = np.asarray(states, dtype=float)
    cols: list[NDArray] = []
    binary: list[bool] = []
    names: list[str] = []
    pose = S[:, 0].astype(int)
    counts = np.bincount(pose)
    frequent = [k for k in range(len(counts)) if counts[k] >= MIN_POSE_SHARE * len(S)]
    if len(frequent) >= 2:  # one pose only: nothing to tell apart
        for k in frequent:
            cols.append((pose == k).astype(float))
            binary.append(True)
            names.append(f"pose_{k}")
    mask_px = np.maximum(S[:, 3], 1.0)
    if not np.isnan(S[:, 1]).any():  # the part has a twin (a feature that breaks its symmetry)
        cols += [S[:, 1], np.log1p(S[:, 2]), S[:, 2] / mask_px]
        binary += [True, False, False]
        names += ["feature_visible", "log_feature_pixels", "feature_share"]
    cols += [S[:, 4] / 90.0, S[:, 5], np.log(mask_px)]
    binary += [False, False, False]
    names += ["elevation", "standoff", "log_mask_pixels"]
    T = np.column_stack(cols)
    keep = T.std(axis=0) > 1e-9  # a constant target carries nothing
    return T[:, keep], np.asarray(binary)[keep], tuple(n for n, k in zip(names, keep) if k)


def _perceive(W: NDArray, binary: NDArray, Xs: NDArray) -> NDArray:
    """Perception coefficients ``W`` applied to standardised features: probabilities for the binary targets."""
    Z = Xs @ W[:-1] + W[-1]
    return np.where(binary[None], _sigmoid(Z), Z)


def _fit_perception(Xs: NDArray, T: NDArray, binary: NDArray, l2: float) -> NDArray:
    n, F = Xs.shape
    W = np.empty((F + 1, T.shape[1]))
    A = np.column_stack([Xs, np.ones(n)])
    R = l2 * np.eye(F + 1)
    R[F, F] = 0.0
    G = A.T @ A + R
    for j in range(T.shape[1]):
        W[:, j] = _fit_logreg(Xs, T[:, j], l2) if binary[j] else np.linalg.solve(G, A.T @ T[:, j])
    return W


def fit_view_state(Xs: NDArray[np.float64], states: NDArray[np.float64], t: NDArray, y: NDArray, fold: NDArray,
                   perception_l2: float = 10.0, judgement_l2: float = 10.0
                   ) -> tuple[ViewStateModel, NDArray[np.float64]] | None:
    """Fit the geometry stage on standardised features ``Xs`` (n, F) of labelled crops.

    ``states`` (n, 6): the rows' view state (NaN rows: unknown, e.g. canonical views; they are
    judged from their predicted state but teach the perception nothing); ``t`` soft targets,
    ``y`` hard labels, ``fold`` the assessor's calibration folds (0 .. k-1).  Returns the model
    fitted on all rows and its out-of-fold logits (n,) for stacking, or ``None`` when too few
    rows have a state (:data:`MIN_VIEWS`), the labels have no contrast or no state variable varies.
    """
    S = np.asarray(states, dtype=float)
    known = ~np.isnan(S[:, 0])
    if known.sum() < MIN_VIEWS or len(np.unique(y)) < 2:
        return None
    T, binary, names = state_targets(S[known])
    if T.shape[1] == 0:  # every state variable constant: nothing to perceive
        return None
    Tfull = np.full((len(S), T.shape[1]), np.nan)
    Tfull[known] = T
    folds = np.unique(fold)
    # perception: out-of-fold predictions for every row (rows of unknown state are always out of sample)
    P = np.empty((len(S), T.shape[1]))
    for k in folds:
        tr = known & (fold != k)
        te = fold == k
        P[te] = _perceive(_fit_perception(Xs[tr], Tfull[tr], binary, perception_l2), binary, Xs[te])
    mu, sd = P.mean(axis=0), P.std(axis=0) + 1e-9
    Q = _quad((P - mu) / sd)
    z = np.empty(len(S))
    for k in folds:
        tr, te = fold != k, fold == k
        c = _fit_logreg(Q[tr], t[tr], judgement_l2, _balanced_weights(y[tr]))
        z[te] = Q[te] @ c[:-1] + c[-1]
    W = _fit_perception(Xs[known], T, binary, perception_l2)
    coef = _fit_logreg(Q, t, judgement_l2, _balanced_weights(y))
    return ViewStateModel(W, binary, names, mu, sd, coef), z


__all__ = ["MIN_VIEWS", "STATE_COLUMNS", "ViewStateModel", "empty_states", "fit_view_state", "state_row",
           "state_targets"]
