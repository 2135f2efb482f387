"""The paper's baselines (Sec. V) as variants of the NBV loop of :mod:`~policies.estimation.agent`.

* **Fixed-View**: estimate once from the first view and stop.
* **Random-NBV**: if the first view is ambiguous (``p_amb >= tau``), move to one random
  IK-feasible candidate of G, estimate again and stop.
* **Entropy-NBV**: Alg. 1 with candidates ranked by the imagined entropy only (``lam = 1``).
* **VLM-NBV**: Alg. 1 ranked by the assessor's ``p_amb`` only (``lam = 0``); with the embedded
  assessor this is "assessor-only".

Every NBV variant starts a move only when the current view is judged ambiguous
(``p_amb >= tau``, Alg. 1's trigger), so the methods differ in *where* they look, not in
*whether*. The baselines run the paper's loop (``ActivePoseConfig.paper()``: no memory across
views, no posterior look-ahead) unless given another config.

``make_agent`` names: ``activepose`` (the default agent: episode posterior, posterior NBV,
posterior stop), ``activepose_paper`` (Alg. 1 exactly), the ablations ``activepose_memory``,
``activepose_posterior_nbv``, ``activepose_posterior_stop`` (Alg. 1 plus that one change),
``activepose_stopH`` (Alg. 1 stopping only when also H < 0.15), ``activepose_lam<x>``,
``activepose_no_orbit`` (the default agent without orbit evidence) and ``activepose_sum`` (its
views' scores summed).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from activepose_envs.perception.protocol import Observation, PoseEstimator

from policies.assessors.polar_cnn import PolarCNNConfig

from .agent import PAPER_SETTINGS, ActivePoseAgent, ActivePoseConfig, EpisodeTrace, NBVAgent, ViewRecord
from .posterior import PosteriorConfig


class FixedViewAgent(NBVAgent):
    """Estimate once and stop (no assessor, no moves)."""

    name = "fixed_view"

    def __init__(self, part, estimator: PoseEstimator | None = None, config: ActivePoseConfig | None = None,
                 **kwargs: Any):
        config = config or ActivePoseConfig.paper()
        super().__init__(part, assessor=_NoAssessor(), estimator=estimator, config=config, max_moves=0, **kwargs)

    def _evaluate_current(self, obs: dict) -> ViewRecord:
        t0 = time.perf_counter()
        hyp = self.estimator.estimate(Observation.from_env(obs))
        T_cam = np.asarray(obs["camera_pose"], dtype=float)
        T = T_cam @ hyp.best if hyp.valid else None
        return ViewRecord(T_cam, T, float(hyp.entropy) if hyp.valid else 1.0, float("nan"),
                          "stop:fixed_view" if T is not None else "stop:no_estimate", hypotheses=hyp,
                          timings_ms={"estimate": (time.perf_counter() - t0) * 1e3})


class _NoAssessor:
    def assess(self, crops):  # pragma: no cover - Fixed-View never asks
        raise RuntimeError("Fixed-View does not assess ambiguity")


class RandomNBVAgent(NBVAgent):
    """On ambiguity, one random feasible candidate, a second estimate, stop."""

    name = "random_nbv"

    def __init__(self, part, assessor=None, estimator=None, config: ActivePoseConfig | None = None, **kw: Any):
        super().__init__(part, assessor, estimator, config or ActivePoseConfig.paper(), selection="random",
                         max_moves=1, **kw)


class EntropyNBVAgent(NBVAgent):
    """Alg. 1 ranked by imagined entropy only (``lam = 1``)."""

    name = "entropy_nbv"

    def __init__(self, part, assessor=None, estimator=None, config: ActivePoseConfig | None = None, **kw: Any):
        super().__init__(part, assessor, estimator, dataclasses.replace(config or ActivePoseConfig.paper(), lam=1.0),
                         **kw)


class AssessorNBVAgent(NBVAgent):
    """Alg. 1 ranked by ``p_amb`` only (``lam = 0``): the paper's VLM-NBV."""

    name = "assessor_nbv"

    def __init__(self, part, assessor=None, estimator=None, config: ActivePoseConfig | None = None, **kw: Any):
        super().__init__(part, assessor, estimator, dataclasses.replace(config or ActivePoseConfig.paper(), lam=0.0),
                         **kw)


