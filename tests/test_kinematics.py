"""Camera IK, the candidate-view generator G and trajectory following."""

import mujoco
import numpy as np
import pytest

from activepose_envs.candidates import CandidateConfig, CandidateGenerator, view_angle_deg
from activepose_envs.geometry import invert, look_at, pose_error
from activepose_envs.geometry import make_pose
from activepose_envs.kinematics import ArmIK, CameraIK
from activepose_envs.trajectory import JointTrajectory, follow


@pytest.fixture(scope="module")
def ik(box_workcell):
    return CameraIK(box_workcell)


def test_reachable_targets_converge(box_workcell, ik):
    wc = box_workcell
    data = wc.make_data()
    rng = np.random.default_rng(0)
    n_ok = 0
    for _ in range(20):
        q = data.qpos.copy()
        q[wc.ids.sensing_qpos] = np.clip(q[wc.ids.sensing_qpos] + rng.normal(0, 0.3, 7), ik.joint_lower, ik.joint_upper)
        target = ik.camera_pose(q)
        res = ik.solve(target, data.qpos)
        if res.feasible:
            n_ok += 1
            assert res.pos_error <= 1e-3 and res.rot_error_deg <= 0.5
            # The returned joints really reach the target.
            q2 = data.qpos.copy()
            q2[wc.ids.sensing_qpos] = res.q
            dp, dr = pose_error(ik.camera_pose(q2), target)
            assert dp <= 1e-3 and dr <= 0.5
    assert n_ok >= 17  # a few random configurations are themselves in collision


def test_other_dofs_stay_frozen(box_workcell, ik):
    wc = box_workcell
    data = wc.make_data()
    T = invert(wc.T_world_base("sensing")) @ look_at([0.0, 0.1, 0.4], [0.08, 0.0, 0.0])
    ik.solve(T, data.qpos)
    q = ik.configuration.q
    np.testing.assert_array_equal(q[wc.ids.manip_qpos], data.qpos[wc.ids.manip_qpos])
    oq = wc.ids.object_qpos
    np.testing.assert_array_equal(q[oq: oq + 7], data.qpos[oq: oq + 7])


@pytest.mark.parametrize(
    "eye, target",
    [
        ((1.6, 0.0, 0.4), (0.1, 0.0, 0.0)),  # far out of reach
        ((0.1, 0.0, -0.2), (0.1, 0.0, -0.4)),  # under the table
        ((0.0, 0.6, 0.3), (0.0, 0.8, 0.0)),  # behind the sensing arm's own base
    ],
)
def test_unreachable_targets_flagged_without_collision(box_workcell, ik, eye, target):
    wc = box_workcell
    data = wc.make_data()
    res = ik.solve(invert(wc.T_world_base("sensing")) @ look_at(eye, target), data.qpos)
    assert not res.feasible
    assert res.reason in {"stalled", "collision", "joint_limits", "target_below_table"}
    assert res.iterations < ik.config.max_iterations  # stall detection, not the cap
    assert res.time_ms < 1000
    # Whatever the solver stopped at, the reported joints are inside their limits.
    assert np.all(res.q >= ik.joint_lower - 1e-3) and np.all(res.q <= ik.joint_upper + 1e-3)


def test_collision_target_is_infeasible(box_workcell, ik):
    """A camera pose inside the object is reachable kinematically but collides."""
    wc = box_workcell
    data = wc.make_data()
    p = data.xpos[wc.ids.object_body]
    res = ik.solve(invert(wc.T_world_base("sensing")) @ look_at(p + [0, 0, 0.005], p + [0.0, 0.0, -0.1]), data.qpos)
    assert not res.feasible


def test_invalid_target_is_reported(box_workcell, ik):
    data = box_workcell.make_data()
    res = ik.solve(np.full((4, 4), np.nan), data.qpos)
    assert not res.feasible and res.reason == "invalid_target"


