"""Self-supervised labelling of random views for the embedded assessor, in parallel processes.

Each training view of :class:`~policies.assessors.embedded.EmbeddedAssessor` costs one render
(~25 ms) and one run of the render-and-compare estimator (~140 ms with its two threads): the
estimator's entropy and its top-1 error are the labels, and the renderer's state of the view
(:func:`~policies.assessors.view_state.state_row`) is kept with them for the geometry stage.  That is the whole training cost, so
:func:`label_training_views` spreads the views over ``workers`` processes (one estimator
thread each; two processes label ~25 % more views per second on two cores than one process
with two estimator threads, measured in docs/experiments/ambiguity.md).

**Any number of workers gives the same views and labels.**  View ``i`` is drawn from its own
generator ``np.random.default_rng([seed, i])`` (pose, camera and depth noise), and the
estimator's result does not depend on its thread count, so ``workers=1`` and ``workers=8``
train the same model; the worker count is not part of the model's cache key.

The workers are fresh interpreters (``python -m policies.assessors.labelling JOB OUT``), not
``multiprocessing`` children: a user's script that trains an assessor on first use needs no
``if __name__ == "__main__"`` guard, and no EGL context or thread is forked.  The parent labels
views while they start: every process takes the next unclaimed block of :data:`CLAIM_BLOCK`
views (an exclusive file creation in a shared temporary folder) until none is left, so a late
or slow process simply labels fewer.  Nothing is lost when a worker fails (or is still running
:data:`WORKER_GRACE_S` after the others finished: it is killed): a
:class:`LabellingWarning` gives its exit status and the end of its stderr, and the blocks it
had claimed are labelled again in this process (the same views, so the same result); an
interrupted parent kills its workers.  Estimators other than
:class:`~activepose_envs.perception.RenderCompareEstimator` (a user's own, which a fresh
process cannot rebuild) and parts that cannot be pickled are labelled in this process only.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import pickle
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
from numpy.typing import NDArray

from activepose_envs.perception.crops import CROP_SIZE
from .view_state import STATE_COLUMNS, state_row

#: environment variable that sets the default number of labelling processes
WORKERS_ENV = "ACTIVEPOSE_LABEL_WORKERS"
#: below this many views per worker, starting a process (~5 s of imports) costs more than it saves
MIN_VIEWS_PER_WORKER = 48
#: views per claim: the processes take the next unclaimed block as they go (work sharing)
CLAIM_BLOCK = 4
#: seconds a worker may still run after this process has labelled its own share (its start-up
#: plus one block take ~10 s); a worker still running then is killed and its views relabelled here
WORKER_GRACE_S = 300.0


class LabellingWarning(RuntimeWarning):
    """A labelling worker process failed; its views were labelled again in this process."""


@dataclass(frozen=True)
class SamplerSettings:
    """What a worker needs to draw the same views as the parent (the :class:`ViewSampler` ranges
    and the top-1 error tolerance, metres / degrees)."""

    standoff_m: tuple[float, float] = (0.3, 0.5)
    elevation_deg: tuple[float, float] = (10.0, 85.0)
    error_tol: tuple[float, float] = (0.005, 5.0)


@dataclass
class LabelledCrops:
    """Labelled views, in view-index order (views with an empty mask or an invalid estimate dropped)."""

    index: NDArray[np.int64]  #: the view indices kept
    crops: NDArray[np.uint8]  #: (n, 224, 224, 3) object-centred crops
    entropy: NDArray[np.float64]  #: the estimator's normalised entropy per view
    wrong: NDArray[np.bool_]  #: top-1 estimate off the rendered pose by more than the tolerance
    #: (n, 6) the renderer's ground truth of each view (:data:`~policies.assessors.view_state.STATE_COLUMNS`:
    #: rest pose, twin-rule feature visibility, feature and mask pixels, elevation, standoff)
    state: NDArray[np.float64]

    @classmethod
    def empty(cls) -> "LabelledCrops":
        return cls(np.zeros(0, np.int64), np.zeros((0, CROP_SIZE, CROP_SIZE, 3), np.uint8), np.zeros(0), np.zeros(0, bool),
                   np.zeros((0, len(STATE_COLUMNS))))

    @classmethod
    def concat(cls, parts: list["LabelledCrops"]) -> "LabelledCrops":
        """Merge shares of several workers back into view-index order."""
        parts = [p for p in parts if len(p.index)]
        if not parts:
            return cls.empty()
        idx = np.concatenate([p.index for p in parts])
        order = np.argsort(idx, kind="stable")
        return cls(idx[order], np.concatenate([p.crops for p in parts])[order],
                   np.concatenate([p.entropy for p in parts])[order], np.concatenate([p.wrong for p in parts])[order],
                   np.concatenate([p.state for p in parts])[order])


def view_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of training view ``index`` (independent of how views are split over workers)."""
    return np.random.default_rng([int(seed), int(index)])


