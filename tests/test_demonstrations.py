"""Teleop demonstrations -> LeRobotDataset v3: round trip, interruption, keyboard path."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig
from policies.teleop.dataset import TASKS, DemoRecorder
from policies.teleop.keyboard import KEY_A, KEY_SPACE, KEY_W, KeyboardTeleop
from policies.tracking import ScriptedExpert

pytest.importorskip("lerobot")
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

SHORT = TrackingConfig(n_steps=12)


@pytest.fixture(scope="module")
def env():
    e = gym.make("ActivePose/TrackLinear-v0", obs_type="pixels_state", config=SHORT)
    yield e
    e.close()


def test_recorded_dataset_round_trips(env, tmp_path):
    root = tmp_path / "ds"
    rec = DemoRecorder(root)
    outs = [rec.record_episode(env, ScriptedExpert(env, seed=s), seed=s, task=TASKS["linear"]) for s in (0, 1)]
    rec.finalize()
    assert all(o.saved and o.success for o in outs)
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == sum(o.frames for o in outs) == 24
    assert ds.fps == 10
    item = ds[3]
    assert tuple(item["observation.state"].shape) == (9,)
    assert tuple(item["observation.environment_state"].shape) == (10,)
    assert tuple(item["action"].shape) == (9,)
    assert tuple(item["observation.images.wrist"].shape) == (3, 224, 224)
    assert item["task"] == TASKS["linear"]
    # The stored state is what the env observed: replaying seed 0 gives the same first frame.
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(ds[0]["observation.state"].numpy(), obs["agent_pos"], atol=1e-5)
    assert (root / "meta" / "info.json").is_file() and any((root / "videos").rglob("*.mp4"))
    # appending frames of another size (or none) is refused before the dataset is opened
    with pytest.raises(ValueError, match="224x224"):
        DemoRecorder(root, image_size=(128, 96))
    with pytest.raises(ValueError, match="has wrist video"):
        DemoRecorder(root, image_size=None)


def test_interrupted_recording_keeps_finished_episodes_and_resumes(env, tmp_path):
    root = tmp_path / "ds"
    rec = DemoRecorder(root)
    rec.record_episode(env, ScriptedExpert(env, seed=0), seed=0, task=TASKS["linear"])

    def interrupt(n):
        if n == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        rec.record_episode(env, ScriptedExpert(env, seed=1), seed=1, task=TASKS["linear"], on_step=interrupt)
    rec.finalize()
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 12  # the half episode is gone, the first is whole
    # A new recorder resumes and appends.
    rec2 = DemoRecorder(root)
    rec2.record_episode(env, ScriptedExpert(env, seed=2), seed=2, task=TASKS["linear"])
    rec2.finalize()
    ds2 = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds2.num_episodes == 2 and ds2.num_frames == 24


def test_keyboard_teleop_records_the_same_way(env, tmp_path):
    teleop = KeyboardTeleop()
    presses = {1: [KEY_W, KEY_W], 4: [KEY_A], 8: [KEY_SPACE]}

    class Scripted:
        """Feeds key events as the MuJoCo viewer's key_callback would."""

        def __init__(self):
            self.k = 0

        def reset(self, obs, info):
            teleop.reset(obs, info)

        def act(self, obs):
            for key in presses.get(self.k, []):
                teleop.handle_key(key)
            self.k += 1
            return teleop.act(obs)

    rec = DemoRecorder(tmp_path / "kb")
    out = rec.record_episode(env, Scripted(), seed=3, task=TASKS["linear"], keep_failed=True)
    rec.finalize()
    ds = LeRobotDataset("local/activepose_tracking", root=tmp_path / "kb")
    assert ds.num_episodes == 1 and ds.num_frames == out.frames
    actions = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
    steps = np.linalg.norm(np.diff(actions[:, :3], axis=0), axis=1)
    # W W: 2 cm per step forward from frame 1; SPACE at frame 8 stops the motion.
    assert steps[1] == pytest.approx(0.02, abs=1e-4)
    assert steps[9:].max() < 1e-6


def test_recorder_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        DemoRecorder(tmp_path / "x")


def test_record_command_builds_a_state_only_multi_part_dataset(tmp_path):
    """``policies.teleop.record --state-only`` for two parts into one root: one dataset, progress
    kept per (part, scenario), so a rerun appends nothing; a video flag mismatch is refused."""
    import json

    from policies.teleop import record

    root = tmp_path / "multi"
    for obj, seed in (("flange", 0), ("peg", 3)):
        assert record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear",
                            "--episodes", "1", "--object", obj, "--seed", str(seed), "--state-only"]) == 0
    progress = json.loads((tmp_path / "multi.progress.json").read_text())
    assert set(progress) == {"flange/linear", "peg/linear"}
    assert all(v["saved"] == 1 for v in progress.values())
    assert progress["peg/linear"]["next_seed"] > 3000  # the part's own seed range
    ds = LeRobotDataset("local/multi", root=root)
    assert ds.num_episodes == 2 and "observation.images.wrist" not in ds.features
    # resuming: both parts are complete, nothing is appended
    assert record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear",
                        "--episodes", "1", "--object", "peg", "--seed", "3", "--state-only"]) == 0
    assert LeRobotDataset("local/multi", root=root).num_episodes == 2
    with pytest.raises(SystemExit):  # argparse error: this root has no video to append to
        record.main(["--root", str(root), "--repo-id", "local/multi", "--scenarios", "linear", "--object", "peg"])
    # the library refuses the same mismatch (not only the command), before opening the dataset
    with pytest.raises(ValueError, match="has no wrist video"):
        DemoRecorder(root, "local/multi", image_size=(224, 224))
    assert DemoRecorder(root, "local/multi", image_size=None).num_episodes == 2


