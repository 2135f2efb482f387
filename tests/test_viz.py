"""Rerun episode recordings: what a user opening the .rrd relies on, read back from the file."""

import os
from collections import defaultdict

import gymnasium as gym
import numpy as np
import pytest
import rerun as rr
from rerun.experimental import RrdReader

import activepose_envs  # noqa: F401
from activepose_envs.envs import action_from_poses
from activepose_envs.envs.tracking import TrackingConfig
from activepose_envs.geometry import vec9_to_pose
from activepose_apps.inspect import main as inspect_main
from activepose_apps.inspect import make_env_and_policy, run_episode
from activepose_envs.viz import RecorderConfig, RerunRecorder
from activepose_envs.viz.scene import simplify_mesh
from activepose_envs.workcell import T_FLANGE_CAM
from policies.tracking import PoseServoPolicy

TRACK_STEPS = 15
ARM_LINKS = [f"/world/bodies/{arm}/link{i}" for arm in ("sensing", "manip") for i in range(8)]
CAMERA_IMAGES = [f"/world/cameras/{c}/image/{k}" for c in ("wrist", "world") for k in ("rgb", "depth", "mask")]


class Rrd:
    """The chunks of a recording grouped by entity, with column helpers."""

    def __init__(self, path):
        store = RrdReader(path).store()
        schema = store.schema()
        self.paths = set(schema.entity_paths())
        self.timelines = {str(c).split(":")[-1].rstrip(")") for c in schema.index_columns()}
        self.chunks = defaultdict(list)
        for ch in store.stream():
            self.chunks[ch.entity_path].append(ch)

    def static_rows(self, entity, column):
        out = []
        for ch in self.chunks[entity]:
            rb = ch.to_record_batch()
            if ch.is_static and column in rb.schema.names:
                out += [v for v in rb.column(column).to_pylist() if v is not None]
        return out

    def temporal(self, entity, column, timeline="step"):
        """``[(time, value)]`` sorted by time, rows that carry ``column`` only."""
        out = []
        for ch in self.chunks[entity]:
            if ch.is_static:
                continue
            rb = ch.to_record_batch()
            if column not in rb.schema.names:
                continue
            out += [(t, v) for t, v in zip(rb.column(timeline).to_pylist(), rb.column(column).to_pylist())
                    if v is not None]
        return sorted(out, key=lambda tv: tv[0])


