"""Contact queries on ``mjData`` as array operations.

A scene with both Pandas on the table has some 50 active contacts in every physics step (the
fingers, the part on the table, the arms' self-contacts MuJoCo keeps). Looping over
``data.contact[i]`` in Python costs more than the ``mj_step`` that made them, so the
trajectory follower, the IK's feasibility check and the path checks select contacts with
boolean masks over geom ids instead (:func:`geom_mask`, :func:`contact_arrays`).
"""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np
from numpy.typing import NDArray


def geom_mask(model: mujoco.MjModel, geoms: Iterable[int]) -> NDArray[np.bool_]:
    """A boolean mask over the model's geom ids (``True`` at ``geoms``), one slot longer than
    ``ngeom`` so that the id -1 (a contact that involves no geom, e.g. a flex) reads ``False``."""
    mask = np.zeros(model.ngeom + 1, dtype=bool)
    ids = np.fromiter((int(g) for g in geoms), dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= model.ngeom):
        raise ValueError(f"geom ids must lie in [0, {model.ngeom}), got {sorted(set(ids.tolist()))}")
    mask[ids] = True
    return mask


def contact_arrays(data: mujoco.MjData) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``(geom1, geom2, dist)`` of the active contacts in ``data`` (arrays of length ``ncon``)."""
    c = data.contact
    return np.asarray(c.geom1, dtype=np.int64), np.asarray(c.geom2, dtype=np.int64), np.asarray(c.dist)


__all__ = ["contact_arrays", "geom_mask"]
