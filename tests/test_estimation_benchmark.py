"""benchmarks.estimation: an interrupted run resumes without losing or repeating a trial."""

import json
import os
import subprocess
import sys
import time

import pytest


def _run(out, trials):
    return [sys.executable, "-m", "benchmarks.estimation", "--methods", "fixed_view", "--objects", "peg",
            "--placements", "random", "--trials", str(trials), "--workers", "1", "--out", str(out)]


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.timeout(600)
def test_kill_and_resume_loses_and_repeats_nothing(tmp_path):
    out = tmp_path / "res"
    jsonl = out / "estimation_trials.jsonl"
    env = dict(os.environ)
    proc = subprocess.Popen(_run(out, 4), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    t0 = time.time()
    while time.time() - t0 < 300:
        if jsonl.is_file() and len(_records(jsonl)) >= 1:
            break
        if proc.poll() is not None:
            pytest.fail(f"the benchmark ended before the kill: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    first = _records(jsonl)
    assert 1 <= len(first) < 4, "kill the run mid-way"
    # An interruption in the middle of a write leaves a cut-off line: that trial runs again.
    with open(jsonl, "a") as f:
        f.write('{"key": "peg|random|3|embedded|fixed_view", "obj')
    res = subprocess.run(_run(out, 4), capture_output=True, text=True, env=env, timeout=500)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = jsonl.read_text().splitlines()
    recs = [json.loads(line) for line in lines if line.strip() and not line.endswith('"obj')]
    seeds = sorted(r["seed"] for r in recs)
    assert seeds == [0, 1, 2, 3], seeds  # every trial exactly once
    for r in first:  # the finished trials were kept, not rerun
        assert r in recs
    md = (out / "estimation.md").read_text()
    assert "Fixed-View" in md and "random/peg 4" in md


def test_results_of_an_earlier_version_stand_only_for_the_methods_it_carries(monkeypatch):
    from benchmarks.assembly import RESULTS_VERSION as ASM_V, version_of
    from benchmarks.estimation import CARRIED, METHOD_VERSIONS, RESULTS_VERSION, current_record
    from benchmarks.estimation import version_of as est_version_of

    # Versions 5-6 (placements that say what they are, the posterior agent) carry nothing over.
    assert CARRIED == {}
    old = {"version": 4, "methods": {"fixed_view": {"success": True}, "activepose": {"success": False}}}
    assert current_record(old) is None
    monkeypatch.setitem(CARRIED, 4, ("fixed_view",))  # a carried method's trials stand, the rest rerun
    kept = current_record(old)
    assert set(kept["methods"]) == {"fixed_view"} and set(old["methods"]) == {"fixed_view", "activepose"}
    assert current_record({"version": 1, "methods": {"fixed_view": {}}}) is None
    now = {"version": RESULTS_VERSION, "methods": {"fixed_view": {}}}
    assert current_record(now) == now
    # a method changed since the results version needs trials of its own version; the others stand
    assert est_version_of("activepose") == METHOD_VERSIONS["activepose"] > RESULTS_VERSION == est_version_of("fixed_view")
    mixed = {"version": RESULTS_VERSION, "methods": {"fixed_view": {}, "activepose": {}}}
    assert set(current_record(mixed)["methods"]) == {"fixed_view"}
    fresh = {"version": RESULTS_VERSION, "methods": {"activepose": {"version": est_version_of("activepose")}}}
    assert current_record(fresh) == fresh
    # a placement whose draws changed reruns every method's trials of it; the other placements stand
    from benchmarks.estimation import PLACEMENT_VERSIONS

    assert PLACEMENT_VERSIONS["hidden_feature"] == 2
    assert current_record({**now, "placement": "hidden_feature"}) is None
    assert current_record({**now, "placement": "hidden_feature", "placement_version": 2}) is not None
    assert current_record({**now, "placement": "high_entropy"}) == {**now, "placement": "high_entropy"}
    # Table V: version 18 (the camera's sampled route, the redraw of an all-unseen G) reruns every
    # method: none carries an earlier version's trials; a carried method keeps the version it names
    from benchmarks import assembly

    assert ASM_V == 19
    for m in ("activepose", "activepose_paper", "random_nbv+pose_servo", "fixed_view+pose_servo", "oracle+pose_servo"):
        assert version_of(m) == ASM_V
    monkeypatch.setitem(assembly.METHOD_VERSIONS, "fixed_view+pose_servo", 4)
    assert version_of("fixed_view+pose_servo") == 4 and version_of("activepose") == ASM_V


@pytest.mark.timeout(600)
def test_trials_of_another_motion_mode_are_kept_apart(tmp_path):
    """``--motion straight`` in a directory that holds trials of the default planned motion runs its
    own trials and tabulates only those, in its own files (tables, runs); the planned ones stay,
    are not counted as done, and their tables are left as they were."""
    out = tmp_path / "res"
    env = dict(os.environ)
    for extra in ([], ["--motion", "straight"]):
        res = subprocess.run(_run(out, 1) + extra, capture_output=True, text=True, env=env, timeout=500)
        assert res.returncode == 0, res.stderr[-2000:]
    recs = _records(out / "estimation_trials.jsonl")
    assert sorted(r.get("motion", "straight") for r in recs) == ["planned", "straight"]
    assert len({r["key"] for r in recs}) == 2
    planned_md = (out / "estimation.md").read_text()
    straight_md = (out / "estimation_straight.md").read_text()
    assert "random/peg 1" in planned_md and "random/peg 1" in straight_md
    assert "arm motion between views: `planned`" in planned_md
    assert "arm motion between views: `straight`" in straight_md and "estimation.md" in straight_md
    for stem, motion in (("estimation", "planned"), ("estimation_straight", "straight")):
        runs = json.loads((out / f"{stem}_runs.json").read_text())
        assert [r["motion"] for r in runs] == [motion], runs
        assert ("--motion straight" in runs[0]["provenance"]) == (motion == "straight")
