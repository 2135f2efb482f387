"""The diffusion-policy tracker: receding-horizon tail execution, R6D, lerobot-train, shipped checkpoint."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9, rotation_angle, vec9_to_pose
from policies.tracking.diffusion import (DEFAULT_CHECKPOINT, DiffusionTracker, DiffusionTrackerConfig,
                                         receding_horizon_targets, tail_segment)

REPO = pathlib.Path(__file__).resolve().parents[1]


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-0.5, 0.5, 3))


def _horizon(rng: np.random.Generator, K: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A smooth horizon of K poses (xyz + R6D) moving away from a start pose."""
    T0 = _random_pose(rng)
    axis = rng.normal(size=3)
    poses = [T0 @ make_pose(axis_angle_to_matrix(axis, 0.05 * (k + 1)), [0.01 * (k + 1), 0.0, 0.0]) for k in range(K)]
    return T0, np.stack([pose_to_vec9(T) for T in poses])


def test_r6d_round_trips_and_projects_network_outputs_to_rotations():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = _random_pose(rng)
        np.testing.assert_allclose(vec9_to_pose(pose_to_vec9(T)), T, atol=1e-12)
    # A network's R6D output is not orthonormal: it must still decode to a rotation near the intended one.
    v = pose_to_vec9(T) + np.r_[np.zeros(3), rng.normal(0, 0.02, 6)]
    R = vec9_to_pose(v)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.degrees(rotation_angle(R.T @ T[:3, :3])) < 5.0


def test_tail_segment_is_the_last_k_h_poses():
    rng = np.random.default_rng(1)
    _, hz = _horizon(rng)
    np.testing.assert_array_equal(tail_segment(hz, 5), hz[5:])
    with pytest.raises(ValueError, match="executed_tail"):
        tail_segment(hz, 11)
    with pytest.raises(ValueError, match=r"\(K, 9\)"):
        tail_segment(hz[:, :6], 5)


