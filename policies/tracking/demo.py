"""One tracking episode with the shipped diffusion-policy checkpoint (used by ``make demo``)."""

from __future__ import annotations

import os
import time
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

    from .diffusion import DEFAULT_CHECKPOINT, DiffusionTracker

    if scenario not in SCENARIO_ENV_IDS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIO_ENV_IDS)}")
    ckpt = checkpoint or DEFAULT_CHECKPOINT
    tracker = DiffusionTracker(ckpt, seed=seed)
    env = gym.make(SCENARIO_ENV_IDS[scenario], object=object)
    try:
        obs, info = env.reset(seed=seed)
        tracker.reset(obs, info)
        steps, policy_s = 0, 0.0
        while True:
            t0 = time.perf_counter()
            action = tracker.act(obs)
            policy_s += time.perf_counter() - t0
            obs, _, term, trunc, info = env.step(action)
            steps += 1
            if term or trunc:
                break
    finally:
        env.close()
    success = bool(info["is_success"])
    out = {"scenario": scenario, "object": object, "seed": seed, "success": success, "steps": steps,
           "cause": "" if success else ("left_fov" if not info["in_fov"] else "invalid>10"),
           "policy_calls": tracker.n_calls, "ms_per_call": 1e3 * policy_s / max(tracker.n_calls, 1),
           "checkpoint": str(ckpt)}
    if verbose:
        print(f"tracking ({scenario}, {object}, seed {seed}) with the diffusion tracker: "
              f"{'SUCCESS' if success else 'pose-loss (' + out['cause'] + ')'} after {steps} steps, "
              f"{out['policy_calls']} policy calls, {out['ms_per_call']:.0f} ms per call", flush=True)
    return out


__all__ = ["run_tracking_demo"]