def test_candidates_are_feasible_local_views(box_workcell, ik):
    wc = box_workcell
    data = wc.make_data()
    T_base_world = invert(wc.T_world_base("sensing"))
    p_w = data.xpos[wc.ids.object_body].copy()
    for eye in ([-0.2, 0.12, 0.32], [-0.15, 0.0, 0.35], [-0.1, 0.2, 0.3]):
        start = ik.solve(T_base_world @ look_at(p_w + eye, p_w), data.qpos)
        if start.feasible:
            break
    assert start.feasible
    q = data.qpos.copy()
    q[wc.ids.sensing_qpos] = start.q
    T_cur = ik.camera_pose(q)
    p_b = (T_base_world @ np.r_[p_w, 1])[:3]
    cfg = CandidateConfig()
    cs = CandidateGenerator(ik, cfg).generate(T_cur, p_b, q, np.random.default_rng(3))
    assert len(cs.candidates) == cfg.M
    for c in cs.candidates:
        assert c.ik.feasible
        # Optical axis through the object, standoff in range, within the cone.
        z = c.T_base_cam[:3, 2]
        to_obj = p_b - c.T_base_cam[:3, 3]
        dist = np.linalg.norm(to_obj)
        assert cfg.standoff_range[0] - 1e-9 <= dist <= cfg.standoff_range[1] + 1e-9
        assert np.degrees(np.arccos(np.clip(z @ to_obj / dist, -1, 1))) < 0.5
        d_cur = T_cur[:3, 3] - p_b
        d_new = c.T_base_cam[:3, 3] - p_b
        ang = np.degrees(np.arccos(d_cur @ d_new / np.linalg.norm(d_cur) / np.linalg.norm(d_new)))
        assert cfg.min_angle_deg - 1e-6 <= ang <= cfg.cone_deg + 1e-6
        assert view_angle_deg(T_cur, c.T_base_cam) > 1.0


def _camera_above_box(wc, ik):
    """The sensing arm's camera on the box from above and aside: (full qpos, T_base_cam, the box's
    position and the world frame in the base frame)."""
    data = wc.make_data()
    T_base_world = invert(wc.T_world_base("sensing"))
    p_w = data.xpos[wc.ids.object_body].copy()
    start = ik.solve(T_base_world @ look_at(p_w + np.array([-0.1, 0.05, 0.33]), p_w), data.qpos)
    assert start.feasible
    q = data.qpos.copy()
    q[wc.ids.sensing_qpos] = start.q
    return q, ik.camera_pose(q), (T_base_world @ np.r_[p_w, 1])[:3], T_base_world


def test_hemisphere_candidates_cover_low_side_views_the_cone_misses(box_workcell, ik):
    """sampling="hemisphere": every candidate is feasible, looks at the object from above the
    table's min elevation, and they spread round the object, low side views included."""
    q, T_cur, p_b, T_base_world = _camera_above_box(box_workcell, ik)
    up = T_base_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    cone = CandidateGenerator(ik, CandidateConfig()).generate(T_cur, p_b, q, np.random.default_rng(3))
    cfg = CandidateConfig(sampling="hemisphere")
    hemi = CandidateGenerator(ik, cfg).generate(T_cur, p_b, q, np.random.default_rng(3))
    assert len(hemi.candidates) == cfg.M

    def elevations(cs):
        d = np.array([c.T_base_cam[:3, 3] - p_b for c in cs.candidates])
        return np.degrees(np.arcsin(d @ up / np.linalg.norm(d, axis=1)))

    el = elevations(hemi)
    assert np.all(el >= cfg.min_elevation_deg - 1e-6)
    assert el.min() < 35.0 < el.max()  # low side views and high ones
    d_cur = (T_cur[:3, 3] - p_b) / np.linalg.norm(T_cur[:3, 3] - p_b)
    ang = [np.degrees(np.arccos(np.clip(d_cur @ (c.T_base_cam[:3, 3] - p_b) / np.linalg.norm(c.T_base_cam[:3, 3] - p_b),
                                        -1, 1))) for c in hemi.candidates]
    assert max(ang) > CandidateConfig().cone_deg  # beyond the paper's cone
    assert all(c.ik.feasible for c in hemi.candidates)
    assert len(cone.candidates) > 0
    with pytest.raises(ValueError, match="sampling"):
        CandidateConfig(sampling="sphere")


