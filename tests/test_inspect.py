"""``activepose-inspect``: every agent, the peg-in-hole episode, the diffusion tracker's horizon and
dataset replay, each written to an .rrd and read back from the file."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_apps.inspect import (ASSEMBLY_POLICIES, ESTIMATION_AGENTS, make_env_and_policy, run_episode)
from activepose_apps.inspect import main as inspect_main
from activepose_envs.viz import RecorderConfig, RerunRecorder
from activepose_envs.viz.recorder import HYPOTHESIS_ALPHA, score_colors

from test_viz import Rrd

#: Small images and renders, two NBV moves at most, three candidates per move: seconds per episode.
SMALL_RENDER = RecorderConfig(render_size=(80, 60))
#: A placement whose first view of the peg is ambiguous (p_amb 0.54 with the small assessor below),
#: so every NBV agent moves at least once.
AMBIGUOUS_SEED = 5


@pytest.fixture(scope="module")
def peg_models(tmp_path_factory):
    """The peg's estimator and a small embedded assessor (60 training views), cached in a temp dir."""
    from activepose_envs.perception import RenderCompareEstimator
    from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig

    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    est = RenderCompareEstimator("peg")
    assessor = EmbeddedAssessor.for_part("peg", est, EmbeddedConfig(n_views=60, canonical_K=8, seed=0))
    yield est, assessor
    mp.undo()


def _record(tmp_path, env, policy, seed, name="episode.rrd", config=SMALL_RENDER):
    path = tmp_path / name
    rec = RerunRecorder(env, path=path, config=config)
    summary = run_episode(rec, policy, seed=seed)
    T_world_base = rec.T_world_base.copy()
    rec.close()
    return Rrd(path), summary, T_world_base


def _rgba(packed: int) -> tuple[int, int, int, int]:
    """rerun's packed 0xRRGGBBAA colour."""
    p = int(packed)
    return (p >> 24) & 255, (p >> 16) & 255, (p >> 8) & 255, p & 255


