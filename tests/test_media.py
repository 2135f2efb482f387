"""policies.media: torchcodec without FFmpeg's shared libraries is said in one line, and LeRobot uses PyAV."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from policies import media

REPO = pathlib.Path(__file__).resolve().parents[1]
MARKER = "=== configure_video_backend ==="


@pytest.fixture
def fresh_status(monkeypatch):
    """Forget the cached status (and restore it afterwards)."""
    monkeypatch.setattr(media, "_status", None)


def _torchcodec_loads() -> bool:
    return media.torchcodec_status().loadable


def test_status_says_why_torchcodec_cannot_load_without_printing(fresh_status, monkeypatch, capfd):
    if _torchcodec_loads():
        pytest.skip("torchcodec loads on this machine (FFmpeg's shared libraries are installed)")
    fast = media.torchcodec_status(refresh=True)  # decided without importing torchcodec
    assert not fast.loadable and fast.installed and fast.ffmpeg_missing
    assert fast.ffmpeg_versions and "libavutil.so." in fast.reason
    # The same answer from a real import of torchcodec, which is then removed from sys.modules again.
    monkeypatch.setattr(media, "_no_ffmpeg_found", lambda versions: False)
    probed = media.torchcodec_status(refresh=True)
    assert not probed.loadable and probed.ffmpeg_missing, probed
    assert "libavutil.so." in probed.reason and "\n" not in probed.reason
    assert probed.ffmpeg_versions == fast.ffmpeg_versions
    assert not any(n == "torchcodec" or n.startswith("torchcodec.") for n in sys.modules)
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)
    assert media.torchcodec_available() is False


@pytest.mark.parametrize("status", [
    media.TorchcodecStatus(False, True, True, "libavutil.so.60 not found", (8, 7, 6, 5, 4)),
    media.TorchcodecStatus(False, True, False, "OSError: undefined symbol: _ZN3c10", (7,)),
    media.TorchcodecStatus(False, installed=False, reason="torchcodec is not installed"),
])
def test_fallback_message_is_one_line_that_names_the_decoder_used(status):
    line = media.fallback_message(status)
    assert "\n" not in line and "PyAV" in line
    if status.ffmpeg_missing:
        assert line.startswith("FFmpeg's shared libraries (libavutil, libavcodec") and "4, 5, 6, 7 or 8" in line
        assert "apt install ffmpeg" in line


def test_a_command_start_up_prints_one_line_and_lerobot_then_uses_pyav(tmp_path):
    """In a fresh process: LeRobot's own default-backend choice prints torchcodec's whole loading
    traceback; after configure_video_backend() a dataset created and loaded again (each picks
    the default backend) and an ``import torchcodec`` add nothing but the one line."""
    if _torchcodec_loads():
        pytest.skip("torchcodec loads on this machine (FFmpeg's shared libraries are installed)")
    script = textwrap.dedent(f"""
        import sys
        from lerobot.utils.import_utils import get_safe_default_video_backend
        assert get_safe_default_video_backend() == "pyav"          # unconfigured: LeRobot's traceback
        print({MARKER!r}, file=sys.stderr, flush=True)

        from policies.media import configure_video_backend
        assert configure_video_backend() == "pyav"
        assert configure_video_backend() == "pyav"                  # again: prints nothing

        import numpy as np
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        features = {{"observation.state": {{"dtype": "float32", "shape": (2,), "names": ["a", "b"]}}}}
        ds = LeRobotDataset.create("local/media_test", fps=10, features=features, root=sys.argv[1],
                                   use_videos=True)
        for _ in range(3):
            ds.add_frame({{"observation.state": np.zeros(2, np.float32), "task": "t"}})
        ds.save_episode()
        ds.finalize()
        loaded = LeRobotDataset("local/media_test", root=sys.argv[1])
        backend = loaded._video_backend  # (LeRobot 0.6.1 keeps the chosen decoder private)
        assert backend == "pyav" and loaded.num_frames == 3, (backend, loaded.num_frames)
        try:
            import torchcodec  # noqa: F401
        except ImportError as e:
            assert "FFmpeg" in str(e) and "\\n" not in str(e), str(e)
        else:
            raise AssertionError("torchcodec imported although it cannot load")
        print("done")
    """)
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "ds")], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert proc.stdout.strip().endswith("done")
    before, after = proc.stderr.split(MARKER + "\n")
    # The check can see the problem: unconfigured, LeRobot logs torchcodec's loading traceback.
    assert "Traceback" in before and len(before.splitlines()) > 30, before[-2000:]
    after_lines = [ln for ln in after.splitlines() if ln.strip()]
    about_it = [ln for ln in after_lines if any(w in ln.lower() for w in ("torchcodec", "ffmpeg", "libav"))]
    assert about_it == [media.fallback_message(media.torchcodec_status())], after
    assert "Traceback" not in after and "libtorchcodec" not in after, after


def test_run_console_script_names_the_installed_lerobot_commands_for_an_unknown_one():
    with pytest.raises(SystemExit, match="no installed console script named 'lerobot-nope'.*lerobot-train"):
        media.run_console_script("lerobot-nope", [])
