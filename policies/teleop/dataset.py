"""Recording tracking demonstrations as a local LeRobotDataset (format v3, no hub).

Features (LeRobot conventions): ``observation.state`` (9) = ``agent_pos`` (sensing flange
pose, xyz + R6D), ``observation.environment_state`` (10) = tracker object pose + validity,
``action`` (9) = the commanded flange target, and ``observation.images.wrist`` (video,
H x W x 3) rendered offscreen. One LeRobot ``task`` string per scenario.

Nothing is lost on interruption, even a hard one: each finished episode is saved
(``save_episode``) and made durable on disk before the next starts (LeRobot's parquet
writers are closed, so every saved episode has complete data, ``meta/episodes`` and video
files of its own). A ``KeyboardInterrupt`` or error mid-episode discards only that episode's
buffer and finalises the dataset. A root left by ``SIGKILL``, an OOM kill or a timeout is
repaired when it is opened again (:func:`repair_dataset`: back to its last durable episode,
the unfinished one dropped with a one-line message), and recording resumes (appends) there.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .perturbation import ActionPerturbation

if TYPE_CHECKING:
    from .dagger import DAggerExecutor

os.environ.setdefault("HF_HUB_OFFLINE", "1")

STATE_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21"]
TASKS = {
    "linear": "keep the part in view while it moves along a long straight line",
    "circular": "keep the part in view while it circles and turns about a point on the table",
    "occlusion": "keep the part in view while an occluder passes in front of it",
    "random": "keep the part in view while it moves unpredictably in 3D",
}


def features(image_size: tuple[int, int] | None = (224, 224)) -> dict[str, dict[str, Any]]:
    """The LeRobot feature spec of a tracking demonstration (``image_size=None``: no wrist video)."""
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": (10,), "names": STATE_NAMES + ["valid"]},
        "action": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
    }
    if image_size is not None:
        w, h = image_size
        feats["observation.images.wrist"] = {"dtype": "video", "shape": (h, w, 3),
                                             "names": ["height", "width", "channels"]}
    return feats


@dataclass
class EpisodeOutcome:
    saved: bool
    success: bool
    frames: int
    seed: int


def _check_resumable(info_file: pathlib.Path, image_size: tuple[int, int] | None) -> None:
    """Refuse to append to an existing dataset whose wrist-video feature does not match
    ``image_size`` (``None`` = state-only): LeRobot would otherwise fail mid-episode or
    silently record frames of another size."""
    import json

    try:
        feats = json.loads(info_file.read_text()).get("features", {})
    except (OSError, ValueError) as e:
        raise ValueError(f"{info_file} is not a readable LeRobot info.json ({e}); choose another root") from e
    root = info_file.parent.parent
    video = feats.get("observation.images.wrist")
    if image_size is None and video is not None:
        raise ValueError(f"{root} has wrist video; record into it with images (drop --state-only / "
                         "image_size=None) or choose another root")
    if image_size is not None and video is None:
        raise ValueError(f"{root} has no wrist video; record into it state-only (--state-only / "
                         "image_size=None) or choose another root")
    if image_size is not None:
        hw = tuple(int(x) for x in video.get("shape", ())[:2])
        if hw and hw != (image_size[1], image_size[0]):
            raise ValueError(f"{root} stores {hw[1]}x{hw[0]} (width x height) wrist frames, not "
                             f"{image_size[0]}x{image_size[1]}; record with its image size or choose another root")


@dataclass
class RepairReport:
    """What :func:`repair_dataset` changed in a dataset root left by a hard stop.

    ``kept_episodes`` / ``kept_frames``: the durable episodes that remain (``0..kept_episodes-1``);
    ``dropped_episodes``: indices of the unfinished episodes that were discarded; ``removed``:
    root-relative paths of the files and folders deleted; ``rewritten``: metadata files rewritten
    to match the kept episodes.
    """

    root: pathlib.Path
    kept_episodes: int
    kept_frames: int
    dropped_episodes: list[int] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    rewritten: list[str] = field(default_factory=list)

    def summary(self, max_paths: int = 6) -> str:
        """One line naming what was dropped and what was kept."""
        dropped = (f"dropped unfinished episode{'s' if len(self.dropped_episodes) > 1 else ''} "
                   f"{', '.join(map(str, self.dropped_episodes))}" if self.dropped_episodes
                   else "no episode lost")
        paths = self.removed[:max_paths] + ([f"... {len(self.removed) - max_paths} more"]
                                            if len(self.removed) > max_paths else [])
        files = f"; removed {', '.join(paths)}" if paths else ""
        fixed = f"; rewrote {', '.join(self.rewritten)}" if self.rewritten else ""
        return (f"repaired {self.root} after an unclean stop: kept {self.kept_episodes} episodes "
                f"({self.kept_frames} frames), {dropped}{files}{fixed}")


def _read_parquet(path: pathlib.Path, columns: list[str] | None = None):
    """The table at ``path``, or ``None`` when it is unreadable (e.g. no footer: its writer was
    killed before closing it)."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except (OSError, ValueError):  # pyarrow.ArrowInvalid is a ValueError
        return None