def test_receding_horizon_executes_the_tail_from_the_current_pose():
    rng = np.random.default_rng(2)
    T0, hz = _horizon(rng)
    targets = receding_horizon_targets(T0, hz, 5)
    assert targets.shape == (5, 9)
    # It ends at the horizon's final pose bTe^{t+K} ...
    np.testing.assert_allclose(vec9_to_pose(targets[-1]), vec9_to_pose(hz[-1]), atol=1e-9)
    # ... and does not depend on the first K - k_h predicted poses (only the tail is executed).
    hz2 = hz.copy()
    hz2[:5] = pose_to_vec9(_random_pose(rng))
    np.testing.assert_allclose(receding_horizon_targets(T0, hz2, 5), targets, atol=1e-12)
    # The path starts from the current pose: the first step is a fraction of the way to the tail.
    d_first = np.linalg.norm(targets[0, :3] - T0[:3, 3])
    d_tail = np.linalg.norm(hz[5, :3] - T0[:3, 3])
    assert 0 < d_first < d_tail
    # Monotone progress along the path, every target a valid pose.
    dist_to_end = [np.linalg.norm(t[:3] - hz[-1, :3]) for t in targets]
    assert all(a > b for a, b in zip(dist_to_end[:-1], dist_to_end[1:]))
    for t in targets:
        R = vec9_to_pose(t)[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_config_rejects_a_tail_longer_than_the_horizon():
    with pytest.raises(ValueError, match="k_h"):
        DiffusionTrackerConfig(prediction_horizon=10, executed_tail=12)
    assert (DiffusionTrackerConfig().history, DiffusionTrackerConfig().prediction_horizon,
            DiffusionTrackerConfig().executed_tail) == (5, 10, 5)


def _env(scenario: str = "linear", n_steps: int | None = None):
    cfg = TrackingConfig(n_steps=n_steps) if n_steps else None
    return gym.make(f"ActivePose/Track{scenario.capitalize()}-v0", object="flange",
                    **({"config": cfg} if cfg else {}))


def test_lerobot_train_on_a_tiny_recorded_dataset_gives_a_checkpoint_that_acts(tmp_path):
    """scripts/train_tracker.sh (lerobot-train) for a few steps on a dataset recorded here."""
    from policies.teleop.dataset import DemoRecorder
    from policies.tracking import PoseServoPolicy

    root = tmp_path / "demos"
    rec = DemoRecorder(root, repo_id="local/tiny", image_size=None)  # state-only
    env = _env(n_steps=20)
    # Any teleoperator will do for a smoke run; Pose-Servo is the cheapest.
    rec.record_episode(env, PoseServoPolicy(), seed=0, task="track", keep_failed=True)
    rec.finalize()
    out = tmp_path / "train"
    envvars = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "LOG_FREQ": "1"}
    res = subprocess.run([str(REPO / "scripts" / "train_tracker.sh"), str(out), "2", str(root),
                          "--batch_size=4", "--num_workers=0"], cwd=REPO, env=envvars,
                         capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    tracker = DiffusionTracker(ckpt)
    obs, info = env.reset(seed=3)
    tracker.reset(obs, info)
    for _ in range(6):
        a = tracker.act(obs)
        assert a.shape == (9,) and np.all(np.isfinite(a))
        obs, *_ = env.step(a)
    assert tracker.n_calls == 3  # the default execution calls the model every 2 steps
    assert tracker.last_horizon.shape == (10, 9)
    # ... and LeRobot's evaluator runs it on our env (the README's lerobot-eval command)
    res = subprocess.run([str(REPO / ".venv" / "bin" / "lerobot-eval"), "--env.discover_packages_path=policies.lerobot_env",
                          "--env.type=activepose", "--env.task=TrackLinear-v0", f"--policy.path={ckpt}",
                          "--policy.device=cpu", "--eval.n_episodes=1", "--eval.batch_size=1",
                          f"--output_dir={tmp_path / 'eval'}"], cwd=REPO, env=envvars,
                         capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert metrics["overall"]["n_episodes"] == 1
    # INIT_FROM continues from that checkpoint (a DAgger round): with a negligible learning rate
    # the new weights are the old ones (a fresh start would be a new random draw).
    from safetensors.torch import load_file

    out2 = tmp_path / "finetune"
    res = subprocess.run([str(REPO / "scripts" / "train_tracker.sh"), str(out2), "1", str(root),
                          "--batch_size=4", "--num_workers=0", "--optimizer.lr=1e-12", "--seed=7"], cwd=REPO,
                         env={**envvars, "INIT_FROM": str(ckpt)}, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    before = load_file(ckpt / "model.safetensors")
    after = load_file(out2 / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert before.keys() == after.keys()
    assert max(float((before[k] - after[k]).abs().max()) for k in before) < 1e-6
    res = subprocess.run([str(REPO / "scripts" / "train_tracker.sh"), str(tmp_path / "bad"), "1", str(root)],
                         cwd=REPO, env={**envvars, "INIT_FROM": str(tmp_path)}, capture_output=True, text=True)
    assert res.returncode == 2 and "not a pretrained_model folder" in res.stderr


_NO_CKPT = pytest.mark.skipif(not (DEFAULT_CHECKPOINT / "model.safetensors").is_file(), reason="no shipped checkpoint")


@_NO_CKPT
def test_shipped_checkpoint_loads_and_acts_within_the_size_budget():
    ckpt_bytes = sum(f.stat().st_size for f in DEFAULT_CHECKPOINT.iterdir())
    assert ckpt_bytes <= 20 * 2**20
    tracker = DiffusionTracker()  # the shipped checkpoint
    env = _env()
    obs, info = env.reset(seed=0)
    tracker.reset(obs, info)
    for _ in range(5):
        a = tracker.act(obs)
        R = vec9_to_pose(a, strict=True)[:3, :3]  # the env accepts it: a valid pose
        assert np.linalg.det(R) == pytest.approx(1.0)
        obs, *_ = env.step(a)
    assert tracker.n_calls == 3  # the default replans every 2 steps: steps 0, 2 and 4


def test_n_samples_averages_horizons_denoised_in_one_batch():
    """``n_samples=4``: the horizon is the mean of the 4 horizons the model samples from the same
    noise (one batch), rotations re-orthonormalised; ``n_samples=1`` is a single sample."""
    import torch

    from activepose_envs.geometry import pose_to_vec9
    from policies.tracking.diffusion import ENV_KEY, STATE_KEY

    rng = np.random.default_rng(5)
    s = np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)).astype(np.float32)
    e = np.c_[np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)), np.ones(5)].astype(np.float32)
    avg = DiffusionTracker(config=DiffusionTrackerConfig(n_samples=4), seed=3)
    got = avg.predict_horizon(s, e)
    one = DiffusionTracker(config=DiffusionTrackerConfig(n_samples=1), seed=3)  # the same weights, one sample
    batch = one.preprocessor({STATE_KEY: torch.from_numpy(s)[None].expand(4, -1, -1),
                              ENV_KEY: torch.from_numpy(e)[None].expand(4, -1, -1)})
    obs = {STATE_KEY: batch[STATE_KEY], ENV_KEY: batch[ENV_KEY]}
    with torch.no_grad():
        g = torch.Generator().manual_seed(3)
        samples = one.policy.diffusion.sample_future(obs, generator=g).numpy().astype(np.float64)
    assert samples.std(axis=0)[:, :3].max() > 1e-4  # the 4 samples differ ...
    np.testing.assert_allclose(got[:, :3], samples.mean(axis=0)[:, :3], atol=1e-5)  # ... and are averaged
    for v in got:
        vec9_to_pose(v, strict=True)  # valid rotations
    assert one.predict_horizon(s, e).shape == (10, 9)
    with pytest.raises(ValueError, match="n_samples"):
        DiffusionTrackerConfig(n_samples=0)