def test_screening_skips_out_of_reach_poses_without_losing_a_feasible_one(box_workcell, ik):
    """CandidateConfig(**SCREENING) (the default agent's G) rejects cameras beyond the arm's reach
    before IK; none of the poses it rejects is one the IK reaches, and the screened G returns the
    same candidates as the unscreened one."""
    from activepose_envs.candidates import SCREENING

    q, T_cur, p_b, T_base_world = _camera_above_box(box_workcell, ik)
    plain = CandidateGenerator(ik, CandidateConfig(sampling="hemisphere"))
    screened = CandidateGenerator(ik, CandidateConfig(sampling="hemisphere", **SCREENING))
    # the shoulder is on joint 2's axis, 0.333 m above the base
    assert np.allclose(screened.shoulder_base, [0.0, 0.0, 0.333], atol=1e-6)
    poses = plain.sample_poses(T_cur, p_b, 48, np.random.default_rng(5))
    rejected = [T for T in poses if screened.out_of_reach(T)]
    assert rejected  # the hemisphere's far side is out of reach
    assert not any(ik.solve(T, q).feasible for T in rejected)
    a = plain.generate(T_cur, p_b, q, np.random.default_rng(3))
    b = screened.generate(T_cur, p_b, q, np.random.default_rng(3))
    assert len(b.candidates) == len(a.candidates) > 0
    assert all(np.allclose(x.T_base_cam, y.T_base_cam) and np.allclose(x.q, y.q)
               for x, y in zip(a.candidates, b.candidates))
    assert b.n_rejected_geometry > a.n_rejected_geometry
    assert not plain.out_of_reach(poses[0])  # no screening: nothing is out of reach
    with pytest.raises(ValueError, match="max_reach"):
        CandidateConfig(max_reach=0.0)
    with pytest.raises(ValueError, match="ik_stall_window"):
        CandidateConfig(ik_stall_window=0)
    with pytest.raises(ValueError, match="stall_window"):
        ik.solve(T_cur, q, stall_window=0)


def test_trajectory_following_reaches_goal_without_contact(box_workcell, ik):
    wc = box_workcell
    data = wc.make_data()
    T = invert(wc.T_world_base("sensing")) @ look_at([-0.1, 0.15, 0.35], data.xpos[wc.ids.object_body])
    res = ik.solve(T, data.qpos)
    assert res.feasible
    traj = JointTrajectory.plan(np.vstack([data.qpos[wc.ids.sensing_qpos], res.q]))
    # Velocity limits are respected by the time scaling.
    ts = np.linspace(0, traj.duration, 400)
    qs = np.array([traj(t) for t in ts])
    vel = np.abs(np.diff(qs, axis=0)) / np.diff(ts)[:, None]
    assert vel.max() <= 0.5 * 2.61 * 1.02
    fr = follow(wc.model, data, traj, wc.ids.sensing_qpos, wc.ids.sensing_act, ik.arm_geoms)
    assert fr.final_error < 2e-3
    dp, dr = pose_error(ik.camera_pose(data.qpos), T)
    assert dp < 3e-3 and dr < 0.5
    assert not fr.contacts


def test_trajectory_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        JointTrajectory.plan(np.array([[0.0] * 7, [np.nan] * 7]))


def test_manipulation_arm_reaches_top_grasps_over_the_workspace_and_follows(box_workcell):
    """The manip arm's TCP reaches a top-down grasp pose over every workspace corner."""
    wc = box_workcell
    data = wc.make_data()
    mik = ArmIK(wc, "manip", "tcp")
    T_base_world = invert(wc.T_world_base("manip"))
    R_down = np.diag([1.0, -1.0, -1.0])  # gripper z pointing down
    x0, x1, y0, y1 = wc.config.workspace
    for x, y in [(x0, y0), (x1, y1), (x0, y1), (x1, y0)]:
        T = T_base_world @ make_pose(R_down, [x, y, 0.03])
        res = mik.solve(T, data.qpos)
        assert res.feasible, (x, y, res.reason, res.pos_error)
    # Execute the last one with the trajectory follower: the hand gets there physically.
    traj = JointTrajectory.plan(np.vstack([data.qpos[wc.ids.manip_qpos[:7]], res.q]))
    fr = follow(wc.model, data, traj, wc.ids.manip_qpos[:7], wc.ids.manip_act[:7], mik.arm_geoms)
    dp, dr = pose_error(mik.site_pose(data.qpos), T)
    assert dp < 3e-3 and dr < 0.5
    # The sensing arm did not move.
    np.testing.assert_allclose(data.qpos[wc.ids.sensing_qpos], wc.model.key_qpos[0][wc.ids.sensing_qpos], atol=2e-3)


