"""The trial runner's Ray backend: one Ray task per trial, results written by the driver.

:func:`benchmarks.common.run_trials` with ``backend="ray"`` sends every trial that is not yet in
its JSONL file to Ray as one task (``num_cpus=1``) and appends each result as it comes back, in
the driver process: workers never touch the file, so an interrupted run resumes exactly as with
the process pool.

Per-part state (the estimation benchmark's estimator, assessors and agents, the tracking
benchmark's envs and diffusion trackers) lives where it does for the process pool: in the trial
module's process-level caches (``benchmarks.estimation._CACHE``, ``benchmarks.tracking._ENVS`` /
``_TRACKERS``, ...). Ray runs successive tasks in the same long-lived worker processes (CPU tasks
have no call limit), so a worker process builds a part's state on its first trial of that part
and reuses it for the next ones, as a pool worker does; a task per trial keeps Ray's scheduling,
retries of tasks lost with a node and load balancing across a cluster. The run reports how many
worker processes on how many nodes ran its trials.

A first-use cache entry (a part's assessor, canonical views, ...) is built once per machine:
concurrent workers wait for one build (:mod:`activepose_envs.cache`).

Ray is imported only here, only when the backend is chosen (``pip install activepose-gym[ray]``).
"""

from __future__ import annotations

import os
from typing import Callable, Iterator, Sequence

#: How to install the backend (named by every error about a missing Ray).
INSTALL_HINT = "pip install 'activepose-gym[ray]'"
#: Settings the driver's environment passes on to a cluster's workers (``--address``: the
#: workers were started by ``ray start`` with that shell's environment; a local instance inherits
#: the driver's whole environment). Secrets (an ``OPENAI_API_KEY``) are not passed: set them in
#: the environment of ``ray start`` on each node.
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "MENAGERIE_ROOT", "ACTIVEPOSE_CACHE_DIR", "ACTIVEPOSE_VLM_MODEL",
                 "OPENAI_BASE_URL", "HF_HUB_OFFLINE", "WANDB_MODE", "NUMBA_CACHE_DIR")


def require_ray():
    """The ``ray`` module; ``ImportError`` naming :data:`INSTALL_HINT` when it is not installed."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"the Ray backend (--backend ray) needs Ray: {INSTALL_HINT} ({e})") from e
    return ray


def init_ray(address: str | None = None, workers: int = 1) -> bool:
    """Connect to the Ray cluster at ``address`` (``"auto"``: the one ``ray start`` runs on this
    machine; ``"ray://host:10001"``: a remote one) or, without one, start a local instance of
    ``workers`` CPUs. Does nothing if Ray is already initialised in this process.

    Returns whether this call initialised Ray (the caller then shuts it down)."""
    ray = require_ray()
    if ray.is_initialized():
        return False
    if address:
        env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        ray.init(address=address, runtime_env={"env_vars": env} if env else None)
    else:
        ray.init(num_cpus=max(1, int(workers)), include_dashboard=False)
    return True


def _run_trial(worker: Callable[[dict], dict], job: dict) -> tuple[dict, str, int]:
    """One trial in a Ray worker process: ``worker(job)``, and the node and process it ran in."""
    import ray

    return worker(job), ray.get_runtime_context().get_node_id(), os.getpid()


def ray_results(worker: Callable[[dict], dict], jobs: Sequence[dict], workers: int = 1, address: str | None = None,
                label: str = "trials") -> Iterator[dict]:
    """``worker(job)`` of every job, one Ray task each, yielded in the driver as they finish.

    Starts (and at the end stops) a local Ray instance of ``workers`` CPUs unless Ray is already
    initialised or ``address`` names a cluster (:func:`init_ray`). A trial that raises stops the
    run with its exception (the trials still running are cancelled; those already yielded stand)."""
    ray = require_ray()
    started = init_ray(address, workers)
    pending: dict = {}
    nodes: set[str] = set()
    processes: set[tuple[str, int]] = set()
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        print(f"{label}: on Ray ({'cluster at ' + address if address else 'local instance'}, {cpus} CPUs: "
              f"up to {cpus} trials at once)", flush=True)
        task = ray.remote(num_cpus=1)(_run_trial)
        pending = {task.remote(worker, job): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                pending.pop(ref)
                res, node, pid = ray.get(ref)
                nodes.add(node)
                processes.add((node, pid))
                yield res
    finally:
        for ref in pending:
            ray.cancel(ref)
        if processes:
            print(f"\n{label}: ran in {len(processes)} Ray worker process(es) on {len(nodes)} node(s)", flush=True)
        if started:
            ray.shutdown()
