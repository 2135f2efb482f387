"""First-use caches: built once, shared by concurrent processes, rebuilt when damaged.

Several results are computed the first time a part is met and kept on disk under
``$ACTIVEPOSE_CACHE_DIR`` (default ``~/.cache/activepose_gym``): the estimator's model data
(``estimator/``), canonical views (``canonical/``), resolvability (``resolvability/``), convex
decompositions (``collision/``) and the embedded assessor's trained model (``assessor/``).
:func:`load_or_build` is the one way they are read and made:

1. read the entry (no lock: entries are only ever replaced whole, so a reader sees a complete
   old or new file, never a half-written one);
2. on a miss, take the entry's file lock (``<entry>.lock`` beside it, :class:`filelock.FileLock`:
   an OS lock, released when its process ends, however it ends) and read again -- another
   process may have built the entry while this one waited ("waiting for another process
   building <entry>" is logged while it waits);
3. still missing: build it, write it atomically (a temporary file in the same directory, then
   ``os.replace``; :func:`write_atomic`, :func:`write_npz`), release the lock.

An entry that cannot be read (a truncated ``.npz``: ``BadZipFile``, a cut-off ``.npy``, a
missing array) is named in one logged line, ``cache entry <path> is damaged (<error>);
rebuilding``, and rebuilt; a reader that says an entry is stale (it returns ``None``, e.g. an
older format) has it rebuilt silently. A cache directory that cannot be written costs the
rebuild each time, with a warning, never an error. Messages go to the ``activepose_envs.cache``
logger at WARNING (shown on stderr unless logging is configured otherwise).

Locks are per machine (the lock file's filesystem): workers of one node share one build; on a
cluster each node builds its own entries unless ``ACTIVEPOSE_CACHE_DIR`` is on a shared
filesystem whose locks work across nodes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import pickle
import tempfile
import time
import zipfile
import zlib
from typing import IO, Callable, Iterator, TypeVar

import numpy as np

__all__ = ["CACHE_ENV", "DAMAGE_ERRORS", "cache_dir", "entry_lock", "load_entry", "load_or_build", "write_atomic",
           "write_npz", "write_text"]

CACHE_ENV = "ACTIVEPOSE_CACHE_DIR"
#: What reading a damaged entry raises: truncated or corrupt zip (``.npz``), cut-off ``.npy``,
#: a missing array or field, bad JSON in an entry, a compressed member that does not inflate.
DAMAGE_ERRORS: tuple[type[BaseException], ...] = (OSError, EOFError, ValueError, KeyError, TypeError, IndexError,
                                                  zipfile.BadZipFile, zlib.error, pickle.UnpicklingError)
#: Seconds between "still waiting" messages while another process builds an entry.
WAIT_REPORT_S = 60.0

log = logging.getLogger(__name__)
T = TypeVar("T")


def cache_dir(*sub: str) -> pathlib.Path:
    """``$ACTIVEPOSE_CACHE_DIR`` (default ``~/.cache/activepose_gym``; ``~`` expanded) joined
    with ``sub`` (e.g. ``cache_dir("assessor")``). Nothing is created."""
    root = os.environ.get(CACHE_ENV) or "~/.cache/activepose_gym"
    return pathlib.Path(root).expanduser().joinpath(*sub)


def _lock_path(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(path.name + ".lock")


@contextlib.contextmanager
def entry_lock(path: pathlib.Path | str) -> Iterator[bool]:
    """Hold the lock of cache entry ``path`` (a file or a directory) for the ``with`` block.

    Waits as long as another process holds it, logging "waiting for another process building
    <path>" at once and again every :data:`WAIT_REPORT_S` seconds. Yields ``True`` with the lock
    held, ``False`` when the lock file cannot be made (an unwritable cache directory: the block
    then runs unlocked, with a warning)."""
    from filelock import FileLock, Timeout

    path = pathlib.Path(path)
    lock: FileLock | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(_lock_path(path)))
        try:
            lock.acquire(timeout=0)
        except Timeout:
            t0 = time.monotonic()
            log.warning("waiting for another process building %s", path)
            while True:
                try:
                    lock.acquire(timeout=WAIT_REPORT_S)
                    break
                except Timeout:
                    log.warning("still waiting for another process building %s (%.0f s)", path,
                                time.monotonic() - t0)
    except OSError as e:
        log.warning("cannot lock cache entry %s (%s); building it without the lock", path, e)
        lock = None
    try:
        yield lock is not None
    finally:
        if lock is not None:
            lock.release()


def load_entry(path: pathlib.Path | str, read: Callable[[pathlib.Path], T | None]) -> T | None:
    """``read(path)``, or ``None`` when the entry is missing, stale (``read`` returned ``None``)
    or damaged (``read`` raised one of :data:`DAMAGE_ERRORS`: logged as "cache entry <path> is
    damaged (<error>); rebuilding")."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    try:
        return read(path)
    except DAMAGE_ERRORS as e:
        log.warning("cache entry %s is damaged (%s: %s); rebuilding", path, type(e).__name__, e)
        return None


def _stamp(path: pathlib.Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def load_or_build(path: pathlib.Path | str, read: Callable[[pathlib.Path], T | None], build: Callable[[], T],
                  write: Callable[[pathlib.Path, T], None], use_cache: bool = True) -> T:
    """The cache entry ``path``: read by ``read``, or built by ``build`` and stored by ``write``
    once across concurrent processes (the module docstring's steps).

    Args:
        path: the entry (a file, or a directory of files that ``read`` / ``write`` know).
        read: entry -> value; returns ``None`` for a stale entry, raises one of
            :data:`DAMAGE_ERRORS` for a damaged one.
        build: computes the value (runs with the entry's lock held).
        write: stores the value at ``path``; it must replace the entry atomically
            (:func:`write_npz`, :func:`write_atomic`). An ``OSError`` here is a warning: the
            value is returned, uncached.
        use_cache: ``False`` builds and stores anew without reading (still under the lock).
    """
    path = pathlib.Path(path)
    seen = None
    if use_cache:
        value = load_entry(path, read)
        if value is not None:
            return value
        seen = _stamp(path)
    with entry_lock(path):
        if use_cache:
            now = _stamp(path)
            if now is not None and now != seen:  # written by another process while this one waited
                value = load_entry(path, read)
                if value is not None:
                    return value
        value = build()
        try:
            write(path, value)
        except OSError as e:
            log.warning("could not write cache entry %s (%s); set %s to a writable directory to keep it", path,
                        e, CACHE_ENV)
        return value


def write_atomic(path: pathlib.Path | str, writer: Callable[[IO[bytes]], None]) -> pathlib.Path:
    """Write ``path`` whole or not at all: ``writer(f)`` fills a temporary file in the same
    directory (its own name per call, so concurrent writers never share one), which then
    replaces ``path`` (``os.replace``). The temporary file is removed if anything fails."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            writer(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_npz(path: pathlib.Path | str, compressed: bool = False, **arrays) -> pathlib.Path:
    """``np.savez`` (or ``np.savez_compressed``) of ``arrays`` to ``path``, atomically."""
    save = np.savez_compressed if compressed else np.savez
    return write_atomic(path, lambda f: save(f, **arrays))


def write_text(path: pathlib.Path | str, text: str) -> pathlib.Path:
    """``text`` (UTF-8) to ``path``, atomically."""
    return write_atomic(path, lambda f: f.write(text.encode()))
