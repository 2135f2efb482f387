"""One tracking episode with the shipped diffusion-policy checkpoint (used by ``make demo``)."""

from __future__ import annotations

import os
from typing import Any

from activepose_envs.envs.tracking import SCENARIO_ENV_IDS


def run_tracking_demo(scenario: str = "linear", object: str = "flange", seed: int = 0,
                      checkpoint: str | os.PathLike | None = None, verbose: bool = True) -> dict[str, Any]:
    """Run one ``ActivePose/Track*-v0`` episode with :class:`DiffusionTracker` and report it.

    Returns ``{"scenario", "object", "seed", "success", "steps", "cause", "policy_calls",
    "ms_per_call", "checkpoint"}``; ``cause`` is ``""``, ``"left_fov"`` or ``"invalid>10"``.
    With ``verbose`` the outcome is printed in one line.
    """
    import gymnasium as gym

    import activepose_envs  # noqa: F401

    from .base import run_episode
    from .diffusion import DEFAULT_CHECKPOINT, DiffusionTracker

    if scenario not in SCENARIO_ENV_IDS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIO_ENV_IDS)}")
    ckpt = checkpoint or DEFAULT_CHECKPOINT
    tracker = DiffusionTracker(ckpt, seed=seed)
    env = gym.make(SCENARIO_ENV_IDS[scenario], object=object)
    calls0 = tracker.n_calls
    try:
        res = run_episode(env, tracker, seed)
    finally:
        env.close()
    out = {"scenario": scenario, "object": object, "seed": seed, "success": res.success, "steps": res.steps,
           "cause": res.cause, "policy_calls": tracker.n_calls - calls0,
           "ms_per_call": 1e3 * res.policy_s / max(tracker.n_calls - calls0, 1),
           "checkpoint": str(ckpt)}
    if verbose:
        print(f"tracking ({scenario}, {object}, seed {seed}) with the diffusion tracker: "
              f"{'SUCCESS' if res.success else 'pose-loss (' + out['cause'] + ')'} after {res.steps} steps, "
              f"{out['policy_calls']} policy calls, {out['ms_per_call']:.0f} ms per call", flush=True)
    return out


__all__ = ["run_tracking_demo"]
