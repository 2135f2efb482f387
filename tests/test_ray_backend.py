"""The benchmarks' trial runner on Ray: the same trials, the same outcomes, the same resumable file.

A local Ray instance (two CPUs) runs the estimation benchmark's Fixed-View trials on the peg; the
process backend runs the same seeds; the per-trial outcomes must be identical. A Ray run on a
results file that already holds a trial resumes: it adds only the trial that is missing.
"""

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("ray")

#: Fields of a method's trial record that are timings (they differ per run; the rest is the outcome).
TIMINGS = ("wall_s", "nbv_ms")


def _bench(out, trials, *extra):
    cmd = [sys.executable, "-m", "benchmarks.estimation", "--methods", "fixed_view", "--objects", "peg",
           "--placements", "random", "--trials", str(trials), "--out", str(out), *extra]
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1", "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return res


def _outcomes(out):
    recs = [json.loads(line) for line in (out / "estimation_trials.jsonl").read_text().splitlines() if line.strip()]
    outcomes = {r["key"]: {m: {k: v for k, v in rec.items() if k not in TIMINGS} for m, rec in r["methods"].items()}
                for r in recs}
    return outcomes, recs


@pytest.mark.timeout(1200)
def test_ray_runs_the_same_trials_as_the_process_pool_and_resumes(tmp_path):
    _bench(tmp_path / "proc", 2, "--workers", "1")
    proc, proc_recs = _outcomes(tmp_path / "proc")
    assert len(proc) == 2
    # A results file holding the first trial: Ray runs only the second, the first stands as written.
    (tmp_path / "ray").mkdir()
    (tmp_path / "ray" / "estimation_trials.jsonl").write_text(json.dumps(proc_recs[0]) + "\n")
    res = _bench(tmp_path / "ray", 2, "--workers", "2", "--backend", "ray")
    assert "on Ray" in res.stdout and "1 to run on Ray" in res.stdout
    ray, ray_recs = _outcomes(tmp_path / "ray")
    assert ray == proc  # identical outcomes on the same seeds
    assert sorted(r["seed"] for r in ray_recs) == [0, 1] and ray_recs[0] == proc_recs[0]  # each trial once
    assert (tmp_path / "ray" / "estimation.md").is_file()


def test_an_address_without_the_ray_backend_is_refused(tmp_path):
    res = subprocess.run([sys.executable, "-m", "benchmarks.estimation", "--address", "auto", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "--address needs --backend ray" in res.stderr
