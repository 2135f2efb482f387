"""The planning demonstrator (policies/tracking/planner.py) and the camera reachability map it
plans with (activepose_envs/reachability_map.py)."""

from __future__ import annotations

import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.tracking import TrackingConfig, TrackingEnv
from activepose_envs.geometry import look_at, make_pose, pose_error, pose_to_vec9
from activepose_envs.reachability_map import (PACKAGED_MAP, CameraReachabilityMap, ReachabilityMapConfig,
                                              map_key)
from activepose_envs.scenarios import register_scenario, scenario_names
from policies.tracking.base import T_C_E, run_episode
from policies.tracking.planner import PlannerConfig, PlanningDemonstrator

#: A scripted sweep: the part is carried 0.42 m across the table at constant height; seen from the
#: first view of seed 5, the manipulation arm's forearm (link5) sweeps across the line of sight.
SWEEP = ("test_arm_sweep", np.array([0.20, -0.20, 0.12]), np.array([-0.05, 0.10, 0.12]))
SWEEP_SEED = 5
STEPS = 60


def _sweep(rng, times, bounds):
    _, a, b = SWEEP
    s = np.clip((times - 0.5) / 4.0, 0.0, 1.0)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum jerk
    return np.stack([make_pose(np.eye(3), a + si * (b - a)) for si in s])


if SWEEP[0] not in scenario_names():
    register_scenario(SWEEP[0], _sweep)


class KeepView:
    """Follows the part keeping the first view's direction and distance (no search)."""

    def __init__(self, env):
        self.env = env

    def reset(self, obs, info):
        e = self.env
        p, c = e.data.xpos[e.ids.object_body], e.T_world_cam("wrist")[:3, 3]
        self.r = float(np.linalg.norm(c - p))
        self.d = (c - p) / self.r

    def act(self, obs):
        e = self.env
        p = e.data.xpos[e.ids.object_body]
        return pose_to_vec9(e.T_base_world @ look_at(p + self.r * self.d, p) @ T_C_E)


@pytest.fixture(scope="module")
def sweep_env():
    env = TrackingEnv(scenario=SWEEP[0], object="flange", config=TrackingConfig(n_steps=STEPS))
    yield env
    env.close()


def _episode(env, policy):
    obs, info = env.reset(seed=SWEEP_SEED)
    policy.reset(obs, info)
    infos = []
    for _ in range(STEPS):
        obs, _, term, trunc, info = env.step(policy.act(obs))
        infos.append(info)
        if term or trunc:
            break
    return infos


def test_the_sweep_hides_the_part_from_a_camera_that_keeps_its_view(sweep_env):
    infos = _episode(sweep_env, KeepView(sweep_env))
    assert infos[-1]["pose_loss"], "the scripted sweep must lose a camera that keeps its view"
    worst = max(i["hidden_by"].get("manip/link5", 0.0) for i in infos)
    assert worst > 0.9, f"the manipulation arm's forearm must hide the part (hid {worst:.2f})"


def test_the_planner_keeps_the_part_in_view_through_the_sweep(sweep_env):
    planner = PlanningDemonstrator(sweep_env)
    infos = _episode(sweep_env, planner)
    assert len(infos) == STEPS and infos[-1]["is_success"], f"lost the part at step {len(infos)}"
    assert max(i["invalid_run"] for i in infos) <= 3
    assert max(i["hidden_by"].get("manip/link5", 0.0) for i in infos) < 0.7
    assert any(p.switched for p in planner.plans[1:]), "it must leave the view the arm sweeps across"
    assert all(p.n_scored > 0 for p in planner.plans)


def _execute(env, planner, view, steps):
    """Fly ``view`` in the env with the planner's own per-step command; the infos of those steps."""
    e = env
    infos = []
    for _ in range(steps):
        planner._sync()
        _, p_fut = planner._planned_state(e._t + int(round(planner.config.lookahead * e.config.control_hz)))
        _, p_next = planner._planned_state(e._t + 1)
        T = planner.command(e.T_world_cam("wrist"), e.data.xpos[e.ids.object_body].copy(), p_next, p_fut, view)
        _, _, term, _, info = e.step(pose_to_vec9(e.T_base_world @ T @ T_C_E))
        infos.append(info)
        if term:
            break
    return infos