# ----------------------------------------------------------------------------- estimation agents
@pytest.mark.parametrize("method", ["activepose", "activepose_paper", "entropy_nbv"])
def test_nbv_agents_log_hypotheses_candidates_and_the_posterior(tmp_path, peg_models, method):
    est, assessor = peg_models
    env, policy = make_env_and_policy("ActivePose/Estimation-v0", method, obj="peg", seed=AMBIGUOUS_SEED, views=2,
                                      image_size=(320, 240), candidates=3, assessor=assessor, estimator=est,
                                      placement="random")
    rrd, summary, T_world_base = _record(tmp_path, env, policy, AMBIGUOUS_SEED)
    trace = policy.agent.trace
    moves = [i for i, v in enumerate(trace.views) if v.decision == "move"]
    assert moves and summary["steps"] == len(trace.views)  # one env step per decision
    assert {"/estimation/hypotheses/0", "/estimation/hypothesis_weights", "/estimation/metrics/entropy",
            "/estimation/metrics/top_weight", "/estimation/metrics/p_amb", "/estimation/metrics/view_entropy",
            "/estimation/candidates/0/image", "/estimation/candidate_scores", "/estimation/nbv/image"} <= rrd.paths

    # The posterior over the episode: the entropy the agent acted on and its top weight, per view.
    entropy = dict(rrd.temporal("/estimation/metrics/entropy", "Scalars:scalars"))
    top = dict(rrd.temporal("/estimation/metrics/top_weight", "Scalars:scalars"))
    assert sorted(entropy) == list(range(len(trace.views)))
    for i, v in enumerate(trace.views):
        hyp = v.posterior if v.posterior is not None and v.posterior.valid else v.hypotheses
        assert entropy[i][0] == pytest.approx(v.entropy, abs=1e-6)
        assert top[i][0] == pytest.approx(float(np.max(hyp.weights)), abs=1e-6)
        assert dict(rrd.temporal("/estimation/metrics/p_amb", "Scalars:scalars"))[i][0] == pytest.approx(v.p_amb)
    assert (method == "activepose") == (trace.views[0].posterior is not None)  # the default keeps a posterior

    # Hypotheses: translucent meshes at the poses the agent held, labelled with their weights.
    v0 = trace.views[0]
    hyp0 = v0.posterior if v0.posterior is not None and v0.posterior.valid else v0.hypotheses
    logged = dict(rrd.temporal("/estimation/hypotheses/0", "Transform3D:translation"))
    np.testing.assert_allclose(np.asarray(logged[0]).reshape(3), (T_world_base @ v0.T_base_cam @ hyp0.poses[0])[:3, 3],
                               atol=1e-5)
    alphas = {_rgba(c[0])[3] for _, c in rrd.temporal("/estimation/hypotheses/0", "Mesh3D:albedo_factor")}
    assert alphas == {HYPOTHESIS_ALPHA} and HYPOTHESIS_ALPHA < 255
    labels = dict(rrd.temporal("/estimation/hypotheses/0/label", "Points3D:labels"))
    assert labels[0] == [f"#0 w={hyp0.weights[0]:.2f}"]

    # Every candidate of each move: a frustum coloured by S (lowest blue), labelled with S, its
    # imagined crop, and the chosen view as the NBV.
    for i in moves:
        v = trace.views[i]
        S = np.array([c.score for c in v.candidates])
        assert v.chosen == int(np.argmin(S))  # the fusion rule: argmin S
        colors = score_colors(S)
        for j, c in enumerate(v.candidates):
            pin = dict(rrd.temporal(f"/estimation/candidates/{j}/image", "Pinhole:color"))
            assert _rgba(pin[i][0]) == tuple(int(x) for x in colors[j])
            lab = dict(rrd.temporal(f"/estimation/candidates/{j}/label", "Points3D:labels"))[i][0]
            seen = c.visible and not c.unseen
            assert lab.startswith(f"#{j} S={c.score:.3f} H={c.entropy:.2f} p=" if seen else
                                  f"#{j} S={c.score:.2f} unseen: "), lab
            pose = dict(rrd.temporal(f"/estimation/candidates/{j}", "Transform3D:translation"))[i]
            np.testing.assert_allclose(np.asarray(pose).reshape(3), (T_world_base @ c.T_base_cam)[:3, 3], atol=1e-5)
            crops = dict(rrd.temporal(f"/estimation/candidates/{j}/image/imagined", "EncodedImage:blob"))
            assert (i in crops) == (c.imagined is not None)
        assert any(c.imagined is not None for c in v.candidates)
        nbv = dict(rrd.temporal("/estimation/nbv", "Transform3D:translation"))[i]
        np.testing.assert_allclose(np.asarray(nbv).reshape(3),
                                   (T_world_base @ v.candidates[v.chosen].T_base_cam)[:3, 3], atol=1e-5)
        bars = dict(rrd.temporal("/estimation/candidate_scores", "BarChart:values"))
        assert len(bars[i][0]) == len(v.candidates)
    texts = [t[0] for _, t in rrd.temporal("/estimation/events", "TextLog:text")]
    assert sum("decision move" in t for t in texts) == len(moves)
    assert any(f"decision {trace.views[-1].decision}" in t for t in texts)


def test_fixed_view_is_inspectable_without_candidates(tmp_path, peg_models):
    est, assessor = peg_models
    env, policy = make_env_and_policy("ActivePose/Estimation-v0", "fixed_view", obj="peg", seed=AMBIGUOUS_SEED,
                                      image_size=(320, 240), estimator=est, placement="random")
    rrd, summary, _ = _record(tmp_path, env, policy, AMBIGUOUS_SEED)
    assert summary["steps"] == 1
    assert "/estimation/hypotheses/0" in rrd.paths and "/estimation/candidates/0" not in rrd.paths
    assert "/estimation/metrics/p_amb" not in rrd.paths  # Fixed-View assesses nothing
    texts = [t[0] for _, t in rrd.temporal("/estimation/events", "TextLog:text")]
    assert any("decision stop:fixed_view" in t for t in texts)


def test_the_cli_knows_every_agent_and_assembly_method():
    from policies.assembly.methods import METHODS
    from policies.estimation.baselines import ACTIVEPOSE_VARIANTS, AGENTS, EMBEDDED_ASSESSOR_VARIANTS

    assert set(ESTIMATION_AGENTS) == set(AGENTS) | set(ACTIVEPOSE_VARIANTS) | set(EMBEDDED_ASSESSOR_VARIANTS)
    assert set(ASSEMBLY_POLICIES) == set(METHODS)
    with pytest.raises(ValueError, match="does not apply"):
        make_env_and_policy("ActivePose/Estimation-v0", "pose_servo")
    with pytest.raises(ValueError, match="does not apply"):
        make_env_and_policy("ActivePose/PegInHole-v0", "entropy_nbv")
    with pytest.raises(SystemExit):
        inspect_main(["--env", "ActivePose/Estimation-v0", "--policy", "activepose", "--depth-every", "0"])


