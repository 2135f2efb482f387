"""Settings of the embedded assessor (:class:`EmbeddedConfig`) and its cache format version."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

from .crop_features import FEATURE_SETS
from .polar_cnn import PolarCNNConfig


# 3: trained on ObjectScene crops lit like the workcell; 4: one generator per training view
# (a model with the optional polar CNN or the geometry stage is saved in the same format, with
# their arrays added; both change the config's digest, so an entry is never read as the other)
CACHE_VERSION = 4


@dataclass(frozen=True)
class EmbeddedConfig:
    """Settings of the embedded assessor (defaults: the benchmarked ones).

    Attributes:
        n_views: random ViewSampler views rendered and labelled (on top of the 48 canonical ones).
        seed: rng seed of the training views (benchmarks evaluate on another seed).
        label_threshold: ``ambiguous = H >= label_threshold`` (normalised entropy).
        label_softness: the logistic model is fitted to the soft target
            ``sigmoid((H - label_threshold) / label_softness)`` (0 = the hard label): views
            whose entropy sits near the threshold are labelled by a noisy estimator, so they
            pull less than clear ones.  Calibration and model selection use the hard label.
        error_label: a random training view whose estimate misses the rendered ground-truth
            pose by more than ``error_tol`` (metres, degrees; plain pose error) is labelled
            ambiguous too, whatever its entropy (still self-supervised: the renderer knows
            the pose).  Off: entropy labels only.
        include_canonical: add the canonical views (with the U/A exemplars).
        canonical_K: how many canonical views (paper: K = 48; smaller only for quick tests).
        exemplars: ``"all"`` (default: every labelled view), ``"canonical"`` (only the 2+2
            canonical U/A exemplars) or ``"random"`` (2+2 random canonical views from the
            low/high-entropy halves) -- the ablation analogues.
        augment_rot90: add the 90/180/270-degree rotations of every training crop (off:
            the features are roll-invariant already).
        feature_sets: candidate feature subsets (:data:`FEATURE_SETS`), chosen per part
            together with the L2 strength by out-of-fold log-loss.
        l2_grid: candidate L2 strengths (on standardised features).
        calib_folds: folds for the out-of-fold decisions used to choose L2 and fit Platt scaling.
        standoff_m / elevation_deg: the ViewSampler ranges of the training views.
        view_state: also fit the geometry stage (:mod:`~policies.assessors.view_state`): linear
            models read each training view's rendered state (rest pose, twin-rule feature
            visibility, feature pixels, elevation, standoff, size) from the image features, and
            a logistic model on the predicted state and its pairwise products judges ambiguity;
            its logit is stacked with the hand-feature model's on out-of-fold decisions.  Off:
            the hand-feature model alone.
        state_l2: L2 strengths (on standardised features / predicted state) of the geometry
            stage's perception and judgement models (picked on validation views, seed 7000 + i,
            not on the benchmark's held-out views; the AUROCs are flat within 0.3-3 / 3-30).
        cnn: also train the polar CNN (:mod:`~policies.assessors.polar_cnn`) on the same labelled
            crops and stack it with the hand-feature model (``PolarCNNConfig()``); ``None``
            (default): the hand-feature model alone; ignored by the 2+2 exemplar ablations.
            It costs 15-22 s more training and 12.8-18.2 ms per call instead of 5.4-8.7, and
            adds no AUROC on top of the geometry stage (module docstring).
        label_workers: processes that render and label the training views
            (:func:`~policies.assessors.labelling.label_training_views`; ``None``:
            ``$ACTIVEPOSE_LABEL_WORKERS`` or the machine's cores, at most 8).  Every count gives
            the same views and labels, so it is not part of the model's cache key.
    """

    n_views: int = 840
    seed: int = 0
    label_threshold: float = 0.15
    label_softness: float = 0.06
    error_label: bool = True
    error_tol: tuple[float, float] = (0.005, 5.0)
    include_canonical: bool = True
    canonical_K: int = 48
    exemplars: str = "all"
    augment_rot90: bool = False
    feature_sets: tuple[str, ...] = ("invariant+polar+lbp",)
    l2_grid: tuple[float, ...] = (3.0, 10.0, 30.0, 100.0)
    calib_folds: int = 4
    standoff_m: tuple[float, float] = (0.3, 0.5)
    elevation_deg: tuple[float, float] = (10.0, 85.0)
    view_state: bool = True
    state_l2: tuple[float, float] = (1.0, 10.0)
    cnn: PolarCNNConfig | None = None
    label_workers: int | None = None

    def __post_init__(self) -> None:
        if self.exemplars not in ("all", "canonical", "random"):
            raise ValueError(f"exemplars must be 'all', 'canonical' or 'random', got {self.exemplars!r}")
        if self.n_views < 0:
            raise ValueError("n_views must be >= 0")
        if self.label_workers is not None and self.label_workers < 1:
            raise ValueError(f"label_workers must be >= 1 (or None: the machine's cores), got {self.label_workers}")
        if len(self.state_l2) != 2 or min(self.state_l2) <= 0:
            raise ValueError(f"state_l2 must be two positive L2 strengths (perception, judgement), got {self.state_l2!r}")
        if self.label_softness < 0:
            raise ValueError(f"label_softness must be >= 0 (0 = hard labels), got {self.label_softness}")
        unknown = [f for f in self.feature_sets if f not in FEATURE_SETS]
        if unknown or not self.feature_sets:
            raise ValueError(f"feature_sets must name some of {sorted(FEATURE_SETS)}, got {self.feature_sets!r}")

    def digest(self) -> str:
        """Content key of the settings that change the model (``label_workers`` does not)."""
        d = dataclasses.asdict(self)
        d.pop("label_workers")
        if d["cnn"] is None:
            d.pop("cnn")  # the hand-feature model keeps the key it had before the CNN option existed
        if not d["view_state"]:
            d.pop("view_state")  # ... and before the geometry stage existed
            d.pop("state_l2")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


__all__ = ["CACHE_VERSION", "EmbeddedConfig"]