#: Method name -> agent class (the benchmark's ``--methods`` names).
AGENTS: dict[str, type[NBVAgent]] = {
    "fixed_view": FixedViewAgent,
    "random_nbv": RandomNBVAgent,
    "entropy_nbv": EntropyNBVAgent,
    "assessor_nbv": AssessorNBVAgent,
    "activepose": ActivePoseAgent,
}


#: ActivePose ablations that run Alg. 1 unchanged with another embedded assessor: method ->
#: ``EmbeddedConfig`` fields (the estimation benchmark's Table III and the assembly's rows).
EMBEDDED_ASSESSOR_VARIANTS: dict[str, dict[str, Any]] = {
    "activepose_ex_canonical": {"exemplars": "canonical"}, "activepose_ex_random": {"exemplars": "random"},
    "activepose_cnn": {"cnn": PolarCNNConfig()}}


#: ActivePose variants: method -> the config built from the default / paper config.
ACTIVEPOSE_VARIANTS: dict[str, Any] = {
    "activepose": lambda c: c or ActivePoseConfig(),
    "activepose_paper": lambda c: ActivePoseConfig.paper() if c is None else dataclasses.replace(c, **PAPER_SETTINGS),
    "activepose_memory": lambda c: ActivePoseConfig.paper(memory=True),
    "activepose_posterior_nbv": lambda c: ActivePoseConfig.paper(posterior_nbv=True, lost_view_deg=15.0,
                                                                 max_occluded=0.5, check_path=True,
                                                                 redraw_unseen=2),
    "activepose_posterior_stop": lambda c: ActivePoseConfig.paper(posterior_stop=True),
    "activepose_cone": lambda c: dataclasses.replace(c or ActivePoseConfig(), candidate_sampling="cone"),
    "activepose_stopH": lambda c: dataclasses.replace(c or ActivePoseConfig.paper(), stop_entropy=0.15),
    "activepose_sum": lambda c: dataclasses.replace(c or ActivePoseConfig(), posterior=PosteriorConfig(combine="sum")),
    "activepose_no_orbit": lambda c: dataclasses.replace(c or ActivePoseConfig(), posterior=PosteriorConfig(orbit=False)),
}


def make_agent(method: str, part, assessor=None, estimator=None, config: ActivePoseConfig | None = None,
               **kwargs: Any) -> NBVAgent:
    """An agent by method name (module docstring); ``config`` replaces the method's default
    config (the paper's for the baselines, ``ActivePoseConfig()`` for ``activepose``)."""
    if method in ACTIVEPOSE_VARIANTS:
        return ActivePoseAgent(part, assessor, estimator, ACTIVEPOSE_VARIANTS[method](config), **kwargs)
    if method.startswith("activepose_lam"):
        lam = float(method[len("activepose_lam"):])
        return ActivePoseAgent(part, assessor, estimator, dataclasses.replace(config or ActivePoseConfig(), lam=lam),
                               **kwargs)
    if method not in AGENTS:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(set(AGENTS) | set(ACTIVEPOSE_VARIANTS))} "
                         "or 'activepose_lam<x>'")
    cls = AGENTS[method]
    if cls is FixedViewAgent:
        return cls(part, estimator=estimator, config=config, **kwargs)
    return cls(part, assessor, estimator, config, **kwargs)


__all__ = ["ACTIVEPOSE_VARIANTS", "AGENTS", "EMBEDDED_ASSESSOR_VARIANTS", "AssessorNBVAgent", "EntropyNBVAgent", "EpisodeTrace", "FixedViewAgent", "RandomNBVAgent",
           "make_agent"]
