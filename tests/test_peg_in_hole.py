"""ActivePose/PegInHole-v0: contact physics of the 1 mm clearance socket, the perfect-pose
insertion, the 180-degree-flipped estimate, failure causes, the Estimation-v0 hand-over."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.envs.estimation import action_from_poses
from activepose_envs.envs.peg_in_hole import FAILURE_CAUSES, EstimationPhase, PegInHoleConfig
from activepose_envs.geometry import axis_angle_to_matrix, invert, look_at, make_pose
from activepose_envs.insertion import SeatTolerance, SocketFixture, add_socket, seat_state, table_grasp
from activepose_envs.objects import resolve_object
from activepose_envs.objects.library import SOCKET_DEPTH, peg_pose_in_socket
from activepose_envs.workcell import compile_workcell
from policies.assembly.camera import BothInView
from policies.assembly.insertion import PoseInsertionController
from policies.assembly.methods import EstimateOnce, run_episode

#: A seed whose placement, socket pose and views are all regular (paired across the tests).
SEED = 1
FLIP = make_pose(axis_angle_to_matrix([0, 0, 1], np.pi))  # 180 deg about the peg axis: the D-flat ambiguity


@pytest.fixture(scope="module")
def env():
    e = gym.make("ActivePose/PegInHole-v0", disable_env_checker=True)
    yield e
    e.close()


def _drop_peg(yaw: float):
    """Drop the peg 2 mm above the hole mouth, rotated by ``yaw`` about the hole axis; where
    it comes to rest (:class:`SeatState`)."""
    peg = resolve_object("peg")
    wc = compile_workcell(peg.mesh, peg.collision, customize=add_socket)
    m, d = wc.model, wc.make_data()
    sock = SocketFixture(m)
    T_ws = make_pose(np.eye(3), [0.1, -0.25, 0.02])
    sock.set_pose(d, T_ws)
    T = T_ws @ make_pose(axis_angle_to_matrix([0, 0, 1], yaw)) @ peg_pose_in_socket(-0.002)
    a = wc.ids.object_qpos
    d.qpos[a: a + 3] = T[:3, 3]
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, T[:3, :3].ravel())
    d.qpos[a + 3: a + 7] = q
    for _ in range(600):
        mujoco.mj_step(m, d)
    b = wc.ids.object_body
    return seat_state(invert(sock.pose(d)) @ make_pose(d.xmat[b].reshape(3, 3), d.xpos[b]))


def test_socket_admits_the_keyed_peg_only():
    s = _drop_peg(0.0)
    assert s.insertion == pytest.approx(SOCKET_DEPTH, abs=0.5e-3) and s.tilt_deg < 1.0  # slides to the floor
    assert s.seated()
    flipped = _drop_peg(np.pi)  # the D-key stops it at the mouth: it topples off
    assert not flipped.seated() and flipped.tilt_deg > 30.0


def _insert(env, T_est, seed: int = SEED):
    obs, info = env.reset(seed=seed)
    T = info["privileged"]["T_base_obj"] if T_est is None else T_est(info["privileged"]["T_base_obj"])
    obs, _, terminated, _, info = env.step(action_from_poses(obs["camera_pose"], T, True))
    ctl, cam = PoseInsertionController(), BothInView()
    ctl.reset(obs, info)
    cam.reset(obs, info)
    while not terminated:
        obs, _, terminated, truncated, info = env.step({"camera": cam.act(obs), "tcp": ctl.act(obs)})
        assert not truncated
    return info


def test_perfect_pose_insertion_succeeds(env):
    info = _insert(env, None)
    assert info["is_success"], info["failure_cause"]
    assert info["failure_cause"] is None
    assert info["grasp"]["ok"] and not info["grasp"]["wrong_pose"]
    assert info["seat"]["insertion_mm"] >= (SOCKET_DEPTH - SeatTolerance().depth) * 1e3
    assert info["peak_force"] < SeatTolerance().max_force


@pytest.mark.parametrize("seed", [14, 2, 36])
def test_socket_hidden_from_the_camera_first_view_is_seen_after_the_carry(env, seed):
    """Seeds 14, 2 and 36: every view the camera can reach before the carry sees <= 20 % of the
    socket (the arm over the pick area blocks the others); the env carries first (seed 2: with the
    camera parked at home, where the carry cannot hit it), re-chooses the view, and the insertion
    starts with the socket in view and succeeds. Before the carry only the nominal camera
    distance is searched: seed 36 has a 52 cm view there that the visibility prediction for the
    hover configuration rates well, but after the real carry the hand hid the peg from it."""
    info = _insert(env, None, seed=seed)
    view = info["tracking_view"]
    assert view["order"].startswith("carry first (the camera-first view saw"), view
    assert view["socket_visibility"] >= env.unwrapped.task.min_socket_visibility
    assert info["socket_ever_tracked"] and info["is_success"], info["failure_cause"]


def test_a_socket_seen_well_only_from_farther_is_tracked(env):
    """Seed 21: the socket lies far out on the table; at the nominal 45 cm no reachable view with a
    free path sees more than 17 % of it past the hovering hand, before or after the carry, so the
    socket was never tracked ("socket out of view", for every wrist-camera method and the
    true-pose reference). After the carry the view search goes on to the other
    ``tracking_standoffs`` and tracks from farther away."""
    info = _insert(env, None, seed=21)
    view = info["tracking_view"]
    assert view["order"].startswith("carry first (the camera-first view saw"), view
    assert view["socket_visibility"] >= env.unwrapped.task.min_socket_visibility, view
    assert f"{env.unwrapped.task.tracking_standoffs[0] * 100:.0f} cm away" not in view["view"], view
    assert info["socket_ever_tracked"] and info["is_success"], (info["failure_cause"], view)


def test_tracking_standoffs_must_be_distances():
    with pytest.raises(ValueError, match="tracking_standoffs"):
        PegInHoleConfig(tracking_standoffs=())
    with pytest.raises(ValueError, match="tracking_standoffs"):
        PegInHoleConfig(tracking_standoffs=(0.45, -0.4))


def test_a_low_socket_is_reached_without_pressing_the_arm_on_the_table(env):
    """Seed 35: on the descent to this socket the manipulation arm's posture puts link 5 on the
    table; without collision avoidance in its IK steps the table held the link and the peg was
    dragged 14 mm sideways into a jam (the privileged true-pose reference failed there). The arm's
    steps keep its links clear (mink's CollisionAvoidanceLimit), so the peg seats."""
    info = _insert(env, None, seed=35)
    assert info["is_success"], (info["failure_cause"], info["seat"])
    assert info["seat"]["lateral_mm"] < 1.0


def test_the_descent_goes_on_when_the_socket_walls_hide_the_peg(env):
    """Seed 39: from ~22 mm inside the hole the socket hides the peg from the held camera (visible
    fraction < 0.3, the tracker invalid); the controller used to hold there until the env called
    it a pose-loss. Inside the hole (commanded tip deeper than ``blind_depth``) the walls guide
    the peg, so the descent goes on from the averaged grasp offset and the peg seats."""
    info = _insert(env, None, seed=39)
    assert info["is_success"], (info["failure_cause"], info["seat"])


def test_the_hand_may_come_close_to_the_socket_top(env):
    """Seed 39 again: seating the peg brings the hand within the IK's 5 mm collision clearance
    of the socket's top. The socket is the insertion's target (left out of the avoided geometry,
    the force guard watches that contact), so the peg goes to the floor of the hole; avoided, the
    descent was clipped at 28.3 of 30 mm, 0.3 mm from failing "seated"."""
    info = _insert(env, None, seed=39)
    assert info["is_success"], (info["failure_cause"], info["seat"])
    assert info["seat"]["insertion_mm"] > SOCKET_DEPTH * 1e3 - 0.5


def test_step_towards_refuses_to_touch_what_it_never_avoids(env):
    ik = env.unwrapped.manip_ik
    with pytest.raises(ValueError, match="not static obstacles"):
        ik.step_towards(np.eye(4), env.unwrapped.data.qpos, 0.05, avoid_collisions=True,
                        may_touch=sorted(ik.arm_geoms)[:1])


def test_flipped_estimate_grasps_wrong_and_jams(env):
    info = _insert(env, lambda T: T @ FLIP)
    assert not info["is_success"]
    assert info["failure_cause"] == "wrong grasp pose"
    assert info["grasp"]["grasp_error_deg"] > 170  # the peg sits rolled by 180 deg in the hand
    assert info["tracker"]["locked"] and info["tracker"]["offset_rot_deg"] == pytest.approx(180.0, abs=2.0)
    assert info["insertion_outcome"] == "insertion jam"  # the D-key stops it at the mouth
    assert info["seat"]["insertion_mm"] < 5.0


def test_failure_cause_is_recorded_for_a_missed_grasp(env):
    obs, info = env.reset(seed=SEED)
    T = info["privileged"]["T_base_obj"].copy()
    T[:3, 3] += T[:3, :3] @ [0.0, 0.0, 0.09]  # 9 cm along the peg axis: the fingers close beside it
    obs, _, terminated, _, info = env.step(action_from_poses(obs["camera_pose"], T, True))
    assert terminated and not info["is_success"]
    assert info["failure_cause"] in FAILURE_CAUSES and info["failure_cause"] == "wrong grasp pose"
    assert not info["grasp"]["ok"]


def test_a_camera_in_the_hands_way_is_parked_at_home_before_the_grasp(env):
    """The sensing arm can end its views where the top-down grasp's hand must go (here: the wrist
    camera 10 cm over the grasp point, its link 6 in the hand's path). The grasp's IK then fails
    on that contact; the planner parks the camera at home along a clear path and tries again."""
    env.reset(seed=SEED)
    e = env.unwrapped
    pl = e.planner
    T_w_obj = e.T_world_obj()
    T_tcp = table_grasp(T_w_obj, pl.T_world_mbase[:2, 3])
    eye = T_tcp[:3, 3] + [0.0, 0.03, 0.10]
    res = pl.camera_ik.solve(e.T_base_world @ look_at(eye, T_w_obj[:3, 3]), e.data.qpos)
    assert res.feasible, res.reason
    route = pl.sensing_route(e.data.qpos[e.ids.sensing_qpos].copy(), res.q)
    assert route is not None
    pl.move_sensing(route)
    path, failed = pl._grasp_joints(T_tcp)
    assert path is None and any(a.startswith("sensing/") or b.startswith("sensing/") for a, b in failed.contacts), \
        "the set-up no longer blocks the grasp"
    rec = pl.grasp(T_w_obj)
    assert rec["ok"] and rec["camera_parked"] and not rec["wrong_pose"], rec
    q_home = np.asarray(e.workcell.config.sensing_home)
    assert np.allclose(e.data.qpos[e.ids.sensing_qpos], q_home, atol=0.05)


def test_the_camera_never_takes_a_path_through_the_other_arm(env):
    """:meth:`HandoverPlanner.sensing_route` (the survey view's path): the straight joint path when
    it is clear; a posture that touches the manipulation arm and the table (where a straight
    survey move once left link 5 pressed on the other arm's link 2) is no route's end."""
    env.reset(seed=SEED)
    e = env.unwrapped
    pl = e.planner
    q0 = e.data.qpos[e.ids.sensing_qpos].copy()
    q_free = q0 + np.array([0.1, -0.1, 0.0, 0.1, 0.0, 0.0, 0.1])
    assert pl.sensing_route(q0, q_free) is not None and len(pl.sensing_route(q0, q_free)) == 2
    q_touching = np.array([-2.15, 1.57, 1.24, -1.6, -1.75, 1.54, 1.49])
    assert not pl.sensing_path_free(q0, q_touching)
    assert pl.sensing_route(q0, q_touching) is None


def test_estimation_phase_hands_over_like_estimation_v0(env):
    """An Estimation-v0 agent (here our estimate-once Fixed-View) drives phase 1 unchanged;
    the run records the outcome and its cause."""
    part = env.unwrapped.part
    rec = run_episode(env, EstimateOnce(part), BothInView(), seed=SEED)
    assert set(rec) >= {"is_success", "failure_cause", "estimation_success", "grasp_ok", "peak_force_n"}
    assert rec["is_success"] == (rec["failure_cause"] is None)
    assert rec["failure_cause"] is None or rec["failure_cause"] in FAILURE_CAUSES
    wrapped = EstimationPhase(env)
    obs, info = wrapped.reset(seed=SEED)
    _, _, terminated, _, info = wrapped.step(action_from_poses(obs["camera_pose"], info["privileged"]["T_base_obj"], True))
    assert terminated and info["is_success"]  # the estimate was exact
    assert wrapped.handover is not None and env.unwrapped.phase == "insert"


def test_insert_phase_rejects_an_estimation_action(env):
    obs, info = env.reset(seed=SEED)
    env.step(action_from_poses(obs["camera_pose"], info["privileged"]["T_base_obj"], True))
    with pytest.raises(ValueError, match="insert phase"):
        env.step(action_from_poses(obs["camera_pose"], info["privileged"]["T_base_obj"], True))


def test_ambiguous_start_places_the_peg_lying_and_hides_its_flat():
    """``placement="lying_high_entropy"`` (the paper's ambiguous grasp-time view): the peg lies
    (its axis within 20 deg of the table, so a top-down grasp can pick it) and the first view is
    one the estimator cannot disambiguate (normalised entropy well above the 0.15 label)."""
    from activepose_envs.perception.estimator import Observation

    e = gym.make("ActivePose/PegInHole-v0", placement="lying_high_entropy", disable_env_checker=True)
    u = e.unwrapped
    H = []
    for seed in range(3):
        obs, info = e.reset(seed=seed)
        T = np.asarray(info["privileged"]["T_base_obj"])  # the base's z is the table normal
        assert abs(T[2, 2]) < np.sin(np.radians(20.0))  # lying: the peg's axis (z) horizontal
        H.append(u.estimator.estimate(Observation.from_env(obs)).entropy)
    assert min(H) > 0.1 and np.mean(H) > 0.3, H
    assert set(u.stable_poses.lying()) >= {0, 1, 2}
    e.close()
    with pytest.raises(ValueError, match="placement must be one of"):
        gym.make("ActivePose/PegInHole-v0", placement="standing", disable_env_checker=True)


def test_spaces_stay_fixed_over_the_phases_and_a_pickled_insertion_continues(env):
    """One observation and one action space for the whole episode: ``phase`` tells the phases
    apart, an action sampled from the space (both phases' keys) drives either phase, and an env
    pickled mid-insertion takes the same next step as the original."""
    import pickle

    from policies.assembly.camera import BothInView as Camera

    u = env.unwrapped
    obs, info = env.reset(seed=SEED)
    assert obs.keys() == u.observation_space.spaces.keys() and u.observation_space.contains(obs)
    assert obs["phase"] == 0 and obs["socket_state"][9] == 0.0 and obs["force"][0] == 0.0
    u.action_space.seed(0)
    action = u.action_space.sample()
    action.update(action_from_poses(obs["camera_pose"], info["privileged"]["T_base_obj"], True))
    obs, _, terminated, _, info = env.step(action)  # the hand-over; the insert keys are ignored
    assert not terminated and obs["phase"] == 1 and u.observation_space.contains(obs)
    assert not obs["rgb"].any() and not obs["depth"].any()  # no wrist render in the insert phase
    ctl, cam = PoseInsertionController(), Camera()
    ctl.reset(obs, info)
    cam.reset(obs, info)
    for _ in range(3):
        obs, *_ = env.step({"camera": cam.act(obs), "tcp": ctl.act(obs)})
    clone = pickle.loads(pickle.dumps(u))
    try:
        act = {**u.action_space.sample(), "camera": cam.act(obs), "tcp": ctl.act(obs)}
        a, b = u.step(act), clone.step(act)
        for k in a[0]:
            np.testing.assert_array_equal(a[0][k], b[0][k], err_msg=k)
        assert a[1:4] == b[1:4] and a[4]["seat"] == b[4]["seat"]
        assert a[0]["phase"] in (1, 2) and u.observation_space.contains(a[0])
    finally:
        clone.close()
    bad = u.action_space.sample()
    bad["tcp"] = np.full(9, np.nan)
    with pytest.raises(ValueError, match="tcp"):
        env.step(bad)


def test_a_camera_boxed_in_beside_the_other_arm_gets_home_along_a_sampled_route(env):
    """A wrist camera left close beside the manipulation arm (the first view of lying seed 28: its
    link 6 a few millimetres from the other arm's link 5) has neither a straight path home nor
    one anywhere near it; :meth:`HandoverPlanner.sensing_route` then samples one (RRT-Connect),
    every segment of which is clear, and :meth:`park_camera` takes it."""
    env.reset(seed=28)  # the camera at its first view
    e = env.unwrapped
    pl = e.planner
    q_beside = e.data.qpos[e.ids.sensing_qpos].copy()
    q_home = np.asarray(e.workcell.config.sensing_home, dtype=float)
    assert pl.sensing_path_free(q_beside, q_beside + 1e-4), "the set-up starts in contact"
    assert not pl.sensing_path_free(q_beside, q_home), "the set-up no longer blocks the straight path home"
    assert pl.sensing_route(q_beside, q_home, sample=False) is None
    route = pl.sensing_route(q_beside, q_home)
    assert route is not None and len(route) > 2
    assert np.allclose(route[0], q_beside) and np.allclose(route[-1], q_home)
    assert all(pl.sensing_path_free(a, b, n=40) for a, b in zip(route[:-1], route[1:]))
    assert pl.park_camera()
    assert np.allclose(e.data.qpos[e.ids.sensing_qpos], q_home, atol=0.05)


def test_the_survey_views_sampled_routes_share_one_budget(env, monkeypatch):
    """Where no candidate survey view has a clear route at all, the sampled routes of all views
    together draw at most ``survey_sample_budget`` samples, and the camera then stays (a boxed-in
    camera costs seconds, not a full sampled search per view)."""
    from activepose_envs.envs.peg_in_hole import PegInHoleConfig
    from activepose_envs.geometry import make_pose

    env.reset(seed=3)
    e = env.unwrapped
    pl = e.planner
    spent = []
    route = pl.sensing_route

    def counted(q0, q1, sample=True, max_samples=600, stats=None):
        out = route(q0, q1, sample=sample, max_samples=max_samples, stats=stats)
        spent.append(stats.get("samples", 0))
        return out

    monkeypatch.setattr(pl, "sensing_path_free", lambda a, b, n=16: False)  # every joint path blocked
    monkeypatch.setattr(pl, "sensing_route", counted)
    q0 = e.data.qpos[e.ids.sensing_qpos].copy()
    b = e.ids.object_body
    msg = pl.survey_view(make_pose(e.data.xmat[b].reshape(3, 3), e.data.xpos[b]), e._socket_prior)
    assert "budget" in msg, msg
    assert sum(spent) == pl.config.survey_sample_budget, spent
    assert np.allclose(e.data.qpos[e.ids.sensing_qpos], q0), "the camera must stay where it was"
    with pytest.raises(ValueError, match="survey_sample_budget"):
        PegInHoleConfig(survey_sample_budget=-1)
