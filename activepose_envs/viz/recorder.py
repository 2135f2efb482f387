"""``RerunRecorder``: a gymnasium wrapper that records episodes of any ActivePose env to rerun.

::

    env = RerunRecorder(gym.make("ActivePose/Estimation-v0"), path="episode.rrd")
    obs, info = env.reset(seed=0)
    ...                       # env.step(...) as usual; every reset/step is logged
    env.log_extras("hypotheses", {"poses": T_base_obj_list, "weights": w, "entropy": H, "p_amb": p})
    env.close()               # flushes the file

Sinks: ``path`` writes an ``.rrd`` file, ``spawn=True`` starts a native viewer (with ``path``
too: both), ``serve=True`` serves the recording over gRPC plus a web viewer (alone).

Timelines: ``step`` (sequence; 0 at the first reset, +1 per ``step()``; a later ``reset()``
continues the count so episodes never overlap), ``sim_time`` (duration: simulated seconds
since the first reset) and ``episode`` (sequence).

Entity paths (spatial ones in the world frame, metres; poses named ``T_<to>_<from>``):

* ``world/bodies/<body>`` — workcell meshes (static) and per-step body transforms; the true
  object pose is ``world/bodies/object`` (green).
* ``world/cameras/{wrist,world}`` — camera pose; ``.../image``: pinhole with ``rgb`` (JPEG),
  ``depth`` (uint16 mm, lossless PNG; every view in estimation, every 10th step in tracking
  and insertion by default, :class:`RecorderConfig`) and ``mask`` (segmentation, 1 = object).
* ``world/object/estimate`` — the agent's estimate (estimation, orange) or the tracker's pose
  (tracking; orange when valid, red when invalid and held).
* ``episode/reward``, ``episode/return`` — scalars; ``episode/events`` — text log.
* ``estimation/metrics/<name>`` — scalars: ``nbv_count``, ``nbv_remaining``, ``visible_px``,
  ``ik_feasible``, ``ik_pos_error_mm``, ``ik_rot_error_deg``, ``ik_time_ms``, ``moved``; at
  the end ``trans_error_mm``, ``rot_error_deg``, ``sym_trans_error_mm``,
  ``sym_rot_error_deg``, ``success``.
* ``estimation/requested_view`` — the camera pose the action asked for (frustum at
  ``.../image``; green = IK-feasible, red = infeasible, labelled with the reason).
* ``estimation/camera_path`` — visited camera positions; ``estimation/events`` — IK outcome,
  moves, stop, final score.
* Hooks (estimation): ``estimation/hypotheses/<i>`` (hypothesis i's object mesh, blue = low
  to red = high weight, labelled), ``estimation/hypothesis_weights`` (bar chart),
  ``estimation/metrics/{entropy,p_amb,top_weight}``, ``estimation/candidates/<j>``
  (candidate view j: frustum coloured by its score S and labelled; ``.../image/imagined``:
  its imagined render), ``estimation/candidate_scores`` (bar chart of S), ``estimation/nbv``
  (the chosen next-best view, yellow); the hypotheses are translucent (the true part shows
  through), and ``estimation/metrics/{entropy,top_weight,n_hypotheses}`` follow the posterior
  over the episode.
* ``tracking/trajectories/{camera,object,estimate}`` — growing line strips of the wrist
  camera, the true object and the valid tracker estimates; ``tracking/target`` — the
  commanded flange target (axes); ``tracking/observation/wrist`` — the policy's own pixels
  (``obs_type="pixels_state"``).
* ``tracking/metrics/<name>`` — ``visible_fraction``, ``pose_valid``, ``invalid_run``,
  ``action_clipped``, ``estimate_error_mm``, ``camera_distance_m``; ``tracking/events`` —
  tracker invalid (with the cause and the bodies that hide the part, ``info["hidden_by"]``) /
  valid again, pose loss, completion.
* Hooks (tracking): ``tracking/horizon`` (a predicted horizon: line + points) and
  ``tracking/tail`` (its executed part).
* ``ActivePose/PegInHole-v0``: the estimation phase as above; then ``assembly/events`` (grasp,
  tracking view, tracker validity, the outcome and its failure cause), ``assembly/metrics/<name>``
  (``force_n``, ``peak_force_n``, ``insertion_mm``, ``lateral_mm``, ``tilt_deg``, ``yaw_deg``,
  ``pose_valid``, ``socket_valid``, ``visible_fraction``, ``success``), ``world/object/estimate``
  (the tracked peg), ``assembly/socket_estimate`` (the tracked socket, axes),
  ``assembly/targets/{camera,tcp}`` (the action's flange and TCP targets) and
  ``assembly/trajectories/{tcp,peg,peg_estimate}``.

Extras (agents): call ``log_extras(name, data)`` or the typed helpers
(:meth:`RerunRecorder.log_hypotheses`, :meth:`~RerunRecorder.log_candidates`,
:meth:`~RerunRecorder.log_nbv`, :meth:`~RerunRecorder.log_horizon`) at any time; they are
stamped with the current step, i.e. the latest observation (log what you computed from
``obs_k`` before calling ``step()``). Poses are 4x4 matrices or 9-vectors in the sensing base
frame (``frame="base"``, the envs' convention) or ``frame="world"``. Register your own kinds
with :meth:`~RerunRecorder.register_extra`, or per-step callbacks with
:meth:`~RerunRecorder.add_hook` (called after the recorder's own logging of each event).
"""

from __future__ import annotations

import dataclasses
import os
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence
from urllib.parse import quote

import gymnasium as gym
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from ..camera import CameraIntrinsics, camera_intrinsics
from ..geometry import vec9_to_pose
from .scene import (
    CAMERA_COLOR,
    ESTIMATE_COLOR,
    INVALID_COLOR,
    TRUE_COLOR,
    SceneConfig,
    SceneLogger,
    camera_path,
    grow_trajectory,
    image_path,
    mujoco_camera_pose,
    pose_transform,
    render_camera,
)

# ----------------------------------------------------------------------------- entity paths
ESTIMATE = "world/object/estimate"
EPISODE_EVENTS = "episode/events"
EST_METRICS = "estimation/metrics"
EST_EVENTS = "estimation/events"
EST_REQUEST = "estimation/requested_view"
EST_CAMERA_PATH = "estimation/camera_path"
EST_HYPOTHESES = "estimation/hypotheses"
EST_HYPOTHESIS_WEIGHTS = "estimation/hypothesis_weights"
EST_CANDIDATES = "estimation/candidates"
EST_NBV = "estimation/nbv"
EST_CANDIDATE_SCORES = "estimation/candidate_scores"
TRK_TRAJECTORIES = "tracking/trajectories"
TRK_TARGET = "tracking/target"
TRK_METRICS = "tracking/metrics"
TRK_EVENTS = "tracking/events"
TRK_HORIZON = "tracking/horizon"
TRK_TAIL = "tracking/tail"
TRK_OBSERVATION = "tracking/observation"
ASM_METRICS = "assembly/metrics"
ASM_EVENTS = "assembly/events"
ASM_SOCKET_ESTIMATE = "assembly/socket_estimate"
ASM_TARGETS = "assembly/targets"
ASM_TRAJECTORIES = "assembly/trajectories"

