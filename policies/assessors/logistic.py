"""The small weighted logistic-regression toolbox that the embedded assessor's models share.

Its hand-feature model, Platt scaling, stacking and the geometry stage (:mod:`~policies.assessors.view_state`)
all fit the same L2 logistic regression; it lives here so that every model imports one definition.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def _fit_logreg(X: NDArray, y: NDArray, l2: float, w: NDArray | None = None, max_iter: int = 50) -> NDArray:
    """Weighted L2 logistic regression (bias unpenalised; ``y`` may be soft targets in [0, 1])
    -> coefficients (F + 1,).  Damped Newton steps with backtracking: the problem is small
    (a few hundred features and crops) and strictly convex, so this converges in ~10 steps,
    far faster than a quasi-Newton solver on a busy machine."""
    N, F = X.shape
    w = np.ones(N) if w is None else np.asarray(w, dtype=float)
    Xb = np.column_stack([X, np.ones(N)])
    sw = w.sum()
    reg = np.full(F + 1, l2 / N)
    reg[F] = 0.0

    def loss(beta: NDArray) -> float:
        z = Xb @ beta
        return float(np.sum(w * (np.logaddexp(0.0, z) - y * z)) / sw + 0.5 * beta @ (reg * beta))

    beta = np.zeros(F + 1)
    f = loss(beta)
    for _ in range(max_iter):
        p = _sigmoid(Xb @ beta)
        grad = Xb.T @ (w * (p - y)) / sw + reg * beta
        hess = (Xb * (w * p * (1 - p) / sw)[:, None]).T @ Xb + np.diag(reg + 1e-9)
        step = np.linalg.solve(hess, grad)
        t = 1.0
        while True:
            cand = beta - t * step
            fc = loss(cand)
            if fc <= f - 1e-4 * t * grad @ step or t < 1e-6:
                break
            t *= 0.5
        beta, f_old, f = cand, f, fc
        if f_old - f < 1e-9 * max(1.0, abs(f)):
            break
    return beta


def _sigmoid(z: NDArray) -> NDArray:
    return 0.5 * (1 + np.tanh(0.5 * np.asarray(z, dtype=float)))


def _balanced_weights(y: NDArray) -> NDArray:
    pos = max(y.sum(), 1e-9)
    neg = max((1 - y).sum(), 1e-9)
    return np.where(y > 0.5, 0.5 / pos, 0.5 / neg) * len(y)


def _platt_targets(y: NDArray) -> NDArray:
    """Platt's smoothed targets for hard labels ``y`` (keeps a separable calibration set finite)."""
    n_pos, n_neg = y.sum(), (1 - y).sum()
    return np.where(y > 0.5, (n_pos + 1) / (n_pos + 2), 1 / (n_neg + 2))


def _platt(z: NDArray, y: NDArray) -> tuple[float, float]:
    """Platt scaling p = sigmoid(a z + b) with Platt's smoothed targets (a 2-parameter logistic fit)."""
    ab = _fit_logreg(np.asarray(z, dtype=float)[:, None], _platt_targets(y), 0.0)
    return float(ab[0]), float(ab[1])
