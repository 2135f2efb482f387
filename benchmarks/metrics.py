"""Statistics the benchmarks report: AUROC with a bootstrap interval, Wilson intervals, the
paired sign test, and whether a pose estimate is wrong."""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest

from activepose_envs.perception.calibration import auroc


def bootstrap_auroc(score: np.ndarray, label: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile 95% interval of ``auroc(score[label], score[~label])`` over views resampled with
    replacement (resamples with an empty class are skipped); NaN when a class is empty."""
    score, label = np.asarray(score, float), np.asarray(label, bool)
    if label.all() or not label.any():
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(n):
        idx = rng.integers(0, len(score), len(score))
        s, y = score[idx], label[idx]
        if y.any() and not y.all():
            vals.append(auroc(s[y], s[~y]))
    lo, hi = np.percentile(vals, [2.5, 97.5])
    return float(lo), float(hi)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate (``(0, 1)`` for no trials)."""
    if n == 0:
        return (0.0, 1.0)
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def sign_test(wins: int, losses: int) -> float:
    """Two-sided p-value of the paired sign test (ties left out); 1 without untied pairs."""
    return float(binomtest(int(wins), int(wins + losses), 0.5).pvalue) if wins + losses else 1.0


def top1_wrong(T_est: np.ndarray, T_true: np.ndarray) -> bool:
    """Whether an estimate misses the true pose by more than the env's success tolerance
    (> 5 mm or > 5 deg, plain pose error)."""
    from activepose_envs.envs.estimation import SUCCESS_ROT_TOL_DEG, SUCCESS_TRANS_TOL
    from activepose_envs.geometry import pose_error

    dt, dr = pose_error(T_est, T_true)
    return bool(dt > SUCCESS_TRANS_TOL or dr > SUCCESS_ROT_TOL_DEG)


__all__ = ["auroc", "bootstrap_auroc", "sign_test", "top1_wrong", "wilson_interval"]
