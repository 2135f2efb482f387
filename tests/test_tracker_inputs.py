"""The tracker sees what a real robot has: its own flange pose and the part's *estimated* pose
(held while the estimate is invalid), never the true pose or the manipulation arm's plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig, TrackingEnv
from activepose_envs.geometry import vec9_to_pose
from policies.teleop.dataset import features

PUBLIC_INPUTS = {"observation.state", "observation.environment_state", "observation.images.wrist"}


class _Recording(dict):
    """An observation that records which keys a policy reads."""

    def __init__(self, *a):
        super().__init__(*a)
        self.read: set[str] = set()

    def __getitem__(self, k):
        self.read.add(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        self.read.add(k)
        return super().get(k, default)


def test_the_recorded_demonstrations_hold_only_the_robots_own_signals():
    feats = features((224, 224))
    inputs = {k for k in feats if k.startswith("observation.")}
    assert inputs <= PUBLIC_INPUTS, f"privileged inputs in the dataset: {inputs - PUBLIC_INPUTS}"
    assert feats["observation.environment_state"]["names"][-1] == "valid"


def test_the_shipped_tracker_takes_the_flange_pose_and_the_estimated_part_pose_only():
    from policies.tracking.diffusion import DEFAULT_CHECKPOINT

    cfg = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())
    assert set(cfg["input_features"]) <= PUBLIC_INPUTS - {"observation.images.wrist"}


def test_the_tracker_reads_only_agent_pos_and_environment_state():
    pytest.importorskip("lerobot")
    from policies.tracking.diffusion import DiffusionTracker

    env = TrackingEnv(scenario="linear", object="flange", config=TrackingConfig(n_steps=12))
    tracker = DiffusionTracker(seed=0)
    obs, info = env.reset(seed=3)
    rec = _Recording(obs)
    tracker.reset(rec, info)
    for _ in range(6):
        rec = _Recording(obs)
        obs, *_ = env.step(tracker.act(rec))
        assert rec.read <= {"agent_pos", "environment_state"}, rec.read
    assert not any(v is env or v is env.unwrapped for v in vars(tracker).values())


def test_the_environment_state_is_the_estimate_not_the_truth():
    env = TrackingEnv(scenario="occlusion", object="flange", config=TrackingConfig(n_steps=200))
    obs, info = env.reset(seed=1)
    T_est = vec9_to_pose(obs["environment_state"][:9])
    T_true = info["privileged"]["T_base_obj"]
    assert not np.allclose(T_est, T_true, atol=1e-6), "the fast tracker adds its calibrated noise"
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.02
    # while the estimate is invalid the last valid one is held, whatever the truth does
    held = 0
    last = obs["environment_state"].copy()
    for _ in range(200):
        obs, _, term, trunc, info = env.step(obs["agent_pos"])  # the camera holds still; the part moves on
        if obs["environment_state"][9] < 0.5:
            np.testing.assert_array_equal(obs["environment_state"][:9], last[:9])
            held += 1
        else:
            last = obs["environment_state"].copy()
        if term or trunc:
            break
    assert held > 0, "no invalid frame happened: choose a seed where the part is lost for a while"
