"""Resample recorded tracking demonstrations to a multiple of their control rate.

    python -m policies.teleop.resample --src data/activepose_tracking_state --dst data/activepose_tracking_20hz
        [--factor 2] [--repo-id local/activepose_tracking] [--new-repo-id local/activepose_tracking_20hz]

**Why.** The paper's receding-horizon execution (Alg. 2) reaches the *last* of the ``K``
predicted poses after ``k_h`` control periods. If the horizon's poses are one control
period apart, as in a dataset recorded at the control rate, the camera then arrives
``K - k_h`` periods ahead of the timing the demonstrations show (measured: 50.6 % vs 72.8 %
with the first ``k_h`` poses at their own steps, ``benchmarks/results/tracking.md``). With
the horizon sampled at ``factor = K / k_h`` times the control rate (``K = 10``, ``k_h = 5``:
twice), its last ``k_h`` poses are those the demonstrations hold over the next ``k_h``
control periods, and the arc-length time-parameterisation from the current pose through
them reproduces the demonstrations' timing for steady motion. Train on the resampled
dataset with ``--policy.observation_stride=factor`` so that the policy still conditions on
``H`` frames one control period apart (what it sees at run time).

**How.** A state-only dataset (``observation.state``, ``observation.environment_state``,
``action``; drop the wrist video first with ``lerobot-edit-dataset ... remove_feature``) is
written anew at ``factor x fps`` with ``factor - 1`` frames between each pair of recorded
ones; an episode of ``N`` frames becomes ``factor (N - 1) + 1``. Frame ``j / factor`` of the
way from frame ``t`` to ``t + 1``:

* ``observation.state`` (the flange pose): interpolated (positions linearly, rotations along
  the geodesic).
* ``observation.environment_state`` (tracked part pose + validity): interpolated when both
  frames are valid; otherwise frame ``t``'s held pose with validity 0 (the env's own rule:
  the last valid pose is held while invalid).
* ``action`` (the flange target for the *next* frame, ``1 / factor`` control periods later
  at the new rate): the recorded targets are the flange's goal at the next control instant,
  so the new target is the recorded target path (the first frame's flange pose, then each
  recorded target) interpolated at that instant.

Task strings are kept per episode. The source is not modified.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import interpolate_pose, pose_to_vec9, vec9_to_pose

os.environ.setdefault("HF_HUB_OFFLINE", "1")

STATE, ENV, ACTION = "observation.state", "observation.environment_state", "action"


def _pose_path(poses: NDArray, factor: int) -> NDArray:
    """``(factor (N - 1) + 1, 9)``: the pose series ``(N, 9)`` with ``factor - 1`` poses between each pair."""
    T = vec9_to_pose(poses)
    out = [poses[0]]
    for a, b in zip(T[:-1], T[1:]):
        out.extend(pose_to_vec9(interpolate_pose(a, b, j / factor)) for j in range(1, factor))
        out.append(pose_to_vec9(b))
    return np.stack(out)


def resample_episode(state: NDArray, env: NDArray, action: NDArray, factor: int) -> dict[str, NDArray]:
    """One episode's columns ``(N, 9)``, ``(N, 10)``, ``(N, 9)`` at ``factor`` times the rate (see the module doc)."""
    state, env, action = (np.asarray(x, dtype=np.float64) for x in (state, env, action))
    N = len(state)
    if N < 2 or env.shape != (N, 10) or state.shape != (N, 9) or action.shape != (N, 9):
        raise ValueError(f"an episode needs >= 2 frames of (9,) states, (10,) environment states and (9,) actions, "
                         f"got {state.shape}, {env.shape}, {action.shape}")
    if factor < 1:
        raise ValueError(f"factor must be an integer >= 1, got {factor}")
    new_state = _pose_path(state, factor)
    # Environment state: interpolated between two valid frames; frame t's held pose, invalid, otherwise.
    new_env = np.hstack([_pose_path(env[:, :9], factor), np.repeat(env[:, 9], factor)[:len(new_state), None]])
    new_env[::factor] = env  # the recorded frames as recorded
    for t in np.flatnonzero((env[:-1, 9] <= 0.5) | (env[1:, 9] <= 0.5)):
        new_env[factor * t + 1:factor * (t + 1)] = np.r_[env[t, :9], 0.0]
    # Actions: the target path g(0) = flange at frame 0, g(t + 1) = action_t, sampled one new
    # period after each new frame: frame f (time f / factor) -> g(f / factor + 1 / factor).
    goal = _pose_path(np.vstack([state[:1], action]), factor)  # goal[f] = g(f / factor), f = 0..factor N
    new_action = goal[1:len(new_state) + 1]
    return {STATE: new_state.astype(np.float32), ENV: new_env.astype(np.float32), ACTION: new_action.astype(np.float32)}


