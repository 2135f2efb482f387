"""An embedded, offline ambiguity assessor: a small per-object image model (no VLM, no network).

:class:`EmbeddedAssessor` maps the same object-centred 224x224 RGB crop the VLM sees
(:func:`~activepose_envs.perception.crops.object_crop`) to ``p_amb`` in [0, 1].  It is a
judgement made from the *image* alone -- it never looks at the estimator's hypotheses at
run time -- so the NBV fusion ``S = lambda H + (1 - lambda) p_amb`` still combines two signals.

**Self-supervised training, per object** (:func:`train_embedded`):

1. ``n_views`` (840) random views are rendered with
   :class:`~activepose_envs.perception.views.ViewSampler` (part resting on the table in
   one of its stable poses, camera on the upper hemisphere at 0.3-0.5 m, random yaw,
   roll and aim offset, D435 depth noise; view ``i`` from its own generator, labelled in
   ``label_workers`` processes by :mod:`policies.assessors.labelling`: 0.10-0.13 s per view
   on two cores, so 840 views fit the two-minute budget), plus the ``K = 48`` canonical views
   (:func:`~activepose_envs.perception.canonical.canonical_views`) whose U/A exemplars are
   thus part of the training set with their labels.
2. The estimator runs on each view; its normalised entropy ``H`` is the label:
   ``ambiguous = H >= label_threshold`` (default 0.15 -- the library's feature-hidden views
   sit at H ~ 0.27 (flange) to 0.92 (keyed shaft) while feature-visible ones are ~0; a
   threshold of 0.5 would leave the flange and peg with almost no positives).  The
   logistic model is fitted to the soft target ``sigmoid((H - 0.15) / 0.06)`` (labels near
   the threshold are noisy), and a random view whose estimate misses the rendered
   ground-truth pose (> 5 mm or > 5 deg) is labelled ambiguous too (``error_label``).
   No human labels.
3. Features of each crop (:func:`crop_features`, 343 numbers, ~2 ms per crop):
   features invariant to the camera roll (the label does not depend on it): a polar
   gradient-orientation histogram (orientation relative to the radial direction x radial
   rings), the Fourier magnitude of the global orientation histogram, ring-wise intensity
   histograms and edge densities, a polar Fourier descriptor (|FFT| along the angle of
   the intensity and gradient magnitude sampled on a polar grid), and ring-wise histograms
   of rotation-invariant uniform local binary patterns (LBP riu2, radii 1, 2, 4 px at
   112 x 112) -- local corner/edge/step patterns such as a notch, keyway or pocket leave.
   Grid HOG and grayscale thumbnails were tried first and generalised worse (held-out
   AUROC ~0.5-0.65 on the flange with 150 views): they are not invariant to the random
   roll.  A small CNN (4 conv layers, 64 x 64 input, rotation augmentation) matched the
   hand features on the hex bar with 500 views but needed minutes to train on 2 busy cores.
4. An L2-regularised logistic regression on the standardised features (damped Newton,
   classes balanced), with its feature subset and regularisation picked by out-of-fold log-loss, then **Platt-calibrated**
   on out-of-fold decision values (``calib_folds``-fold, grouped by view so augmented
   copies never straddle folds) so that ``tau = 0.5`` is a meaningful threshold.

5. **The geometry stage** (``view_state``, on by default; :mod:`~policies.assessors.view_state`):
   the renderer also knows each training view's *state* -- rest pose, whether the
   symmetry-breaking feature shows (twin rule), its depth pixels, elevation, standoff, size.
   Linear models read that state from the same standardised features, and a logistic model on
   the predicted state and its pairwise products (ambiguity is a nonlinear function of it: a
   feature stops resolving in depth below some elevation, but only on the face it is on)
   judges ambiguity.  Its out-of-fold logit is stacked with the hand-feature model's by one
   logistic fit on both (replacing Platt scaling; a non-positive weight drops the stage).  On
   150 validation views per part (seed 7000 + i) it raised AUROC entropy / wrong from
   0.876 / 0.822 to 0.897 / 0.851 (bolt plate), 0.917 / 0.854 to 0.950 / 0.887 (flange) and
   0.958 / 0.970 to 0.983 / 0.988 (keyed shaft), peg and hex bar unchanged within 0.01.  On
   the benchmark's 300 held-out views (``benchmarks/results/ambiguity.md``): bolt plate
   0.869 / 0.842 -> 0.892 / 0.869, flange 0.900 / 0.853 -> 0.935 / 0.877, keyed shaft
   0.959 / 0.969 -> 0.981 / 0.984, peg, hex bar and L-bracket within 0.005 (dropped on the
   L-bracket, 2 ambiguous views).  It adds two small matrix products per call; all fitting together takes ~2 s quiet.

**Optional polar CNN** (``EmbeddedConfig(cnn=PolarCNNConfig())``, :mod:`~policies.assessors.polar_cnn`):
a small CNN on the crop in polar coordinates about its centre (exactly invariant to quarter turns,
trained from scratch in ~20 s) learns from the same labelled crops of folds 1.. of the
calibration split, and one logistic fit on fold 0 of the two models' out-of-sample decisions
stacks and calibrates them (``p = sigmoid(a z_hand + s z_state + c z_cnn + b)``, replacing Platt
scaling; ``s = 0`` without the geometry stage).  Off by default: stacked on the hand features
alone it raised held-out AUROC by 0.01-0.03 for every benchmarked part, but with the geometry
stage it adds nothing (``ambiguity.md``, '+CNN' columns), and it costs 12.8-18.2 ms per M = 12
call on these two cores (the default: 5.4-8.7 ms; target 10 ms).

The model (weights, feature scaler, Platt coefficients) is cached as
``$ACTIVEPOSE_CACHE_DIR/assessor/<part hash>-<config hash>.npz`` (default
``~/.cache/activepose_gym``) and reused; a changed part or config is a cache miss.

Ablations (the paper's text-only / random-exemplar VLM variants): ``exemplars="canonical"``
trains on only the 2+2 canonical exemplars U, A; ``exemplars="random"`` on 2+2 crops drawn at
random from the low- and high-entropy halves of the canonical views.  With 4 training crops
Platt scaling is not fitted; the logistic output is used as is (strongly regularised).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from activepose_envs.cache import cache_dir, load_entry, load_or_build, write_npz

from .crop_features import FEATURE_SETS, features_and_gray, crop_features, validate_crops
from .embedded_config import CACHE_VERSION, EmbeddedConfig
from .embedded_fit import (FittedAssessor, TrainingData, fit_part, render_labelled_views, render_training_views)
from .embedded_fit import fit_from_crops as _fit_from_crops
from .logistic import _sigmoid
from .polar_cnn import PolarCNN, PolarCNNConfig
from .view_state import ViewStateModel


class EmbeddedAssessor:
    """``p_amb`` from a per-object logistic model on image features (module docstring).

    Attributes:
        last_latency_s: wall-clock seconds of the last :meth:`assess` call.
        from_cache: whether the model was loaded from the disk cache (no training ran).
        train_s: seconds spent training (rendering + labelling + fitting; 0 when cached).
        info: training summary (views, positives, chosen L2, Platt a/b, ...).
    """

    #: class-wide count of models actually trained (not loaded), for tests and logs.
    trainings: int = 0

    @classmethod
    def from_fitted(cls, fitted: FittedAssessor) -> "EmbeddedAssessor":
        """The assessor of a fitted model (:mod:`policies.assessors.embedded_fit`)."""
        return cls(fitted.mean, fitted.scale, fitted.coef, fitted.platt, fitted.config, fitted.info,
                   constant=fitted.constant, columns=fitted.columns, cnn=fitted.cnn, cnn_weight=fitted.cnn_weight,
                   state=fitted.state, state_weight=fitted.state_weight)

    def __init__(self, mean: NDArray, scale: NDArray, coef: NDArray, platt: tuple[float, float],
                 config: EmbeddedConfig = EmbeddedConfig(), info: dict | None = None, constant: float | None = None,
                 columns: NDArray | None = None, cnn: PolarCNN | None = None, cnn_weight: float = 0.0,
                 state: ViewStateModel | None = None, state_weight: float = 0.0):
        self.cnn = cnn
        self.cnn_weight = float(cnn_weight)
        self.state = state
        self.state_weight = float(state_weight)
        self.columns = None if columns is None else np.asarray(columns, dtype=np.int64)
        self.mean = np.asarray(mean, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.coef = np.asarray(coef, dtype=float)
        self.platt = (float(platt[0]), float(platt[1]))
        self.config = config
        self.info = dict(info or {})
        self.constant = constant
        self.last_latency_s = 0.0
        self.from_cache = False
        self.train_s = 0.0
        self.cache_path: pathlib.Path | None = None

    # -- inference
    def decision(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.float64]:
        """The hand-feature model's logit per crop (uncalibrated; :meth:`assess` combines it with the CNN's)."""
        return self._hand_decision(crop_features(crops))

    def _standardised(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.columns is not None:
            X = X[:, self.columns]
        return (X - self.mean) / self.scale

    def _hand_decision(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._hand_logit(self._standardised(X))

    def _hand_logit(self, Xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return Xs @ self.coef[:-1] + self.coef[-1]

    def predicted_state(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> dict[str, NDArray[np.float64]]:
        """The geometry stage's reading of each crop's view state (name -> (M,) values: rest-pose and
        feature-visibility probabilities, log feature pixels, elevation / 90 deg, ...); ``{}`` without one."""
        if self.state is None:
            return {}
        P = self.state.predict_state(self._standardised(crop_features(crops)))
        return {name: P[:, j] for j, name in enumerate(self.state.names)}

    def assess(self, crops: Sequence[NDArray[np.uint8]] | NDArray[np.uint8]) -> NDArray[np.float64]:
        """(M,) calibrated p_amb for (M, 224, 224, 3) uint8 crops; ``ValueError`` on bad input."""
        t0 = time.perf_counter()
        arr = validate_crops(crops)
        if self.constant is not None:
            out = np.full(len(arr), float(self.constant))
        elif len(arr) == 0:
            out = np.zeros(0)
        else:
            a, b = self.platt
            X, gray = features_and_gray(np.ascontiguousarray(arr))
            Xs = self._standardised(X)
            z = a * self._hand_logit(Xs) + b
            if self.state is not None:
                z = z + self.state_weight * self.state.decision(Xs)
            if self.cnn is not None:
                z = z + self.cnn_weight * self.cnn.decision_from_gray(gray)
            out = np.clip(_sigmoid(z), 0.0, 1.0)
        self.last_latency_s = time.perf_counter() - t0
        return out

    # -- persistence
    def save(self, path: pathlib.Path) -> None:
        """Write the model to ``path`` (atomically: :func:`activepose_envs.cache.write_npz`)."""
        write_npz(path, mean=self.mean, scale=self.scale, coef=self.coef, platt=np.array(self.platt),
                  constant=np.array(np.nan if self.constant is None else self.constant),
                  columns=np.array([-1] if self.columns is None else self.columns),
                  info=np.array(json.dumps(self.info, default=str)), version=np.array(CACHE_VERSION),
                  cnn_weight=np.array(self.cnn_weight),
                  cnn_config=np.array(json.dumps(None if self.cnn is None else dataclasses.asdict(self.cnn.config))),
                  state_weight=np.array(self.state_weight),
                  **({} if self.cnn is None else {f"cnn/{k}": v for k, v in self.cnn.state_arrays().items()}),
                  **({} if self.state is None else {f"state/{k}": v for k, v in self.state.arrays().items()}))

    @classmethod
    def load(cls, path: pathlib.Path, config: EmbeddedConfig) -> "EmbeddedAssessor | None":
        """The model saved at ``path``, or ``None`` when it is missing, of another format version,
        or damaged (a damaged file is named in the ``activepose_envs.cache`` log)."""
        return load_entry(path, lambda p: cls._read(p, config))

    @classmethod
    def _read(cls, path: pathlib.Path, config: EmbeddedConfig) -> "EmbeddedAssessor | None":
        with np.load(path) as z:
            if int(z["version"]) != CACHE_VERSION:
                return None
            c = float(z["constant"])
            cnn_cfg = json.loads(str(z["cnn_config"])) if "cnn_config" in z.files else None
            cnn = None
            if cnn_cfg is not None:
                cnn_cfg["channels"] = tuple(cnn_cfg["channels"])
                cnn = PolarCNN.from_arrays(PolarCNNConfig(**cnn_cfg),
                                           {k[4:]: z[k] for k in z.files if k.startswith("cnn/")})
            state_keys = [k for k in z.files if k.startswith("state/")]
            state = ViewStateModel.from_arrays({k[6:]: z[k] for k in state_keys}) if state_keys else None
            if state is not None and state.W.shape[0] != len(z["mean"]) + 1:
                return None  # a geometry stage of another feature set: retrain
            m = cls(z["mean"], z["scale"], z["coef"], tuple(z["platt"]), config, json.loads(str(z["info"])),
                    None if np.isnan(c) else c, None if int(z["columns"][0]) < 0 else z["columns"],
                    cnn, float(z["cnn_weight"]) if cnn is not None else 0.0,
                    state, float(z["state_weight"]) if state is not None else 0.0)
        m.from_cache = True
        m.cache_path = path
        return m

    @classmethod
    def for_part(cls, part, estimator=None, config: EmbeddedConfig = EmbeddedConfig(),
                 use_cache: bool = True) -> "EmbeddedAssessor":
        """The assessor of ``part`` (a Part, library name or CAD path): from the cache, or
        trained now (with ``estimator``, default ``RenderCompareEstimator(part)``) and cached.

        Trained once across concurrent processes: one trains while the others wait for its
        model and load it (:func:`activepose_envs.cache.load_or_build`)."""
        from activepose_envs.objects import resolve_object

        part = resolve_object(part) if not hasattr(part, "mesh") else part
        path = cache_path(part, config, estimator)

        def train() -> EmbeddedAssessor:
            est = estimator
            if est is None:
                from activepose_envs.perception import RenderCompareEstimator

                est = RenderCompareEstimator(part)
            return train_embedded(part, est, config)

        m = load_or_build(path, lambda p: cls._read(p, config), train, lambda p, model: model.save(p),
                          use_cache=use_cache)
        m.cache_path = path
        return m


def cache_root() -> pathlib.Path:
    return cache_dir("assessor")


def cache_path(part, config: EmbeddedConfig, estimator=None) -> pathlib.Path:
    """Cache file of the model for ``part``: keyed by the part's content, the config, the
    labelling estimator's behaviour (its labels are the estimator's entropies) and the version."""
    from activepose_envs.perception.canonical import estimator_digest

    return cache_root() / (f"{part.content_hash[:16]}-{config.digest()}-{estimator_digest(estimator)[:12]}"
                           f"-v{CACHE_VERSION}.npz")


def fit_from_crops(crops: NDArray[np.uint8], entropies: NDArray, config: EmbeddedConfig = EmbeddedConfig(),
                   seed: int = 0, states: NDArray[np.float64] | None = None) -> EmbeddedAssessor:
    """An :class:`EmbeddedAssessor` fitted on labelled crops
    (:func:`policies.assessors.embedded_fit.fit_from_crops`)."""
    return EmbeddedAssessor.from_fitted(_fit_from_crops(crops, entropies, config, seed=seed, states=states))


def train_embedded(part, estimator, config: EmbeddedConfig = EmbeddedConfig()) -> EmbeddedAssessor:
    """Render, label (estimator entropy) and fit an :class:`EmbeddedAssessor` for ``part`` (no
    cache; :func:`policies.assessors.embedded_fit.fit_part`)."""
    fitted, data = fit_part(part, estimator, config)
    model = EmbeddedAssessor.from_fitted(fitted)
    EmbeddedAssessor.trainings += 1
    model.train_s = float(fitted.info["train_s"])
    model.training_data = data
    return model


__all__ = ["FEATURE_SETS", "EmbeddedAssessor", "EmbeddedConfig", "PolarCNNConfig", "TrainingData", "cache_path",
           "crop_features", "fit_from_crops", "render_labelled_views", "render_training_views", "train_embedded"]