# ----------------------------------------------------------------------------- peg-in-hole
def test_peg_in_hole_episode_logs_estimation_handover_and_insertion(tmp_path, peg_models):
    est, assessor = peg_models
    steps = 6
    env, policy = make_env_and_policy("ActivePose/PegInHole-v0", "fixed_view+pose_servo", seed=1, steps=steps,
                                      image_size=(320, 240), assessor=assessor, estimator=est)
    rrd, summary, _ = _record(tmp_path, env, policy, 1)
    assert summary["terminated"] and policy.inserting
    n = summary["steps"]
    assert n == 1 + steps  # the stop (hand-over: grasp and carry), then the insertion's step limit
    assert {"/estimation/hypotheses/0", "/assembly/events", "/assembly/metrics/force_n",
            "/assembly/metrics/insertion_mm", "/assembly/metrics/pose_valid", "/assembly/socket_estimate",
            "/assembly/targets/camera", "/assembly/targets/tcp", "/assembly/trajectories/tcp",
            "/world/object/estimate", "/world/bodies/socket"} <= rrd.paths
    # Estimation at step 0, the insertion from the hand-over (step 1) on, one row per control step.
    assert [t for t, _ in rrd.temporal("/estimation/metrics/entropy", "Scalars:scalars")] == [0]
    assert [t for t, _ in rrd.temporal("/assembly/metrics/insertion_mm", "Scalars:scalars")] == list(range(1, n + 1))
    assert [t for t, _ in rrd.temporal("/assembly/targets/tcp", "Transform3D:translation")] == list(range(2, n + 1))
    # The wrist camera: the observation's image while estimating, rendered during the insertion.
    assert [t for t, _ in rrd.temporal("/world/cameras/wrist/image/rgb", "EncodedImage:blob")] == list(range(n + 1))
    texts = [t[0] for _, t in rrd.temporal("/assembly/events", "TextLog:text")]
    assert any(t.startswith("step 1: grasp") for t in texts) and any("insertion phase starts" in t for t in texts)
    final = texts[-1]
    assert final.startswith(f"step {n}: ") and ("SEATED" in final or "failure:" in final)


# ----------------------------------------------------------------------------- diffusion tracker
def test_diffusion_tracker_logs_each_predicted_horizon_and_its_executed_targets(tmp_path):
    steps = 9
    env, tracker = make_env_and_policy("ActivePose/TrackLinear-v0", "diffusion", seed=0, steps=steps)
    calls = []
    act = tracker.act

    def counting_act(obs):  # the horizon each denoising call predicts, to compare with the file
        n = tracker.n_calls
        out = act(obs)
        if tracker.n_calls != n:
            calls.append(tracker.last_horizon.copy())
        return out

    tracker.act = counting_act
    rrd, summary, T_world_base = _record(tmp_path, env, tracker, 0, config=RecorderConfig(render_size=(64, 48)))
    assert summary["steps"] == steps
    cfg = tracker.config
    horizon = rrd.temporal("/tracking/horizon", "LineStrips3D:strips")
    tail = rrd.temporal("/tracking/tail", "LineStrips3D:strips")
    every = cfg.replan_every or cfg.executed_tail
    assert [t for t, _ in horizon] == list(range(0, steps, every)) == [t for t, _ in tail]
    assert len(calls) == len(horizon)
    for (_, strips), H in zip(horizon, calls):
        pts = np.asarray(strips[0], dtype=float)
        assert pts.shape == (cfg.prediction_horizon, 3)
        want = H[:, :3] @ T_world_base[:3, :3].T + T_world_base[:3, 3]
        np.testing.assert_allclose(pts, want, atol=1e-5)
    for (_, strips), H in zip(tail, calls):
        pts = np.asarray(strips[0], dtype=float)
        assert pts.shape == (every, 3)  # what this call executes before the next one
        if cfg.execute == "prefix":
            s = tracker.observation_stride
            want = H[s - 1::s][:every, :3] @ T_world_base[:3, :3].T + T_world_base[:3, 3]
            np.testing.assert_allclose(pts, want, atol=1e-5)