def resample_dataset(src: str | os.PathLike, dst: str | os.PathLike, factor: int = 2,
                     repo_id: str = "local/activepose_tracking", new_repo_id: str | None = None) -> dict[str, int]:
    """Write ``dst``: the state-only LeRobotDataset at ``src`` at ``factor`` times its fps."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from .dataset import features

    src, dst = pathlib.Path(src), pathlib.Path(dst)
    if not isinstance(factor, (int, np.integer)) or factor < 2:
        raise ValueError(f"factor must be an integer >= 2 (1 would copy the dataset), got {factor!r}")
    if dst.exists() and any(dst.iterdir()):
        raise FileExistsError(f"{dst} exists and is not empty; choose a new folder (the source is never overwritten)")
    ds = LeRobotDataset(repo_id, root=src)
    feats = set(ds.meta.features)
    missing = {STATE, ENV, ACTION} - feats
    if missing:
        raise ValueError(f"{src} lacks {sorted(missing)}: it is not a tracking demonstration dataset")
    if any(ds.meta.features[k]["dtype"] in ("video", "image") for k in feats):
        raise ValueError(f"{src} has image features; resample a state-only copy (lerobot-edit-dataset "
                         "--operation.type remove_feature --operation.feature_names \"['observation.images.wrist']\")")
    hf = ds.hf_dataset.with_format("numpy")
    cols = {k: np.asarray(hf[k]) for k in (STATE, ENV, ACTION, "episode_index", "task_index")}
    tasks = {int(i): str(name) for name, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    out = LeRobotDataset.create(new_repo_id or repo_id, fps=int(ds.meta.fps) * int(factor),
                                features=features(None), root=dst,
                                robot_type=ds.meta.robot_type or "dual_panda_activepose", use_videos=False)
    frames = 0
    episodes = np.unique(cols["episode_index"])
    from activepose_envs.progress import progress_bar

    bar = progress_bar(len(episodes), f"resampling to {int(ds.meta.fps) * int(factor)} fps", unit="episode")
    try:
        for e in episodes:
            idx = np.where(cols["episode_index"] == e)[0]
            ep = resample_episode(cols[STATE][idx], cols[ENV][idx], cols[ACTION][idx], int(factor))
            task = tasks[int(cols["task_index"][idx[0]])]
            for f in range(len(ep[STATE])):
                out.add_frame({STATE: ep[STATE][f], ENV: ep[ENV][f], ACTION: ep[ACTION][f], "task": task})
            out.save_episode()
            frames += len(ep[STATE])
            bar.update(1)
    finally:
        bar.close()
        out.finalize()
    return {"episodes": int(len(episodes)), "frames": frames,
            "fps": int(ds.meta.fps) * int(factor)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", type=pathlib.Path, required=True, help="state-only tracking dataset root")
    ap.add_argument("--dst", type=pathlib.Path, required=True, help="new dataset root (must not exist or be empty)")
    ap.add_argument("--factor", type=int, default=2, help="new fps = factor x the source's (K / k_h for Alg. 2)")
    ap.add_argument("--repo-id", default="local/activepose_tracking")
    ap.add_argument("--new-repo-id", default=None, help="default: --repo-id")
    a = ap.parse_args(argv)
    from policies.media import configure_video_backend

    configure_video_backend()  # one line, not torchcodec's traceback, where FFmpeg's libraries are missing
    t0 = time.time()
    try:
        r = resample_dataset(a.src, a.dst, a.factor, a.repo_id, a.new_repo_id)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.dst}: {r['episodes']} episodes, {r['frames']} frames at {r['fps']} fps ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
