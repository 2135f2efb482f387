"""``lerobot-eval --env.type=activepose`` end to end: the shipped checkpoint, its videos, its success rate.

Runs the real console command (as documented in the README) on a few short episodes and checks
what it writes to ``eval_info.json``: every listed video exists and is a decodable mp4 of the
world camera with one frame per control step, and the reported success rates agree with the
per-episode records.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

av = pytest.importorskip("av")
pytest.importorskip("lerobot")

REPO = pathlib.Path(__file__).resolve().parents[1]
from policies.tracking.diffusion import DEFAULT_CHECKPOINT as CHECKPOINT  # noqa: E402  (the shipped checkpoint)
LEROBOT_EVAL = pathlib.Path(sys.executable).parent / "lerobot-eval"
N_EPISODES = 3
EPISODE_LENGTH = 50  # control steps (5 s at 10 Hz): the shipped tracker keeps some linear motions this fast, not all


@pytest.fixture(scope="module")
def eval_run(tmp_path_factory) -> tuple[pathlib.Path, dict]:
    if not LEROBOT_EVAL.exists():
        pytest.skip(f"{LEROBOT_EVAL} is not installed")
    out = tmp_path_factory.mktemp("lerobot_eval") / "eval"
    cmd = [str(LEROBOT_EVAL), "--env.discover_packages_path=policies.lerobot_env", "--env.type=activepose",
           "--env.task=TrackLinear-v0", f"--env.episode_length={EPISODE_LENGTH}", f"--policy.path={CHECKPOINT}",
           "--policy.device=cpu", f"--eval.n_episodes={N_EPISODES}", "--eval.batch_size=1",
           f"--output_dir={out}"]
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    log = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, f"lerobot-eval failed ({proc.returncode}):\n{log}"
    info_path = out / "eval_info.json"
    assert info_path.is_file(), f"lerobot-eval wrote no {info_path}:\n{log}"
    return out, json.loads(info_path.read_text())


def _episodes(info: dict) -> dict:
    (task,) = info["per_task"]
    assert task["task_group"] == "activepose"
    return task["metrics"]


def test_reported_success_rate_matches_the_per_episode_records(eval_run):
    _, info = eval_run
    m = _episodes(info)
    successes, sum_rewards = m["successes"], m["sum_rewards"]
    assert len(successes) == len(sum_rewards) == N_EPISODES
    assert all(isinstance(s, bool) for s in successes)
    expected = 100.0 * sum(successes) / N_EPISODES
    for agg in (info["overall"], info["per_group"]["activepose"]):
        assert agg["n_episodes"] == N_EPISODES
        assert agg["pc_success"] == pytest.approx(expected)
        assert agg["avg_sum_reward"] == pytest.approx(np.mean(sum_rewards))
    # The env's reward is 1 for every control step the part stays tracked and 0 on the step it is
    # lost (which ends the episode); success = all EPISODE_LENGTH steps tracked. So a success has
    # the full reward and a failure less.
    for ok, reward in zip(successes, sum_rewards):
        assert (reward == EPISODE_LENGTH) == ok, (successes, sum_rewards)
        assert 0 <= reward <= EPISODE_LENGTH
    assert m["max_rewards"] == [1.0] * N_EPISODES  # the part is in view at the start of every episode


def test_every_listed_video_is_a_decodable_mp4_with_one_frame_per_step(eval_run):
    out, info = eval_run
    m = _episodes(info)
    paths = m["video_paths"]
    assert len(paths) == min(N_EPISODES, 10)  # lerobot-eval renders the first 10 episodes
    assert info["overall"]["video_paths"] == paths == info["per_group"]["activepose"]["video_paths"]
    for i, (path, ok, reward) in enumerate(zip(paths, m["successes"], m["sum_rewards"])):
        p = pathlib.Path(path)
        assert p == out / "videos" / "activepose_0" / f"eval_episode_{i}.mp4"
        assert p.is_file() and p.stat().st_size > 0, f"{p} is listed in eval_info.json but missing or empty"
        with av.open(str(p)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name == "h264" and stream.average_rate == 10  # libx264 at the env's render_fps
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        # One frame per control step (the reset frame, then each step's but the last): a success runs
        # all EPISODE_LENGTH steps; a failure ends on the step that lost the part, the only one with reward 0.
        steps = EPISODE_LENGTH if ok else int(reward) + 1
        assert len(frames) == steps, (p, len(frames), ok, reward)
        assert frames[0].shape == (480, 640, 3)  # the fixed world camera
        moved = np.abs(frames[0].astype(np.int16) - frames[-1].astype(np.int16)).mean()
        assert moved > 2.0, f"{p}: first and last frames are the same image (mean |diff| {moved:.2f})"


def test_every_sub_environment_has_what_lerobot_eval_asks_of_it():
    """``task`` / ``task_description`` (a missing one stops --eval.batch_size > 1 workers), the
    episode length, and an rgb_array render (the videos)."""
    import warnings

    from lerobot.envs.utils import check_env_attributes_and_types

    from policies.lerobot_env import ActivePoseTrackingEnv

    cfg = ActivePoseTrackingEnv(task="TrackCircular-v0", object="peg", episode_length=20)
    vec = cfg.create_envs(n_envs=2, use_async_envs=False)["activepose"][0]
    try:
        assert tuple(vec.call("task")) == ("TrackCircular-v0",) * 2
        assert tuple(vec.call("task_description")) == (cfg.task_description,) * 2
        assert "peg" in cfg.task_description and "circle" in cfg.task_description
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env_attributes_and_types(vec)
        assert tuple(vec.call("_max_episode_steps")) == (20, 20)
        assert [e.unwrapped.config.n_steps for e in vec.envs] == [20, 20]  # the motion is planned over 20 steps
        vec.reset(seed=[0, 1])
        frames = vec.call("render")
        assert [f.shape for f in frames] == [(480, 640, 3)] * 2 and all(f.dtype == np.uint8 for f in frames)
    finally:
        vec.close()
