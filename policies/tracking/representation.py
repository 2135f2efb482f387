"""Flange-relative action and observation representation of the learned tracker.

The recorded demonstrations store what the env speaks: ``observation.state`` = the sensing
flange pose ``bTe`` and ``observation.environment_state`` = the tracked part pose ``bTo`` +
validity, both in the sensing-arm base frame, and ``action`` = the commanded flange target
``bTe*``, all ``[x, y, z, r6d]``. Regressing absolute base-frame targets asks a diffusion
model for millimetre precision over a ~1 m workspace range (MIN_MAX-normalised), and a
short CPU training run does not get there: after 10 epochs its first predicted pose was 2-7
cm and 2-8 deg off the expert's (where the expert itself moves <= 3.5 cm per step), and it
lost the part within 5-60 steps. The *relative* representation (as in UMI's relative
trajectories) is what the model is trained on instead:

* ``action`` = ``bTe(t)^-1 bTe*(t)``: the target in the current flange frame (per-step
  delta, <= 3.5 cm and 0.2 rad for the expert), ``[x, y, z, r6d]``;
* ``observation.environment_state`` (19) = ``[bTo (9), valid, eTo (9)]``: the base-frame
  part pose and validity as recorded, plus the same part pose in the flange frame ``eTo =
  bTe^-1 bTo`` -- the geometry the camera must keep, so the network need not learn the
  SE(3) inverse from absolute inputs;
* ``observation.state`` = ``bTe`` (unchanged).

The policy is still conditioned on the last H frames of both poses in the base frame and
predicts K future flange poses: they are the composition ``bTe(t) d_t d_{t+1} ...`` of the
predicted deltas (each delta is relative to the flange pose the previous target reached).
:func:`relative_dataset` converts a recorded (state-only) dataset; the tracker, the
``lerobot-eval`` env and the training script use the same functions.
"""

from __future__ import annotations

import pathlib
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from activepose_envs.geometry import invert, pose_to_vec9, vec9_to_pose

#: ``observation.environment_state`` width of each representation.
ENV_DIM_ABSOLUTE = 10
ENV_DIM_RELATIVE = 19

POSE_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21"]


def relative_env_state(agent_pos: ArrayLike, environment_state: ArrayLike) -> NDArray[np.float64]:
    """``[bTo, valid]`` (10,) + flange pose ``bTe`` (9,) -> ``[bTo, valid, eTo]`` (19,) (batched over leading dims)."""
    e = np.asarray(environment_state, dtype=float)
    s = np.asarray(agent_pos, dtype=float)
    if e.shape[-1] != ENV_DIM_ABSOLUTE or s.shape[-1] != 9 or e.shape[:-1] != s.shape[:-1]:
        raise ValueError(f"need agent_pos (..., 9) and environment_state (..., 10), got {s.shape} and {e.shape}")
    eTo = invert(vec9_to_pose(s)) @ vec9_to_pose(e[..., :9])
    return np.concatenate([e, pose_to_vec9(eTo)], axis=-1)


def relative_action(agent_pos: ArrayLike, target: ArrayLike) -> NDArray[np.float64]:
    """Absolute flange target ``bTe*`` -> the delta ``bTe^-1 bTe*`` (both ``[x, y, z, r6d]``, batched)."""
    return pose_to_vec9(invert(vec9_to_pose(agent_pos)) @ vec9_to_pose(target))