def _episode_stats(row: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """The per-episode statistics stored in a ``meta/episodes`` row (``stats/<feature>/<stat>``)."""
    stats: dict[str, dict[str, np.ndarray]] = {}
    for key, value in row.items():
        if key.startswith("stats/") and value is not None:
            feature, stat = key[len("stats/"):].rsplit("/", 1)
            stats.setdefault(feature, {})[stat] = np.asarray(value, dtype=np.float64 if stat != "count" else np.int64)
    return stats


def repair_dataset(root: str | os.PathLike) -> RepairReport | None:
    """Bring a LeRobot v3 dataset root left by a hard stop (``SIGKILL``, OOM, timeout) back to
    its last durable episode, in place.

    An episode is durable when its ``meta/episodes`` row is readable, its rows in the data file
    are complete (``length`` rows, ``dataset_from_index..dataset_to_index``) and its video files
    exist; the durable episodes are the longest run ``0..N-1`` of such episodes. Everything of
    later (unfinished) episodes is removed: data, metadata and video files no durable episode
    uses, their frames staged under ``images/`` and the encoders' ``tmp*`` folders; rows of
    unfinished episodes inside a readable file are filtered out. ``meta/info.json`` (episode and
    frame totals), ``meta/stats.json`` (re-aggregated from the kept episodes' own statistics) and
    an unreadable ``meta/tasks.parquet`` are rewritten to match, ``info.json`` last, so an
    interrupted repair can simply run again. Returns ``None`` when the root was already
    consistent; raises ``ValueError`` when ``meta/info.json`` itself cannot be read.
    """
    import pandas as pd
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_info, load_stats, load_tasks, write_info, write_stats, write_tasks

    root = pathlib.Path(root)
    try:
        info = load_info(root)
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{root / 'meta' / 'info.json'} cannot be read ({e}); the dataset's description is "
                         "lost, so record into another root") from e
    video_keys = [k for k, ft in info.features.items() if ft.get("dtype") == "video"]
    rel = lambda p: p.relative_to(root).as_posix()  # noqa: E731

    # Episode rows from every readable meta/episodes file.
    meta_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    meta_rows: dict[pathlib.Path, list[dict[str, Any]]] = {}
    unreadable_meta = []
    for f in meta_files:
        table = _read_parquet(f)
        if table is None:
            unreadable_meta.append(f)
        else:
            meta_rows[f] = table.to_pylist()
    rows = sorted((r for rs in meta_rows.values() for r in rs), key=lambda r: r["episode_index"])

    # The durable prefix: contiguous indices whose data rows and videos are complete.
    data_cols: dict[pathlib.Path, Any] = {}

    def data_complete(row: dict[str, Any]) -> pathlib.Path | None:
        path = root / info.data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        if path not in data_cols:
            data_cols[path] = _read_parquet(path, ["episode_index", "index"]) if path.is_file() else None
        table = data_cols[path]
        if table is None:
            return None
        ep = table.column("episode_index").to_numpy()
        idx = table.column("index").to_numpy()[ep == row["episode_index"]]
        ok = (len(idx) == row["length"] and len(idx) > 0 and int(idx.min()) == row["dataset_from_index"]
              and int(idx.max()) + 1 == row["dataset_to_index"])
        return path if ok else None

    def videos_complete(row: dict[str, Any]) -> list[pathlib.Path] | None:
        paths = []
        for key in video_keys:
            c, f = row.get(f"videos/{key}/chunk_index"), row.get(f"videos/{key}/file_index")
            if c is None or f is None:
                return None
            path = root / info.video_path.format(video_key=key, chunk_index=c, file_index=f)
            if not path.is_file() or path.stat().st_size == 0:
                return None
            paths.append(path)
        return paths

    kept: list[dict[str, Any]] = []
    used_data: set[pathlib.Path] = set()
    used_videos: set[pathlib.Path] = set()
    for row in rows:
        if row["episode_index"] != len(kept):
            break
        data_path, video_paths = data_complete(row), videos_complete(row)
        if data_path is None or video_paths is None:
            break
        kept.append(row)
        used_data.add(data_path)
        used_videos.update(video_paths)
    n_kept = len(kept)
    kept_frames = int(sum(r["length"] for r in kept))

    # Unfinished episodes: counted in info.json, present in metadata, or staged under images/.
    dropped = {r["episode_index"] for r in rows[n_kept:]} | set(range(n_kept, info.total_episodes))
    for d in (root / "images").glob("*/episode-*"):
        try:
            dropped.add(int(d.name.split("-")[-1]))
        except ValueError:
            pass
    dropped = {i for i in dropped if i >= n_kept}

    removed: list[str] = []
    rewritten: list[str] = []

    def remove(path: pathlib.Path) -> None:
        removed.append(rel(path) + ("/" if path.is_dir() else ""))
        shutil.rmtree(path) if path.is_dir() else path.unlink()

    def rewrite_filtered(path: pathlib.Path, table) -> None:
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        rewritten.append(rel(path))

    keep_ids = list(range(n_kept))
    for f in unreadable_meta:
        remove(f)
    for f, rs in meta_rows.items():
        ids = {r["episode_index"] for r in rs}
        if not ids & set(keep_ids):
            remove(f)
        elif not ids <= set(keep_ids):
            table = pq.read_table(f)
            rewrite_filtered(f, table.filter(pc.is_in(table.column("episode_index"), value_set=_int_array(keep_ids))))
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        if f not in used_data:
            remove(f)
        elif not set(data_cols[f].column("episode_index").to_numpy().tolist()) <= set(keep_ids):
            table = pq.read_table(f)
            rewrite_filtered(f, table.filter(pc.is_in(table.column("episode_index"), value_set=_int_array(keep_ids))))
    for f in sorted((root / "videos").glob("*/chunk-*/file-*.mp4")):
        if f not in used_videos:
            remove(f)
    for d in sorted((root / "images").glob("*/episode-*")):  # frames staged for an unfinished episode
        remove(d)
    for d in sorted(root.glob("tmp*")):  # video encoders' scratch folders (tempfile.mkdtemp(dir=root))
        if d.is_dir():
            remove(d)
    for top in ("data", "videos", "meta/episodes"):  # chunk folders left empty
        for d in sorted((root / top).glob("**/"), reverse=True):
            if d != root / top and d.is_dir() and not any(d.iterdir()):
                d.rmdir()

    # Metadata that must describe exactly the kept episodes.
    tasks_path = root / "meta" / "tasks.parquet"
    if n_kept == 0:
        if tasks_path.exists():
            remove(tasks_path)
        total_tasks = 0
    else:
        try:
            total_tasks = len(load_tasks(root))
        except (OSError, ValueError):
            names = list(dict.fromkeys(t for r in kept for t in r["tasks"]))
            write_tasks(pd.DataFrame({"task_index": range(len(names))}, index=pd.Index(names, name="task")), root)
            rewritten.append("meta/tasks.parquet")
            total_tasks = len(names)
    try:
        stats_ok = load_stats(root) is not None or n_kept == 0
    except (OSError, ValueError):
        stats_ok = False
    if dropped or not stats_ok:
        stats_path = root / "meta" / "stats.json"
        if n_kept:
            write_stats(aggregate_stats([_episode_stats(r) for r in kept]), root)
            rewritten.append("meta/stats.json")
        elif stats_path.exists():
            remove(stats_path)
    splits = {"train": f"0:{n_kept}"} if n_kept else {}
    if (info.total_episodes, info.total_frames, info.total_tasks, info.splits) != (n_kept, kept_frames,
                                                                                   total_tasks, splits):
        info.total_episodes, info.total_frames, info.total_tasks, info.splits = n_kept, kept_frames, total_tasks, splits
        write_info(info, root)
        rewritten.append("meta/info.json")
    if not (removed or rewritten):
        return None
    return RepairReport(root, n_kept, kept_frames, sorted(dropped), removed, rewritten)