def test_perturbation_is_a_smooth_offset_with_the_configured_spread():
    """DART noise: stationary 1-sigma per axis as configured, correlated over tau (not white
    jitter), applied in the flange frame; a zero config or bad values are refused or inert."""
    from activepose_envs.geometry import invert, pose_to_vec9, rotation_log, vec9_to_pose
    from policies.teleop.perturbation import ActionPerturbation, PerturbationConfig

    cfg = PerturbationConfig(rot_deg=4.0, pos_m=0.015, tau_s=0.8)
    pert = ActionPerturbation(cfg, seed=0)
    T = vec9_to_pose(np.r_[0.4, -0.1, 0.5, 1, 0, 0, 0, 0, -1.0])
    a = pose_to_vec9(T)
    offs = []
    for ep in range(40):
        pert.reset(seed=ep)
        for _ in range(100):
            off = invert(T) @ vec9_to_pose(pert.executed(a))  # the offset, in the flange frame
            offs.append(np.r_[off[:3, 3], rotation_log(off[:3, :3])])
    offs = np.array(offs).reshape(40, 100, 6)
    std = offs.reshape(-1, 6).std(axis=0)
    np.testing.assert_allclose(std[:3], 0.015, rtol=0.15)
    np.testing.assert_allclose(np.degrees(std[3:]), 4.0, rtol=0.15)
    lag1 = np.mean([np.corrcoef(offs[e, :-1, 0], offs[e, 1:, 0])[0, 1] for e in range(40)])
    assert lag1 > 0.8  # exp(-0.1 / 0.8) = 0.88
    assert not PerturbationConfig(rot_deg=0.0, pos_m=0.0).enabled
    with pytest.raises(ValueError, match="rot_deg"):
        PerturbationConfig(rot_deg=float("nan"))
    with pytest.raises(ValueError, match="tau_s"):
        PerturbationConfig(tau_s=0.0)


def test_perturbed_recording_stores_the_experts_targets_not_the_executed_ones(tmp_path):
    """The env executes the disturbed target (the part drifts off the optical axis), the dataset
    keeps the expert's own target at each visited state, and the record command takes the flags."""
    from activepose_envs.geometry import invert, vec9_to_pose
    from policies.teleop import record
    from policies.teleop.perturbation import ActionPerturbation, PerturbationConfig
    from policies.tracking.base import T_E_C

    env = gym.make("ActivePose/TrackLinear-v0", config=SHORT)
    rec = DemoRecorder(tmp_path / "dart", "local/dart", image_size=None)
    sent: list[np.ndarray] = []
    expert = ScriptedExpert(env, seed=4)
    pert = ActionPerturbation(PerturbationConfig(rot_deg=4.0, pos_m=0.015), seed=None)
    step = env.step

    def spy(action):
        sent.append(np.asarray(action, dtype=float))
        return step(action)

    env.step = spy
    out = rec.record_episode(env, expert, seed=4, task=TASKS["linear"], perturbation=pert)
    rec.finalize()
    assert out.saved and out.frames == 12
    ds = LeRobotDataset("local/dart", root=tmp_path / "dart")
    actions = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(ds.num_frames)])
    objs = np.stack([ds[i]["observation.environment_state"].numpy() for i in range(ds.num_frames)])
    # Executed and recorded differ by the offset (about 1.5 cm / 4 degrees), each step.
    assert np.all(np.linalg.norm(np.stack(sent)[:, :3] - actions[:, :3], axis=1) > 1e-4)
    # ... and the part is seen off-axis, as it never is in clean demonstrations (< 1 degree).
    p = (invert(vec9_to_pose(states.astype(float)) @ T_E_C) @ vec9_to_pose(objs[:, :9].astype(float)))[:, :3, 3]
    assert np.degrees(np.arctan2(np.linalg.norm(p[:, :2], axis=1), p[:, 2])).max() > 2.0
    env.close()
    with pytest.raises(SystemExit):  # argparse error naming the flag
        record.main(["--root", str(tmp_path / "bad"), "--state-only", "--perturb-rot-deg", "-1"])