def default_workers() -> int:
    """``$ACTIVEPOSE_LABEL_WORKERS`` if set, else the machine's cores (at most 8)."""
    env = os.environ.get(WORKERS_ENV)
    if env:
        try:
            w = int(env)
        except ValueError:
            raise ValueError(f"{WORKERS_ENV} must be a positive integer, got {env!r}") from None
        if w < 1:
            raise ValueError(f"{WORKERS_ENV} must be a positive integer, got {env!r}")
        return w
    return max(1, min(8, os.cpu_count() or 1))


def rebuildable(estimator: Any) -> bool:
    """Whether a worker process can rebuild ``estimator`` (a :class:`RenderCompareEstimator`)."""
    from activepose_envs.perception import RenderCompareEstimator
    from activepose_envs.perception.canonical import underlying_estimator

    return type(underlying_estimator(estimator)) is RenderCompareEstimator


def iter_labelled(part, estimator, indices, seed: int, settings: SamplerSettings,
                  sequential: bool = False) -> Iterator[tuple]:
    """Yield ``(index, crop, entropy, wrong, view, hypotheses)`` for the training views ``indices``
    of ``part`` (in this process), skipping views with < 20 mask pixels or an invalid estimate
    (no pose: an entropy of 1 would be an artefact of the estimator, not of the image).
    ``sequential``: draw the views one after another from ``default_rng(seed)`` (how the
    benchmarks' held-out sets are drawn) instead of view ``i`` from :func:`view_rng`."""
    from activepose_envs.geometry import pose_error
    from activepose_envs.perception.crops import object_crop
    from activepose_envs.perception.views import ViewSampler

    shared = np.random.default_rng(seed) if sequential else None
    with ViewSampler(part, standoff_m=settings.standoff_m, elevation_deg=settings.elevation_deg) as vs:
        for i in indices:
            v = vs.sample(shared if shared is not None else view_rng(seed, i))
            if v.mask_pixels < 20:
                continue
            hyp = estimator.estimate(v.obs)
            if not hyp.valid:
                continue
            dt, dr = pose_error(hyp.best, v.T_cam_obj)
            wrong = dt > settings.error_tol[0] or dr > settings.error_tol[1]
            yield int(i), object_crop(v.obs.rgb, v.obs.mask, CROP_SIZE), float(hyp.entropy), bool(wrong), v, hyp


def _ticking(indices, tick: Callable[[], None] | None) -> Iterator[int]:
    """``indices``, calling ``tick()`` once each view is done (when the next one is asked for)."""
    for i in indices:
        yield i
        if tick is not None:
            tick()


def label_in_process(part, estimator, indices, seed: int, settings: SamplerSettings,
                     tick: Callable[[], None] | None = None) -> LabelledCrops:
    """Label the training views ``indices`` here (no worker processes); ``tick()`` after each view."""
    rows = [(i, c, h, w, state_row(v))
            for i, c, h, w, v, _ in iter_labelled(part, estimator, _ticking(indices, tick), seed, settings)]
    if not rows:
        return LabelledCrops.empty()
    i, c, h, w, st = zip(*rows)
    return LabelledCrops(np.asarray(i, np.int64), np.stack(c), np.asarray(h, float), np.asarray(w, bool), np.stack(st))


