"""Offline canonical views, their entropies, the exemplars U and A, and the entropy map
(paper Sec. IV-A, Alg. 1 lines 1-4).

``K`` cameras on the tabletop-facing hemisphere around the part resting on the table in a
stable pose (a Fibonacci lattice above ``min_elevation_deg``; standoff ``standoff``; optical
axis through the part's centre) are rendered with the D435 colour optics, the estimator
runs on each, and the normalised entropy ``H`` of its hypotheses is recorded. ``U`` = the
``K_u`` lowest-entropy views, ``A`` = the ``K_a`` highest. Everything is saved per part
under ``$ACTIVEPOSE_CACHE_DIR/canonical/<mesh hash>-<config hash>/`` and reused; a changed
mesh or config gives a new key (a cache miss), so a stale cache is never read.

The :class:`EntropyMap` interpolates ``H`` over viewing directions (expressed in the
part's *resting frame*: world axes at the resting pose with the yaw removed) for envs and
plots; :func:`canonical_views` can also compute a denser map (``K`` larger).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from ..cache import cache_dir, load_or_build, write_npz, write_text
from ..camera import D435_COLOR_640x480, CameraIntrinsics
from ..depth_noise import D435NoiseConfig
from ..geometry import invert, look_at
from ..object_scene import ObjectScene
from ..objects import Part, StablePoses
from ..progress import progress_bar
from .crops import object_crop
from .protocol import Observation, PoseEstimator

CACHE_VERSION = 2  # 2: ObjectScene lit and shaded like the workcell (RGB crops changed)


@dataclass(frozen=True)
class CanonicalConfig:
    """Paper defaults: K = 48, K_u = K_a = 2."""

    K: int = 48
    K_u: int = 2
    K_a: int = 2
    standoff: float = 0.40  # d, metres
    min_elevation_deg: float = 15.0
    stable_index: int = 0  # which resting pose (0 = most probable)
    intrinsics: CameraIntrinsics = D435_COLOR_640x480
    noise: bool = True  # D435 depth model on the renders the estimator sees
    seed: int = 0
    crop_size: int = 224

    def digest(self) -> str:
        d = dataclasses.asdict(self)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def hemisphere_directions(K: int, min_elevation_deg: float) -> NDArray[np.float64]:
    """``K`` unit vectors spread evenly (Fibonacci lattice, equal area) on the spherical cap
    above ``min_elevation_deg``."""
    z_lo = np.sin(np.radians(min_elevation_deg))
    i = np.arange(K) + 0.5
    z = 1 - (1 - z_lo) * i / K  # from the zenith down to the lowest elevation
    r = np.sqrt(np.clip(1 - z * z, 0, None))
    phi = i * np.pi * (3 - np.sqrt(5))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@dataclass
class EntropyMap:
    """Entropy over viewing directions (unit vectors in the part's resting frame)."""

    directions: NDArray[np.float64]  # (K, 3)
    entropies: NDArray[np.float64]  # (K,)
    k_neighbours: int = 3

    def __call__(self, direction: NDArray) -> float | NDArray[np.float64]:
        """Inverse-angle-weighted mean of the nearest views' entropies at ``direction``(s)."""
        d = np.atleast_2d(np.asarray(direction, dtype=float))
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        cos = np.clip(d @ self.directions.T, -1, 1)
        ang = np.arccos(cos)
        k = min(self.k_neighbours, len(self.entropies))
        idx = np.argsort(ang, axis=1)[:, :k]
        a = np.take_along_axis(ang, idx, axis=1)
        w = 1.0 / (a + 1e-3)
        out = np.sum(w * self.entropies[idx], axis=1) / np.sum(w, axis=1)
        return float(out[0]) if np.ndim(direction) == 1 else out

    def high_entropy_directions(self, quantile: float = 0.75) -> NDArray[np.float64]:
        """Canonical directions whose entropy is at or above the given quantile."""
        thr = np.quantile(self.entropies, quantile)
        return self.directions[self.entropies >= thr]


@dataclass
class CanonicalViews:
    """The offline result for one part (see the module docstring)."""

    part_name: str
    key: str
    config: CanonicalConfig
    T_rest: NDArray[np.float64]  # the resting pose (part frame -> table frame, yaw 0)
    directions: NDArray[np.float64]  # (K, 3), resting frame
    T_cam_obj: NDArray[np.float64]  # (K, 4, 4)
    entropies: NDArray[np.float64]  # (K,)
    crops: NDArray[np.uint8]  # (K, S, S, 3) object-centred RGB crops (assessor input)
    U: NDArray[np.int64]  # K_u lowest-entropy view indices
    A: NDArray[np.int64]  # K_a highest-entropy view indices
    cache_dir: pathlib.Path
    compute_s: float = 0.0
    from_cache: bool = False
    extras: dict = field(default_factory=dict)

    @property
    def entropy_map(self) -> EntropyMap:
        return EntropyMap(self.directions, self.entropies)

    def render_path(self, k: int) -> pathlib.Path:
        """Full-resolution RGB render of view ``k`` (PNG)."""
        return self.cache_dir / f"view{k:03d}_rgb.png"


def cache_root() -> pathlib.Path:
    return cache_dir("canonical")


def cache_key(part: Part, config: CanonicalConfig, estimator_digest: str) -> str:
    return f"{part.content_hash[:16]}-{config.digest()}-{estimator_digest[:12]}-v{CACHE_VERSION}"


def underlying_estimator(estimator: PoseEstimator | None) -> PoseEstimator | None:
    """The estimator whose results ``estimator`` returns: followed through ``behaves_as``
    (a wrapper that returns exactly what the estimator it delegates to returns, e.g. a memo
    or a timer, exposes that estimator as ``behaves_as``)."""
    seen = 0
    while estimator is not None and getattr(estimator, "behaves_as", None) is not None and seen < 16:
        estimator, seen = estimator.behaves_as, seen + 1
    return estimator


def estimator_digest(estimator: PoseEstimator | None) -> str:
    """Content key of an estimator's behaviour: its type and config (``threads`` excluded: it
    does not change the result). ``None`` = the default :class:`RenderCompareEstimator`.

    A wrapper that returns exactly what the estimator it delegates to returns (a memo, a timer)
    exposes that estimator as ``behaves_as`` and gets its digest, so caches keyed by the
    estimator's behaviour are shared instead of recomputed."""
    import dataclasses

    estimator = underlying_estimator(estimator)
    if estimator is None:
        from .estimator import EstimatorConfig, RenderCompareEstimator

        name, cfg = RenderCompareEstimator.__qualname__, EstimatorConfig()
    else:
        name, cfg = type(estimator).__qualname__, getattr(estimator, "config", None)
    if dataclasses.is_dataclass(cfg) and any(f.name == "threads" for f in dataclasses.fields(cfg)):
        cfg = dataclasses.replace(cfg, threads=1)
    return hashlib.sha256((name + repr(cfg)).encode()).hexdigest()



def canonical_views(part: Part, estimator: PoseEstimator, config: CanonicalConfig = CanonicalConfig(),
                    use_cache: bool = True) -> CanonicalViews:
    """Compute (or load from the cache) the canonical views of ``part``: computed once across
    concurrent processes (:func:`activepose_envs.cache.load_or_build`)."""
    key = cache_key(part, config, estimator_digest(estimator))
    d = cache_root() / key
    return load_or_build(d / "views.npz", lambda _: _load(d, part, config, key),
                         lambda: _compute(part, estimator, config, key, d), lambda _, cv: _save(cv), use_cache=use_cache)


def _compute(part: Part, estimator: PoseEstimator, config: CanonicalConfig, key: str, d: pathlib.Path
             ) -> CanonicalViews:
    t0 = time.perf_counter()
    stable = StablePoses.of(part.mesh)
    if not 0 <= config.stable_index < len(stable.probs):
        raise ValueError(f"stable_index {config.stable_index} out of range: the part has {len(stable.probs)} resting poses")
    T_rest = stable.transforms[config.stable_index]
    dirs = hemisphere_directions(config.K, config.min_elevation_deg)
    K = config.intrinsics
    rng = np.random.default_rng(config.seed)
    centre_world = T_rest @ np.r_[part.mesh.bounds.mean(axis=0), 1.0]
    T_cam_obj = np.empty((config.K, 4, 4))
    entropies = np.empty(config.K)
    crops = np.zeros((config.K, config.crop_size, config.crop_size, 3), dtype=np.uint8)
    d.mkdir(parents=True, exist_ok=True)
    scene = ObjectScene(part.mesh)
    bar = progress_bar(config.K, f"canonical views of {part.name} (rest pose {config.stable_index})", unit="view")
    try:
        for k, v in enumerate(dirs):
            eye = centre_world[:3] + config.standoff * v
            T_world_cam = look_at(eye, centre_world[:3])
            T_co = invert(T_world_cam) @ T_rest
            T_ct = invert(T_world_cam)  # table frame = world (z up, z = 0 on the top)
            frame, mask = scene.render(T_co, K, T_cam_table=T_ct,
                                       noise=D435NoiseConfig() if config.noise else None, rng=rng)
            obs = Observation(rgb=frame.rgb, depth=frame.depth, mask=mask, intrinsics=K)
            hyp = estimator.estimate(obs)
            T_cam_obj[k] = T_co
            entropies[k] = hyp.entropy
            if mask.any():
                crops[k] = object_crop(frame.rgb, mask, config.crop_size)
            Image.fromarray(frame.rgb).save(d / f"view{k:03d}_rgb.png")
            bar.update(1)
    finally:
        bar.close()
        scene.close()
    order = np.argsort(entropies, kind="stable")
    U = order[: config.K_u]
    A = order[::-1][: config.K_a]
    cv = CanonicalViews(part.name, key, config, T_rest, dirs, T_cam_obj, entropies, crops, U.astype(np.int64),
                        A.astype(np.int64), d, time.perf_counter() - t0, False)
    return cv  # stored by canonical_views (load_or_build)


def _save(cv: CanonicalViews) -> None:
    d = cv.cache_dir
    # meta.json first: views.npz, whose presence makes the entry, is the last file written
    write_text(d / "meta.json", json.dumps({"part": cv.part_name, "key": cv.key, "compute_s": cv.compute_s,
                                            "config": dataclasses.asdict(cv.config)}, default=str, indent=1))
    write_npz(d / "views.npz", compressed=True, T_rest=cv.T_rest, directions=cv.directions, T_cam_obj=cv.T_cam_obj,
              entropies=cv.entropies, crops=cv.crops, U=cv.U, A=cv.A)


def _load(d: pathlib.Path, part: Part, config: CanonicalConfig, key: str) -> CanonicalViews | None:
    f = d / "views.npz"
    if not f.is_file():
        return None
    with np.load(f) as z:
        cv = CanonicalViews(part.name, key, config, z["T_rest"], z["directions"], z["T_cam_obj"], z["entropies"],
                            z["crops"], z["U"], z["A"], d, 0.0, True)
    if len(cv.entropies) != config.K:
        return None
    return cv