@_NO_CKPT
def test_medoid_combination_executes_one_consistent_sample_never_an_outlier():
    """``combine="medoid"``: of the horizons sampled in one batch the tracker returns the one
    closest to all the others, unchanged (a real sample, not an average); an outlying horizon is
    never it."""
    import torch

    from policies.tracking.diffusion import ENV_KEY, STATE_KEY, medoid_costs

    # Three horizons near each other and one 0.2 m away: the middle of the three is the medoid.
    base = np.zeros((10, 9))
    near = [base + np.r_[dx, 0, 0, np.zeros(6)] for dx in (0.0, 0.01, 0.02)]
    outlier = base + np.r_[0.2, 0, 0, np.zeros(6)]
    costs = medoid_costs(np.stack(near + [outlier]))
    assert int(np.argmin(costs)) == 1 and int(np.argmax(costs)) == 3

    rng = np.random.default_rng(6)
    s = np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)).astype(np.float32)
    e = np.c_[np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)), np.ones(5)].astype(np.float32)
    med = DiffusionTracker(config=DiffusionTrackerConfig(n_samples=4, combine="medoid"), seed=7)
    got = med.predict_horizon(s, e)
    one = DiffusionTracker(seed=7)
    batch = one.preprocessor({STATE_KEY: torch.from_numpy(s)[None].expand(4, -1, -1),
                              ENV_KEY: torch.from_numpy(e)[None].expand(4, -1, -1)})
    with torch.no_grad():
        samples = one.policy.diffusion.sample_future({STATE_KEY: batch[STATE_KEY], ENV_KEY: batch[ENV_KEY]},
                                                     generator=torch.Generator().manual_seed(7))
    samples = samples.numpy().astype(np.float64)
    np.testing.assert_allclose(got, samples[int(np.argmin(medoid_costs(samples)))], atol=1e-6)
    with pytest.raises(ValueError, match="combine"):
        DiffusionTrackerConfig(combine="median")


@_NO_CKPT
def test_inference_steps_sets_the_ddim_steps_of_a_call():
    """``inference_steps`` overrides the checkpoint's DDIM step count (the scheduler runs that many
    steps per call; the default 8, ``None`` the checkpoint's 10); more than the training timesteps,
    or fewer than 1, is refused."""
    rng = np.random.default_rng(8)
    s = np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)).astype(np.float32)
    e = np.c_[np.tile(pose_to_vec9(_random_pose(rng)), (5, 1)), np.ones(5)].astype(np.float32)
    default = DiffusionTracker(seed=1)
    default.predict_horizon(s, e)
    assert len(default.policy.diffusion.noise_scheduler.timesteps) == DiffusionTrackerConfig().inference_steps == 8
    own = DiffusionTracker(config=DiffusionTrackerConfig(inference_steps=None), seed=1)
    own.predict_horizon(s, e)
    assert len(own.policy.diffusion.noise_scheduler.timesteps) == own.policy.config.num_inference_steps == 10
    fine = DiffusionTracker(config=DiffusionTrackerConfig(inference_steps=25), seed=1)
    fine.predict_horizon(s, e)
    assert len(fine.policy.diffusion.noise_scheduler.timesteps) == 25
    with pytest.raises(ValueError, match="training timesteps"):
        DiffusionTracker(config=DiffusionTrackerConfig(inference_steps=101))
    with pytest.raises(ValueError, match="inference_steps must be >= 1"):
        DiffusionTrackerConfig(inference_steps=0)