def _single_thread(estimator: Any):
    """A one-thread :class:`RenderCompareEstimator` with ``estimator``'s config (same results)."""
    from activepose_envs.perception import RenderCompareEstimator
    from activepose_envs.perception.canonical import underlying_estimator

    base = underlying_estimator(estimator)
    if base.config.threads == 1:
        return base
    return RenderCompareEstimator(base.mesh, dataclasses.replace(base.config, threads=1))


def label_training_views(part, estimator, n: int, seed: int, settings: SamplerSettings = SamplerSettings(),
                         workers: int | None = None) -> LabelledCrops:
    """Render and label training views ``0 .. n-1`` of ``part`` with ``estimator``.

    ``workers`` processes share them (``None``: :func:`default_workers`); fewer when there are
    fewer than :data:`MIN_VIEWS_PER_WORKER` views per process, one (this process) when the
    estimator cannot be rebuilt in another process.  The result is the same for every
    ``workers``; a failed worker's views are labelled here (:class:`LabellingWarning`)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    w = default_workers() if workers is None else int(workers)
    if w < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    w = max(1, min(w, n // MIN_VIEWS_PER_WORKER))
    from activepose_envs.progress import progress_bar

    with progress_bar(n, f"labelling {getattr(part, 'name', 'part')} training views", unit="view") as bar:
        if w == 1 or not rebuildable(estimator):
            return label_in_process(part, estimator, range(n), seed, settings, tick=lambda: bar.update(1))
        local = _single_thread(estimator)
        try:  # the part renders the views, the estimator's own mesh + config label them
            payload = pickle.dumps({"part": part, "mesh": local.mesh, "config": local.config, "n": n, "seed": seed,
                                    "settings": settings})
        except (pickle.PicklingError, TypeError, AttributeError):  # not transferable: label here
            return label_in_process(part, estimator, range(n), seed, settings, tick=lambda: bar.update(1))
        return _label_in_workers(part, local, n, seed, settings, w, payload, bar)


def _label_in_workers(part, local, n: int, seed: int, settings: SamplerSettings, w: int, payload: bytes,
                      bar) -> LabelledCrops:
    """:func:`label_training_views` in this process and ``w - 1`` workers; ``bar`` counts every
    process's finished views (each worker appends a byte to ``progress<k>`` per view)."""
    with tempfile.TemporaryDirectory(prefix="activepose-label-") as tmp:
        tmpd = pathlib.Path(tmp)
        (tmpd / "claims").mkdir()
        (tmpd / "job.pkl").write_bytes(payload)
        procs = []
        own = [0]

        def show() -> None:
            done = own[0] + sum(f.stat().st_size for f in tmpd.glob("progress*"))
            bar.update(min(n, done) - bar.n)

        def tick() -> None:
            own[0] += 1
            show()

        try:
            for k in range(1, w):
                procs.append(_start_worker(tmpd, k))
            results = [label_in_process(part, local, claimed_views(tmpd / "claims", n), seed, settings, tick=tick)]
            t_wait = time.monotonic()
            while any(p[0].poll() is None for p in procs) and time.monotonic() - t_wait < WORKER_GRACE_S:
                show()  # the workers' last views
                time.sleep(0.5)
            show()
            grace = max(0.1, WORKER_GRACE_S - (time.monotonic() - t_wait))
            failed = []
            for p in procs:
                res, problem = _collect(*p, grace_s=grace)
                if res is not None:
                    results.append(res)
                else:
                    failed.append(str(p[1]))
                    warnings.warn(LabellingWarning(problem + "\nits views are labelled again in this process"),
                                  stacklevel=3)
            if failed:  # nothing is lost: the failed workers' blocks again, here (the same views, the same labels)
                redo = [i for b in _blocks_of(tmpd / "claims", failed + [""]) for i in range(b * CLAIM_BLOCK,
                                                                                                min(n, (b + 1) * CLAIM_BLOCK))]
                results.append(label_in_process(part, local, redo, seed, settings))
        finally:
            for proc, *_ in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return LabelledCrops.concat(results)