@pytest.mark.parametrize("view", [None, (5, 0)])
def test_a_rollout_predicts_what_the_env_then_does(sweep_env, view):
    """The rollout runs the env's own IK step and physics on a copy of its state, so executing the
    option afterwards sees what the rollout predicted, frame by frame (holding, and a long orbit
    that the IK clips)."""
    planner = PlanningDemonstrator(sweep_env)
    obs, info = sweep_env.reset(seed=SWEEP_SEED)
    planner.reset(obs, info)
    for _ in range(8):
        obs, *_ = sweep_env.step(planner.act(obs))
    r = planner.rollout(view, 12)
    infos = _execute(sweep_env, planner, view, 12)
    seen = np.array([i["visible_fraction"] for i in infos])
    np.testing.assert_allclose(r.visible[:len(seen)], seen, atol=1e-9)
    assert list(r.in_fov[:len(seen)]) == [i["in_fov"] for i in infos]
    assert r.lost == (len(infos) < 12 or r.lost_at >= 0)


def test_the_committed_trace_is_extended_not_simulated_again(sweep_env):
    planner = PlanningDemonstrator(sweep_env)
    r = planner.config.replan_every
    obs, info = sweep_env.reset(seed=SWEEP_SEED)
    planner.reset(obs, info)
    for _ in range(2 * r + 1):  # plans at steps 0, r, 2r
        obs, *_ = sweep_env.step(planner.act(obs))
    trace = planner._traces.committed
    assert trace is not None and trace.t0 == 2 * r and trace.view == planner._view
    fresh = PlanningDemonstrator(sweep_env, reach_map=planner.map).rollout(planner._view)
    for _ in range(r):  # the next plan (step 3r) reuses the trace when it keeps its option
        obs, *_ = sweep_env.step(planner.act(obs))
    if planner._view == trace.view and planner._traces.committed is trace:
        assert trace.t0 == 3 * r and len(trace.vis) >= planner.config.rollout_steps
    np.testing.assert_allclose(fresh.visible[r:], planner.rollout(trace.view).visible[:len(fresh.visible) - r],
                               atol=1e-9)


def test_the_look_ahead_does_not_see_the_cameras_own_housing(sweep_env):
    """An eye a centimetre behind the lens is inside the camera housing: its rays must pass through
    it (the camera is mounted there; it never sees its housing), or the look-ahead would call every
    view near the current one blind."""
    from activepose_envs.visibility import VisibilityConfig, VisibilityModel

    e = sweep_env
    e.reset(seed=SWEEP_SEED)
    T = e.T_world_cam("wrist")
    eye = T[:3, 3] - 0.01 * T[:3, 2]
    p = e.data.xpos[e.ids.object_body].copy()
    cfg = VisibilityConfig(n_points=48, geom_groups=(0, 3))
    blind = VisibilityModel(e.model, e.part.mesh, e.ids.object_body, cfg)
    mounted = VisibilityModel(e.model, e.part.mesh, e.ids.object_body, cfg,
                              exclude_body=int(e.model.cam_bodyid[e.ids.wrist_cam]))
    assert blind.visible_fractions(e.data, eye[None], p, e.wrist_K_full)[0] == 0.0
    assert mounted.visible_fractions(e.data, eye[None], p, e.wrist_K_full)[0] > 0.7
    with pytest.raises(ValueError, match="exclude_body"):
        VisibilityModel(e.model, e.part.mesh, e.ids.object_body, cfg, exclude_body=e.model.nbody)


def test_the_shipped_map_is_this_workcells_and_agrees_with_the_ik(sweep_env):
    wc = sweep_env.workcell
    assert PACKAGED_MAP.is_file(), "python -m activepose_envs.reachability_map --package-data writes it"
    with np.load(PACKAGED_MAP) as z:
        assert str(z["key"]) == map_key(wc, ReachabilityMapConfig()), \
            "the workcell changed: regenerate the shipped map (python -m activepose_envs.reachability_map --package-data)"
    m = CameraReachabilityMap.for_workcell(wc)
    assert 0.2 < m.reachable_share() < 0.95
    rng = np.random.default_rng(0)
    xs, ys, zs = m.axes
    ik = sweep_env.camera_ik
    data = wc.make_data()
    data.qpos[wc.ids.object_qpos: wc.ids.object_qpos + 3] = [0.0, 0.0, -2.0]
    positives = negatives = missed = 0
    for _ in range(40):
        i, j, k = rng.integers(len(xs)), rng.integers(len(ys)), rng.integers(len(zs))
        di, si = rng.integers(len(m.directions)), rng.integers(len(m.standoffs))
        p = np.array([xs[i], ys[j], zs[k]])
        T_wc = look_at(p + m.standoffs[si] * m.directions[di], p)
        if m.feasible[i, j, k, di, si]:
            # a reachable entry is real: its joints are within the limits and put the camera on the view
            q_arm = m.q[i, j, k, di, si]
            assert np.all(q_arm >= ik.joint_lower - 1e-3) and np.all(q_arm <= ik.joint_upper + 1e-3)
            q = data.qpos.copy()
            q[wc.ids.sensing_qpos] = q_arm
            dp, dr = pose_error(sweep_env.T_world_base @ ik.camera_pose(q), T_wc)
            assert dp < 4e-3 and dr < 2.0, (dp, dr)
            positives += 1
        else:
            # an unreachable one: the workcell's own IK (from the home pose) does not reach it either
            negatives += 1
            missed += ik.solve(sweep_env.T_base_world @ T_wc, data.qpos).feasible
    assert positives >= 10 and negatives >= 10
    assert missed <= 1, f"the map calls {missed} of {negatives} views unreachable that the IK reaches"