@_NO_CKPT
def test_prefix_execution_runs_the_first_k_h_poses_at_their_own_steps():
    """``execute="prefix"`` (Diffusion Policy's default, the ablation of the paper's tail): the
    targets of the next ``k_h`` steps are the predicted poses for those steps themselves (every
    ``observation_stride``-th: the shipped checkpoint's horizon is at twice the control rate), the
    model is called again after them; ``"tail"`` ends the same call at the horizon's last pose instead."""
    env = _env()
    obs, info = env.reset(seed=0)
    pre = DiffusionTracker(config=DiffusionTrackerConfig(execute="prefix", replan_every=None), seed=2)
    tail = DiffusionTracker(config=DiffusionTrackerConfig(execute="tail", replan_every=None), seed=2)
    pre.reset(obs, info)
    tail.reset(obs, info)
    acts = [pre.act(obs) for _ in range(5)]
    tail_acts = [tail.act(obs) for _ in range(5)]
    s = pre.observation_stride  # the shipped checkpoint predicts poses 1/s control period apart
    np.testing.assert_allclose(np.stack(acts), pre.last_horizon[s - 1::s][:5])
    np.testing.assert_allclose(tail.last_horizon, pre.last_horizon)  # same seed, same sample
    np.testing.assert_allclose(tail_acts[-1], tail.last_horizon[-1], atol=1e-9)
    assert pre.n_calls == 1
    pre.act(obs)
    assert pre.n_calls == 2
    with pytest.raises(ValueError, match="execute must be"):
        DiffusionTrackerConfig(execute="middle")


@_NO_CKPT
def test_replan_every_calls_the_model_sooner_from_the_current_pose():
    """``replan_every=1``: the model is called every control step and each action is the first
    target of the segment from the flange's pose at that step through the new horizon's tail;
    the default replans after all ``k_h`` (the paper's ``t <- t + k_h``)."""
    env = _env()
    obs, info = env.reset(seed=0)
    fast = DiffusionTracker(config=DiffusionTrackerConfig(execute="tail", replan_every=1), seed=4)
    fast.reset(obs, info)
    for step in range(3):
        a = fast.act(obs)
        assert fast.n_calls == step + 1
        first = receding_horizon_targets(vec9_to_pose(obs["agent_pos"]), fast.last_horizon, 5)[0]
        np.testing.assert_allclose(a, first, atol=1e-12)
        obs, *_ = env.step(a)
    paper = DiffusionTracker(config=DiffusionTrackerConfig.paper(), seed=4)
    paper.reset(obs, info)
    for _ in range(5):
        paper.act(obs)
    assert paper.n_calls == 1
    for bad in (0, 6):
        with pytest.raises(ValueError, match="replan_every"):
            DiffusionTrackerConfig(replan_every=bad)


def test_trial_tag_names_every_departure_from_the_papers_execution():
    """Benchmark trial keys carry the execution: empty for the paper's Alg. 2 (``paper()``), and
    every setting that changes the actions appears, so no two executions share trials."""
    paper = DiffusionTrackerConfig.paper()
    assert paper.trial_tag == ""
    assert (paper.n_samples, paper.inference_steps, paper.execute, paper.executed_tail, paper.replan_every) == (
        1, None, "tail", 5, None)
    assert DiffusionTrackerConfig().trial_tag == "n2-ddim8-prefix5-replan2"
    variants = [DiffusionTrackerConfig.paper(n_samples=2), DiffusionTrackerConfig.paper(n_samples=2, combine="medoid"),
                DiffusionTrackerConfig.paper(execute="prefix"), DiffusionTrackerConfig.paper(replan_every=1),
                DiffusionTrackerConfig.paper(inference_steps=10), DiffusionTrackerConfig.paper(executed_tail=4),
                DiffusionTrackerConfig()]
    tags = [v.trial_tag for v in variants]
    assert len(set(tags + [""])) == len(tags) + 1 and all("|" not in t for t in tags)
    assert DiffusionTrackerConfig.paper(replan_every=5).trial_tag == ""  # = k_h: the paper's replanning
    assert DiffusionTrackerConfig.paper(device="cpu") == paper


@_NO_CKPT
def test_shipped_checkpoint_keeps_the_part_in_view_on_the_linear_scenario():
    """A held-out linear motion the shipped checkpoint tracks for all 200 steps (it does so in
    90 % of the linear trials, benchmarks/results/tracking.md; the sampling noise is seeded)."""
    from policies.tracking.demo import run_tracking_demo

    out = run_tracking_demo(scenario="linear", object="flange", seed=10_000, verbose=False)  # held-out motion
    assert out["success"], out
