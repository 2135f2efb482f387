"""Object placement strategies for the estimation environment.

A placement decides where the object rests on the table and which first view the sensing
camera gets. ``random`` (paper: Random Placement) draws a stable resting pose of the part
(trimesh's quasi-static stable poses, weighted by their probability), a random yaw and a
random position in the workspace, then lets physics settle it; the first camera view looks
at the object from a random direction above the table at a random standoff.

``high_entropy`` (the default; :mod:`.high_entropy`) starts at an ambiguous canonical view of
a configuration some reachable view resolves, ``hidden_feature`` at one no view resolves. A new
strategy is any callable ``(env, rng) -> PlacementSample`` (:class:`Placement`); make it
available by name with :func:`register_placement`.
"""

from __future__ import annotations

from typing import Callable

from .base import Placement, PlacementContext, PlacementSample
from .high_entropy import HiddenFeaturePlacement, HighEntropyPlacement
from .random import RandomPlacement

_PLACEMENTS: dict[str, Callable[[], Placement]] = {"random": RandomPlacement, "high_entropy": HighEntropyPlacement,
                                                   "hidden_feature": HiddenFeaturePlacement}


def register_placement(name: str, factory: Callable[[], Placement]) -> None:
    """Make ``placement=name`` available to ``ActivePose/Estimation-v0``."""
    _PLACEMENTS[name] = factory


def available_placements() -> list[str]:
    """Every placement name ``make_placement`` accepts."""
    return sorted(_PLACEMENTS)


def make_placement(name: str) -> Placement:
    """Instantiate a registered placement strategy, with a clear error for unknown names."""
    if name not in _PLACEMENTS:
        raise ValueError(f"unknown placement {name!r}; available: {available_placements()}")
    return _PLACEMENTS[name]()


__all__ = ["HiddenFeaturePlacement", "HighEntropyPlacement", "Placement", "PlacementContext", "PlacementSample",
           "RandomPlacement", "available_placements", "make_placement", "register_placement"]
