"""Video decoding without FFmpeg's shared libraries: one line instead of torchcodec's traceback.

LeRobot decodes dataset videos with torchcodec when it loads, else with PyAV (which brings its
own FFmpeg build). torchcodec itself needs the system's FFmpeg shared libraries (``libavutil``,
``libavcodec``, ... of FFmpeg 4 to 8); without them ``import torchcodec`` fails with a ~100-line
message (one traceback per FFmpeg version it tried), and LeRobot logs that message every time
it picks a default video backend (``lerobot.utils.import_utils.get_safe_default_video_backend``:
every ``LeRobotDataset``, every ``lerobot-train`` config) before falling back to PyAV.

:func:`configure_video_backend`, called when a command starts, says it once, in one line::

    FFmpeg's shared libraries (libavutil, libavcodec, ... of FFmpeg 4, 5, 6, 7 or 8) were not found:
    video decoding uses PyAV; install FFmpeg (Debian/Ubuntu: apt install ffmpeg) for torchcodec

and, for the rest of the process, makes ``import torchcodec`` fail at once with that line (no
retry of the five library loads), so that LeRobot picks ``pyav`` wherever it would have picked
``torchcodec``, and drops LeRobot's own fallback warning. :func:`torchcodec_status` tells whether
torchcodec can load without printing anything. A LeRobot console command runs the same way with
``python -m policies.media lerobot-train ARGS...`` (any installed console script).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import importlib
import importlib.abc
import importlib.machinery
import importlib.metadata
import importlib.util
import io
import logging
import pathlib
import re
import sys
import warnings
from dataclasses import dataclass
from typing import TextIO

#: The logger of LeRobot's video-backend choice (its torchcodec fallback warnings).
LEROBOT_BACKEND_LOGGER = "lerobot.utils.import_utils"

_FFMPEG_LIBS = ("libavutil", "libavcodec", "libavformat", "libavdevice", "libavfilter", "libswscale",
                "libswresample", "libpostproc")
_MISSING_LIB = re.compile(r"(lib[\w+-]+\.so[.\d]*): cannot open shared object file")
_ERROR_LINE = re.compile(r"^\s*(?:[\w.]+(?:Error|Exception)): (.+)$", re.MULTILINE)


@dataclass(frozen=True)
class TorchcodecStatus:
    """Whether torchcodec loads in this process, and if not, why.

    ``loadable``: ``import torchcodec`` works. ``installed``: the package is present.
    ``ffmpeg_missing``: it failed because FFmpeg's shared libraries were not found (every
    library it could not open was one of FFmpeg's). ``reason``: a one-line cause ("" when
    loadable). ``ffmpeg_versions``: the FFmpeg major versions this torchcodec build supports.
    """

    loadable: bool
    installed: bool = True
    ffmpeg_missing: bool = False
    reason: str = ""
    ffmpeg_versions: tuple[int, ...] = ()


_status: TorchcodecStatus | None = None
_configured: str | None = None


def _torchcodec_dir() -> pathlib.Path | None:
    # the path finder alone: this module's own blocker (configure_video_backend) is not asked
    spec = importlib.machinery.PathFinder.find_spec("torchcodec") if "torchcodec" not in sys.modules else None
    if spec is None or not spec.submodule_search_locations:
        return None
    return pathlib.Path(next(iter(spec.submodule_search_locations)))


def _ffmpeg_versions(pkg_dir: pathlib.Path) -> tuple[int, ...]:
    """FFmpeg major versions that this torchcodec build has a core library for, newest first."""
    found = {int(m.group(1)) for p in pkg_dir.glob("libtorchcodec_core*")
             if (m := re.match(r"libtorchcodec_core(\d+)\.", p.name))}
    return tuple(sorted(found, reverse=True))


def _no_ffmpeg_found(versions: tuple[int, ...]) -> bool:
    """True only when certainly no libavutil is loadable: none of the sonames of ``versions``
    (FFmpeg N ships libavutil.so.(N + 52)) opens and the system knows no libavutil at all.
    Decides without importing torch; anything less certain is left to a real import."""
    if not sys.platform.startswith("linux") or not versions:
        return False
    for v in versions:
        try:
            ctypes.CDLL(f"libavutil.so.{v + 52}")
            return False
        except OSError:
            pass
    return ctypes.util.find_library("avutil") is None


def _purge_torchcodec_modules() -> None:
    for name in [n for n in sys.modules if n == "torchcodec" or n.startswith("torchcodec.")]:
        del sys.modules[name]


def _describe_failure(error: BaseException, versions: tuple[int, ...]) -> TorchcodecStatus:
    text = str(error)
    missing = list(dict.fromkeys(_MISSING_LIB.findall(text)))
    if missing and all(lib.startswith(_FFMPEG_LIBS) for lib in missing):
        return TorchcodecStatus(False, True, True, f"{', '.join(missing)} not found", versions)
    lines = _ERROR_LINE.findall(text)
    first = lines[-1] if lines else (text.strip().splitlines() or [type(error).__name__])[0]
    return TorchcodecStatus(False, True, False, f"{type(error).__name__}: {first.strip()}", versions)


def torchcodec_status(refresh: bool = False) -> TorchcodecStatus:
    """Whether torchcodec loads here, found without printing anything (cached per process).

    Without any libavutil on the system (Linux) it decides without importing torch; otherwise
    it imports torchcodec (and so torch), capturing its warnings and output, and on failure
    removes the partly imported modules again. ``refresh=True`` looks again.
    """
    global _status
    if _status is not None and not refresh:
        return _status
    if _configured == "pyav" and _status is not None:  # torchcodec is blocked in this process
        return _status
    mod = sys.modules.get("torchcodec")
    if mod is not None and hasattr(mod, "decoders"):
        _status = TorchcodecStatus(True)
        return _status
    pkg_dir = _torchcodec_dir()
    if pkg_dir is None:
        _status = TorchcodecStatus(False, installed=False, reason="torchcodec is not installed")
        return _status
    versions = _ffmpeg_versions(pkg_dir)
    if _no_ffmpeg_found(versions):
        tried = ", ".join(f"libavutil.so.{v + 52}" for v in versions)
        _status = TorchcodecStatus(False, True, True, f"{tried} not found", versions)
        return _status
    sink = io.StringIO()
    blockers = [f for f in sys.meta_path if isinstance(f, _TorchcodecUnavailable)]
    for f in blockers:  # a real import, past this module's own blocker (restored below)
        sys.meta_path.remove(f)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            warnings.simplefilter("ignore")
            try:
                importlib.import_module("torchcodec")
            except Exception as e:  # noqa: BLE001  (torchcodec raises RuntimeError, OSError or ImportError)
                _purge_torchcodec_modules()
                _status = _describe_failure(e, versions)
                return _status
    finally:
        sys.meta_path[:0] = blockers
    _status = TorchcodecStatus(True, ffmpeg_versions=versions)
    return _status


def torchcodec_available() -> bool:
    """``True`` when torchcodec loads in this process (see :func:`torchcodec_status`)."""
    return torchcodec_status().loadable


def fallback_message(status: TorchcodecStatus) -> str:
    """The one line that :func:`configure_video_backend` prints for a torchcodec that does not load."""
    if not status.installed:
        line = "torchcodec is not installed: video decoding uses PyAV"
    elif status.ffmpeg_missing:
        vs = [str(v) for v in sorted(status.ffmpeg_versions)] or ["4", "5", "6", "7", "8"]
        which = vs[0] if len(vs) == 1 else f"{', '.join(vs[:-1])} or {vs[-1]}"
        line = (f"FFmpeg's shared libraries (libavutil, libavcodec, ... of FFmpeg {which}) were not found: "
                "video decoding uses PyAV; install FFmpeg (Debian/Ubuntu: apt install ffmpeg) for torchcodec")
    else:
        line = (f"torchcodec cannot load ({status.reason}): video decoding uses PyAV; reinstall the torchcodec "
                "that matches the installed torch to use it")
    if importlib.util.find_spec("av") is None:
        line += "; PyAV is not installed either (pip install av), so videos cannot be encoded or decoded"
    return line


class _TorchcodecUnavailable(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Makes ``import torchcodec`` (and its submodules) raise ``ImportError(message)`` at once."""

    def __init__(self, message: str):
        self.message = message

    def find_spec(self, fullname, path=None, target=None):
        if fullname == "torchcodec" or fullname.startswith("torchcodec."):
            return importlib.machinery.ModuleSpec(fullname, self)
        return None

    def create_module(self, spec):
        raise ImportError(f"torchcodec is not usable here: {self.message}", name=spec.name)

    def exec_module(self, module):  # pragma: no cover  (create_module already raised)
        raise ImportError(f"torchcodec is not usable here: {self.message}", name=module.__name__)


