"""Replaying a recorded tracking demonstration (a LeRobotDataset) in 3D with rerun.

``lerobot-dataset-viz`` plots a dataset's state and action vectors; this shows one episode in
the workcell::

    activepose-inspect --dataset data/activepose_tracking --episode 0 --out demo0.rrd
    rerun demo0.rrd

Per frame (timelines ``frame_index``, sequence, and ``timestamp``, duration; the ``step``
timeline is the frame index too):

* ``world/bodies/...`` -- the static workcell and the sensing arm, posed by IK from
  ``observation.state`` (the flange pose ``bTe``; the dataset records no joint angles, so the
  arm is *a* configuration that reaches it; the manipulation arm, the occluder and the true
  part are not recorded and not drawn);
* ``world/cameras/wrist`` -- the wrist camera (``bTe`` and the camera mount) with its pinhole
  and, where the dataset has ``observation.images.wrist``, the video frame at ``.../image/rgb``;
* ``world/object/estimate`` -- the part (``--object``, default ``flange``: the dataset does not
  say which part it saw) at the tracked pose of ``observation.environment_state``, orange when
  valid, red when not;
* ``replay/target`` -- the action (the commanded flange target, axes);
  ``replay/trajectories/{camera,estimate,target}`` -- growing paths;
* ``replay/metrics/{valid,camera_distance_m,ik_error_mm}`` and ``replay/events`` (the
  dataset, episode, task, validity changes).

Frames are read with ``LeRobotDataset(repo_id, root=..., episodes=[n], video_backend="pyav")``
(PyAV decodes the video; torchcodec needs FFmpeg's shared libraries). ``repo_id`` defaults to
``local/<root folder name>``, the convention of :mod:`policies.teleop.record`.
"""

from __future__ import annotations

import json
import os
import pathlib
import uuid
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from ..geometry import vec9_to_pose
from .recorder import file_batcher_config
from .scene import (CAMERA_COLOR, ESTIMATE_COLOR, INVALID_COLOR, SceneConfig, SceneLogger, camera_path,
                    grow_trajectory, image_path, pose_transform)

STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
ACTION_KEY = "action"
WRIST_KEY = "observation.images.wrist"

REPLAY_TARGET = "replay/target"
REPLAY_TRAJECTORIES = "replay/trajectories"
REPLAY_METRICS = "replay/metrics"
REPLAY_EVENTS = "replay/events"
ESTIMATE = "world/object/estimate"
TARGET_COLOR = (255, 255, 255, 255)


@dataclass(frozen=True)
class ReplayConfig:
    """``object``: the part to draw at the tracked pose (library name or CAD path);
    ``jpeg_quality``: of the logged video frames; ``image_every``: log every k-th frame's image;
    ``arm``: pose the sensing arm by IK (else only the camera is drawn)."""

    object: str = "flange"
    jpeg_quality: int = 80
    image_every: int = 1
    arm: bool = True

    def __post_init__(self) -> None:
        if self.image_every < 1:
            raise ValueError(f"image_every must be >= 1, got {self.image_every}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")


def default_repo_id(root: str | os.PathLike) -> str:
    """``local/<folder name>``: the repo id :mod:`policies.teleop.record` gives a root by default."""
    return f"local/{pathlib.Path(root).resolve().name}"


def dataset_info(root: str | os.PathLike) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobotDataset root (``FileNotFoundError`` saying what is missing)."""
    info_file = pathlib.Path(root) / "meta" / "info.json"
    if not info_file.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset root ({info_file} missing); give the folder that "
                                "holds meta/, data/ and videos/")
    return json.loads(info_file.read_text())


def load_episode(root: str | os.PathLike, episode: int, repo_id: str | None = None):
    """The frames of one episode as a ``LeRobotDataset`` (PyAV video decoding)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = dataset_info(root)
    n = int(info.get("total_episodes", 0))
    if not 0 <= int(episode) < n:
        raise ValueError(f"episode {episode} is not in {root} (it has episodes 0..{n - 1})")
    missing = {STATE_KEY, ENV_KEY} - set(info.get("features", {}))
    if missing:
        raise ValueError(f"{root} has no {sorted(missing)}: replay needs a tracking dataset "
                         f"({STATE_KEY} = flange pose, {ENV_KEY} = tracked part pose + validity)")
    return LeRobotDataset(repo_id or default_repo_id(root), root=root, episodes=[int(episode)], video_backend="pyav")