# ----------------------------------------------------------------------------- dataset replay
@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """Two short demonstrations (6 frames each, wrist video), recorded as the teleop recorder does."""
    import gymnasium as gym

    from activepose_envs.envs.tracking import TrackingConfig
    from policies.teleop.dataset import TASKS, DemoRecorder
    from policies.tracking import ScriptedExpert

    root = tmp_path_factory.mktemp("demos") / "activepose_tracking"
    env = gym.make("ActivePose/TrackLinear-v0", obs_type="pixels_state", config=TrackingConfig(n_steps=6))
    rec = DemoRecorder(root)
    for s in (0, 1):
        assert rec.record_episode(env, ScriptedExpert(env, seed=s), seed=s, task=TASKS["linear"]).saved
    rec.finalize()
    env.close()
    return root


def test_dataset_episode_replays_in_3d_with_its_video(tmp_path, tiny_dataset, capsys):
    import io

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from PIL import Image

    from activepose_envs.geometry import vec9_to_pose
    from activepose_envs.objects import resolve_object
    from activepose_envs.workcell import T_FLANGE_CAM, compile_workcell

    out = tmp_path / "replay.rrd"
    assert inspect_main(["--dataset", str(tiny_dataset), "--episode", "1", "--out", str(out)]) == 0
    assert "episode 1: 6 frames with wrist video" in capsys.readouterr().out
    rrd = Rrd(out)
    assert {"/world/cameras/wrist/image/rgb", "/world/object/estimate", "/world/bodies/sensing/link7",
            "/world/bodies/world", "/replay/target", "/replay/trajectories/camera", "/replay/metrics/valid",
            "/replay/events"} <= rrd.paths
    assert "/world/bodies/manip/link7" not in rrd.paths  # not recorded, not drawn
    assert {"frame_index", "timestamp"} <= rrd.timelines
    ds = LeRobotDataset("local/activepose_tracking", root=tiny_dataset, episodes=[1], video_backend="pyav")
    part = resolve_object("flange")
    T_world_base = compile_workcell(part.mesh, part.collision).T_world_base("sensing")
    cams = dict(rrd.temporal("/world/cameras/wrist", "Transform3D:translation", "frame_index"))
    objs = dict(rrd.temporal("/world/object/estimate", "Transform3D:translation", "frame_index"))
    rgbs = dict(rrd.temporal("/world/cameras/wrist/image/rgb", "EncodedImage:blob", "frame_index"))
    ik = dict(rrd.temporal("/replay/metrics/ik_error_mm", "Scalars:scalars", "frame_index"))
    assert sorted(cams) == sorted(objs) == sorted(rgbs) == list(range(6))
    for i in range(6):
        item = ds[i]
        T_cam = T_world_base @ vec9_to_pose(item["observation.state"].numpy().astype(float)) @ T_FLANGE_CAM
        np.testing.assert_allclose(np.asarray(cams[i]).reshape(3), T_cam[:3, 3], atol=1e-5)
        T_obj = T_world_base @ vec9_to_pose(item["observation.environment_state"].numpy()[:9].astype(float))
        np.testing.assert_allclose(np.asarray(objs[i]).reshape(3), T_obj[:3, 3], atol=1e-5)
        frame = np.asarray(Image.open(io.BytesIO(bytes(rgbs[i][0]))).convert("RGB"), dtype=float)
        video = np.moveaxis(item["observation.images.wrist"].numpy(), 0, -1) * 255.0
        assert frame.shape == video.shape and np.abs(frame - video).mean() < 6.0  # the same frame, JPEG'd
        assert ik[i][0] < 1.0  # the drawn arm reaches the recorded flange pose
    texts = [t[0] for _, t in rrd.temporal("/replay/events", "TextLog:text", "frame_index")]
    assert "episode 1: 6 frames" in texts[0] and "straight line" in texts[0]


def test_dataset_replay_says_what_is_wrong(tmp_path, tiny_dataset, capsys):
    with pytest.raises(SystemExit):
        inspect_main(["--dataset", str(tiny_dataset), "--episode", "5", "--out", str(tmp_path / "x.rrd")])
    assert "episodes 0..1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        inspect_main(["--dataset", str(tmp_path), "--out", str(tmp_path / "x.rrd")])
    assert "not a LeRobotDataset root" in capsys.readouterr().err