def _int_array(values: list[int]):
    import pyarrow as pa

    return pa.array(values, type=pa.int64())


def _check_writer_internals(dataset) -> None:
    """Refuse a LeRobot whose writer lacks the state :meth:`DemoRecorder._make_durable` uses."""
    meta, writer = dataset.meta, dataset.writer
    missing = [name for obj, name in ((meta, "_close_writer"), (meta, "latest_episode"), (meta, "episodes"),
                                      (writer, "close_writer"), (writer, "_latest_episode"))
               if not hasattr(obj, name)]
    if missing:
        import lerobot

        raise RuntimeError(f"lerobot {getattr(lerobot, '__version__', '?')} lacks {missing} used to make each "
                           "episode durable; install the version pinned in requirements.lock (lerobot 0.6.1)")


class DemoRecorder:
    """Append tracking episodes to a LeRobotDataset at ``root`` (created or resumed).

    ``image_size=None`` records a state-only dataset (no wrist video; the env may then use
    ``obs_type="state"``), e.g. for quick training runs.  Resuming a dataset whose wrist video
    (present or not, and its frame size) does not match ``image_size`` raises ``ValueError``
    before the dataset is opened.

    Every saved episode is durable at once (its own data, ``meta/episodes`` and video files,
    complete on disk), so a hard kill loses at most the episode being recorded. Opening a root
    that a kill left behind repairs it first (:func:`repair_dataset`): the report is kept in
    ``repair`` and printed as one line to stderr, and new episodes follow the durable ones.
    """

    def __init__(self, root: str | os.PathLike, repo_id: str = "local/activepose_tracking", fps: int = 10,
                 image_size: tuple[int, int] | None = (224, 224)):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = pathlib.Path(root)
        self.repo_id = repo_id
        self.with_images = image_size is not None
        info_file = self.root / "meta" / "info.json"
        self.repair: RepairReport | None = None
        if info_file.is_file():
            _check_resumable(info_file, image_size)
            self.repair = repair_dataset(self.root)
            if self.repair is not None:
                print(self.repair.summary(), file=sys.stderr, flush=True)
            self.dataset = LeRobotDataset.resume(repo_id, root=self.root)
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise FileExistsError(f"{self.root} exists and is not a LeRobot dataset; choose an empty folder")
            self.dataset = LeRobotDataset.create(repo_id, fps=fps, features=features(image_size), root=self.root,
                                                 robot_type="dual_panda_activepose", use_videos=self.with_images)
        _check_writer_internals(self.dataset)

    @property
    def num_episodes(self) -> int:
        return int(self.dataset.num_episodes)

    def record_episode(self, env, policy, seed: int, task: str,
                       keep_failed: bool = False, on_step: Callable[[int], None] | None = None,
                       perturbation: ActionPerturbation | None = None,
                       executor: DAggerExecutor | None = None,
                       max_steps: int | None = None) -> EpisodeOutcome:
        """Run one episode of ``policy`` in ``env`` (``obs_type="pixels_state"``) and save it.

        Failed episodes (pose-loss) are discarded unless ``keep_failed``. With ``perturbation``
        (DART, :mod:`policies.teleop.perturbation`) the env executes the policy's target
        disturbed by it, while the recorded ``action`` is the policy's own target. With ``executor``
        (DAgger, :mod:`policies.teleop.dagger`; ``policy`` is then the expert that labels) the env
        executes what the executor chooses (the learner's target, or the expert's when it takes
        over) and the recorded ``action`` is ``policy``'s label for the visited state.
        With ``max_steps`` only the first ``max_steps`` control steps of the scenario's motion
        are recorded (the motion itself is the full episode's); the episode then counts as
        successful when the part was not lost by then.
        """
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 (or None for the whole episode), got {max_steps}")
        if perturbation is not None and executor is not None:
            raise ValueError("use either a DART perturbation or a DAgger executor, not both")
        obs, info = env.reset(seed=seed)
        if perturbation is not None:
            perturbation.reset(seed)
        if self.with_images and "pixels" not in obs:
            raise ValueError("record with obs_type='pixels_state' so the wrist images are stored "
                             "(or create the recorder with image_size=None for a state-only dataset)")
        policy.reset(obs, info)
        if executor is not None:
            executor.reset(obs, info, seed)
        n = 0
        try:
            while True:
                action = np.asarray(policy.act(obs), dtype=np.float32)
                frame = {
                    "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
                    "observation.environment_state": np.asarray(obs["environment_state"], dtype=np.float32),
                    "action": action,
                    "task": task,
                }
                if self.with_images:
                    frame["observation.images.wrist"] = obs["pixels"]["wrist"]
                self.dataset.add_frame(frame)
                n += 1
                if executor is not None:
                    executed = executor.executed(action, obs, info)
                elif perturbation is not None:
                    executed = perturbation.executed(action)
                else:
                    executed = action
                obs, _, terminated, truncated, info = env.step(executed)
                if on_step:
                    on_step(n)
                if terminated or truncated:
                    break
                if max_steps is not None and n >= max_steps:
                    info = {**info, "is_success": True}  # the part is still tracked at the cut
                    break
        except BaseException:
            self.dataset.clear_episode_buffer()
            raise
        success = bool(info.get("is_success", False))
        if success or keep_failed:
            self.dataset.save_episode()
            self._make_durable()
            return EpisodeOutcome(True, success, n, seed)
        self.dataset.clear_episode_buffer()
        return EpisodeOutcome(False, success, n, seed)

    def _make_durable(self) -> None:
        """Put the episode ``save_episode`` just wrote completely on disk, and start the next
        episode in new files.

        LeRobot keeps its data and ``meta/episodes`` parquet writers open for the whole session
        (episode rows buffered, footers written only by ``finalize``), so until then nothing
        saved is readable. Closing both writers writes the footers now; clearing the writers'
        "latest episode" state, as ``LeRobotDataset.resume`` starts, makes the next episode open
        the next data / metadata / video file instead of reopening (truncating) this one.
        ``meta.episodes`` gets this episode's row (without statistics, like ``load_episodes``),
        which is what that rotation reads.
        """
        ds = self.dataset
        meta, writer = ds.meta, ds.writer
        row = {k: (v[0] if isinstance(v, list) else v) for k, v in meta.latest_episode.items()
               if not k.startswith("stats/")}
        try:
            writer.close_writer()  # data/chunk-*/file-*.parquet footer
            meta._close_writer()  # flush the buffered episode row, meta/episodes/... footer
        finally:
            if meta.episodes is None:
                meta.episodes = []
            elif not isinstance(meta.episodes, list):  # the HF dataset loaded by resume()
                meta.episodes = meta.episodes.to_list()
            meta.episodes.append(row)
            meta.latest_episode = None
            writer._latest_episode = None

    def finalize(self) -> None:
        """Close the dataset (idempotent); every saved episode is already on disk."""
        self.dataset.finalize()