def test_a_query_is_reachable_only_where_every_neighbour_is():
    cfg = ReachabilityMapConfig(x=(0.0, 0.1), y=(0.0, 0.1), z=(0.0, 0.1), spacing=0.1, n_directions=4,
                                standoffs=(0.3,))
    shape = (2, 2, 2, 4, 1)
    feasible = np.ones(shape, bool)
    feasible[1, 1, 1, 0, 0] = False  # direction 0 unreachable at one corner
    q = np.zeros(shape + (7,), np.float32)
    q[1] += 1.0  # x = 0.1 nodes have joints 1
    m = CameraReachabilityMap(cfg, feasible, q, np.eye(4, 3))
    f, qq = m.query(np.array([0.05, 0.05, 0.05]))
    assert not f[0, 0] and f[1:, 0].all()
    np.testing.assert_allclose(qq[1, 0], 0.5)  # the weighted mean of the corners
    f, qq = m.query(np.array([0.0, 0.0, 0.0]))  # on a node: that node alone
    assert f.all()
    np.testing.assert_allclose(qq[:, 0], 0.0)
    assert not m.inside(np.array([0.2, 0.0, 0.0])) and m.inside(np.array([0.1, 0.1, 0.1]))


def test_bad_settings_are_refused_with_what_to_fix(sweep_env):
    with pytest.raises(ValueError, match="replan_every"):
        PlannerConfig(replan_every=0)
    with pytest.raises(ValueError, match="horizon_s"):
        PlannerConfig(horizon_s=())
    with pytest.raises(ValueError, match="rollout_steps"):
        PlannerConfig(rollout_steps=-1)
    with pytest.raises(ValueError, match="standoffs"):
        ReachabilityMapConfig(standoffs=(0.1,))
    with pytest.raises(ValueError, match="built-in"):
        register_scenario("linear", _sweep)
    with pytest.raises(ValueError, match="register_scenario"):
        TrackingEnv(scenario="no_such_motion")
    with pytest.raises(RuntimeError, match="reset"):
        PlanningDemonstrator(sweep_env).act({})


def test_the_planner_is_inspectable_from_the_command_line_api():
    from activepose_apps.inspect import TRACKING_POLICIES, make_env_and_policy

    assert "planner" in TRACKING_POLICIES
    env, policy = make_env_and_policy("ActivePose/TrackLinear-v0", "planner", steps=5)
    assert isinstance(policy, PlanningDemonstrator)
    assert run_episode(env, policy, seed=0).steps == 5
    env.close()


def _actions_with_the_future_plan_replaced(env, config, steps, replace: bool):
    """The planner's actions over ``steps``; with ``replace``, the manipulation arm's plan beyond the
    next step holds still (its current joints) while the planner decides, then is restored for the
    env's own step."""
    planner = PlanningDemonstrator(env, config)
    obs, info = env.reset(seed=SWEEP_SEED)
    planner.reset(obs, info)
    out = []
    for _ in range(steps):
        if replace:
            real = env._q_manip.copy()
            env._q_manip[env._t + 2:] = env._q_manip[env._t + 1]
            a = planner.act(obs)
            env._q_manip[:] = real
        else:
            a = planner.act(obs)
        out.append(a)
        obs, *_ = env.step(a)
    return np.array(out)


def test_history_anticipation_never_reads_the_manipulation_plan(sweep_env):
    """``anticipation="history"`` predicts the arm from its observed joints: replacing its future
    plan while the planner decides changes nothing (with the plan read, it changes the actions)."""
    hist = PlannerConfig(anticipation="history")
    a = _actions_with_the_future_plan_replaced(sweep_env, hist, 12, replace=False)
    b = _actions_with_the_future_plan_replaced(sweep_env, hist, 12, replace=True)
    np.testing.assert_array_equal(a, b)
    c = _actions_with_the_future_plan_replaced(sweep_env, PlannerConfig(), 12, replace=False)
    d = _actions_with_the_future_plan_replaced(sweep_env, PlannerConfig(), 12, replace=True)
    assert np.abs(c - d).max() > 1e-6
    with pytest.raises(ValueError, match="anticipation"):
        PlannerConfig(anticipation="oracle")
