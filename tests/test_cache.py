"""First-use caches (activepose_envs.cache): one build across concurrent processes, damaged
entries named and rebuilt. Every test uses its own ACTIVEPOSE_CACHE_DIR."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap

import numpy as np

from activepose_envs.cache import cache_dir, load_or_build, write_npz

#: Run by two processes at once: wait until both are ready, then ask for the same entry.
_TWO_AT_ONCE = textwrap.dedent('''
    import json, os, pathlib, sys, time

    def barrier(dir_):
        (dir_ / f"ready{os.getpid()}").touch()
        t0 = time.time()
        while len(list(dir_.glob("ready*"))) < 2:
            if time.time() - t0 > 120:
                sys.exit("the other process never got ready")
            time.sleep(0.01)
''')

_GENERIC = _TWO_AT_ONCE + textwrap.dedent('''
    import numpy as np
    from activepose_envs.cache import cache_dir, load_or_build, write_npz

    sync = pathlib.Path(sys.argv[1])
    entry = cache_dir("test", "entry.npz")

    def build():
        with open(sync / "builds", "a") as f:  # the build's marker: one line per build
            f.write(f"{os.getpid()}\\n")
        time.sleep(1.5)  # a build that takes a while, so the other process meets it
        return np.arange(7) * os.getpid()

    barrier(sync)
    value = load_or_build(entry, lambda p: np.load(p)["x"], build, lambda p, v: write_npz(p, x=v))
    print(json.dumps(value.tolist()))
''')

_CANONICAL = _TWO_AT_ONCE + textwrap.dedent('''
    from activepose_envs.objects import make_part
    from activepose_envs.perception import RenderCompareEstimator
    from activepose_envs.perception.canonical import CanonicalConfig, canonical_views

    part = make_part("peg")
    est = RenderCompareEstimator(part)
    barrier(pathlib.Path(sys.argv[1]))
    cv = canonical_views(part, est, CanonicalConfig(K=4, noise=False))
    print(json.dumps({"from_cache": cv.from_cache, "entropies": cv.entropies.tolist()}))
''')


def _two_processes(script: str, tmp_path, cache) -> list[subprocess.CompletedProcess]:
    sync = tmp_path / "sync"
    sync.mkdir()
    path = tmp_path / "script.py"
    path.write_text(script)
    env = {**os.environ, "ACTIVEPOSE_CACHE_DIR": str(cache)}
    procs = [subprocess.Popen([sys.executable, str(path), str(sync)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for _ in range(2)]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=240)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
        assert p.returncode == 0, stderr[-3000:]
    return out


def test_two_processes_build_an_entry_once_and_the_other_waits_and_loads_it(tmp_path):
    cache = tmp_path / "cache"
    runs = _two_processes(_GENERIC, tmp_path, cache)
    builds = (tmp_path / "sync" / "builds").read_text().split()
    assert len(builds) == 1, f"built {len(builds)} times"
    values = [json.loads(r.stdout.strip().splitlines()[-1]) for r in runs]
    assert values[0] == values[1] == (np.arange(7) * int(builds[0])).tolist()  # the builder's value, for both
    entry = cache / "test" / "entry.npz"
    waited = [r for r in runs if f"waiting for another process building {entry}" in r.stderr]
    assert len(waited) == 1, [r.stderr[-500:] for r in runs]
    assert not list(entry.parent.glob("*.tmp"))  # no temporary file left behind


def test_two_processes_compute_a_parts_canonical_views_once(tmp_path):
    """The real first-use cache: two workers that meet the same part at once; one renders and
    estimates its canonical views, the other waits and loads them."""
    runs = _two_processes(_CANONICAL, tmp_path, tmp_path / "cache")
    res = [json.loads(r.stdout.strip().splitlines()[-1]) for r in runs]
    assert sorted(r["from_cache"] for r in res) == [False, True]
    assert res[0]["entropies"] == res[1]["entropies"]
    waiter = runs[[r["from_cache"] for r in res].index(True)]
    assert "waiting for another process building" in waiter.stderr and "views.npz" in waiter.stderr


def _truncate(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_a_truncated_entry_is_named_and_rebuilt(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path))
    entry = cache_dir("test", "entry.npz")
    assert entry == tmp_path / "test" / "entry.npz"
    builds = []

    def build():
        builds.append(1)
        return np.arange(1000.0)

    def read(p):
        with np.load(p) as z:
            return z["x"]

    def write(p, v):
        write_npz(p, x=v)

    load_or_build(entry, read, build, write)
    _truncate(entry)
    with caplog.at_level(logging.WARNING, logger="activepose_envs.cache"):
        value = load_or_build(entry, read, build, write)
    np.testing.assert_array_equal(value, np.arange(1000.0))
    assert len(builds) == 2
    damaged = [r.getMessage() for r in caplog.records if "is damaged" in r.getMessage()]
    assert damaged == [f"cache entry {entry} is damaged (BadZipFile: File is not a zip file); rebuilding"]
    np.testing.assert_array_equal(read(entry), value)  # the rebuilt entry is whole again


def test_a_truncated_assessor_model_is_named_not_raised(tmp_path, caplog):
    """A cached embedded-assessor model cut short reads as missing (so ``for_part`` retrains it),
    with its path in the log instead of a bare ``BadZipFile``."""
    from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig

    path = tmp_path / "assessor" / "part-model.npz"
    model = EmbeddedAssessor(np.zeros(3), np.ones(3), np.array([0.5, -0.2, 0.1, 0.0]), (1.0, 0.0), info={"views": 3})
    model.save(path)
    loaded = EmbeddedAssessor.load(path, EmbeddedConfig())
    assert loaded is not None and loaded.from_cache and loaded.info == {"views": 3}
    np.testing.assert_array_equal(loaded.coef, model.coef)
    _truncate(path)
    with caplog.at_level(logging.WARNING, logger="activepose_envs.cache"):
        assert EmbeddedAssessor.load(path, EmbeddedConfig()) is None
    assert any(f"cache entry {path} is damaged (BadZipFile" in r.getMessage() for r in caplog.records)


def test_a_truncated_estimator_model_is_rebuilt_the_same(tmp_path, monkeypatch, caplog):
    from activepose_envs.objects import make_part
    from activepose_envs.perception import model as model_mod

    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(model_mod, "_MEMORY", {})  # this test's own in-memory cache
    part = make_part("peg")
    first = model_mod.model_data_for(part.mesh, part.content_hash)
    (path,) = model_mod.estimator_cache_dir().glob("*.npz")
    _truncate(path)
    model_mod._MEMORY.clear()
    with caplog.at_level(logging.WARNING, logger="activepose_envs.cache"):
        again = model_mod.model_data_for(part.mesh, part.content_hash)
    assert any(f"cache entry {path} is damaged" in r.getMessage() and "rebuilding" in r.getMessage()
               for r in caplog.records)
    np.testing.assert_array_equal(again.grid_index, first.grid_index)
    model_mod._MEMORY.clear()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="activepose_envs.cache"):
        model_mod.model_data_for(part.mesh, part.content_hash)  # the rebuilt entry loads quietly
    assert not caplog.records


def test_an_unwritable_cache_costs_the_rebuild_not_an_error(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(blocker / "cache"))  # nothing can be created under it
    with caplog.at_level(logging.WARNING, logger="activepose_envs.cache"):
        v = load_or_build(cache_dir("test", "x.npz"), lambda p: None, lambda: np.ones(2), lambda p, v: write_npz(p, x=v))
    np.testing.assert_array_equal(v, np.ones(2))
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "without the lock" in messages and "set ACTIVEPOSE_CACHE_DIR to a writable directory" in messages
