"""Calibrating the softmax temperature that turns hypothesis scores into weights.

The estimator's hypotheses and their (normalised) scores do not depend on the
temperature, so every held-out view is estimated once and the weights are recomputed
for each candidate temperature.  Views are rendered with
:class:`~.views.ViewSampler` (parts on a table in stable poses, camera on the upper
hemisphere at 0.3-0.5 m, D435 noise) from seeds disjoint from the benchmark's.

Criterion ``"nll"`` (default): the mean negative log-likelihood of the *correct*
hypothesis -- the first of the top N within 5 mm / 5 deg of the true pose, exactly
(not up to symmetry: with the feature hidden the truth is one of several equally good
poses, which is what the entropy should express).  Views where no hypothesis is
correct carry no information about the temperature and are left out (their count is
reported).  Criterion ``"auroc"``: the temperature that best separates the entropy of
feature-hidden from feature-visible views.  Both curves are returned.

Run ``python -m activepose_envs.perception.calibration --views 25 --seed 1000`` to
reproduce :attr:`EstimatorConfig.temperature`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..camera import D435_COLOR_640x480, CameraIntrinsics
from ..depth_noise import D435NoiseConfig
from ..geometry import pose_error
from ..objects import Part, library_names, resolve_object
from .estimator import EstimatorConfig, RenderCompareEstimator
from .hypotheses import softmax_weights
from .protocol import normalized_entropy
from .views import ViewSampler


def auroc(positive: Sequence[float], negative: Sequence[float]) -> float:
    """Area under the ROC curve of ``positive`` scoring above ``negative`` (ties count 1/2).

    The Mann-Whitney statistic; NaN when either group is empty.
    """
    from scipy.stats import mannwhitneyu

    p = np.asarray(positive, dtype=float).ravel()
    n = np.asarray(negative, dtype=float).ravel()
    if len(p) == 0 or len(n) == 0:
        return float("nan")
    return float(mannwhitneyu(p, n, method="asymptotic").statistic / (len(p) * len(n)))


@dataclass
class CalibrationResult:
    """Outcome of :func:`calibrate`.

    Attributes:
        temperature: the chosen temperature.
        criterion: ``"nll"`` or ``"auroc"``.
        temperatures: the candidates tried.
        nll: mean NLL of the correct hypothesis per candidate.
        auroc: entropy AUROC (feature hidden vs visible) per candidate.
        n_views: views estimated; ``n_used``: views with a correct hypothesis in the top N.
        records: per view: part, feature_visible, scores, index of the correct
            hypothesis (-1 if none).
    """

    temperature: float
    criterion: str
    temperatures: NDArray[np.float64]
    nll: NDArray[np.float64]
    auroc: NDArray[np.float64]
    n_views: int
    n_used: int
    records: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> str:
        i = int(np.argmin(np.abs(self.temperatures - self.temperature)))
        return (f"temperature={self.temperature:.4g} ({self.criterion}); NLL={self.nll[i]:.3f}, "
                f"entropy AUROC={self.auroc[i]:.3f}; {self.n_used}/{self.n_views} views had a correct hypothesis")


def _evaluate(records: list[dict[str, Any]], temperatures: NDArray) -> tuple[NDArray, NDArray]:
    nll = np.zeros(len(temperatures))
    au = np.zeros(len(temperatures))
    for k, T in enumerate(temperatures):
        losses, hid, vis = [], [], []
        for r in records:
            w = softmax_weights(r["scores"], T)
            if r["correct"] >= 0:
                losses.append(-np.log(max(w[r["correct"]], 1e-300)))
            if r["feature_visible"] is not None:
                (vis if r["feature_visible"] else hid).append(normalized_entropy(w))
        nll[k] = float(np.mean(losses)) if losses else np.nan
        au[k] = auroc(hid, vis)
    return nll, au


def calibrate(
    parts: Sequence[str | Part] | None = None,
    *,
    views_per_part: int = 25,
    seed: int = 1000,
    intrinsics: CameraIntrinsics = D435_COLOR_640x480,
    noise: D435NoiseConfig | None = D435NoiseConfig(),
    temperatures: Sequence[float] | None = None,
    criterion: str = "nll",
    config: Any = None,
    estimator_cls: type | None = None,
    verbose: bool = False,
) -> CalibrationResult:
    """Pick the softmax temperature on held-out rendered views (module docstring).

    Args:
        parts: library names, paths or Parts (default: the whole library).
        views_per_part: rendered views per part.
        seed: base seed (part ``i`` uses ``seed + i``); keep it apart from benchmark seeds.
        intrinsics, noise: camera and depth model of the views.
        temperatures: candidates (default 40 log-spaced values in [1e-3, 0.3]).
        criterion: ``"nll"`` or ``"auroc"``.
        config: :class:`EstimatorConfig` of the estimator (default config).
        estimator_cls: the estimator class (default :class:`RenderCompareEstimator`).
    """
    if criterion not in ("nll", "auroc"):
        raise ValueError(f"criterion must be 'nll' or 'auroc', got {criterion!r}")
    estimator_cls = estimator_cls or RenderCompareEstimator
    config = config or EstimatorConfig()
    temps = np.asarray(temperatures if temperatures is not None else np.geomspace(1e-3, 0.3, 40), dtype=float)
    records: list[dict[str, Any]] = []
    for i, p in enumerate(parts if parts is not None else library_names()):
        part = p if isinstance(p, Part) else resolve_object(p)
        est = estimator_cls(part, config)
        rng = np.random.default_rng(seed + i)
        with ViewSampler(part, intrinsics, noise=noise) as sampler:
            for _ in range(views_per_part):
                view = sampler.sample(rng)
                hyp = est.estimate(view.obs)
                if not hyp.valid:
                    continue
                correct = -1
                for j, T in enumerate(hyp.poses):
                    dt, dr = pose_error(T, view.T_cam_obj)
                    if dt <= 0.005 and dr <= 5.0:
                        correct = j
                        break
                records.append({"part": part.name, "feature_visible": view.feature_visible,
                                "scores": np.asarray(hyp.scores), "correct": correct})
        if verbose:
            print(f"  {part.name}: {sum(r['part'] == part.name for r in records)} views")
    nll, au = _evaluate(records, temps)
    if criterion == "nll":
        k = int(np.nanargmin(nll)) if np.isfinite(nll).any() else len(temps) // 2
    else:
        k = int(np.nanargmax(au)) if np.isfinite(au).any() else len(temps) // 2
    n_used = sum(r["correct"] >= 0 for r in records)
    return CalibrationResult(float(temps[k]), criterion, temps, nll, au, len(records), n_used, records)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Calibrate the estimator's softmax temperature on rendered views.")
    ap.add_argument("--objects", nargs="*", default=None, help="library names or CAD paths (default: library)")
    ap.add_argument("--views", type=int, default=25, help="views per part")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--criterion", choices=["nll", "auroc"], default="nll")
    ap.add_argument("--noise", choices=["on", "off"], default="on")
    args = ap.parse_args(argv)
    res = calibrate(args.objects, views_per_part=args.views, seed=args.seed, criterion=args.criterion,
                    noise=D435NoiseConfig() if args.noise == "on" else None, verbose=True)
    for T, n, a in zip(res.temperatures, res.nll, res.auroc):
        print(f"T={T:.4g}  NLL={n:.3f}  AUROC={a:.3f}")
    print(res.summary())


if __name__ == "__main__":
    main()


__all__ = ["CalibrationResult", "auroc", "calibrate", "main"]