def claimed_views(claims: pathlib.Path, n: int, block: int = CLAIM_BLOCK, owner: str = "0") -> Iterator[int]:
    """The views ``0 .. n-1`` of the blocks this process claims first (``O_CREAT | O_EXCL`` of
    ``claims/<block>``, which then holds ``owner``: exactly one process gets each block)."""
    for b in range((n + block - 1) // block):
        try:
            fd = os.open(claims / str(b), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            continue
        try:
            os.write(fd, owner.encode())
        finally:
            os.close(fd)
        yield from range(b * block, min(n, (b + 1) * block))


def _blocks_of(claims: pathlib.Path, owners: list[str]) -> list[int]:
    """The blocks claimed by ``owners`` (``""``: a claim whose owner died before writing it)."""
    return sorted(int(f.name) for f in claims.iterdir() if f.read_text() in owners)


def _start_worker(tmp: pathlib.Path, k: int):
    out, err = tmp / f"out{k}.npz", tmp / f"err{k}.txt"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)  # import what the parent imports
    env.setdefault("OMP_NUM_THREADS", "1")
    with open(err, "wb") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "policies.assessors.labelling", str(tmp / "job.pkl"), str(out)],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=ferr, env=env)
    return proc, k, out, err


def _collect(proc: subprocess.Popen, k: int, out: pathlib.Path, err: pathlib.Path, grace_s: float = WORKER_GRACE_S
             ) -> tuple[LabelledCrops | None, str]:
    """Worker ``k``'s labelled views, or ``None`` and what went wrong (killed after ``grace_s`` more seconds)."""
    try:
        rc = proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None, f"labelling worker {k} was still running {WORKER_GRACE_S:.0f} s after the others finished (killed)"
    if rc == 0 and out.is_file():
        try:
            with np.load(out) as z:
                return LabelledCrops(z["index"], z["crops"], z["entropy"], z["wrong"], z["state"]), ""
        except (OSError, KeyError, ValueError) as exc:
            return None, f"labelling worker {k} wrote an unreadable result ({exc})"
    tail = err.read_text(errors="replace")[-2000:] if err.is_file() else ""
    return None, f"labelling worker {k} failed (exit status {rc}); its stderr ends with:\n{tail}"


def _worker_main(job_path: str, out_path: str) -> None:
    import activepose_envs  # noqa: F401  (selects the GL backend before mujoco is imported)
    from activepose_envs.perception import RenderCompareEstimator

    with open(job_path, "rb") as f:
        job = pickle.load(f)
    t0 = time.perf_counter()
    est = RenderCompareEstimator(job["mesh"], job["config"])
    claims = pathlib.Path(job_path).parent / "claims"  # shared with the parent and the other workers
    owner = pathlib.Path(out_path).stem.removeprefix("out")
    with open(pathlib.Path(job_path).parent / f"progress{owner}", "ab", buffering=0) as progress:
        res = label_in_process(job["part"], est, claimed_views(claims, job["n"], owner=owner), job["seed"],
                               job["settings"], tick=lambda: progress.write(b"."))
    tmp = pathlib.Path(out_path).with_suffix(".partial.npz")
    np.savez(tmp, index=res.index, crops=res.crops, entropy=res.entropy, wrong=res.wrong, state=res.state,
             seconds=time.perf_counter() - t0)
    os.replace(tmp, out_path)  # the parent never reads a half-written file


if __name__ == "__main__":  # a worker process (see label_training_views)
    if len(sys.argv) != 3:
        raise SystemExit("usage: python -m policies.assessors.labelling JOB.pkl OUT.npz (started by the assessor)")
    _worker_main(sys.argv[1], sys.argv[2])


__all__ = ["LabelledCrops", "LabellingWarning", "SamplerSettings", "claimed_views", "default_workers", "iter_labelled",
           "label_in_process", "label_training_views", "rebuildable", "view_rng"]
