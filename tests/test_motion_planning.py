"""RRT-Connect and shortcut smoothing (activepose_envs.motion_planning) on a joint space with a wall."""

import numpy as np
import pytest

from activepose_envs.motion_planning import rrt_connect, shortcut

LO, HI = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def wall_free(gap: bool):
    """Segments of the square that do not cross the wall x = 0 (except, with ``gap``, through
    the opening at y > 0.6), checked densely."""
    def free(a, b):
        for s in np.linspace(0.0, 1.0, 200):
            x, y = a + s * (b - a)
            if abs(x) < 0.05 and not (gap and y > 0.6):
                return False
        return True
    return free


def test_finds_a_clear_path_through_the_only_opening_and_replays_exactly():
    free = wall_free(gap=True)
    start, goal = np.array([-0.8, -0.8]), np.array([0.8, -0.8])
    assert not free(start, goal)
    path = rrt_connect(start, goal, free, LO, HI, np.random.default_rng(0), step=0.3)
    assert path is not None and np.allclose(path[0], start) and np.allclose(path[-1], goal)
    assert all(free(a, b) for a, b in zip(path[:-1], path[1:]))
    assert all(np.all(q >= LO) and np.all(q <= HI) for q in path)
    again = rrt_connect(start, goal, free, LO, HI, np.random.default_rng(0), step=0.3)
    assert len(again) == len(path) and all(np.array_equal(a, b) for a, b in zip(again, path))


def test_returns_none_when_no_path_exists_and_the_straight_path_when_clear():
    start, goal = np.array([-0.8, 0.0]), np.array([0.8, 0.0])
    stats: dict = {}
    assert rrt_connect(start, goal, wall_free(gap=False), LO, HI, np.random.default_rng(0), max_samples=200,
                       stats=stats) is None
    assert stats["samples"] == 200, "a failed search reports the samples it spent (a shared budget subtracts them)"
    path = rrt_connect(start, goal, lambda a, b: True, LO, HI, np.random.default_rng(0))
    assert len(path) == 2


def test_shortcut_keeps_the_ends_and_only_clear_segments():
    free = wall_free(gap=True)
    zigzag = [np.array([-0.8, -0.8]), np.array([-0.5, -0.2]), np.array([-0.7, 0.3]), np.array([-0.2, 0.8]),
              np.array([0.3, 0.8]), np.array([0.8, -0.8])]
    assert all(free(a, b) for a, b in zip(zigzag[:-1], zigzag[1:]))
    short = shortcut(zigzag, free, np.random.default_rng(0), attempts=100)
    assert np.array_equal(short[0], zigzag[0]) and np.array_equal(short[-1], zigzag[-1])
    assert len(short) < len(zigzag) and all(free(a, b) for a, b in zip(short[:-1], short[1:]))


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="same shape"):
        rrt_connect(np.zeros(2), np.zeros(3), lambda a, b: True, LO, HI, np.random.default_rng(0))
    with pytest.raises(ValueError, match="step"):
        rrt_connect(np.zeros(2), np.ones(2), lambda a, b: False, LO, HI, np.random.default_rng(0), step=0.0)