WEB_PORT = 9090

FEASIBLE_COLOR = (40, 200, 60, 255)
NBV_COLOR = (255, 220, 0, 255)
HORIZON_COLOR = (190, 80, 255, 255)
TAIL_COLOR = (255, 255, 255, 255)
#: opacity of the hypothesis meshes (0-255): the true part shows through them
HYPOTHESIS_ALPHA = 110


@dataclass(frozen=True)
class RecorderConfig:
    """What gets logged, and how often.

    ``render_size``: resolution of the renders the recorder makes itself (the world camera;
    in tracking and in the peg-in-hole insertion also the wrist camera; the estimation env's wrist
    images are the observation's own). ``cameras``: which of ``"wrist"`` / ``"world"`` to log.
    ``image_every``: log RGB images every k-th step (poses are logged every step).
    ``depth`` / ``mask``: log those images at all. ``depth_every``: log depth every k-th step
    (``None``: every view in estimation, where each step is a new view, and every 10th control
    step in tracking and in the insertion); ``mask_every``: the same for the mask (``None``:
    with the depth). Every image is also logged at the reset and at the episode's last step.
    ``jpeg_quality``: of the logged RGB images (rerun's ``Image.compress()``; ``None``: the
    scene config's). ``compress_depth``: depth as lossless 16-bit PNG (``DepthImage.compress()``,
    millimetres) instead of a raw buffer.

    With the defaults a 200-step tracking episode at 320x240 is a few MB (raw depth and masks
    every step made it ~34 MB).
    """

    render_size: tuple[int, int] = (320, 240)
    cameras: tuple[str, ...] = ("wrist", "world")
    image_every: int = 1
    depth: bool = True
    mask: bool = True
    depth_every: int | None = None
    mask_every: int | None = None
    jpeg_quality: int | None = None
    compress_depth: bool = True
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        for name in ("image_every", "depth_every", "mask_every"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise ValueError(f"RecorderConfig.{name} must be >= 1 (or None for the default), got {v}")
        if self.jpeg_quality is not None and not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"RecorderConfig.jpeg_quality must be in [1, 100], got {self.jpeg_quality}")

    @property
    def quality(self) -> int:
        """The JPEG quality in use."""
        return int(self.jpeg_quality if self.jpeg_quality is not None else self.scene.jpeg_quality)


@dataclass
class StepEvent:
    """One logged event, as passed to hooks."""

    kind: str  # "reset" or "step"
    step: int  # value on the ``step`` timeline
    episode: int
    obs: Any
    info: dict[str, Any]
    action: Any = None
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False


Hook = Callable[["RerunRecorder", StepEvent], None]
ExtraHandler = Callable[["RerunRecorder", Any], None]


class VizSource(Protocol):
    """What a policy may implement to have :mod:`activepose_apps.inspect` log its internals."""

    def viz_extras(self) -> Iterable[tuple[str, Any]]: ...


# ----------------------------------------------------------------------------- helpers
#: Chunk batching of a recording that only goes to a file: rerun's default (a chunk every 200 ms)
#: suits a live viewer; for a file, a chunk per entity every few seconds of logging halves the
#: .rrd (each chunk carries its own schema and index columns).
FILE_FLUSH_TICK_S = 10.0
FILE_FLUSH_NUM_BYTES = 16 * 1024 * 1024


def file_batcher_config() -> rr.ChunkBatcherConfig | None:
    """The batcher for a file-only recording (``None``, rerun's own, when ``RERUN_FLUSH_TICK_SECS``
    or ``RERUN_FLUSH_NUM_BYTES`` is set: the user's settings win)."""
    if os.environ.get("RERUN_FLUSH_TICK_SECS") or os.environ.get("RERUN_FLUSH_NUM_BYTES"):
        return None
    return rr.ChunkBatcherConfig(flush_tick=FILE_FLUSH_TICK_S, flush_num_bytes=FILE_FLUSH_NUM_BYTES)


def as_pose(p: Any) -> NDArray[np.float64]:
    """A 4x4 pose from a 4x4 matrix or a 9-vector ``[x, y, z, r6d]``."""
    a = np.asarray(p, dtype=float)
    if a.shape == (4, 4):
        return a
    if a.shape == (9,):
        return vec9_to_pose(a)
    raise ValueError(f"a pose must be a 4x4 matrix or a 9-vector [x, y, z, r6d], got shape {a.shape}")


def as_positions(points: Any) -> NDArray[np.float64]:
    """(N, 3) positions from (N, 3) points, (N, 9) pose vectors or (N, 4, 4) poses."""
    a = np.asarray(points, dtype=float)
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return a[:, :3, 3]
    if a.ndim == 2 and a.shape[1] in (3, 9, 10):
        return a[:, :3]
    raise ValueError(f"expected (N, 3) points, (N, 9) pose vectors or (N, 4, 4) poses, got shape {a.shape}")


