"""What a placement returns (:class:`PlacementSample`) and what it may read (:class:`PlacementContext`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from ..objects import Part, StablePoses

if TYPE_CHECKING:
    from ..perception.protocol import PoseEstimator
    from ..resolvability import RestResolvability
    from ..workcell import Workcell


@dataclass
class PlacementSample:
    """Where the object starts (world frame) and the desired first camera view."""

    T_world_obj: NDArray[np.float64]
    view_direction: NDArray[np.float64]  # unit vector from the object to the camera (world)
    standoff: float
    #: True: the first view must be exactly this direction (else the env may perturb it
    #: to find a reachable one); False: any nearby reachable view will do.
    exact_view: bool = False
    #: the canonical entropy of the intended first view (high_entropy placement), if known
    expected_entropy: float | None = None
    #: which of the env's stable poses the part was put in (None: not a stable pose)
    rest_index: int | None = None
    #: the placement already judged the configuration: resolvable by some reachable view
    #: (:mod:`activepose_envs.resolvability`) or not; None: not judged
    resolvable: bool | None = None


class PlacementContext(Protocol):
    """What a placement may read of the env it places the part in
    (:class:`~activepose_envs.envs.estimation.EstimationEnv` provides all of it)."""

    part: Part
    stable_poses: StablePoses
    workcell: Workcell  # its ``config.workspace`` (x0, x1, y0, y1) bounds the position

    @property
    def estimator(self) -> PoseEstimator: ...

    def rest_resolvability(self, rest_index: int) -> RestResolvability: ...

    def configuration_resolvable(self, T_world_obj: NDArray, rest_index: int, jointly: bool = False) -> bool: ...


class Placement(Protocol):
    """Draws where the part starts and the first view, from ``rng`` (the env's seeded generator)."""

    def __call__(self, env: PlacementContext, rng: np.random.Generator) -> PlacementSample: ...


__all__ = ["Placement", "PlacementContext", "PlacementSample"]
