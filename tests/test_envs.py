"""Every registered ActivePose id through the Gymnasium contract a user relies on.

For each id in :data:`activepose_envs.ENV_IDS`: Gymnasium's ``check_env`` (spaces, reset/step
signatures, seeding, render), the same seed giving the same episode (observations, rewards and
flags over a few steps of seeded actions), a pickled env playing the same episode, and every
render mode the env declares returning what Gymnasium says it must.
"""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import activepose_envs
from activepose_envs.envs.tracking import TrackingConfig

IDS = sorted(activepose_envs.ENV_IDS)
STEPS = 3


def _kwargs(env_id: str) -> dict:
    """Small settings that keep each env's behaviour but make the checks quick."""
    if "/Track" in env_id:
        return {"config": TrackingConfig(n_steps=30)}
    return {"image_size": (320, 240)}


def _make(env_id: str, **kw) -> gym.Env:
    return gym.make(env_id, **_kwargs(env_id), **kw)


def _assert_same(a, b, where: str = "obs") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}[{k!r}]")
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where)


def _rollout(env: gym.Env, seed: int) -> list:
    """Observations, rewards and flags of ``STEPS`` steps of seeded random actions."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(STEPS):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        out.append((obs, float(reward), bool(terminated), bool(truncated)))
        if terminated or truncated:
            break
    return out


def _assert_same_rollout(a: list, b: list) -> None:
    assert len(a) == len(b)
    _assert_same(a[0], b[0], "reset obs")
    for i, (x, y) in enumerate(zip(a[1:], b[1:]), 1):
        _assert_same(x[0], y[0], f"step {i} obs")
        assert x[1:] == y[1:], f"step {i}: reward/terminated/truncated differ"


@pytest.mark.parametrize("env_id", IDS)
def test_check_env(env_id):
    env = _make(env_id, render_mode="rgb_array")
    try:
        check_env(env.unwrapped, skip_render_check=False)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_episode_also_after_pickling(env_id):
    """Same seed, same episode; a pickled env (what vector envs and Ray workers receive) is
    the same env: reset with that seed, it plays the same episode."""
    env = _make(env_id)
    try:
        env.reset(seed=3)
        env.step(env.action_space.sample())  # pickled mid-episode
        clone = pickle.loads(pickle.dumps(env))
        try:
            first = _rollout(env, seed=7)
            _assert_same_rollout(first, _rollout(env, seed=7))
            _assert_same_rollout(first, _rollout(clone, seed=7))
        finally:
            clone.close()
    finally:
        env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_every_render_mode(env_id):
    probe = _make(env_id)
    modes = probe.unwrapped.metadata["render_modes"]
    probe.close()
    assert modes, f"{env_id} declares no render mode"
    for mode in modes:
        env = _make(env_id, render_mode=mode)
        try:
            env.reset(seed=0)
            frame = env.render()
            if mode == "rgb_array":
                assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
                assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
            elif mode == "depth_array":
                assert isinstance(frame, np.ndarray) and frame.ndim == 2 and np.isfinite(frame).all()
                assert frame.max() > 0
            else:
                pytest.fail(f"{env_id} declares render mode {mode!r}, which this test does not know")
        finally:
            env.close()