def score_colors(values: Sequence[float]) -> NDArray[np.uint8]:
    """Blue (lowest) to red (highest) RGBA colours of scores."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return np.zeros((0, 4), dtype=np.uint8)
    span = float(v.max() - v.min())
    t = (v - v.min()) / span if span > 0 else np.ones_like(v)
    lo, hi = np.array([40, 90, 255, 255]), np.array([255, 40, 40, 255])
    return np.round(lo + t[:, None] * (hi - lo)).astype(np.uint8)


def _tup(c: NDArray) -> tuple[int, int, int, int]:
    return tuple(int(x) for x in c)  # type: ignore[return-value]


def default_blueprint(kind: str, cameras: Sequence[str] = ("wrist", "world")) -> rrb.Blueprint:
    """3D workcell view, one 2D view per camera (RGB + mask, depth in a tab), metrics and events."""
    cam_views = []
    for name in cameras:
        origin = image_path(name)
        cam_views.append(rrb.Tabs(
            rrb.Spatial2DView(origin=origin, contents=["$origin/rgb", "$origin/mask"], name=f"{name} camera"),
            rrb.Spatial2DView(origin=origin, contents=["$origin/depth"], name=f"{name} depth"),
            name=f"{name} camera",
        ))
    families = {"estimation": ("estimation",), "tracking": ("tracking",),
                "assembly": ("estimation", "assembly")}.get(kind, ())
    plots: list[Any] = []
    for fam in families:
        plots.append(rrb.TimeSeriesView(origin=f"{fam}/metrics", name=f"{fam} metrics"))
    plots.append(rrb.TimeSeriesView(origin="episode", name="reward"))
    plots.append(rrb.TextLogView(origin="/", contents=["+ episode/events"] + [f"+ {f}/events" for f in families],
                                 name="events"))
    if "estimation" in families:
        plots.append(rrb.BarChartView(origin=EST_HYPOTHESIS_WEIGHTS, name="hypothesis weights"))
        plots.append(rrb.BarChartView(origin=EST_CANDIDATE_SCORES, name="candidate scores S"))
    view3d = rrb.Spatial3DView(origin="/", contents=["+ world/**", "+ estimation/**", "+ tracking/**",
                                                     "+ assembly/**"], name="workcell")
    return rrb.Blueprint(
        rrb.Horizontal(
            view3d,
            rrb.Vertical(rrb.Horizontal(*cam_views), rrb.Tabs(*plots), row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------- per-env logging
class _EpisodeLogger:
    """Logs the env-specific part of each reset/step; one subclass per env family."""

    kind = ""
    #: entity path under which :meth:`_grow` logs this family's trajectories
    trajectories_root = ""

    def __init__(self, rec: "RerunRecorder"):
        self.r = rec
        self.traj: dict[str, list[NDArray]] = {}

    def _grow(self, name: str, p: NDArray, color: tuple[int, int, int, int]) -> None:
        """Append ``p`` to trajectory ``name`` and log it (:func:`~.scene.grow_trajectory`)."""
        grow_trajectory(self.r.rec, f"{self.trajectories_root}/{name}", self.traj.setdefault(name, []), p, color)

    def on_reset(self, ev: StepEvent) -> None:
        raise NotImplementedError

    def on_step(self, ev: StepEvent) -> None:
        raise NotImplementedError

    #: default ``depth_every`` of this env family (``RecorderConfig.depth_every=None``)
    default_depth_every = 10

    def _due(self, ev: StepEvent, every: int) -> bool:
        return ev.kind == "reset" or ev.terminated or ev.truncated or ev.step % max(1, int(every)) == 0

    def images_due(self, ev: StepEvent) -> bool:
        """Log RGB images at this event (``RecorderConfig.image_every``)."""
        return self._due(ev, self.r.config.image_every)

    def depth_due(self, ev: StepEvent) -> bool:
        """Log depth at this event (``RecorderConfig.depth`` and ``depth_every``)."""
        cfg = self.r.config
        return cfg.depth and self._due(ev, cfg.depth_every or self.default_depth_every)

    def mask_due(self, ev: StepEvent) -> bool:
        """Log the mask at this event (``RecorderConfig.mask`` and ``mask_every``)."""
        cfg = self.r.config
        return cfg.mask and self._due(ev, cfg.mask_every or cfg.depth_every or self.default_depth_every)

    def camera_ids(self) -> dict[str, int]:
        ids = self.r.ids
        return {"wrist": int(ids.wrist_cam), "world": int(ids.world_cam)}

    def log_rendered_camera(self, name: str, cam: int, ev: StepEvent) -> None:
        r = self.r
        cfg = r.config
        rgb_due, depth_due, mask_due = self.images_due(ev), self.depth_due(ev), self.mask_due(ev)
        if not (rgb_due or depth_due or mask_due):
            w, h = cfg.render_size
            r.scene.log_frustum(camera_path(name), mujoco_camera_pose(r.model, r.data, cam),
                                camera_intrinsics(r.model, cam, w, h))
            return
        K, rgb, depth, mask = render_camera(r.renderer, r.model, r.data, cam, cfg.render_size, r.object_geoms,
                                            depth=depth_due, mask=mask_due)
        r.scene.log_camera(name, mujoco_camera_pose(r.model, r.data, cam), K, rgb=rgb if rgb_due else None,
                           depth=depth, mask=mask, compress_depth=cfg.compress_depth)

    def log_cameras(self, ev: StepEvent, skip: Sequence[str] = ()) -> None:
        for name, cam in self.camera_ids().items():
            if name in self.r.config.cameras and name not in skip:
                self.log_rendered_camera(name, cam, ev)


class _EstimationLogger(_EpisodeLogger):
    """``ActivePose/Estimation-v0``: observation images, the estimate, IK outcome, final score."""

    kind = "estimation"
    default_depth_every = 1  # each step is a new view

    def __init__(self, rec: "RerunRecorder"):
        super().__init__(rec)
        self.camera_positions: list[NDArray] = []
        self._series_styled: set[str] = set()

    def metric(self, name: str, value: float) -> None:
        path = f"{EST_METRICS}/{name}"
        if path not in self._series_styled:  # few steps: points read better than lines
            self.r.rec.log(path, rr.SeriesPoints(markers="circle", marker_sizes=4.0), static=True)
            self._series_styled.add(path)
        self.r.rec.log(path, rr.Scalars(float(value)))

    def log_wrist(self, ev: StepEvent) -> None:
        obs = ev.obs
        r = self.r
        T_world_cam = r.T_world_base @ np.asarray(obs["camera_pose"], dtype=float)
        Km = np.asarray(obs["intrinsics"], dtype=float)
        h, w = np.asarray(obs["rgb"]).shape[:2]
        K = CameraIntrinsics(w, h, float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]), float(Km[1, 2]))
        if "wrist" in r.config.cameras:
            rgb_due, depth_due, mask_due = self.images_due(ev), self.depth_due(ev), self.mask_due(ev)
            if rgb_due or depth_due or mask_due:
                r.scene.log_camera("wrist", T_world_cam, K, rgb=obs["rgb"] if rgb_due else None,
                                   depth=obs["depth"] if depth_due else None,
                                   mask=obs["mask"] if mask_due else None, compress_depth=r.config.compress_depth)
            else:
                r.scene.log_frustum(camera_path("wrist"), T_world_cam, K)
        self.camera_positions.append(T_world_cam[:3, 3].copy())
        r.rec.log(EST_CAMERA_PATH, rr.LineStrips3D([np.array(self.camera_positions)], colors=[CAMERA_COLOR],
                                                   radii=0.002),
                  rr.Points3D(np.array(self.camera_positions), colors=[CAMERA_COLOR], radii=0.006))

    def on_reset(self, ev: StepEvent) -> None:
        self.camera_positions = []
        self.log_wrist(ev)
        self.log_cameras(ev, skip=("wrist",))
        for path in (EST_REQUEST, ESTIMATE, EST_CANDIDATES, EST_HYPOTHESES, EST_NBV, EST_CANDIDATE_SCORES,
                     EST_HYPOTHESIS_WEIGHTS):
            self.r.scene.clear(path)
        self.r.forget_shown()
        self.metric("nbv_remaining", float(ev.obs["nbv_remaining"]))
        self.metric("nbv_count", float(ev.info.get("nbv_count", 0)))
        self.metric("visible_px", float(ev.info.get("object_visible_px", 0)))
        u = self.r.unwrapped_env
        self.r.rec.log(EST_EVENTS, rr.TextLog(
            f"reset: object {getattr(u.part, 'name', '?')}, placement {getattr(u, 'placement_name', '?')}, "
            f"NBV budget {ev.info.get('nbv_budget', '?')}, object visible in {ev.info.get('object_visible_px', 0)} px",
            level=rr.TextLogLevel.INFO))

    def on_step(self, ev: StepEvent) -> None:
        r, info, a = self.r, ev.info, ev.action
        self.log_wrist(ev)
        self.log_cameras(ev, skip=("wrist",))
        T_est = r.T_world_base @ as_pose(a["object_pose"])
        r.scene.log_object(ESTIMATE, T_est, ESTIMATE_COLOR)
        stop = bool(int(np.asarray(a["stop"])))
        ik = info.get("ik", {"requested": False})
        if ik.get("requested"):
            feasible = bool(ik.get("feasible"))
            T_req = r.T_world_base @ as_pose(a["camera_pose"])
            r.scene.log_frustum(EST_REQUEST, T_req, r.wrist_intrinsics(),
                                color=FEASIBLE_COLOR if feasible else INVALID_COLOR, line_width=0.003,
                                label="requested" if feasible else f"infeasible: {ik.get('reason', '')}")
            self.metric("ik_feasible", 1.0 if feasible else 0.0)
            self.metric("ik_pos_error_mm", ik.get("pos_error_mm", np.nan))
            self.metric("ik_rot_error_deg", ik.get("rot_error_deg", np.nan))
            self.metric("ik_time_ms", ik.get("time_ms", np.nan))
            if feasible:
                dur = info.get("motion", {}).get("duration_s", 0.0)
                r.rec.log(EST_EVENTS, rr.TextLog(
                    f"step {ev.step}: moved to the requested view ({dur:.2f} s, IK {ik.get('iterations', 0)} it, "
                    f"{ik.get('time_ms', 0):.1f} ms)", level=rr.TextLogLevel.INFO))
            else:
                r.rec.log(EST_EVENTS, rr.TextLog(
                    f"step {ev.step}: requested view infeasible ({ik.get('reason', '?')}; "
                    f"{ik.get('pos_error_mm', float('nan')):.1f} mm, {ik.get('rot_error_deg', float('nan')):.1f} deg"
                    f"{', contacts ' + str(ik.get('contacts')) if ik.get('contacts') else ''})",
                    level=rr.TextLogLevel.WARN))
        else:
            r.scene.clear(EST_REQUEST)
            why = "stop" if stop else "NBV budget spent"
            r.rec.log(EST_EVENTS, rr.TextLog(f"step {ev.step}: {why}, estimate submitted", level=rr.TextLogLevel.INFO))
        self.metric("moved", 1.0 if info.get("moved") else 0.0)
        self.metric("nbv_count", float(info.get("nbv_count", 0)))
        self.metric("nbv_remaining", float(ev.obs["nbv_remaining"]))
        self.metric("visible_px", float(info.get("object_visible_px", 0)))
        pe = info.get("pose_error")
        if pe is not None:
            for key, name in (("trans_mm", "trans_error_mm"), ("rot_deg", "rot_error_deg"),
                              ("sym_trans_mm", "sym_trans_error_mm"), ("sym_rot_deg", "sym_rot_error_deg")):
                self.metric(name, pe[key])
            ok = bool(info.get("is_success"))
            self.metric("success", 1.0 if ok else 0.0)
            r.rec.log(EST_EVENTS, rr.TextLog(
                f"final estimate: {'SUCCESS' if ok else 'failure'}; "
                f"error {pe['trans_mm']:.1f} mm, {pe['rot_deg']:.1f} deg "
                f"(symmetry-aware {pe['sym_trans_mm']:.1f} mm, {pe['sym_rot_deg']:.1f} deg) after "
                f"{info.get('nbv_count', 0)} views", level=rr.TextLogLevel.INFO if ok else rr.TextLogLevel.WARN))


class _TrackingLogger(_EpisodeLogger):
    """``ActivePose/Track*-v0``: trajectories, tracker estimate and validity, events."""

    kind = "tracking"
    trajectories_root = TRK_TRAJECTORIES

    def __init__(self, rec: "RerunRecorder"):
        super().__init__(rec)
        self._valid = True

    def metric(self, name: str, value: float) -> None:
        self.r.rec.log(f"{TRK_METRICS}/{name}", rr.Scalars(float(value)))

    def _common(self, ev: StepEvent) -> None:
        r, obs, info = self.r, ev.obs, ev.info
        self.log_cameras(ev)
        if "pixels" in obs and "wrist" in obs["pixels"] and self.images_due(ev):
            r.rec.log(f"{TRK_OBSERVATION}/wrist", rr.Image(obs["pixels"]["wrist"]).compress(
                jpeg_quality=r.scene.config.jpeg_quality))
        es = np.asarray(obs["environment_state"], dtype=float)
        valid = bool(es[9] > 0.5)
        T_est = r.T_world_base @ vec9_to_pose(es[:9])
        T_true = r.T_world_base @ np.asarray(info["privileged"]["T_base_obj"], dtype=float)
        r.scene.log_object(ESTIMATE, T_est, ESTIMATE_COLOR if valid else INVALID_COLOR)
        T_cam = mujoco_camera_pose(r.model, r.data, int(r.ids.wrist_cam))
        self._grow("camera", T_cam[:3, 3], CAMERA_COLOR)
        self._grow("object", T_true[:3, 3], TRUE_COLOR)
        if valid:
            self._grow("estimate", T_est[:3, 3], ESTIMATE_COLOR)
        self.metric("visible_fraction", info.get("visible_fraction", np.nan))
        self.metric("pose_valid", 1.0 if info.get("pose_valid") else 0.0)
        self.metric("invalid_run", info.get("invalid_run", 0))
        self.metric("estimate_error_mm", 1e3 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])))
        self.metric("camera_distance_m", float(np.linalg.norm(T_cam[:3, 3] - T_true[:3, 3])))
        if valid != self._valid:
            if valid:
                r.rec.log(TRK_EVENTS, rr.TextLog(f"step {ev.step}: tracker valid again", level=rr.TextLogLevel.INFO))
            else:
                cause = "occluder" if info.get("occluded_by_occluder") else (
                    "out of view" if not info.get("in_fov", True) else "too little visible")
                hidden = ", ".join(f"{name} {share:.2f}" for name, share in list(info.get("hidden_by", {}).items())[:3])
                r.rec.log(TRK_EVENTS, rr.TextLog(
                    f"step {ev.step}: tracker invalid ({cause}; visible {info.get('visible_fraction', 0):.2f}"
                    + (f"; hidden by {hidden}" if hidden else "") + ")",
                    level=rr.TextLogLevel.WARN))
            self._valid = valid

    def on_reset(self, ev: StepEvent) -> None:
        self.traj = {}
        self._valid = True
        for path in (TRK_TRAJECTORIES, TRK_TARGET, TRK_HORIZON, TRK_TAIL, ESTIMATE):
            self.r.scene.clear(path)
        u = self.r.unwrapped_env
        self.r.rec.log(TRK_EVENTS, rr.TextLog(
            f"reset: scenario {getattr(u, 'scenario', '?')}, object {getattr(u.part, 'name', '?')}, "
            f"tracker camera {getattr(u, 'tracker_camera', '?')}", level=rr.TextLogLevel.INFO))
        self._common(ev)

    def on_step(self, ev: StepEvent) -> None:
        r, info = self.r, ev.info
        self._common(ev)
        T_target = r.T_world_base @ as_pose(ev.action)
        r.rec.log(TRK_TARGET, pose_transform(T_target), rr.TransformAxes3D(0.05))
        self.metric("action_clipped", 1.0 if info.get("action_clipped") else 0.0)
        if info.get("pose_loss"):
            why = "object left the field of view" if not info.get("in_fov", True) else \
                f"{info.get('invalid_run', 0)} consecutive invalid frames"
            r.rec.log(TRK_EVENTS, rr.TextLog(f"step {ev.step}: POSE LOSS ({why})", level=rr.TextLogLevel.ERROR))
        elif ev.truncated:
            r.rec.log(TRK_EVENTS, rr.TextLog(
                f"step {ev.step}: episode complete without pose loss (success={bool(info.get('is_success'))})",
                level=rr.TextLogLevel.INFO))


class _AssemblyLogger(_EstimationLogger):
    """``ActivePose/PegInHole-v0``: phase 1 as ``Estimation-v0``; the hand-over (grasp, carry,
    tracking view) as events; phase 2 (insertion) with the tracked peg and socket, the camera
    and TCP targets, contact force and seat metrics."""

    kind = "assembly"
    trajectories_root = ASM_TRAJECTORIES

    def __init__(self, rec: "RerunRecorder"):
        super().__init__(rec)
        self._valid = True

    def asm_metric(self, name: str, value: Any) -> None:
        if value is None:
            return
        self.r.rec.log(f"{ASM_METRICS}/{name}", rr.Scalars(float(value)))

    def event(self, text: str, level: str = rr.TextLogLevel.INFO) -> None:
        self.r.rec.log(ASM_EVENTS, rr.TextLog(text, level=level))

    def on_reset(self, ev: StepEvent) -> None:
        for path in (ASM_SOCKET_ESTIMATE, ASM_TARGETS, ASM_TRAJECTORIES):
            self.r.scene.clear(path)
        self.traj = {}
        self._valid = True
        super().on_reset(ev)
        self.event(f"reset: estimation phase; socket in the world camera's view: "
                   f"{ev.info.get('socket_in_world_view', '?')}")

    def on_step(self, ev: StepEvent) -> None:
        a = ev.action
        estimation_action = isinstance(a, Mapping) and "object_pose" in a
        if self.r.unwrapped_env.phase == "estimate":  # still estimating: Estimation-v0's logging
            super().on_step(ev)
            return
        if estimation_action:  # the stop that handed the estimate over (grasp, carry)
            self._handover(ev)
        else:
            self._insert_step(ev)
        self._insert_common(ev)

    def _handover(self, ev: StepEvent) -> None:
        r, info = self.r, ev.info
        r.scene.log_object(ESTIMATE, r.T_world_base @ as_pose(ev.action["object_pose"]), ESTIMATE_COLOR)
        for path in (EST_REQUEST, EST_CANDIDATES, EST_NBV):
            r.scene.clear(path)
        est = info.get("estimation") or {}
        if est:
            for key, name in (("trans_mm", "trans_error_mm"), ("rot_deg", "rot_error_deg"),
                              ("sym_trans_mm", "sym_trans_error_mm"), ("sym_rot_deg", "sym_rot_error_deg")):
                if key in est:
                    self.metric(name, est[key])
            self.metric("success", 1.0 if est.get("is_success") else 0.0)
            r.rec.log(EST_EVENTS, rr.TextLog(
                f"step {ev.step}: estimate handed over: {'SUCCESS' if est.get('is_success') else 'failure'}; error "
                f"{est.get('trans_mm', float('nan')):.1f} mm, {est.get('rot_deg', float('nan')):.1f} deg after "
                f"{est.get('nbv_count', 0)} views", level=rr.TextLogLevel.INFO if est.get("is_success")
                else rr.TextLogLevel.WARN))
        g = info.get("grasp") or {}
        if g:
            self.event(f"step {ev.step}: grasp {'ok' if g.get('ok') else 'FAILED'}"
                       + (f" ({g['reason']})" if g.get("reason") else "")
                       + (f"; in hand {g['grasp_error_mm']:.1f} mm / {g['grasp_error_deg']:.1f} deg off the plan"
                          if g.get("grasp_error_mm") is not None and g.get("grasp_error_deg") is not None else "")
                       + ("; WRONG grasp pose" if g.get("wrong_pose") else ""),
                       rr.TextLogLevel.INFO if g.get("ok") and not g.get("wrong_pose") else rr.TextLogLevel.WARN)
        tv = info.get("tracking_view") or {}
        if tv:
            self.event(f"step {ev.step}: tracking view: socket visibility "
                       f"{tv.get('socket_visibility', float('nan')):.2f}" + (f", {tv['order']}" if tv.get("order") else ""))
        self.event(f"step {ev.step}: insertion phase starts")

    def _insert_step(self, ev: StepEvent) -> None:
        r, a, info = self.r, ev.action, ev.info
        for key in ("camera", "tcp"):
            if isinstance(a, Mapping) and key in a:
                r.rec.log(f"{ASM_TARGETS}/{key}", pose_transform(r.T_world_base @ as_pose(a[key])),
                          rr.TransformAxes3D(0.04))
        held = (info.get("ik") or {}).get("camera", "")
        if isinstance(held, str) and held.startswith("held"):
            self.event(f"step {ev.step}: camera {held}", rr.TextLogLevel.WARN)

    def _insert_common(self, ev: StepEvent) -> None:
        r, obs, info = self.r, ev.obs, ev.info
        self.log_cameras(ev)
        es = np.asarray(obs["environment_state"], dtype=float)
        ss = np.asarray(obs["socket_state"], dtype=float)
        valid = bool(es[9] > 0.5)
        T_peg = r.T_world_base @ vec9_to_pose(es[:9])
        r.scene.log_object(ESTIMATE, T_peg, ESTIMATE_COLOR if valid else INVALID_COLOR)
        T_sock = r.T_world_base @ vec9_to_pose(ss[:9])
        sock_valid = bool(ss[9] > 0.5)
        r.rec.log(ASM_SOCKET_ESTIMATE, pose_transform(T_sock), rr.TransformAxes3D(0.05))
        r.rec.log(ASM_SOCKET_ESTIMATE + "/label", rr.Points3D(
            [[0.0, 0.0, 0.0]], labels=["socket (tracked)" if sock_valid else "socket (not tracked)"],
            colors=[ESTIMATE_COLOR if sock_valid else INVALID_COLOR], radii=0.004))
        T_tcp = r.T_world_base @ vec9_to_pose(np.asarray(obs["tcp_pose"], dtype=float))
        self._grow("tcp", T_tcp[:3, 3], CAMERA_COLOR)
        if valid:
            self._grow("peg_estimate", T_peg[:3, 3], ESTIMATE_COLOR)
        T_true = info.get("privileged", {}).get("T_base_obj")
        if T_true is not None:
            self._grow("peg", (r.T_world_base @ np.asarray(T_true, dtype=float))[:3, 3], TRUE_COLOR)
        self.asm_metric("force_n", float(np.asarray(obs["force"]).reshape(-1)[0]))
        self.asm_metric("peak_force_n", info.get("peak_force"))
        seat = info.get("seat") or {}
        for key in ("insertion_mm", "lateral_mm", "tilt_deg", "yaw_deg"):
            self.asm_metric(key, seat.get(key))
        self.asm_metric("pose_valid", 1.0 if valid else 0.0)
        self.asm_metric("socket_valid", 1.0 if sock_valid else 0.0)
        if "visible_fraction" in info:
            self.asm_metric("visible_fraction", info["visible_fraction"])
        if valid != self._valid:
            self.event(f"step {ev.step}: peg tracker {'valid again' if valid else 'invalid'}",
                       rr.TextLogLevel.INFO if valid else rr.TextLogLevel.WARN)
            self._valid = valid
        if ev.terminated or ev.truncated:
            ok = bool(info.get("is_success"))
            cause = info.get("failure_cause")
            self.asm_metric("success", 1.0 if ok else 0.0)
            self.event(f"step {ev.step}: {'SEATED (success)' if ok else f'failure: {cause}'}"
                       + (f" (insertion outcome: {info['insertion_outcome']})" if info.get("insertion_outcome") else "")
                       + f"; insertion {seat.get('insertion_mm', float('nan')):.1f} mm, peak force "
                         f"{float(info.get('peak_force', 0.0)):.1f} N",
                       rr.TextLogLevel.INFO if ok else rr.TextLogLevel.ERROR)


# ----------------------------------------------------------------------------- the wrapper
class RerunRecorder(gym.Wrapper):
    """Record every ``reset``/``step`` of an ActivePose env to rerun (see the module docstring).

    Args:
        env: an ``ActivePose/Estimation-v0``, ``ActivePose/Track*-v0`` or ``ActivePose/PegInHole-v0``
            env, wrapped or not (anything else raises ``TypeError``).
        path: ``.rrd`` file to write.
        spawn: start a native rerun viewer and stream to it (can be combined with ``path``).
        serve: serve the recording over gRPC and a web viewer (``serve_url`` / ``web_url``);
            not combinable with ``path`` or ``spawn``.
        application_id / recording_id: rerun's ids (recording id: random if omitted).
        config: what to log (:class:`RecorderConfig`).
        blueprint: the layout sent to the viewer; ``None`` uses :func:`default_blueprint`,
            ``False`` sends none.
    """

    def __init__(self, env: gym.Env, path: str | os.PathLike | None = None, *, spawn: bool = False,
                 serve: bool = False, application_id: str = "activepose_gym", recording_id: str | None = None,
                 config: RecorderConfig = RecorderConfig(), blueprint: rrb.Blueprint | bool | None = None):
        super().__init__(env)
        if serve and (path is not None or spawn):
            raise ValueError("serve=True streams to its own gRPC server; do not combine it with path or spawn")
        if path is None and not spawn and not serve:
            raise ValueError("give a path (.rrd file), spawn=True or serve=True")
        from ..envs.estimation import EstimationEnv
        from ..envs.tracking import TrackingEnv

        try:
            from ..envs.peg_in_hole import PegInHoleEnv
        except ImportError:  # without it no PegInHoleEnv can exist: the other envs still record
            PegInHoleEnv = None  # type: ignore[assignment,misc]

        u = env.unwrapped
        if PegInHoleEnv is not None and isinstance(u, PegInHoleEnv):
            self._logger: _EpisodeLogger = _AssemblyLogger(self)
        elif isinstance(u, EstimationEnv):
            self._logger = _EstimationLogger(self)
        elif isinstance(u, TrackingEnv):
            self._logger = _TrackingLogger(self)
        else:
            raise TypeError(f"RerunRecorder records ActivePose envs (EstimationEnv, TrackingEnv, PegInHoleEnv), "
                            f"not {type(u).__name__}")
        self.kind = self._logger.kind
        self.config = config
        self.model = u.model
        self.ids = u.workcell.ids
        self.path = None if path is None else os.fspath(path)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()),
                                      batcher_config=file_batcher_config() if not (spawn or serve) else None)
        self.serve_url: str | None = None
        self.web_url: str | None = None
        cams = [c for c in config.cameras if c in self._logger.camera_ids()]
        if blueprint is None or blueprint is True:
            bp: rrb.Blueprint | None = default_blueprint(self.kind, cams)
        else:
            bp = None if blueprint is False else blueprint
        self.blueprint = bp
        self._open_sinks(spawn, serve, bp)

        self.object_geoms = np.asarray(self.ids.object_geoms)
        self.T_world_base = np.asarray(u.T_world_base, dtype=float)
        self.scene = SceneLogger(self.rec, self.model, dataclasses.replace(config.scene, jpeg_quality=config.quality),
                                 object_body=int(self.ids.object_body),
                                 object_geoms=[int(self.ids.object_visual_geom)])
        self.scene.log_static(u.data)

        self._extras: dict[str, ExtraHandler] = {
            "hypotheses": lambda r, d: r.log_hypotheses(**d),
            "candidates": lambda r, d: r.log_candidates(**d),
            "nbv": lambda r, d: r.log_nbv(**d) if isinstance(d, Mapping) else r.log_nbv(d),
            "horizon": lambda r, d: r.log_horizon(**d) if isinstance(d, Mapping) else r.log_horizon(d),
        }
        self._hooks: list[Hook] = []
        self._step = -1
        self._episode = -1
        self._sim_offset = 0.0
        self._sim_t0 = 0.0
        self._sim_now = 0.0
        self._return = 0.0
        self._shown: dict[str, int] = {}
        self._closed = False

    # ------------------------------------------------------------------ plumbing
    def _open_sinks(self, spawn: bool, serve: bool, bp: rrb.Blueprint | None) -> None:
        if serve:
            self.serve_url = self.rec.serve_grpc(default_blueprint=bp)
            rr.serve_web_viewer(web_port=WEB_PORT, connect_to=self.serve_url, open_browser=False)
            self.web_url = f"http://localhost:{WEB_PORT}/?url={quote(self.serve_url, safe='')}"
            return
        sinks: list[Any] = []
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if self.path is not None:
            sinks.append(rr.FileSink(self.path))
        self.rec.set_sinks(*sinks)
        if bp is not None:
            self.rec.send_blueprint(bp, make_active=True, make_default=True)

    @property
    def unwrapped_env(self):
        """The innermost ActivePose env."""
        return self.env.unwrapped

    @property
    def data(self):
        """The env's ``MjData`` (what the scene is logged from)."""
        return self.env.unwrapped.data

    @property
    def renderer(self):
        return self.env.unwrapped.renderer  # the env's own (one GL context per env)

    @property
    def step_index(self) -> int:
        """The current value of the ``step`` timeline (-1 before the first reset)."""
        return self._step

    @property
    def episode_index(self) -> int:
        """The current value of the ``episode`` timeline (-1 before the first reset)."""
        return self._episode

    def wrist_intrinsics(self) -> CameraIntrinsics:
        """The wrist camera's intrinsics at the env's native resolution."""
        u = self.env.unwrapped
        return u.intrinsics if self.kind in ("estimation", "assembly") else u.wrist_K_full

    def _set_time(self) -> None:
        self.rec.set_time("step", sequence=self._step)
        self.rec.set_time("episode", sequence=self._episode)
        self.rec.set_time("sim_time", duration=self._sim_now)

    def _to_world(self, T: Any, frame: str) -> NDArray[np.float64]:
        if frame not in ("base", "world"):
            raise ValueError(f"frame must be 'base' (sensing-arm base) or 'world', got {frame!r}")
        P = as_pose(T)
        return self.T_world_base @ P if frame == "base" else P

    def _positions_world(self, pts: Any, frame: str) -> NDArray[np.float64]:
        p = as_positions(pts)
        if frame == "base":
            p = p @ self.T_world_base[:3, :3].T + self.T_world_base[:3, 3]
        elif frame != "world":
            raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
        return p

    def _clear_beyond(self, root: str, n: int) -> None:
        """Clear ``root/<i>`` for the indices a previous call showed but this one does not."""
        for i in range(n, self._shown.get(root, 0)):
            self.scene.clear(f"{root}/{i}")
        self._shown[root] = n

    def forget_shown(self) -> None:
        """Forget how many indexed extras were shown (after their roots were cleared)."""
        self._shown.clear()

    def _emit(self, ev: StepEvent) -> None:
        for hook in self._hooks:
            hook(self, ev)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode += 1
        self._step += 1
        self._sim_offset = self._sim_now
        self._sim_t0 = float(self.data.time)
        self._sim_now = self._sim_offset
        self._return = 0.0
        self._set_time()
        self.scene.log_bodies(self.data)
        self.rec.log(EPISODE_EVENTS, rr.TextLog(f"episode {self._episode} reset (seed={seed})",
                                                level=rr.TextLogLevel.INFO))
        ev = StepEvent("reset", self._step, self._episode, obs, info)
        self._logger.on_reset(ev)
        self._emit(ev)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        self._sim_now = self._sim_offset + float(self.data.time) - self._sim_t0
        self._return += float(reward)
        self._set_time()
        self.scene.log_bodies(self.data)
        self.rec.log("episode/reward", rr.Scalars(float(reward)))
        self.rec.log("episode/return", rr.Scalars(self._return))
        ev = StepEvent("step", self._step, self._episode, obs, info, action, float(reward), bool(terminated),
                       bool(truncated))
        self._logger.on_step(ev)
        if terminated or truncated:
            self.rec.log(EPISODE_EVENTS, rr.TextLog(
                f"episode {self._episode} {'terminated' if terminated else 'truncated'}: return {self._return:.3f}, "
                f"success={bool(info.get('is_success', False))}", level=rr.TextLogLevel.INFO))
        self._emit(ev)
        return obs, reward, terminated, truncated, info

    def close(self):
        """Flush and close the recording, then close the env."""
        if not self._closed:
            self._closed = True
            self.rec.flush()
            if self.serve_url is None:
                self.rec.disconnect()
        super().close()

    # ------------------------------------------------------------------ extras
    def add_hook(self, hook: Hook) -> None:
        """Call ``hook(recorder, event)`` after each logged reset/step (time already set)."""
        self._hooks.append(hook)

    def register_extra(self, name: str, handler: ExtraHandler) -> None:
        """Make ``log_extras(name, data)`` call ``handler(recorder, data)``."""
        self._extras[name] = handler

    def log_extras(self, name: str, data: Any) -> None:
        """Log agent-side data at the current step.

        ``name`` is a registered kind (``"hypotheses"``, ``"candidates"``, ``"nbv"``,
        ``"horizon"`` or one added with :meth:`register_extra`; ``data`` = the keyword
        arguments of the matching ``log_*`` method) or an entity path, in which case ``data``
        may be a rerun archetype (logged as is), a number (a scalar), a string (a text log
        line) or a mapping of those (logged under ``<name>/<key>``).
        """
        handler = self._extras.get(name)
        if handler is not None:
            handler(self, data)
            return
        if hasattr(data, "as_component_batches"):
            self.rec.log(name, data)
        elif isinstance(data, str):
            self.rec.log(name, rr.TextLog(data))
        elif isinstance(data, Mapping):
            for k, v in data.items():
                self.log_extras(f"{name}/{k}", v)
        elif np.ndim(data) == 0 and isinstance(np.asarray(data).item(), (int, float, bool)):
            self.rec.log(name, rr.Scalars(float(data)))
        else:
            raise TypeError(f"log_extras({name!r}, ...): cannot log a {type(data).__name__}; pass a rerun archetype, "
                            "a number, a string or a mapping of those")

    def log_hypotheses(self, poses: Sequence[Any], weights: Sequence[float], *, entropy: float | None = None,
                       p_amb: float | None = None, frame: str = "base", labels: Sequence[str] | None = None,
                       alpha: int = HYPOTHESIS_ALPHA) -> None:
        """Top-N pose hypotheses: translucent meshes at ``estimation/hypotheses/<i>`` coloured by
        weight (blue low, red high; ``alpha`` 0-255 the opacity), labelled with their weight, a bar
        chart of the weights and the scalars ``entropy``, ``p_amb`` and ``top_weight``
        (``estimation/metrics/...``), so the posterior can be followed over the episode."""
        w = np.asarray(weights, dtype=float).reshape(-1)
        if len(poses) != len(w):
            raise ValueError(f"{len(poses)} poses but {len(w)} weights")
        if labels is not None and len(labels) != len(w):
            raise ValueError(f"{len(labels)} labels for {len(w)} hypotheses")
        colors = score_colors(w)
        colors[:, 3] = int(np.clip(alpha, 0, 255))
        for i, (T, c) in enumerate(zip(poses, colors)):
            lab = labels[i] if labels is not None else f"#{i} w={w[i]:.2f}"
            self.scene.log_object(f"{EST_HYPOTHESES}/{i}", self._to_world(T, frame), _tup(c), label=lab)
        self._clear_beyond(EST_HYPOTHESES, len(w))
        if len(w) >= 2:
            self.rec.log(EST_HYPOTHESIS_WEIGHTS, rr.BarChart(w))
        else:  # rerun 0.33 rejects one-bar charts ("should only be 1D")
            self.rec.log(EST_HYPOTHESIS_WEIGHTS, rr.Clear(recursive=False))
        if entropy is not None:
            self.rec.log(f"{EST_METRICS}/entropy", rr.Scalars(float(entropy)))
        if p_amb is not None:
            self.rec.log(f"{EST_METRICS}/p_amb", rr.Scalars(float(p_amb)))
        if len(w):
            self.rec.log(f"{EST_METRICS}/top_weight", rr.Scalars(float(w.max())))
            self.rec.log(f"{EST_METRICS}/n_hypotheses", rr.Scalars(float(len(w))))

    def log_candidates(self, poses: Sequence[Any], scores: Sequence[float], *, chosen: int | None = None,
                       imagined: Sequence[NDArray | None] | None = None, intrinsics: CameraIntrinsics | None = None,
                       frame: str = "base", labels: Sequence[str] | None = None) -> None:
        """Candidate camera views: frustums at ``estimation/candidates/<j>`` coloured by the
        score S (blue low, red high) and labelled with it (or ``labels[j]``); ``imagined[j]`` (an
        HxWx3 RGB or HxW depth image, or ``None``) is shown in frustum j at
        ``.../image/imagined``; ``chosen`` also logs :meth:`log_nbv`. The scores are also logged
        as a bar chart at ``estimation/candidate_scores``."""
        s = np.asarray(scores, dtype=float).reshape(-1)
        if len(poses) != len(s):
            raise ValueError(f"{len(poses)} poses but {len(s)} scores")
        if imagined is not None and len(imagined) != len(s):
            raise ValueError(f"{len(imagined)} imagined views for {len(s)} candidates")
        if labels is not None and len(labels) != len(s):
            raise ValueError(f"{len(labels)} labels for {len(s)} candidates")
        K0 = intrinsics or self.wrist_intrinsics()
        colors = score_colors(s)
        for j, (T, c) in enumerate(zip(poses, colors)):
            img = None if imagined is None else imagined[j]
            K = K0 if img is None else K0.scaled(np.asarray(img).shape[1], np.asarray(img).shape[0])
            path = f"{EST_CANDIDATES}/{j}"
            label = labels[j] if labels is not None else f"S={s[j]:.3f}"
            ip = self.scene.log_frustum(path, self._to_world(T, frame), K, color=_tup(c), label=label)
            if img is not None:
                a = np.asarray(img)
                self.rec.log(ip + "/imagined", rr.Image(a).compress(jpeg_quality=self.scene.config.jpeg_quality)
                             if a.ndim == 3 else rr.DepthImage(a, meter=1.0))
            else:
                self.rec.log(ip + "/imagined", rr.Clear(recursive=False))
        self._clear_beyond(EST_CANDIDATES, len(s))
        if len(s) >= 2:
            self.rec.log(EST_CANDIDATE_SCORES, rr.BarChart(s))
        else:
            self.rec.log(EST_CANDIDATE_SCORES, rr.Clear(recursive=False))
        if chosen is not None:
            self.log_nbv(poses[chosen], frame=frame, score=float(s[chosen]))

    def log_nbv(self, pose: Any, *, frame: str = "base", score: float | None = None) -> None:
        """The chosen next-best view at ``estimation/nbv`` (a yellow, thick frustum)."""
        label = "NBV" if score is None else f"NBV S={score:.3f}"
        self.scene.log_frustum(EST_NBV, self._to_world(pose, frame), self.wrist_intrinsics(), color=NBV_COLOR,
                               line_width=0.004, distance=1.5 * self.config.scene.image_plane_distance, label=label)

    def log_horizon(self, predicted: Any, *, executed: Any | None = None, frame: str = "base") -> None:
        """A predicted horizon (``tracking/horizon``: line + points) and the part of it that
        was executed (``tracking/tail``). Each is (N, 3) positions, (N, 9) pose vectors or
        (N, 4, 4) poses, e.g. of the sensing flange as in the tracking action."""
        p = self._positions_world(predicted, frame)
        self.rec.log(TRK_HORIZON, rr.LineStrips3D([p], colors=[HORIZON_COLOR], radii=0.002),
                     rr.Points3D(p, colors=[HORIZON_COLOR], radii=0.004))
        if executed is not None:
            q = self._positions_world(executed, frame)
            self.rec.log(TRK_TAIL, rr.LineStrips3D([q], colors=[TAIL_COLOR], radii=0.003),
                         rr.Points3D(q, colors=[TAIL_COLOR], radii=0.005))


__all__ = [
    "RerunRecorder", "RecorderConfig", "StepEvent", "VizSource", "default_blueprint", "score_colors",
    "as_pose", "as_positions", "file_batcher_config",
    "ESTIMATE", "EPISODE_EVENTS", "EST_METRICS", "EST_EVENTS", "EST_REQUEST", "EST_CAMERA_PATH", "EST_HYPOTHESES",
    "EST_HYPOTHESIS_WEIGHTS", "EST_CANDIDATES", "EST_CANDIDATE_SCORES", "EST_NBV", "TRK_TRAJECTORIES", "TRK_TARGET", "TRK_METRICS",
    "TRK_EVENTS", "TRK_HORIZON", "TRK_TAIL", "TRK_OBSERVATION", "ASM_METRICS", "ASM_EVENTS", "ASM_SOCKET_ESTIMATE",
    "ASM_TARGETS", "ASM_TRAJECTORIES",
]