class _DropTorchcodecFallback(logging.Filter):
    """Drops LeRobot's torchcodec fallback warnings (already said in one line)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "torchcodec" not in record.getMessage()


def configure_video_backend(stream: TextIO | None = None) -> str:
    """Pick the video decoder for this process; call it when a command starts.

    Returns ``"torchcodec"`` when torchcodec loads (and changes nothing). Otherwise returns
    ``"pyav"`` and, the first time, prints :func:`fallback_message` as one line to ``stream``
    (default ``sys.stderr``); from then on ``import torchcodec`` raises that line as an
    ``ImportError`` at once, so LeRobot's default backend is ``pyav`` wherever it would have
    tried torchcodec, and LeRobot's own torchcodec fallback warnings are dropped. Repeated calls
    print nothing and return the same backend.
    """
    global _configured
    if _configured is not None:
        return _configured
    status = torchcodec_status()
    if status.loadable:
        _configured = "torchcodec"
        return _configured
    line = fallback_message(status)
    _purge_torchcodec_modules()
    sys.meta_path.insert(0, _TorchcodecUnavailable(line))
    logging.getLogger(LEROBOT_BACKEND_LOGGER).addFilter(_DropTorchcodecFallback())
    importlib.invalidate_caches()
    print(line, file=stream if stream is not None else sys.stderr, flush=True)
    _configured = "pyav"
    return _configured


def run_console_script(name: str, args: list[str]) -> int:
    """Run the installed console script ``name`` (e.g. ``lerobot-train``) with ``args`` in this
    process, after :func:`configure_video_backend`; returns its exit status."""
    matches = importlib.metadata.entry_points(group="console_scripts", name=name)
    if not matches:
        lerobot = sorted(ep.name for ep in importlib.metadata.entry_points(group="console_scripts")
                         if ep.name.startswith("lerobot"))
        raise SystemExit(f"no installed console script named {name!r} (LeRobot's: {', '.join(lerobot)})")
    entry = next(iter(matches))
    configure_video_backend()
    sys.argv = [name, *args]
    result = entry.load()()
    return result if isinstance(result, int) else 0


__all__ = ["TorchcodecStatus", "configure_video_backend", "fallback_message", "run_console_script",
           "torchcodec_available", "torchcodec_status"]


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print("usage: python -m policies.media CONSOLE_SCRIPT [ARGS...]   (e.g. lerobot-train --dataset.root=...)\n"
              "Runs an installed console script after choosing the video decoder (one line if torchcodec cannot load).")
        sys.exit(0 if len(sys.argv) >= 2 else 2)
    sys.exit(run_console_script(sys.argv[1], sys.argv[2:]))
