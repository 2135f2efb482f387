"""The ActivePose NBV agent (Alg. 1), its baselines and robot imagination, on the real env."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.geometry import invert
from activepose_envs.objects import make_part
from activepose_envs.perception import RenderCompareEstimator
from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig
from policies.estimation import (ActivePoseAgent, ActivePoseConfig, FixedViewAgent, RandomNBVAgent, RobotImagination,
                                 make_agent)

SMALL = EmbeddedConfig(n_views=60, canonical_K=8, seed=0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    part = make_part("peg")
    est = RenderCompareEstimator(part)
    assessor = EmbeddedAssessor.for_part(part, est, SMALL)
    env = gym.make("ActivePose/Estimation-v0", object=part, placement="random")
    yield part, est, assessor, env
    env.close()
    mp.undo()


def test_stops_at_once_on_an_unambiguous_view(setup):
    part, est, assessor, env = setup
    # tau = 1: every p_amb < 1, so the first view is judged unambiguous.
    agent = ActivePoseAgent(part, assessor, est, ActivePoseConfig.paper(tau=1.0))
    trace = agent.run(env, seed=3)
    assert len(trace.views) == 1 and trace.views[0].decision == "stop:unambiguous"
    assert trace.moves == 0 and trace.info["nbv_count"] == 0 and trace.info["stopped"]
    # The env scored exactly the estimate of that view.
    T_est = trace.views[0].T_base_obj
    T_true = trace.info["privileged"]["T_base_obj"]
    assert np.allclose(trace.final_pose, T_est)
    err_mm = np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1e3
    assert abs(err_mm - trace.info["pose_error"]["trans_mm"]) < 1e-6


def test_entropy_gated_stop_needs_both_signals(setup):
    part, est, assessor, env = setup
    # p_amb < tau = 1 always, but H < 0 never: the entropy-gated variant keeps looking.
    agent = ActivePoseAgent(part, assessor, est, ActivePoseConfig.paper(tau=1.0, stop_entropy=0.0, L=1))
    trace = agent.run(env, seed=3)
    assert [v.decision for v in trace.views] == ["move", "stop:budget"] and trace.moves == 1
    assert make_agent("activepose_stopH", part, assessor, est).config.stop_entropy == 0.15


def test_takes_at_most_L_moves_and_picks_argmin_of_S(setup):
    part, est, assessor, env = setup
    cfg = ActivePoseConfig.paper(tau=0.0, L=2)  # never unambiguous: the budget ends the episode
    agent = ActivePoseAgent(part, assessor, est, cfg)
    trace = agent.run(env, seed=5)
    assert trace.moves == 2 == trace.info["nbv_count"]
    assert [v.decision for v in trace.views] == ["move", "move", "stop:budget"]
    for v in trace.views[:2]:
        S = np.array([c.score for c in v.candidates])
        H = np.array([c.entropy for c in v.candidates])
        p = np.array([c.p_amb for c in v.candidates])
        assert len(v.candidates) >= 1 and np.allclose(S, cfg.lam * H + (1 - cfg.lam) * p)
        assert v.chosen == int(np.argmin(S))
        assert np.all((H >= 0) & (H <= 1)) and np.all((p >= 0) & (p <= 1))
    # The camera went where the agent chose (executed through the env's IK and motion).
    chosen = trace.views[1].candidates[trace.views[1].chosen].T_base_cam
    assert np.linalg.norm(trace.views[2].T_base_cam[:3, 3] - chosen[:3, 3]) < 0.005
    assert len(trace.views[-1].candidates) == 0


def test_baselines_follow_their_definitions(setup):
    part, est, assessor, env = setup
    fixed = FixedViewAgent(part, est)
    tr = fixed.run(env, seed=7)
    assert len(tr.views) == 1 and tr.moves == 0 and tr.views[0].decision == "stop:fixed_view"

    rnd = RandomNBVAgent(part, assessor, est, ActivePoseConfig.paper(tau=0.0))
    tr = rnd.run(env, seed=7)
    assert tr.moves == 1 and len(tr.views) == 2 and tr.views[-1].decision == "stop:budget"
    assert np.isnan(tr.views[0].candidates[0].score)  # random: no scoring at all

    ent = make_agent("entropy_nbv", part, assessor, est, ActivePoseConfig.paper(tau=0.0, L=1))
    tr = ent.run(env, seed=7)
    v = tr.views[0]
    assert ent.config.lam == 1.0 and all(c.score == c.entropy for c in v.candidates)
    assert v.chosen == int(np.argmin([c.entropy for c in v.candidates]))

    ass = make_agent("assessor_nbv", part, assessor, est, ActivePoseConfig.paper(tau=0.0, L=1))
    tr = ass.run(env, seed=7)
    v = tr.views[0]
    assert ass.config.lam == 0.0 and all(c.score == c.p_amb for c in v.candidates)
    lam3 = make_agent("activepose_lam0.3", part, assessor, est)
    assert lam3.config.lam == pytest.approx(0.3)
    with pytest.raises(ValueError, match="unknown method"):
        make_agent("greedy", part, assessor, est)


def test_imagination_matches_the_real_view_at_the_true_pose(setup):
    """Rendering the CAD at the *true* pose from the current camera reproduces the real mask."""
    part, est, assessor, env = setup
    obs, info = env.reset(seed=11)
    T_base_cam = obs["camera_pose"]
    T_base_obj = info["privileged"]["T_base_obj"]
    T_base_world = invert(info["privileged"]["T_world_base"])
    from activepose_envs.camera import CameraIntrinsics

    K = obs["intrinsics"]
    H, W = obs["depth"].shape
    intr = CameraIntrinsics(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    im = RobotImagination(part.mesh, intr, T_base_world)
    v = im.imagine(T_base_cam, T_base_obj)
    im.close()
    assert v.visible and v.crop.shape == (224, 224, 3)
    u0, v0, w, h = v.window
    real = obs["mask"].astype(bool)
    window_real = real[v0: v0 + h, u0: u0 + w]
    assert window_real.sum() == real.sum()  # the window holds the whole object
    inter = np.logical_and(window_real, v.obs.mask).sum()
    union = np.logical_or(window_real, v.obs.mask).sum()
    assert inter / union > 0.9
    # Depth agrees on the object (noise-free truth vs noisy real: within a few mm).
    both = window_real & v.obs.mask & (obs["depth"][v0: v0 + h, u0: u0 + w] > 0) & (v.obs.depth > 0)
    d = np.abs(obs["depth"][v0: v0 + h, u0: u0 + w][both] - v.obs.depth[both])
    assert np.median(d) < 0.003
    # ...and it looks like the real view (same lights and materials): the assessor is trained on
    # such renders and judges real crops. Before the lighting was matched, the imagined part and
    # table were half as bright (median 111 vs 216 on the part).
    real_rgb = obs["rgb"][v0: v0 + h, u0: u0 + w].astype(float)
    sim_rgb = v.obs.rgb.astype(float)
    for region in (window_real & v.obs.mask, ~window_real & ~v.obs.mask):
        assert np.abs(np.median(real_rgb[region], axis=0) - np.median(sim_rgb[region], axis=0)).max() < 12
    # A pose behind the camera is "not visible", not an error.
    behind = T_base_cam @ np.diag([1.0, 1.0, 1.0, 1.0])
    behind[:3, 3] = T_base_cam[:3, 3] - 0.3 * T_base_cam[:3, 2]
    assert not RobotImagination(part.mesh, intr, T_base_world).imagine(T_base_cam, behind).visible


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="tau"):
        ActivePoseConfig(tau=1.5)
    with pytest.raises(ValueError, match="lam"):
        ActivePoseConfig(lam=-0.1)
    with pytest.raises(ValueError, match="K_u"):
        ActivePoseConfig(K_u=0)
    assert dataclasses.asdict(ActivePoseConfig())["M"] == 12


def test_the_paper_agent_turns_every_change_off_whatever_config_it_is_given():
    from policies.estimation.baselines import ACTIVEPOSE_VARIANTS

    # make_agent("activepose_paper", config=...) keeps the given parameters (tau, lambda, ...) but
    # is Alg. 1: no posterior, no refinement, the paper's cone G without screening
    given = ActivePoseConfig(tau=0.4)
    paper = ACTIVEPOSE_VARIANTS["activepose_paper"](given)
    assert paper == ActivePoseConfig.paper(tau=0.4)
    assert not (paper.memory or paper.refine_before_stop or paper.candidate_screening)
    assert ACTIVEPOSE_VARIANTS["activepose_paper"](None) == ActivePoseConfig.paper()


#: Decisions of Alg. 1 as the agent made them before the posterior agent existed (commit 40be9e6,
#: ``ActivePoseConfig(tau=0.0, L=2)``, the module's peg fixture, random placement): per seed the
#: decisions, the chosen candidates, every candidate's S and the returned pose.
ALG1_DECISIONS = {5: {'decisions': ['move', 'move', 'stop:budget'],
                      'chosen': [10, 1, None],
                      'S': [[0.720796, 0.689849, 0.624705, 0.688517, 0.778268, 0.602693, 0.44135, 0.410566, 0.584757, 0.591881,
                             0.391705, 0.645634],
                            [0.462273, 0.118718, 0.321472, 0.669352, 0.482021, 0.68731, 0.754008, 0.641657, 0.512162, 0.346538,
                             0.81678, 0.305778],
                            []],
                      'final': [[0.995116, -0.018356, -0.096989, 0.407116], [0.096948, -0.003085, 0.995285, -0.406942],
                                [-0.018568, -0.999827, -0.00129, 0.005965], [0.0, 0.0, 0.0, 1.0]]},
                  7: {'decisions': ['move', 'move', 'stop:budget'],
                      'chosen': [7, 7, None],
                      'S': [[0.684922, 0.572247, 0.600546, 0.5333, 0.505498, 0.731118, 0.689573, 0.365236, 0.79449, 0.600543,
                             0.635084, 0.688224],
                            [0.701877, 0.683798, 0.633937, 0.607941, 0.672008, 0.765597, 0.675401, 0.50326, 0.538673, 0.621165,
                             0.715659, 0.683044],
                            []],
                      'final': [[-0.158016, 0.033453, -0.98687, 0.394998], [0.9665, -0.199476, -0.161516, -0.347932],
                                [-0.20226, -0.979332, -0.000812, 0.006001], [0.0, 0.0, 0.0, 1.0]]}}


@pytest.mark.parametrize("seed", [5, 7])
def test_paper_config_reproduces_alg1_decisions(setup, seed):
    part, est, assessor, env = setup
    agent = ActivePoseAgent(part, assessor, est, ActivePoseConfig.paper(tau=0.0, L=2))
    tr = agent.run(env, seed=seed)
    want = ALG1_DECISIONS[seed]
    assert [v.decision for v in tr.views] == want["decisions"]
    assert [v.chosen for v in tr.views] == want["chosen"]
    for v, S in zip(tr.views, want["S"]):
        assert np.allclose([c.score for c in v.candidates], S, atol=1e-4)
    assert np.allclose(tr.final_pose, want["final"], atol=1e-4)
    assert agent.posterior is None  # Alg. 1 keeps no memory across views


def test_default_agent_returns_the_posterior_and_reports_what_it_could_not_resolve(setup):
    part, est, assessor, env = setup
    cfg = ActivePoseConfig(tau=0.0, L=2, stop_confident_entropy=None)  # never unambiguous: budget ends it
    agent = ActivePoseAgent(part, assessor, est, cfg)
    tr = agent.run(env, seed=5)
    assert [v.decision for v in tr.views] == ["move", "move", "stop:budget"]
    post = agent.posterior
    assert len(post.views) == 3 and post.valid
    # the returned pose and entropy are the posterior's, over all three views
    assert np.allclose(tr.final_pose, post.best) and tr.final_entropy == pytest.approx(post.entropy)
    assert post.scores.shape[1] == 3 and np.isfinite(post.scores).all()
    for v in tr.views[:2]:  # candidates ranked under the posterior: S = lam H~ + (1 - lam) p~, argmin chosen
        S = np.array([c.score for c in v.candidates])
        assert np.allclose(S, cfg.lam * np.array([c.entropy for c in v.candidates])
                           + (1 - cfg.lam) * np.array([c.p_amb for c in v.candidates]))
        assert v.chosen == int(np.argmin(S)) and "posterior_predict" in v.timings_ms
    # stopped on the budget: the agent told the env it is ambiguous, and which hypotheses remain
    assert tr.ambiguous and tr.info["reported_ambiguous"] and tr.remaining
    assert all(T.shape == (4, 4) for T, _ in tr.remaining)
    assert sum(w for _, w in tr.remaining) == pytest.approx(1.0)


def test_path_check_follows_the_envs_motion_planning(setup):
    """``check_path`` bars a candidate by the path the env will execute: the straight joint path,
    or, when the env reports ``motion_planning == "planned"`` at reset, the path it would plan
    (straight, else through the home pose)."""
    from activepose_envs.candidates import CandidateConfig, CandidateGenerator

    part, est, assessor, env = setup
    agent = ActivePoseAgent(part, assessor, est)
    found = None
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        T_obj = info["privileged"]["T_base_obj"]
        q_now = agent._agent_qpos(obs, T_obj)
        G = CandidateGenerator(agent.ik, CandidateConfig(M=24, sampling="hemisphere"))
        for c in G.generate(obs["camera_pose"], T_obj[:3, 3], q_now, np.random.default_rng(0)).candidates:
            home = agent._data.qpos[agent.workcell.ids.sensing_qpos]
            if agent.ik.path_contacts(q_now, c.q) and agent.ik.plan_path(q_now, c.q, via=[home]) is not None:
                found = (obs, q_now, c.q)
                break
        if found:
            break
    assert found is not None, "no candidate whose straight path is blocked and the path through home is clear"
    obs, q_now, q = found
    agent.reset(obs, {"motion_planning": "straight"})
    assert agent._path_blocked(q_now, q)
    agent.reset(obs, {"motion_planning": "planned"})
    assert not agent._path_blocked(q_now, q)
    agent.reset(obs, {})  # an env that does not say: the straight path
    assert agent._path_blocked(q_now, q)


@pytest.mark.parametrize("redraws", [2, 0])
def test_agent_never_moves_where_it_predicts_to_see_nothing(setup, redraws):
    """When every candidate of G's draw scores as unseen, the default agent draws again
    (``redraw_unseen`` times) and then stops, reported as ambiguous, instead of moving into a
    view it predicts shows nothing; with ``redraw_unseen=0`` (Alg. 1) it moves to argmin S anyway.
    Every direction is barred here as if a move had lost the part from all of them."""
    part, est, assessor, env = setup
    agent = ActivePoseAgent(part, assessor, est,
                            ActivePoseConfig(tau=0.0, lost_view_deg=180.0, redraw_unseen=redraws))
    obs, info = env.reset(seed=5)
    agent.reset(obs, info, seed=5)
    agent._lost_dirs.append(np.array([0.0, 0.0, 1.0]))  # within 180 deg of every direction
    action = agent.act(obs)
    v = agent.trace.views[-1]
    assert v.candidates and all(not c.visible and c.unseen == "lost direction" for c in v.candidates)
    assert v.redraws == redraws
    if redraws:
        assert v.decision == "stop:no_view" and action["stop"] == 1 and action["ambiguous"] == 1
        obs, _, terminated, _, info = env.step(action)
        assert terminated and info["reported_ambiguous"] and info["nbv_count"] == 0
    else:
        assert v.decision == "move" and action["stop"] == 0


def test_config_rejects_a_negative_redraw_count():
    with pytest.raises(ValueError, match="redraw_unseen"):
        ActivePoseConfig(redraw_unseen=-1)


def test_agent_stops_when_no_candidate_would_tell_a_twin_apart(tmp_path, monkeypatch):
    """A bolt plate lying on the face its fifth hole opens on (a configuration no view resolves):
    with the orbit look-ahead no candidate of any draw separates two hypotheses that carry weight,
    so the default agent stops at once, reported ambiguous and right up to symmetry, where the
    agent without ``stop_no_gain`` spends its moves."""
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path))
    part = make_part("bolt_plate")
    est = RenderCompareEstimator(part)
    assessor = EmbeddedAssessor.for_part(part, est, SMALL)
    env = gym.make("ActivePose/Estimation-v0", object=part, placement="random", motion="planned")
    try:
        agent = ActivePoseAgent(part, assessor, est, ActivePoseConfig())
        assert agent.posterior.symmetries.shape == (7, 4, 4)  # 4-fold with a flip
        tr = agent.run(env, seed=11)
        v = tr.views[-1]
        assert v.decision == "stop:no_gain" and tr.moves == 0 and v.redraws == agent.config.redraw_unseen
        H = agent.posterior.entropy
        assert all(c.entropy >= H - agent.config.no_gain_margin for c in v.candidates if c.visible)
        assert tr.info["reported_ambiguous"] and tr.info["pose_correct_up_to_symmetry"]
        keep_going = ActivePoseAgent(part, assessor, est, ActivePoseConfig(stop_no_gain=False, L=1))
        assert keep_going.run(env, seed=11).moves == 1
    finally:
        env.close()