def compose_deltas(T_current: ArrayLike, deltas: ArrayLike) -> NDArray[np.float64]:
    """Future flange poses ``(K, 9)`` from the current pose (4x4) and K predicted deltas ``(K, 9)``.

    Each delta's rotation is projected onto SO(3) (a network's raw R6D is not exactly orthonormal).
    """
    d = np.asarray(deltas, dtype=float)
    if d.ndim != 2 or d.shape[1] != 9:
        raise ValueError(f"deltas must have shape (K, 9), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("predicted deltas contain NaN or inf")
    T = np.asarray(T_current, dtype=float)
    out = []
    for D in vec9_to_pose(d):
        T = T @ D
        out.append(pose_to_vec9(T))
    return np.stack(out)


def absolute_target(agent_pos: ArrayLike, delta: ArrayLike) -> NDArray[np.float64]:
    """One delta action -> the absolute flange target ``bTe d`` (9,) (for env-side execution)."""
    return pose_to_vec9(vec9_to_pose(agent_pos) @ vec9_to_pose(delta))


class RelativeTrackingWrapper(gym.Wrapper):
    """Gymnasium wrapper of a tracking env (``ActivePose/Track*-v0``) in the relative representation.

    Observations gain the 19-wide ``environment_state`` (``[bTo, valid, eTo]``); an action is a
    flange-frame delta ``[x, y, z, r6d]`` (its R6D projected onto SO(3)), executed as the
    absolute target ``bTe d``. What ``lerobot-eval`` runs a relative checkpoint in
    (:class:`policies.lerobot_env.ActivePoseTrackingEnv`).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        obs_spaces = dict(env.observation_space.spaces)
        obs_spaces["environment_state"] = spaces.Box(-np.inf, np.inf, (ENV_DIM_RELATIVE,), np.float64)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-np.inf, np.inf, (9,), np.float64)
        self._agent_pos: NDArray | None = None

    def _obs(self, obs: dict) -> dict:
        obs = dict(obs)
        self._agent_pos = np.asarray(obs["agent_pos"], dtype=float).copy()
        obs["environment_state"] = relative_env_state(obs["agent_pos"], obs["environment_state"])
        return obs

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._obs(obs), info

    def step(self, action):
        if self._agent_pos is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (9,) or not np.all(np.isfinite(a)):
            raise ValueError(f"a relative tracking action is a finite flange-frame delta [x, y, z, r6d] (9,), "
                             f"got shape {a.shape}: {a}")
        obs, r, term, trunc, info = self.env.step(absolute_target(self._agent_pos, a))
        return self._obs(obs), r, term, trunc, info


def relative_dataset(src_root: str | pathlib.Path, dst_root: str | pathlib.Path,
                     dst_repo_id: str = "local/activepose_tracking_relative",
                     src_repo_id: str = "local/activepose_tracking_state") -> dict[str, Any]:
    """Write the relative-representation copy of a state-only tracking dataset.

    Reads ``src_root`` (features ``observation.state`` (9), ``observation.environment_state``
    (10), ``action`` (9), e.g. the ``lerobot-edit-dataset remove_feature`` copy of the
    recorded demonstrations) and writes a new LeRobotDataset at ``dst_root`` with the same
    episodes, frames, fps and tasks, ``observation.environment_state`` (19) and the delta
    ``action`` (see the module docstring). Refuses to overwrite ``dst_root``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src_root, dst_root = pathlib.Path(src_root), pathlib.Path(dst_root)
    if dst_root.exists():
        raise FileExistsError(f"{dst_root} exists; remove it or choose another --dst")
    src = LeRobotDataset(src_repo_id, root=src_root)
    feats = src.meta.features
    for key, dim in (("observation.state", 9), ("observation.environment_state", ENV_DIM_ABSOLUTE), ("action", 9)):
        if key not in feats or tuple(feats[key]["shape"]) != (dim,):
            raise ValueError(f"{src_root}: expected feature {key!r} of shape ({dim},) (a state-only tracking "
                             f"dataset), found {feats.get(key, {}).get('shape')}")
    if any(f.get("dtype") in ("video", "image") for f in feats.values()):
        raise ValueError(f"{src_root} has image features; convert its state-only copy (lerobot-edit-dataset "
                         "--operation.type remove_feature --operation.feature_names \"['observation.images.wrist']\")")
    out_feats = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": POSE_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_DIM_RELATIVE,),
                                          "names": POSE_NAMES + ["valid"] + [f"e_{n}" for n in POSE_NAMES]},
        "action": {"dtype": "float32", "shape": (9,), "names": [f"d_{n}" for n in POSE_NAMES]},
    }
    dst = LeRobotDataset.create(dst_repo_id, fps=src.fps, features=out_feats, root=dst_root, use_videos=False)
    hf = src.hf_dataset.with_format("numpy")
    ep_index = np.asarray(hf["episode_index"])
    S = np.asarray(hf["observation.state"], dtype=float)
    E = np.asarray(hf["observation.environment_state"], dtype=float)
    A = np.asarray(hf["action"], dtype=float)
    task_index = np.asarray(hf["task_index"])
    tasks = src.meta.tasks
    task_of = {int(i): str(name) for name, i in zip(tasks.index, tasks["task_index"])}
    E_rel = relative_env_state(S, E)
    A_rel = relative_action(S, A)
    n_ep = 0
    for ep in np.unique(ep_index):
        rows = np.flatnonzero(ep_index == ep)
        for r in rows:
            dst.add_frame({"observation.state": S[r].astype(np.float32),
                           "observation.environment_state": E_rel[r].astype(np.float32),
                           "action": A_rel[r].astype(np.float32), "task": task_of[int(task_index[r])]})
        dst.save_episode()
        n_ep += 1
    dst.finalize()
    return {"episodes": n_ep, "frames": int(len(S)), "root": str(dst_root),
            "max_delta_m": float(np.linalg.norm(A_rel[:, :3], axis=1).max())}


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Write the relative-representation copy of a state-only tracking dataset.")
    ap.add_argument("--src", default="data/activepose_tracking_state")
    ap.add_argument("--src-repo-id", default="local/activepose_tracking_state")
    ap.add_argument("--dst", default="data/activepose_tracking_relative")
    ap.add_argument("--dst-repo-id", default="local/activepose_tracking_relative")
    a = ap.parse_args(argv)
    print(relative_dataset(a.src, a.dst, a.dst_repo_id, a.src_repo_id))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
