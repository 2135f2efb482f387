"""Recording survives a hard stop: every saved episode is on disk, a killed root is repaired
and recording resumes after its last complete episode."""

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import threading

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

pytest.importorskip("lerobot")
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
SAVED = re.compile(r"seed (\d+): saved \((\d+) frames")


def _env() -> dict[str, str]:
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def _run_script(code: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (it ends by SIGKILLing itself)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _assert_consistent(ds: LeRobotDataset, lengths: list[int] | None = None) -> None:
    """Episode indices 0..E-1 in order, frame_index 0..len-1 within each, global index 0..F-1."""
    hf = ds.hf_dataset
    ep = np.asarray(hf["episode_index"])
    fi = np.asarray(hf["frame_index"])
    idx = np.asarray(hf["index"])
    np.testing.assert_array_equal(idx, np.arange(ds.num_frames))
    assert sorted(set(ep.tolist())) == list(range(ds.num_episodes))
    assert np.all(np.diff(ep) >= 0)
    for e in range(ds.num_episodes):
        np.testing.assert_array_equal(fi[ep == e], np.arange(int((ep == e).sum())))
        row, rows = ds.meta.episodes[e], idx[ep == e]
        assert row["dataset_from_index"] == int(rows[0]) and row["dataset_to_index"] == int(rows[-1]) + 1
    if lengths is not None:
        assert [int((ep == e).sum()) for e in range(ds.num_episodes)] == lengths


def test_sigkill_after_two_saved_episodes_keeps_them_and_a_rerun_appends(tmp_path, capsys):
    """``kill -9`` of ``policies.teleop.record`` right after its second "saved" line: the root
    loads with those two episodes (wrist video included), and the same command appends after
    them, with consistent indices and progress counts."""
    from policies.teleop import record

    root = tmp_path / "ds"
    cmd = [sys.executable, "-m", "policies.teleop.record", "--root", str(root), "--repo-id", "local/kill",
           "--scenarios", "linear", "--episodes", "10", "--max-steps", "6"]
    err = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=err, text=True)
    watchdog = threading.Timer(300, proc.kill)
    watchdog.start()
    saved = []
    try:
        for line in proc.stdout:
            m = SAVED.search(line)
            if m:
                saved.append(int(m.group(2)))
                if len(saved) == 2:
                    os.kill(proc.pid, signal.SIGKILL)
                    break
    finally:
        watchdog.cancel()
        proc.wait(timeout=60)
        err.seek(0)
        log = err.read()
        err.close()
    assert len(saved) == 2, f"the recorder stopped before saving two episodes:\n{log[-3000:]}"
    assert proc.returncode == -signal.SIGKILL
    assert saved == [6, 6]

    ds = LeRobotDataset("local/kill", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 12
    _assert_consistent(ds, [6, 6])
    assert tuple(ds[11]["observation.images.wrist"].shape) == (3, 224, 224)  # the video decodes

    # The same command again, now for 4 per scenario: two more episodes after the two saved ones.
    assert record.main(cmd[3:-4] + ["--episodes", "4", "--max-steps", "6"]) == 0
    out = capsys.readouterr()
    assert len(SAVED.findall(out.out)) == 2
    # A repair, if the kill caught the third episode being staged, names exactly that episode.
    for line in out.err.splitlines():
        if line.startswith("repaired"):
            assert "kept 2 episodes (12 frames), dropped unfinished episode 2" in line
    ds2 = LeRobotDataset("local/kill", root=root)
    assert ds2.num_episodes == 4 and ds2.num_frames == 24
    _assert_consistent(ds2, [6, 6, 6, 6])
    np.testing.assert_allclose(ds2[0]["observation.state"].numpy(), ds[0]["observation.state"].numpy())
    assert tuple(ds2[23]["observation.images.wrist"].shape) == (3, 224, 224)
    progress = json.loads((tmp_path / "ds.progress.json").read_text())
    assert progress["flange/linear"]["saved"] == 4 and progress["flange/linear"]["episodes"] == [0, 1, 2, 3]
    assert "pending" not in progress["flange/linear"]
    # Every saved episode went to files of its own (nothing is left open between episodes).
    assert len(list((root / "data").rglob("*.parquet"))) == 4
    assert len(list((root / "meta" / "episodes").rglob("*.parquet"))) == 4
    assert record.main(["--root", str(root), "--repair"]) == 0  # a finished root needs nothing
    assert "nothing to repair" in capsys.readouterr().out


def test_a_kill_while_saving_an_episode_is_repaired_and_recording_resumes(tmp_path, capfd):
    """Killed inside ``save_episode`` of the third episode (its data, video and totals partly
    written, its metadata not yet): reopening drops exactly that episode with a one-line
    message, the statistics describe the kept frames only, and new episodes follow."""
    import gymnasium as gym

    from activepose_envs.envs.tracking import TrackingConfig
    from policies.teleop import record
    from policies.teleop.dataset import TASKS, DemoRecorder
    from policies.tracking import ScriptedExpert

    root = tmp_path / "ds"
    res = _run_script(f"""
        import os, signal
        import gymnasium as gym
        import activepose_envs
        from activepose_envs.envs.tracking import TrackingConfig
        from policies.teleop.dataset import TASKS, DemoRecorder
        from policies.tracking import ScriptedExpert

        env = gym.make("ActivePose/TrackLinear-v0", obs_type="pixels_state", config=TrackingConfig(n_steps=5))
        rec = DemoRecorder({str(root)!r})
        for s in (0, 1):
            rec.record_episode(env, ScriptedExpert(env, seed=s), seed=s, task=TASKS["linear"])
        save = rec.dataset.meta.save_episode

        def save_then_die(*args, **kwargs):  # the totals and stats are written, the row is not flushed
            save(*args, **kwargs)
            print("dying", flush=True)
            os.kill(os.getpid(), signal.SIGKILL)

        rec.dataset.meta.save_episode = save_then_die
        rec.record_episode(env, ScriptedExpert(env, seed=2), seed=2, task=TASKS["linear"])
    """)
    assert res.returncode == -signal.SIGKILL and "dying" in res.stdout, res.stderr[-3000:]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3  # the killed save had already counted its episode
    assert (root / "data" / "chunk-000" / "file-002.parquet").is_file()  # ... and written its rows (no footer)

    # --repair alone brings the root back to its two complete episodes.
    capfd.readouterr()
    assert record.main(["--root", str(root), "--repair"]) == 0
    line = capfd.readouterr().out.strip()
    assert "\n" not in line and line.startswith(f"repaired {root}")
    assert "kept 2 episodes (10 frames), dropped unfinished episode 2" in line
    assert "data/chunk-000/file-002.parquet" in line
    assert "videos/observation.images.wrist/chunk-000/file-002.mp4" in line
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 10
    _assert_consistent(ds, [5, 5])
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["action"]["count"] == [10]  # the dropped episode's frames are out of the statistics
    assert record.main(["--root", str(root), "--repair"]) == 0
    assert "nothing to repair" in capfd.readouterr().out  # idempotent

    env = gym.make("ActivePose/TrackLinear-v0", obs_type="pixels_state", config=TrackingConfig(n_steps=5))
    rec = DemoRecorder(root)
    assert rec.repair is None and rec.num_episodes == 2
    out = rec.record_episode(env, ScriptedExpert(env, seed=7), seed=7, task=TASKS["linear"])
    rec.finalize()
    env.close()
    assert out.saved
    ds = LeRobotDataset("local/activepose_tracking", root=root)
    assert ds.num_episodes == 3 and ds.num_frames == 15
    _assert_consistent(ds, [5, 5, 5])
    assert tuple(ds[14]["observation.images.wrist"].shape) == (3, 224, 224)
    assert json.loads((root / "meta" / "stats.json").read_text())["action"]["count"] == [15]


def test_a_root_killed_before_any_episode_was_durable_is_reset_and_rerecorded(tmp_path, capfd):
    """The unprotected LeRobot writer killed after two episodes (footerless data file, no
    ``meta/episodes``; what this recorder left before): opening it keeps nothing, says so, and
    records afresh from episode 0."""
    from policies.teleop.dataset import DemoRecorder, features

    root = tmp_path / "ds"
    res = _run_script(f"""
        import os, signal
        import numpy as np
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from policies.teleop.dataset import features

        ds = LeRobotDataset.create("local/old", fps=10, features=features(None), root={str(root)!r},
                                   use_videos=False)
        for ep in range(2):
            for i in range(4):
                ds.add_frame({{"observation.state": np.full(9, ep, np.float32),
                              "observation.environment_state": np.zeros(10, np.float32),
                              "action": np.zeros(9, np.float32), "task": "t"}})
            ds.save_episode()
        print("saved 2", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    assert res.returncode == -signal.SIGKILL and "saved 2" in res.stdout, res.stderr[-3000:]
    assert (root / "data" / "chunk-000" / "file-000.parquet").is_file()
    assert not (root / "meta" / "episodes").exists()

    capfd.readouterr()
    rec = DemoRecorder(root, "local/old", image_size=None)
    err = capfd.readouterr().err
    assert rec.num_episodes == 0 and rec.repair is not None
    assert "kept 0 episodes (0 frames), dropped unfinished episodes 0, 1" in err
    assert "data/chunk-000/file-000.parquet" in err
    import gymnasium as gym

    from activepose_envs.envs.tracking import TrackingConfig
    from policies.teleop.dataset import TASKS
    from policies.tracking import ScriptedExpert

    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=3))
    assert rec.record_episode(env, ScriptedExpert(env, seed=0), seed=0, task=TASKS["linear"]).saved
    rec.finalize()
    env.close()
    ds = LeRobotDataset("local/old", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 3
    _assert_consistent(ds, [3])
    assert ds[0]["task"] == TASKS["linear"]
    assert features(None).keys() <= ds.features.keys()


def test_torn_metadata_files_are_dropped_or_rebuilt(tmp_path):
    """A half-written ``meta/episodes`` file loses only its episode (and what follows it); a
    half-written ``stats.json`` or ``tasks.parquet`` is rebuilt from the kept episodes."""
    import gymnasium as gym

    from activepose_envs.envs.tracking import TrackingConfig
    from policies.teleop.dataset import TASKS, DemoRecorder, repair_dataset
    from policies.tracking import ScriptedExpert

    root = tmp_path / "ds"
    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=3))
    rec = DemoRecorder(root, "local/torn", image_size=None)
    for s, sc in ((0, "linear"), (1, "random"), (2, "linear")):
        assert rec.record_episode(env, ScriptedExpert(env, seed=s), seed=s, task=TASKS[sc]).saved
    rec.finalize()
    env.close()
    full = json.loads((root / "meta" / "stats.json").read_text())
    meta2 = root / "meta" / "episodes" / "chunk-000" / "file-001.parquet"
    meta2.write_bytes(meta2.read_bytes()[: meta2.stat().st_size // 2])  # episode 1's row, torn
    (root / "meta" / "stats.json").write_text('{"action": {"min": [0.1, ')
    tasks = root / "meta" / "tasks.parquet"
    tasks.write_bytes(tasks.read_bytes()[:20])

    report = repair_dataset(root)
    assert report is not None and report.kept_episodes == 1 and report.dropped_episodes == [1, 2]
    assert "meta/episodes/chunk-000/file-001.parquet" in report.removed
    assert "data/chunk-000/file-002.parquet" in report.removed  # episode 2 follows the gap: dropped too
    assert {"meta/stats.json", "meta/tasks.parquet", "meta/info.json"} <= set(report.rewritten)
    ds = LeRobotDataset("local/torn", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 3 and ds[2]["task"] == TASKS["linear"]
    _assert_consistent(ds, [3])
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["action"]["count"] == [3] and full["action"]["count"] == [9]
    first = np.stack([ds[i]["action"].numpy() for i in range(3)])
    np.testing.assert_allclose(stats["action"]["min"], first.min(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["mean"], first.mean(axis=0), atol=1e-6)
    assert repair_dataset(root) is None
