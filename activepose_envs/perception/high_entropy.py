"""Moved: the high-entropy placements live in :mod:`activepose_envs.placement.high_entropy`."""

from ..placement.high_entropy import HiddenFeaturePlacement, HighEntropyPlacement  # noqa: F401