def test_arm_ik_rejects_unknown_arm_or_site(box_workcell):
    with pytest.raises(ValueError, match="arm"):
        ArmIK(box_workcell, "left", "tcp")
    with pytest.raises(ValueError, match="site"):
        ArmIK(box_workcell, "manip", "nowhere")


def test_start_slightly_past_a_joint_limit_does_not_crash(box_workcell):
    """Physics can push a joint a hair past its limit; the QP must still be solvable."""
    wc = box_workcell
    data = wc.make_data()
    ik = ArmIK(wc, "sensing", "flange")
    q = data.qpos.copy()
    q[wc.ids.sensing_qpos[3]] = ik.joint_upper[3] + 2e-3  # joint 4 beyond its upper limit
    T = ik.site_pose(data.qpos)
    res = ik.step_towards(T, q, period=0.1)
    assert res.reason in {"ok", "clipped"}
    assert np.all(res.q <= ik.joint_upper + 1e-6)
    res2 = ik.solve(T, q)
    assert res2.feasible


def test_path_contacts_find_what_the_executed_joint_path_hits(box_workcell, ik):
    """A candidate view can be collision-free at its end and still be unreachable along the
    straight joint path the env executes; path_contacts checks that path in the model."""
    wc = box_workcell
    data = wc.make_data()
    mujoco.mj_resetDataKeyframe(wc.model, data, wc.ids.key_home)
    q_home = data.qpos[wc.ids.sensing_qpos].copy()
    assert ik.path_contacts(data.qpos, q_home) == []  # staying put hits nothing
    # A configuration in collision (the arm in the table or the other arm): every path there hits.
    rng = np.random.default_rng(0)
    for _ in range(200):
        bad = np.clip(q_home + rng.normal(0, 1.2, 7), ik.joint_lower, ik.joint_upper)
        if ik.path_contacts(data.qpos, bad, steps=2):  # steps=2: the end configuration only
            break
    else:
        pytest.fail("no colliding configuration found")
    hits = ik.path_contacts(data.qpos, bad)
    assert hits and all(isinstance(a, str) and isinstance(b, str) for a, b in hits)
    # a small move away from home is clear
    clear = q_home + 0.02
    assert ik.path_contacts(data.qpos, clear) == []
    # the model's own state is not changed by the check
    assert np.array_equal(data.qpos[wc.ids.sensing_qpos], q_home)


def test_contact_selection_matches_mujocos_contact_list(box_workcell, ik):
    """The array contact query (what the path checks and the trajectory follower use) selects
    exactly the contacts a loop over ``data.contact`` does, and a bad geom id is refused."""
    from activepose_envs.contacts import contact_arrays, geom_mask

    wc = box_workcell
    m = wc.model
    data = wc.make_data()
    rng = np.random.default_rng(3)
    arm = geom_mask(m, ik.arm_geoms)
    assert arm.shape == (m.ngeom + 1,) and not arm[-1]  # id -1 (no geom) reads False
    n_hits = 0
    for _ in range(60):
        data.qpos[wc.ids.sensing_qpos] = rng.uniform(ik.joint_lower, ik.joint_upper)
        mujoco.mj_kinematics(m, data)
        mujoco.mj_collision(m, data)
        g1, g2, dist = contact_arrays(data)
        assert len(g1) == data.ncon
        expect = [(int(c.geom1), int(c.geom2)) for c in (data.contact[i] for i in range(data.ncon))
                  if (int(c.geom1) in ik.arm_geoms) != (int(c.geom2) in ik.arm_geoms) and c.dist < 0]
        hit = (arm[g1] != arm[g2]) & (dist < 0)
        assert list(zip(g1[hit].tolist(), g2[hit].tolist())) == expect
        n_hits += bool(expect)
    assert n_hits > 0  # some random configurations do touch the cell
    with pytest.raises(ValueError, match="geom ids"):
        geom_mask(m, [m.ngeom])