def test_dagger_recording_executes_the_learner_and_stores_the_experts_labels(tmp_path):
    """DAgger: the learner's target is executed while it keeps the part, the expert's when it
    takes over (for hold_steps), and the dataset always stores the expert's label."""
    from policies.teleop import record
    from policies.teleop.dagger import DAggerExecutor, TakeoverConfig, takeover_reason
    from policies.tracking import DiffusionTracker

    env = gym.make("ActivePose/TrackLinear-v0", config=SHORT)
    learner = DiffusionTracker()
    sent: list[np.ndarray] = []
    step = env.step

    def spy(action):
        sent.append(np.asarray(action, dtype=float))
        return step(action)

    env.step = spy

    def run(config: TakeoverConfig, name: str):
        sent.clear()
        expert = ScriptedExpert(env, seed=3)
        labels: list[np.ndarray] = []
        act = expert.act
        expert.act = lambda obs: labels.append(np.asarray(act(obs), dtype=float)) or labels[-1]
        executor = DAggerExecutor(learner, expert, config)
        rec = DemoRecorder(tmp_path / name, f"local/{name}", image_size=None)
        out = rec.record_episode(env, expert, seed=3, task=TASKS["linear"], keep_failed=True, executor=executor)
        rec.finalize()
        ds = LeRobotDataset(f"local/{name}", root=tmp_path / name)
        stored = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
        np.testing.assert_allclose(stored, np.stack(labels), atol=1e-6)  # float32 storage
        return out, executor.stats, np.stack(sent), np.stack(labels)

    # Generous limits: the learner drives every step of the easy start (its targets are executed).
    out, stats, sent_l, labels_l = run(TakeoverConfig(max_distance_error=1.0, max_off_axis_deg=90, min_visible=0.0),
                                       "learner")
    assert out.saved and out.frames == 12
    assert stats.learner_steps == 12 and stats.expert_steps == 0 and stats.takeovers == 0
    assert np.abs(sent_l - labels_l).max() > 1e-4  # the learner's targets are not the expert's
    # A limit the camera always violates: the expert takes over at once and keeps control for
    # hold_steps, then the check runs again (and takes over again).
    out, stats, sent_e, labels_e = run(TakeoverConfig(max_distance_error=1e-6, hold_steps=5), "expert")
    assert stats.expert_steps == 12 and stats.takeovers == 3 and stats.reasons == {"distance": 3}
    np.testing.assert_allclose(sent_e, labels_e)
    env.close()

    # The take-over rule reads the state: a camera 0.1 m further back is a distance violation.
    e2 = gym.make("ActivePose/TrackLinear-v0", config=SHORT)
    obs, info = e2.reset(seed=3)
    cfg = TakeoverConfig()
    assert takeover_reason(obs, info, cfg) == ""
    assert takeover_reason(obs, {**info, "pose_valid": False}, cfg) == "invalid"
    assert takeover_reason(obs, {**info, "visible_fraction": 0.2}, cfg) == "hidden"
    from activepose_envs.geometry import make_pose, pose_to_vec9, vec9_to_pose
    from policies.tracking.base import T_E_C

    T_be = vec9_to_pose(obs["agent_pos"])
    back = pose_to_vec9(T_be @ T_E_C @ make_pose(np.eye(3), [0.0, 0.0, -0.1]) @ np.linalg.inv(T_E_C))
    assert takeover_reason({**obs, "agent_pos": back}, info, cfg) == "distance"
    e2.close()
    with pytest.raises(ValueError, match="hold_steps"):
        TakeoverConfig(hold_steps=0)
    with pytest.raises(SystemExit):  # DAgger and DART together are refused by the command
        record.main(["--root", str(tmp_path / "bad"), "--state-only", "--dagger", "x", "--perturb-rot-deg", "2"])


def test_recording_only_the_start_keeps_the_full_motions_first_steps(tmp_path):
    """``max_steps`` records the first N steps of the scenario's motion (not a shorter motion):
    the frames equal the full episode's first N frames, and the cut episode counts as a success."""
    env = gym.make("ActivePose/TrackRandom-v0", config=TrackingConfig(n_steps=20))
    full_rec = DemoRecorder(tmp_path / "full", "local/full", image_size=None)
    full = full_rec.record_episode(env, ScriptedExpert(env, seed=5), seed=5, task=TASKS["random"])
    full_rec.finalize()
    cut_rec = DemoRecorder(tmp_path / "cut", "local/cut", image_size=None)
    cut = cut_rec.record_episode(env, ScriptedExpert(env, seed=5), seed=5, task=TASKS["random"], max_steps=8)
    cut_rec.finalize()
    assert full.saved and full.frames == 20
    assert cut.saved and cut.success and cut.frames == 8
    a = LeRobotDataset("local/full", root=tmp_path / "full")
    b = LeRobotDataset("local/cut", root=tmp_path / "cut")
    assert b.num_frames == 8
    for key in ("observation.state", "observation.environment_state", "action"):
        np.testing.assert_allclose(np.stack([b[i][key].numpy() for i in range(8)]),
                                   np.stack([a[i][key].numpy() for i in range(8)]), atol=1e-6)
    with pytest.raises(ValueError, match="max_steps"):
        cut_rec.record_episode(env, ScriptedExpert(env, seed=5), seed=5, task=TASKS["random"], max_steps=0)
    env.close()
    from policies.teleop import record

    with pytest.raises(SystemExit):  # argparse error naming the flag
        record.main(["--root", str(tmp_path / "bad"), "--state-only", "--max-steps", "0"])
