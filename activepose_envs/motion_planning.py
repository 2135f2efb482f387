"""Sampling-based joint-space motion planning: RRT-Connect with shortcut smoothing.

Where neither a straight joint path nor one through a fixed posture (e.g. home) is clear -- a
wrist camera left close beside the other arm, every direction but one blocked -- a route is
searched with RRT-Connect (Kuffner & LaValle, ICRA 2000): two trees grow from the start and
the goal through uniformly sampled joint configurations, each step a straight joint segment
checked by the caller's ``segment_free``, until they meet. The path found is then shortened by
random shortcuts (a straight segment between two of its waypoints replaces what lies between
when it is clear). Deterministic for a given ``rng`` state.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

SegmentFree = Callable[[NDArray[np.float64], NDArray[np.float64]], bool]


class _Tree:
    def __init__(self, root: NDArray[np.float64]):
        self.nodes = [root]
        self.parent = [-1]

    def nearest(self, q: NDArray[np.float64]) -> int:
        return int(np.argmin(np.linalg.norm(np.asarray(self.nodes) - q, axis=1)))

    def add(self, q: NDArray[np.float64], parent: int) -> int:
        self.nodes.append(q)
        self.parent.append(parent)
        return len(self.nodes) - 1

    def path_to_root(self, i: int) -> list[NDArray[np.float64]]:
        out = []
        while i >= 0:
            out.append(self.nodes[i])
            i = self.parent[i]
        return out


def rrt_connect(q_start: NDArray, q_goal: NDArray, segment_free: SegmentFree, lower: NDArray, upper: NDArray,
                rng: np.random.Generator, step: float = 0.3, max_samples: int = 600,
                shortcuts: int = 60, stats: dict | None = None) -> list[NDArray[np.float64]] | None:
    """A collision-free joint path ``[q_start, ..., q_goal]`` (each consecutive pair a segment
    ``segment_free`` accepts), or ``None`` when ``max_samples`` samples did not connect the two
    trees. ``step``: the longest joint-space extension (radians, Euclidean); ``lower``/``upper``:
    the joint limits samples are drawn within; ``shortcuts``: smoothing attempts on the result;
    ``stats``: receives ``"samples"``, the number drawn (a caller sharing one budget across
    searches subtracts it)."""
    q_start, q_goal = np.asarray(q_start, dtype=float), np.asarray(q_goal, dtype=float)
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if not (q_start.shape == q_goal.shape == lower.shape == upper.shape):
        raise ValueError("rrt_connect: start, goal and joint limits must have the same shape")
    if step <= 0 or max_samples < 1:
        raise ValueError(f"rrt_connect needs step > 0 and max_samples >= 1, got {step} and {max_samples}")
    if stats is not None:
        stats["samples"] = 0
    if segment_free(q_start, q_goal):
        return [q_start, q_goal]
    a, b = _Tree(q_start), _Tree(q_goal)
    for _ in range(max_samples):
        if stats is not None:
            stats["samples"] += 1
        q_rand = rng.uniform(lower, upper)
        i_new = _extend(a, q_rand, segment_free, step)
        if i_new is not None:
            j = _connect(b, a.nodes[i_new], segment_free, step)
            if j is not None:
                pa, pb = a.path_to_root(i_new)[::-1], b.path_to_root(j)
                path = pa + pb[1:]  # both end at the meeting configuration
                if a.nodes[0] is not q_start:
                    path = path[::-1]
                return shortcut(path, segment_free, rng, shortcuts)
        a, b = b, a
    return None


def _extend(tree: _Tree, q: NDArray, segment_free: SegmentFree, step: float) -> int | None:
    """One step of ``tree`` from its nearest node towards ``q``; the new node's index or ``None``."""
    i = tree.nearest(q)
    q_near = tree.nodes[i]
    d = q - q_near
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        return None
    q_new = q if n <= step else q_near + d * (step / n)
    if not segment_free(q_near, q_new):
        return None
    return tree.add(q_new, i)


def _connect(tree: _Tree, q: NDArray, segment_free: SegmentFree, step: float) -> int | None:
    """Extend ``tree`` towards ``q`` until it reaches it (its index) or is blocked (``None``)."""
    while True:
        i = _extend(tree, q, segment_free, step)
        if i is None:
            return None
        if np.linalg.norm(tree.nodes[i] - q) < 1e-9:
            return i


def shortcut(path: list[NDArray[np.float64]], segment_free: SegmentFree, rng: np.random.Generator,
             attempts: int = 60) -> list[NDArray[np.float64]]:
    """``path`` with random waypoints skipped wherever the straight segment that replaces them is clear."""
    path = list(path)
    for _ in range(attempts):
        if len(path) <= 2:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i >= 2 and segment_free(path[i], path[j]):
            path = path[: i + 1] + path[j:]
    return path


__all__ = ["rrt_connect", "shortcut"]
