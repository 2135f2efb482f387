"""Helpers shared by the benchmark scripts: timing, result tables, provenance."""

from __future__ import annotations

import csv
import datetime as _dt
import os
import pathlib
import platform
import shlex
import subprocess
import sys
import time
from typing import Callable, Sequence

import numpy as np

RESULTS_DIR = pathlib.Path(__file__).resolve().parent / "results"


#: The library parts, in the order the benchmarks derive their per-part seeds from.
LIBRARY = ("flange", "keyed_shaft", "bolt_plate", "peg")


def time_calls(fn: Callable[[], object], n: int, warmup: int = 2) -> np.ndarray:
    """Wall-clock seconds of ``n`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), or ``""`` where the system does not say
    (timings in the results depend on it, not only on the number of cores)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def provenance(module: str) -> str:
    """Markdown lines naming the command, commit, date and machine of a run."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=RESULTS_DIR.parent, timeout=10).stdout.strip() or "unknown"
        # Result files being (re)written by this very run do not count as uncommitted code.
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                                ":(top,exclude)benchmarks/results"], capture_output=True, text=True,
                               cwd=RESULTS_DIR.parent, timeout=10).stdout.strip()
        if dirty:
            commit += " (+ uncommitted changes)"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    args = " ".join(shlex.quote(a) for a in sys.argv[1:])
    cpu = cpu_model()
    return "\n".join(
        [
            f"- command: `{('python -m ' + module + ' ' + args).strip()}`",
            f"- commit: {commit}",
            f"- date: {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
            f"- machine: {platform.processor() or platform.machine()}"
            + (f" ({cpu})" if cpu else "") + f", {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, MUJOCO_GL={os.environ.get('MUJOCO_GL', '?')}",
        ]
    )


def write_table(name: str, header: Sequence[str], rows: Sequence[Sequence[object]], intro: str,
                out_dir: pathlib.Path | None = None, sections: Sequence[str] = ()) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``<name>.csv`` and ``<name>.md`` (intro + markdown table + ``sections``, markdown
    text after the table) into ``out_dir`` (default: :data:`RESULTS_DIR`), replacing both files.

    Returns:
        The paths of the csv and markdown files written.
    """
    out = pathlib.Path(out_dir or RESULTS_DIR)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / f"{name}.csv", out / f"{name}.md"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    lines = [intro.rstrip(), "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(v) for v in r) + " |")
    text = "\n".join(lines) + "\n" + "".join(sec if sec.endswith("\n") else sec + "\n" for sec in sections)
    write_markdown(md_path, text)
    return csv_path, md_path


def write_markdown(md_path: pathlib.Path, text: str) -> pathlib.Path:
    """Write the generated ``text`` to ``md_path`` (ending it with a newline), replacing the file.

    Returns:
        ``md_path``.
    """
    md_path = pathlib.Path(md_path)
    md_path.write_text(text if text.endswith("\n") else text + "\n")
    return md_path


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


# ----------------------------------------------------------------------------- trial runner


def load_done(path: pathlib.Path) -> dict[str, dict]:
    """Finished trials of an interrupted run (one JSON object per line, keyed by ``key``)."""
    import json

    done: dict[str, dict] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut off by an interruption: that trial runs again
            done[rec["key"]] = rec
    return done


#: Where trials run: ``process`` (a pool of local worker processes, the default) or ``ray``
#: (one Ray task per trial, locally or on a cluster: :mod:`benchmarks.ray_backend`).
BACKENDS = ("process", "ray")


def add_backend_arguments(ap) -> None:
    """``--backend process|ray`` and ``--address`` on a benchmark's ``argparse`` parser (its
    ``--workers`` sets the local pool's, or local Ray instance's, size); check them with
    :func:`check_backend_arguments`."""
    ap.add_argument("--backend", choices=BACKENDS, default="process",
                    help="run the trials in a local process pool (default) or on Ray, one task per trial "
                         "(pip install 'activepose-gym[ray]')")
    ap.add_argument("--address", default=None,
                    help="with --backend ray: the cluster to run on ('auto': the one `ray start --head` runs here, "
                         "or ray://host:10001); default: a local Ray instance of --workers CPUs")


def check_backend_arguments(ap, args) -> None:
    """``ap.error`` (exit 2 with the message) when ``--address`` comes without ``--backend ray``
    or Ray is not installed for it."""
    if args.address and args.backend != "ray":
        ap.error("--address needs --backend ray")
    if args.backend == "ray":
        from .ray_backend import require_ray

        try:
            require_ray()
        except ImportError as e:
            ap.error(str(e))


def run_trials(jobs: Sequence[dict], worker: Callable[[dict], dict], out_jsonl: pathlib.Path,
               workers: int = 1, label: str = "trials", backend: str = "process",
               address: str | None = None) -> list[dict]:
    """Run every job not yet in ``out_jsonl``, appending each result as it finishes.

    ``jobs`` are dicts with a unique ``key``; ``worker(job)`` (a module-level function, so that
    worker processes can import it) returns a JSON-able dict. An interrupted run resumes:
    finished trials are read back, none is lost or duplicated. Only this (the driver) process
    writes ``out_jsonl``, whatever the backend.

    Args:
        workers: ``process`` backend: worker processes (1: run in this process); ``ray`` without
            ``address``: the CPUs of the local Ray instance started for the run.
        backend: ``"process"`` or ``"ray"`` (:data:`BACKENDS`; one Ray task per trial,
            :mod:`benchmarks.ray_backend`).
        address: ``ray`` only: the Ray cluster to connect to (``"auto"``, ``"ray://host:10001"``).
    """
    import contextlib
    import json
    import multiprocessing as mp

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if address and backend != "ray":
        raise ValueError("a Ray address needs backend='ray'")
    if backend == "ray":
        from .ray_backend import ray_results, require_ray

        require_ray()  # a missing Ray fails now, also when nothing is left to run
    out_jsonl.parent.mkdir(parents=True, exist_ok=True)
    done = load_done(out_jsonl)
    todo = [j for j in jobs if j["key"] not in done]
    how = "on Ray" if backend == "ray" else f"with {workers} worker(s)"
    print(f"{label}: {len(jobs)} in total, {len(jobs) - len(todo)} already done, {len(todo)} to run {how}", flush=True)
    t0 = time.time()
    with open(out_jsonl, "a+b") as fb:
        if fb.tell():  # a line cut off by an interruption: end it, so the next record starts clean
            fb.seek(-1, os.SEEK_END)
            if fb.read(1) != b"\n":
                fb.write(b"\n")
    with open(out_jsonl, "a") as f, contextlib.ExitStack() as stack:
        def record(res: dict, i: int) -> None:
            f.write(json.dumps(res) + "\n")
            f.flush()
            os.fsync(f.fileno())
            done[res["key"]] = res
            el = time.time() - t0
            print(f"\r{label}: {i}/{len(todo)} done, {el:.0f} s elapsed, ~{el / i * (len(todo) - i):.0f} s left",
                  end="", flush=True)

        if not todo:
            results = iter(())
        elif backend == "ray":
            results = stack.enter_context(contextlib.closing(ray_results(worker, todo, workers, address, label)))
        elif workers <= 1:
            results = (worker(job) for job in todo)
        else:
            pool = stack.enter_context(mp.get_context("spawn").Pool(workers))
            results = pool.imap_unordered(worker, todo)
        for i, res in enumerate(results, 1):
            record(res, i)
    if todo:
        print()
    return [done[j["key"]] for j in jobs]