def _to_rgb(img: Any) -> NDArray[np.uint8]:
    a = np.asarray(img.numpy() if hasattr(img, "numpy") else img)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)  # CHW -> HWC
    if a.dtype != np.uint8:
        a = np.clip(np.round(a * 255.0 if a.max() <= 1.0 + 1e-6 else a), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def replay_blueprint(with_video: bool) -> rrb.Blueprint:
    """3D workcell, the wrist video, the replay metrics and events."""
    right: list[Any] = []
    if with_video:
        right.append(rrb.Spatial2DView(origin=image_path("wrist"), name="wrist camera"))
    right.append(rrb.Tabs(rrb.TimeSeriesView(origin=REPLAY_METRICS, name="replay metrics"),
                          rrb.TextLogView(origin=REPLAY_EVENTS, name="events")))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="/", contents=["+ world/**", "+ replay/**"], name="workcell"),
                       rrb.Vertical(*right), column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame_index"), collapse_panels=True)


def replay_episode(root: str | os.PathLike, episode: int, path: str | os.PathLike | None = None, *,
                   repo_id: str | None = None, config: ReplayConfig = ReplayConfig(), spawn: bool = False,
                   application_id: str = "activepose_dataset") -> dict[str, Any]:
    """Log one recorded episode to rerun (see the module docstring): an ``.rrd`` at ``path``
    and/or a spawned viewer. Returns a summary (frames, task, fps, whether it had video)."""
    from ..objects import resolve_object
    from ..workcell import T_FLANGE_CAM, compile_workcell

    if path is None and not spawn:
        raise ValueError("give a path (.rrd file) or spawn=True")
    ds = load_episode(root, episode, repo_id)
    fps = float(ds.fps)
    with_video = WRIST_KEY in ds.meta.features
    part = resolve_object(config.object)
    wc = compile_workcell(part.mesh, part.collision)
    model, ids = wc.model, wc.ids
    data = wc.make_data()
    mujoco.mj_resetDataKeyframe(model, data, ids.key_home)
    mujoco.mj_kinematics(model, data)
    sensing_bodies = {b for b in range(model.nbody) if model.body(b).name.startswith("sensing/")}
    skip = [b for b in range(model.nbody)
            if (int(model.body_weldid[b]) != 0 or int(model.body_mocapid[b]) >= 0)
            and not (config.arm and b in sensing_bodies)]

    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()),
                             batcher_config=None if spawn else file_batcher_config())
    sinks: list[Any] = []
    if spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if path is not None:
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(os.fspath(path)))
    rec.set_sinks(*sinks)
    rec.send_blueprint(replay_blueprint(with_video), make_active=True, make_default=True)
    scene = SceneLogger(rec, model, SceneConfig(jpeg_quality=config.jpeg_quality), object_body=int(ids.object_body),
                        object_geoms=[int(ids.object_visual_geom)], skip_bodies=skip)
    scene.log_static(data)

    T_world_base = wc.T_world_base("sensing")
    ik = None
    if config.arm:
        from ..kinematics import ArmIK

        ik = ArmIK(wc, "sensing", "flange")
    traj: dict[str, list[NDArray]] = {"camera": [], "estimate": [], "target": []}

    def grow(name: str, p: NDArray, color) -> None:
        grow_trajectory(rec, f"{REPLAY_TRAJECTORIES}/{name}", traj[name], p, color)

    task = ""
    valid_before: bool | None = None
    n = len(ds)
    a = ids.object_qpos
    for i in range(n):
        item = ds[i]
        fi = int(item["frame_index"]) if "frame_index" in item else i
        rec.set_time("frame_index", sequence=fi)
        rec.set_time("step", sequence=fi)
        rec.set_time("timestamp", duration=float(item["timestamp"]) if "timestamp" in item else fi / fps)
        if i == 0:
            task = str(item.get("task", ""))
            rec.log(REPLAY_EVENTS, rr.TextLog(
                f"dataset {root}, episode {episode}: {n} frames at {fps:g} fps; task: {task or '?'}; part drawn: "
                f"{part.name} (the dataset does not record which part)", level=rr.TextLogLevel.INFO))
        T_be = vec9_to_pose(np.asarray(item[STATE_KEY], dtype=float))
        es = np.asarray(item[ENV_KEY], dtype=float)
        valid = bool(es[9] > 0.5)
        T_bo = vec9_to_pose(es[:9])
        T_wo = T_world_base @ T_bo
        if ik is not None:
            data.qpos[a: a + 3] = T_wo[:3, 3]  # the part where the tracker saw it (for the IK's checks)
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, T_wo[:3, :3].ravel())
            data.qpos[a + 3: a + 7] = q
            res = ik.solve(T_be, data.qpos)
            data.qpos[ids.sensing_qpos] = res.q
            mujoco.mj_kinematics(model, data)
            scene.log_bodies(data)
            rec.log(f"{REPLAY_METRICS}/ik_error_mm", rr.Scalars(1e3 * float(res.pos_error)
                                                                 if np.isfinite(res.pos_error) else np.nan))
        T_wc = T_world_base @ T_be @ T_FLANGE_CAM
        img = _to_rgb(item[WRIST_KEY]) if with_video and i % config.image_every == 0 else None
        h, w = (img.shape[:2] if img is not None else
                tuple(ds.meta.features[WRIST_KEY]["shape"][:2]) if with_video else (480, 640))
        K = wc.image_intrinsics("wrist", int(w), int(h))
        scene.log_camera("wrist", T_wc, K, rgb=img)
        grow("camera", T_wc[:3, 3], CAMERA_COLOR)
        scene.log_object(ESTIMATE, T_wo, ESTIMATE_COLOR if valid else INVALID_COLOR)
        if valid:
            grow("estimate", T_wo[:3, 3], ESTIMATE_COLOR)
        if ACTION_KEY in item:
            T_target = T_world_base @ vec9_to_pose(np.asarray(item[ACTION_KEY], dtype=float))
            rec.log(REPLAY_TARGET, pose_transform(T_target), rr.TransformAxes3D(0.05))
            grow("target", T_target[:3, 3], TARGET_COLOR)
        rec.log(f"{REPLAY_METRICS}/valid", rr.Scalars(1.0 if valid else 0.0))
        rec.log(f"{REPLAY_METRICS}/camera_distance_m", rr.Scalars(float(np.linalg.norm(T_wc[:3, 3] - T_wo[:3, 3]))))
        if valid_before is not None and valid != valid_before:
            rec.log(REPLAY_EVENTS, rr.TextLog(f"frame {fi}: tracker {'valid again' if valid else 'invalid'}",
                                              level=rr.TextLogLevel.INFO if valid else rr.TextLogLevel.WARN))
        valid_before = valid
    rec.flush()
    rec.disconnect()
    return {"frames": n, "task": task, "fps": fps, "video": with_video, "camera": camera_path("wrist")}


__all__ = ["ReplayConfig", "default_repo_id", "dataset_info", "load_episode", "replay_blueprint", "replay_episode",
           "REPLAY_TARGET", "REPLAY_TRAJECTORIES", "REPLAY_METRICS", "REPLAY_EVENTS"]
