"""``placement="high_entropy"``: start the episode at a precomputed ambiguous viewpoint.

Paper (Sec. V-A): the object is "deliberately positioned at a precomputed high-entropy
(ambiguous) viewpoint". Canonical views (:mod:`activepose_envs.perception.canonical`) are computed for each of the
part's most probable resting poses (those with probability >= ``min_prob``, at most
``max_rest_poses``), their (resting pose, direction) pairs are pooled, and the pairs whose
entropy is in the pool's top quartile (and at least ``min_entropy``) are the high-entropy
viewpoints. An episode draws one of them, puts the part in that resting pose at a random
position and yaw in the workspace, and starts the camera exactly at that direction (rotated
by the yaw) and the canonical standoff. Everything is drawn from the env's seed; the env
rejects draws the sensing arm cannot reach and draws again, so the first view is always a
reachable high-entropy view.

Both placements say what they are (:mod:`activepose_envs.resolvability`):

* ``high_entropy`` (``require="resolvable"``): an ambiguous first view of a configuration that
  *some* reachable view resolves -- the paper's premise, that moving the camera can help.
  Resting poses without any resolving direction (a bolt plate on its feature face) are left
  out, and a drawn position/yaw is kept only when the sensing arm reaches a resolving view.
* ``hidden_feature`` (:class:`HiddenFeaturePlacement`): an ambiguous first view of a
  configuration that *no set* of reachable views resolves (some twin is told apart from the
  pose by no reachable view: ``jointly`` in
  :func:`~activepose_envs.resolvability.configuration_resolvable`); an agent can only end right
  up to the part's symmetry, and should say that it is ambiguous. Configurations that only a set
  of views resolves (each ruling out some twins) are drawn by neither placement. A part every configuration of which is
  resolvable (no near-symmetry, e.g. an L-bracket) raises an error naming it.

``require=None`` is the unfiltered placement (PegInHole-v0's ``lying_high_entropy``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..geometry import axis_angle_to_matrix, make_pose
from ..objects import StablePoses
from ..perception.canonical import CanonicalConfig, CanonicalViews, canonical_views, estimator_digest
from .base import PlacementContext, PlacementSample


@dataclass(frozen=True)
class HighEntropyPlacement:
    quantile: float = 0.75
    min_entropy: float = 0.15
    max_rest_poses: int = 3
    min_prob: float = 0.05
    config: CanonicalConfig = CanonicalConfig()
    #: only resting poses in which the part's z axis lies within this many degrees of the table
    #: (:meth:`StablePoses.lying`; PegInHole-v0's ``"lying_high_entropy"``); None: any
    max_axis_tilt_deg: float | None = None
    #: "resolvable": only configurations some reachable view resolves; "hidden": only those no
    #: reachable view resolves; None: any (the env then need not judge resolvability)
    require: str | None = "resolvable"
    #: position/yaw draws tried per reset before another viewpoint is drawn
    max_draws: int = 20
    #: the canonical views and high-entropy pairs per part (:meth:`viewpoints`); not a setting
    _viewpoints: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def rest_indices(self, env: PlacementContext) -> list[int]:
        """The resting poses (indices into ``env.stable_poses``) the part may be placed in: the
        ``max_rest_poses`` most likely ones with probability >= ``min_prob`` (at least the first),
        among the lying ones if ``max_axis_tilt_deg`` is set (an error if there are none)."""
        stable: StablePoses = env.stable_poses
        if self.max_axis_tilt_deg is None and self.require is not None:
            probable = [i for i, p in enumerate(stable.probs) if p >= self.min_prob] or [0]
            if self.require == "resolvable":
                keep = [i for i in probable if env.rest_resolvability(i).any]
            else:
                keep = [i for i in probable if env.rest_resolvability(i).share < 1.0]
            if not keep:
                what = "any view resolves" if self.require == "resolvable" else "some view cannot resolve"
                raise RuntimeError(
                    f"{env.part.name!r} has no resting pose (probability >= {self.min_prob}) that {what}; "
                    f"placement={'high_entropy' if self.require == 'resolvable' else 'hidden_feature'!r} cannot "
                    "be drawn for it (see activepose_envs.resolvability); use placement='random'")
            return keep[: self.max_rest_poses]
        if self.max_axis_tilt_deg is None:
            n = sum(1 for p in stable.probs[: self.max_rest_poses] if p >= self.min_prob) or 1
            return list(range(n))
        lying = [i for i in stable.lying(self.max_axis_tilt_deg) if stable.probs[i] >= self.min_prob]
        if not lying:
            raise RuntimeError(f"{env.part.name!r} has no resting pose within {self.max_axis_tilt_deg} deg of lying "
                               f"with probability >= {self.min_prob}")
        return lying[: self.max_rest_poses]

    def viewpoints(self, env: PlacementContext) -> tuple[list[CanonicalViews], NDArray[np.int64]]:
        """The canonical views per resting pose and the ``(position in rest_indices, view index)``
        pairs that count as high-entropy (computed once per part and estimator)."""
        key = (env.part.content_hash, estimator_digest(env.estimator))
        if key in self._viewpoints:
            return self._viewpoints[key]
        views = [canonical_views(env.part, env.estimator, dataclasses.replace(self.config, stable_index=i))
                 for i in self.rest_indices(env)]
        H = np.concatenate([v.entropies for v in views])
        idx = np.array([(i, k) for i, v in enumerate(views) for k in range(len(v.entropies))], dtype=np.int64)
        thr = max(float(np.quantile(H, self.quantile)), self.min_entropy)
        chosen = idx[H >= thr]
        if len(chosen) == 0:  # no view reaches min_entropy: take the most ambiguous ones there are
            chosen = idx[H >= np.quantile(H, self.quantile)]
        self._viewpoints[key] = (views, chosen)
        return views, chosen

    def __call__(self, env: PlacementContext, rng: np.random.Generator) -> PlacementSample:
        views, chosen = self.viewpoints(env)
        rests = self.rest_indices(env)
        i, k = chosen[int(rng.integers(len(chosen)))]
        cv = views[int(i)]
        x0, x1, y0, y1 = env.workcell.config.workspace
        resolvable = None
        for _ in range(max(1, self.max_draws)):
            yaw = rng.uniform(-np.pi, np.pi)
            Rz = axis_angle_to_matrix([0, 0, 1], yaw)
            T = make_pose(Rz) @ cv.T_rest
            T[:3, 3] += [rng.uniform(x0, x1), rng.uniform(y0, y1), 0.0]
            if self.require is None:
                break
            # hidden_feature: not even a set of views (each ruling out some twins) may resolve it
            resolvable = env.configuration_resolvable(T, rests[int(i)], jointly=self.require == "hidden")
            if resolvable == (self.require == "resolvable"):
                break
        else:  # no position/yaw of this viewpoint fits: the env draws again (another viewpoint)
            return PlacementSample(T, Rz @ cv.directions[int(k)], cv.config.standoff, exact_view=True,
                                   expected_entropy=float(cv.entropies[int(k)]), rest_index=rests[int(i)],
                                   resolvable=None)
        return PlacementSample(T, Rz @ cv.directions[int(k)], cv.config.standoff, exact_view=True,
                               expected_entropy=float(cv.entropies[int(k)]), rest_index=rests[int(i)],
                               resolvable=resolvable)


@dataclass(frozen=True)
class HiddenFeaturePlacement(HighEntropyPlacement):
    """``placement="hidden_feature"``: an ambiguous first view of a configuration no reachable
    view resolves (module docstring)."""

    require: str | None = "hidden"


__all__ = ["HiddenFeaturePlacement", "HighEntropyPlacement"]