@pytest.fixture(scope="module")
def estimation(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "estimation.rrd"
    env, policy = make_env_and_policy("ActivePose/Estimation-v0", "candidates", views=2, seed=0, placement="random")
    rec = RerunRecorder(env, path=path)
    events = []

    def hook(r, ev):  # an estimator's per-step internals, logged the way agents will
        events.append(ev)
        T = ev.info["privileged"]["T_base_obj"]
        flipped = T @ np.diag([1.0, -1.0, -1.0, 1.0])
        r.log_hypotheses([T, flipped], [0.8, 0.2], entropy=0.5, p_amb=0.2)

    rec.add_hook(hook)
    summary = run_episode(rec, policy, seed=0)
    T_world_base = rec.T_world_base.copy()
    rec.close()
    return Rrd(path), path, events, summary, T_world_base


@pytest.fixture(scope="module")
def tracking(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "tracking.rrd"
    env = gym.make("ActivePose/TrackLinear-v0", config=TrackingConfig(n_steps=TRACK_STEPS), obs_type="pixels_state")
    rec = RerunRecorder(env, path=path)
    actions = []

    def hook(r, ev):  # what a diffusion tracker will log: its predicted horizon and executed tail
        if ev.action is not None:
            actions.append(np.asarray(ev.action))
        if len(actions) >= 2:
            vel = actions[-1][:3] - actions[-2][:3]
            horizon = actions[-1][:3] + np.arange(1, 9)[:, None] * vel
            r.log_horizon(horizon, executed=np.array(actions[-4:]))

    rec.add_hook(hook)
    summary = run_episode(rec, PoseServoPolicy(), seed=0)
    rec.log_extras("extras/score", 1.5)
    rec.log_extras("extras/note", "hello")
    rec.log_extras("extras/stats", {"a": 1, "b": 2.0})
    rec.log_extras("extras/points", rr.Points3D([[0.0, 0.0, 0.5]]))
    rec.register_extra("custom", lambda r, d: r.rec.log("extras/custom", rr.Scalars(d["value"])))
    rec.log_extras("custom", {"value": 3.0})
    with pytest.raises(TypeError, match="cannot log"):
        rec.log_extras("extras/bad", object())
    # Candidate views with imagined renders (any env with the wrist camera can show them).
    T_cam = vec9_to_pose(actions[-1]) @ T_FLANGE_CAM  # the last commanded flange pose, as a camera
    rec.log_extras("candidates", {"poses": [T_cam, T_cam], "scores": [0.2, 0.9], "chosen": 1,
                                  "imagined": [np.zeros((60, 80, 3), np.uint8), np.full((60, 80), 0.4, np.float32)]})
    rec.close()
    return Rrd(path), path, summary


# ----------------------------------------------------------------------------- estimation
def test_estimation_recording_has_workcell_cameras_and_agent_entities(estimation):
    rrd, path, events, summary, _ = estimation
    assert summary["success"] and summary["steps"] == 3  # two moves, then stop
    expected = ARM_LINKS + CAMERA_IMAGES + [
        "/world/bodies/world", "/world/bodies/object", "/world/bodies/manip/hand", "/world/bodies/sensing/attachment",
        "/world/cameras/wrist/image", "/world/object/estimate", "/estimation/requested_view/image",
        "/estimation/camera_path", "/estimation/candidates/0/image", "/estimation/nbv/image",
        "/estimation/hypotheses/0", "/estimation/hypotheses/1", "/estimation/hypothesis_weights",
        "/estimation/metrics/nbv_count", "/estimation/metrics/ik_feasible", "/estimation/metrics/entropy",
        "/estimation/metrics/p_amb", "/estimation/metrics/trans_error_mm", "/estimation/events", "/episode/events",
    ]
    assert not set(expected) - rrd.paths
    assert {"step", "sim_time", "episode"} <= rrd.timelines
    assert rrd.static_rows("/", "ViewCoordinates:xyz")  # z up


def test_every_step_is_on_both_timelines_and_meshes_are_static(estimation):
    rrd, _, events, summary, _ = estimation
    n = summary["steps"] + 1  # reset + steps
    for entity in ["/world/cameras/wrist/image/rgb", "/world/cameras/world/image/depth",
                   "/world/bodies/sensing/link7"]:
        col = "EncodedImage:blob" if entity.endswith("rgb") else (
            "EncodedDepthImage:blob" if entity.endswith("depth") else "Transform3D:translation")
        assert [t for t, _ in rrd.temporal(entity, col)] == list(range(n)), entity
    sim = [t for t, _ in rrd.temporal("/world/bodies/sensing/link7", "Transform3D:translation", "sim_time")]
    assert len(sim) == n and sim[0].total_seconds() == 0.0
    assert all(b >= a for a, b in zip(sim, sim[1:])) and sim[-1].total_seconds() > 0.5  # the arm moved twice
    # Geometry once, statically; the links move only by their transforms.
    for link in ARM_LINKS:
        meshes = rrd.static_rows(link, "Mesh3D:vertex_positions")
        assert len(meshes) == 1, link
        assert not rrd.temporal(link, "Mesh3D:vertex_positions")
    assert rrd.static_rows("/world/bodies/world", "Transform3D:translation")  # the table never moves
    assert not rrd.temporal("/world/bodies/world", "Transform3D:translation")


def test_logged_camera_pose_and_images_are_the_observation(estimation):
    rrd, _, events, _, T_world_base = estimation
    logged = dict(rrd.temporal("/world/cameras/wrist", "Transform3D:translation"))
    for ev in events:
        want = (T_world_base @ ev.obs["camera_pose"])[:3, 3]
        np.testing.assert_allclose(np.asarray(logged[ev.step]).reshape(3), want, atol=1e-6)
    K = np.asarray(rrd.temporal("/world/cameras/wrist/image", "Pinhole:image_from_camera")[0][1]).reshape(3, 3)
    np.testing.assert_allclose(K.T, events[0].obs["intrinsics"], atol=1e-3)  # rerun stores column-major
    # Depth in millimetres as a 16-bit PNG, losslessly within 1 mm of the observation, at every view.
    import io

    from PIL import Image

    pngs = rrd.temporal("/world/cameras/wrist/image/depth", "EncodedDepthImage:blob")
    assert [t for t, _ in pngs] == [ev.step for ev in events]
    assert rrd.temporal("/world/cameras/wrist/image/depth", "EncodedDepthImage:media_type")[0][1] == ["image/png"]
    depth_mm = np.asarray(Image.open(io.BytesIO(bytes(pngs[0][1][0]))), dtype=np.uint16)
    assert depth_mm.shape == events[0].obs["depth"].shape
    assert np.abs(depth_mm / 1000.0 - events[0].obs["depth"]).max() <= 0.0005 + 1e-6
    masks = rrd.temporal("/world/cameras/wrist/image/mask", "SegmentationImage:buffer")
    mask = np.frombuffer(bytes(masks[0][1][0]), dtype=np.uint8).reshape(events[0].obs["mask"].shape)
    assert mask.any() and np.array_equal(mask, events[0].obs["mask"])


def test_estimate_ik_outcome_and_final_error_are_logged(estimation):
    rrd, _, events, summary, T_world_base = estimation
    est = rrd.temporal("/world/object/estimate", "Transform3D:translation")
    assert [t for t, _ in est] == [1, 2, 3]  # one estimate per action
    final_true = T_world_base @ events[-1].info["privileged"]["T_base_obj"]
    np.testing.assert_allclose(np.asarray(est[-1][1]).reshape(3), final_true[:3, 3], atol=1e-5)
    assert [v for _, v in rrd.temporal("/estimation/metrics/ik_feasible", "Scalars:scalars")] == [[1.0], [1.0]]
    assert [v for _, v in rrd.temporal("/estimation/metrics/nbv_count", "Scalars:scalars")] == [[0.0], [1.0], [2.0],
                                                                                                [2.0]]
    (t, err), = rrd.temporal("/estimation/metrics/trans_error_mm", "Scalars:scalars")
    assert t == 3 and err[0] == pytest.approx(0.0, abs=1e-3)  # the tour stops with the true pose
    texts = [v[0] for _, v in rrd.temporal("/estimation/events", "TextLog:text")]
    assert any("moved to the requested view" in s for s in texts) and "SUCCESS" in texts[-1]
    # Candidates: one frustum per candidate, coloured by score, the chosen one as the NBV.
    assert len([p for p in rrd.paths if p.startswith("/estimation/candidates/") and p.endswith("/image")]) >= 2
    assert [t for t, _ in rrd.temporal("/estimation/nbv", "Transform3D:translation")] == [0, 1]


def test_the_file_carries_the_default_layout(estimation):
    reader = RrdReader(estimation[1])
    (bp,) = reader.blueprints()
    views = {}
    for ch in reader.store(store=bp).stream():
        rb = ch.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            views[rb.column("ViewBlueprint:display_name").to_pylist()[0][0]] = (
                rb.column("ViewBlueprint:class_identifier").to_pylist()[0][0],
                rb.column("ViewBlueprint:space_origin").to_pylist()[0][0])
    assert views["workcell"][0] == "3D"
    assert views["wrist camera"] == ("2D", "world/cameras/wrist/image")
    assert views["world camera"] == ("2D", "world/cameras/world/image")
    assert views["estimation metrics"] == ("TimeSeries", "estimation/metrics")


def test_recordings_stay_small(estimation, tracking):
    assert os.path.getsize(estimation[1]) < 8e6
    assert os.path.getsize(tracking[1]) < 6e6


def test_tracking_logs_depth_and_masks_at_a_reduced_rate_and_rgb_as_jpeg(tracking):
    rrd, _, _ = tracking
    every = RecorderConfig().depth_every or 10  # the tracking default: every 10th control step
    want = sorted({0, TRACK_STEPS} | set(range(0, TRACK_STEPS + 1, every)))  # reset, every k-th, the last
    for cam in ("wrist", "world"):
        assert [t for t, _ in rrd.temporal(f"/world/cameras/{cam}/image/depth", "EncodedDepthImage:blob")] == want
        assert [t for t, _ in rrd.temporal(f"/world/cameras/{cam}/image/mask", "SegmentationImage:buffer")] == want
        rgb = rrd.temporal(f"/world/cameras/{cam}/image/rgb", "EncodedImage:media_type")
        assert [t for t, _ in rgb] == list(range(TRACK_STEPS + 1)) and rgb[0][1] == ["image/jpeg"]


def test_image_flags_set_the_rates_quality_and_depth_encoding(tmp_path):
    out = tmp_path / "flags.rrd"
    assert inspect_main(["--env", "ActivePose/TrackLinear-v0", "--policy", "pose_servo", "--steps", "4",
                         "--out", str(out), "--render-size", "80x60", "--depth-every", "2", "--mask-every", "4",
                         "--raw-depth", "--image-every", "3", "--jpeg-quality", "30"]) == 0
    rrd = Rrd(out)
    assert [t for t, _ in rrd.temporal("/world/cameras/world/image/depth", "DepthImage:buffer")] == [0, 2, 4]
    assert not rrd.temporal("/world/cameras/world/image/depth", "EncodedDepthImage:blob")  # raw, not PNG
    assert [t for t, _ in rrd.temporal("/world/cameras/world/image/mask", "SegmentationImage:buffer")] == [0, 4]
    assert [t for t, _ in rrd.temporal("/world/cameras/world/image/rgb", "EncodedImage:blob")] == [0, 3, 4]
    with pytest.raises(ValueError, match="depth_every"):
        RecorderConfig(depth_every=0)
    with pytest.raises(ValueError, match="jpeg_quality"):
        RecorderConfig(jpeg_quality=0)


# ----------------------------------------------------------------------------- tracking
def test_tracking_recording_grows_trajectories_and_logs_validity(tracking):
    rrd, _, summary = tracking
    assert summary["steps"] == TRACK_STEPS
    expected = ARM_LINKS + CAMERA_IMAGES + [
        "/world/bodies/occluder", "/world/object/estimate", "/tracking/target", "/tracking/observation/wrist",
        "/tracking/trajectories/camera", "/tracking/trajectories/object", "/tracking/trajectories/estimate",
        "/tracking/metrics/visible_fraction", "/tracking/metrics/pose_valid", "/tracking/events",
        "/tracking/horizon", "/tracking/tail",
    ]
    assert not set(expected) - rrd.paths
    n = TRACK_STEPS + 1
    cam = rrd.temporal("/tracking/trajectories/camera", "LineStrips3D:strips")
    assert [t for t, _ in cam] == list(range(1, n))  # a line from the second point on
    assert [len(v[0]) for _, v in cam] == list(range(2, n + 1))  # growing by one point per step
    vis = rrd.temporal("/tracking/metrics/visible_fraction", "Scalars:scalars")
    assert [t for t, _ in vis] == list(range(n)) and all(0.0 <= v[0] <= 1.0 for _, v in vis)
    assert [t for t, _ in rrd.temporal("/world/cameras/world/image/rgb", "EncodedImage:blob")] == list(range(n))
    texts = [v[0] for _, v in rrd.temporal("/tracking/events", "TextLog:text")]
    assert texts[0].startswith("reset: scenario linear") and "complete without pose loss" in texts[-1]
    horizon = rrd.temporal("/tracking/horizon", "LineStrips3D:strips")
    assert len(horizon[-1][1][0]) == 8


def test_log_extras_accepts_scalars_text_mappings_archetypes_and_custom_kinds(tracking):
    rrd, _, _ = tracking
    last = TRACK_STEPS  # stamped with the latest step
    assert rrd.temporal("/extras/score", "Scalars:scalars") == [(last, [1.5])]
    assert rrd.temporal("/extras/note", "TextLog:text") == [(last, ["hello"])]
    assert rrd.temporal("/extras/stats/b", "Scalars:scalars") == [(last, [2.0])]
    assert rrd.temporal("/extras/custom", "Scalars:scalars") == [(last, [3.0])]
    assert "/extras/points" in rrd.paths and "/extras/bad" not in rrd.paths
    assert {"/estimation/candidates/0/image/imagined", "/estimation/candidates/1/image/imagined",
            "/estimation/nbv/image"} <= rrd.paths
    (t, K), = rrd.temporal("/estimation/candidates/1/image", "Pinhole:resolution")
    assert t == last and K == [[80.0, 60.0]]  # the frustum takes the imagined render's size


# ----------------------------------------------------------------------------- CLI and API edges
def test_inspect_cli_writes_an_rrd_with_the_policy_extras(tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    assert inspect_main(["--env", "ActivePose/Estimation-v0", "--policy", "candidates", "--views", "1",
                         "--placement", "random", "--out", str(out), "--render-size", "160x120", "--no-depth"]) == 0
    assert f"rerun {out}" in capsys.readouterr().out
    rrd = Rrd(out)
    assert {"/estimation/candidates/0", "/estimation/nbv", "/world/cameras/world/image/rgb"} <= rrd.paths
    assert "/world/cameras/world/image/depth" not in rrd.paths
    with pytest.raises(SystemExit):
        inspect_main(["--env", "ActivePose/Estimation-v0", "--policy", "expert", "--out", str(out)])


def test_inspect_replays_a_lost_trial_of_the_shipped_tracker_and_names_what_hid_the_part(tmp_path, capsys):
    """``--policy diffusion`` runs the shipped checkpoint with the trial's sampling seed, so a Table II
    trial it loses (random motion, peg, seed 10011: the hand and the arm's wrist close over the part)
    replays; the invalid event names the bodies that hide the part."""
    out = tmp_path / "lost.rrd"
    assert inspect_main(["--env", "ActivePose/TrackRandom-v0", "--policy", "diffusion", "--object", "peg",
                         "--seed", "10011", "--out", str(out), "--render-size", "80x60", "--no-depth",
                         "--image-every", "50"]) == 0
    assert "success=False" in capsys.readouterr().out
    texts = [v[0] for _, v in Rrd(out).temporal("/tracking/events", "TextLog:text")]
    invalid = [t for t in texts if "tracker invalid" in t]
    assert invalid and "hidden by manip/" in invalid[0], texts


def test_tracking_info_says_what_hides_the_part():
    """``info["hidden_by"]``: body name -> share of the part's camera-facing surface it hides, largest
    first; the hand that carries the part hides some of it, and what is hidden and what is visible
    never add up to more than the whole."""
    env = gym.make("ActivePose/TrackRandom-v0", object="peg")
    obs, info = env.reset(seed=10011)
    for _ in range(3):
        hidden = info["hidden_by"]
        assert hidden and all(isinstance(k, str) and 0.0 < v <= 1.0 for k, v in hidden.items())
        assert list(hidden.values()) == sorted(hidden.values(), reverse=True)
        assert any(k.startswith("manip/") for k in hidden)
        assert info["visible_fraction"] + sum(hidden.values()) <= 1.0 + 1e-9
        obs, _, _, _, info = env.step(obs["agent_pos"])  # hold the flange where it is


def test_recorder_needs_exactly_one_kind_of_sink():
    class Dummy(gym.Env):
        observation_space = action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match="give a path"):
        RerunRecorder(Dummy())
    with pytest.raises(ValueError, match="serve=True"):
        RerunRecorder(Dummy(), path="x.rrd", serve=True)
    with pytest.raises(TypeError, match="records ActivePose envs"):
        RerunRecorder(Dummy(), path=os.devnull)


def test_vertex_clustering_keeps_the_shape_and_welds_vertices():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    v = m.vertices[m.faces].reshape(-1, 3)  # unwelded, like MuJoCo's mesh_vert
    f = np.arange(len(v)).reshape(-1, 3)
    v2, f2 = simplify_mesh(v, f, 0.004)
    assert len(v2) < len(m.vertices) < len(v) and len(f2) < len(f)
    assert np.abs(np.linalg.norm(v2, axis=1) - 0.05).max() < 0.004


def test_later_episodes_continue_the_timelines_clear_old_extras_and_explain_refusals(tmp_path):
    path = tmp_path / "two.rrd"
    env, policy = make_env_and_policy("ActivePose/Estimation-v0", "candidates", views=1, seed=0, placement="random")
    rec = RerunRecorder(env, path=path)
    n_hyp = {0: 3, 1: 1, 2: 1}
    rec.add_hook(lambda r, ev: r.log_hypotheses([ev.info["privileged"]["T_base_obj"]] * n_hyp[ev.episode],
                                                np.ones(n_hyp[ev.episode])))
    first = run_episode(rec, policy, seed=0)
    second_reset = rec.step_index + 1
    run_episode(rec, policy, seed=1)
    # A third episode asks for an unreachable view: the recording says why it was refused.
    obs, info = rec.reset(seed=2)
    far = obs["camera_pose"].copy()
    far[:3, 3] += [0.0, 0.0, 1.5]
    _, _, terminated, _, info = rec.step(action_from_poses(far, info["privileged"]["T_base_obj"], stop=False))
    assert not info["ik"]["feasible"] and not terminated
    refused = rec.step_index
    rec.close()
    rrd = Rrd(path)
    texts = dict(rrd.temporal("/estimation/events", "TextLog:text"))
    assert "requested view infeasible" in texts[refused][0]
    assert dict(rrd.temporal("/estimation/requested_view/image", "Pinhole:color"))[refused] != \
        dict(rrd.temporal("/estimation/requested_view/image", "Pinhole:color"))[1]  # red, not green
    assert dict(rrd.temporal("/estimation/metrics/ik_feasible", "Scalars:scalars"))[refused] == [0.0]
    steps = [t for t, _ in rrd.temporal("/world/cameras/wrist", "Transform3D:translation")]
    assert steps == list(range(2 * (first["steps"] + 1) + 2))  # no overlap between episodes
    episodes = [e for e, _ in rrd.temporal("/world/cameras/wrist", "Transform3D:translation", "episode")]
    assert episodes == [0] * (first["steps"] + 1) + [1] * (first["steps"] + 1) + [2, 2]
    sim = [t for t, _ in rrd.temporal("/world/cameras/wrist", "Transform3D:translation", "sim_time")]
    assert all(b >= a for a, b in zip(sim, sim[1:]))
    # Episode 1 shows one hypothesis: its reset clears the first episode's three.
    assert (second_reset, [True]) in rrd.temporal("/estimation/hypotheses", "Clear:is_recursive")
    for i in (1, 2):
        assert max(t for t, _ in rrd.temporal(f"/estimation/hypotheses/{i}", "Transform3D:translation")) < second_reset
    assert min(t for t, _ in rrd.temporal("/estimation/hypotheses/0", "Mesh3D:vertex_positions")
               if t >= second_reset) == second_reset  # the geometry comes back with the new hypothesis
