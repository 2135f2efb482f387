"""The scripted teleoperator's observable mode: what it aims at must be learnable from the
tracker policy's inputs (the part's observed motion, not the manipulation plan), and the same
state must give the same demonstration."""

import copy

import gymnasium as gym
import numpy as np
import pytest

import activepose_envs  # noqa: F401
from policies.tracking import ScriptedExpert
from policies.tracking.expert import ExpertConfig, parse_escape_rings

OBSERVABLE = ExpertConfig(anticipation="history", alternatives="ring")


def _twin(expert: ScriptedExpert) -> ScriptedExpert:
    """A copy of ``expert`` that continues from its state (the expert keeps state between steps)."""
    twin = copy.copy(expert)
    twin._past = copy.copy(expert._past)
    return twin


def _frozen_plan(motion, k_now):
    """The manipulation plan with the part standing still from step ``k_now`` on."""
    frozen = copy.deepcopy(motion)
    for k in range(k_now, len(frozen)):
        frozen[k] = frozen[k_now].copy()
    return frozen


@pytest.mark.parametrize("cfg, plan_matters", [(OBSERVABLE, False), (ExpertConfig(alternatives="ring"), True)])
def test_observable_expert_does_not_read_the_plan_and_is_deterministic(cfg, plan_matters):
    """Two observable experts with different random seeds give the same targets at every step,
    even when one of them is shown a plan in which the part stops; the plan-reading expert's
    targets change with the plan (so the comparison can fail)."""
    env = gym.make("ActivePose/TrackLinear-v0", object="peg")
    u = env.unwrapped
    obs, info = env.reset(seed=3)
    a, b = ScriptedExpert(env, cfg, seed=1), ScriptedExpert(env, cfg, seed=2)
    a.reset(obs, info)
    b.reset(obs, info)
    differed = 0
    for k in range(40):
        act_a = a.act(obs)
        real = u._motion
        u._motion = _frozen_plan(real, u._t)
        try:
            act_b = b.act(obs)
        finally:
            u._motion = real
        if plan_matters:
            differed += int(np.linalg.norm(act_a[:3] - act_b[:3]) > 1e-4)
            b = _twin(a)  # resynchronise
        else:
            np.testing.assert_allclose(act_b, act_a, atol=1e-9, err_msg=f"step {k}")
        obs, _, term, trunc, info = env.step(act_a)
        assert not term, f"the expert lost the part at step {k}"
    if plan_matters:
        assert differed > 10
    env.close()


def test_history_anticipation_extrapolates_the_observed_motion():
    """On the long-range linear motion (smooth, ~2 cm per 0.6 s at mid-course) the part's observed
    velocity predicts the plan: the point the observable expert aims at 0.6 s ahead stays within
    5 mm of the plan's; right after reset (no motion seen yet) it aims at the part itself."""
    env = gym.make("ActivePose/TrackLinear-v0", object="flange")
    u = env.unwrapped
    obs, info = env.reset(seed=5)
    expert = ScriptedExpert(env, OBSERVABLE)
    expert.reset(obs, info)
    np.testing.assert_allclose(expert._future_object(0.6), u.T_world_obj_true()[:3, 3])
    plan_expert = ScriptedExpert(env, ExpertConfig())
    gaps, leads = [], []
    for k in range(150):
        obs, _, term, _, info = env.step(expert.act(obs))
        assert not term
        if k >= 50:
            p_now = u.T_world_obj_true()[:3, 3]
            hist, plan = expert._future_object(0.6), plan_expert._future_object(0.6)
            gaps.append(np.linalg.norm(hist - plan))
            leads.append(np.linalg.norm(plan - p_now))
    assert np.median(leads) > 0.015  # the part really moves over the look-ahead
    assert max(gaps) < 0.005
    env.close()


def _label_jumps(alternatives: str) -> list[float]:
    """Per step of an occluded episode (where the direction choices matter), how far the expert's
    label moves when the part is 1 mm higher (mm); fails if the expert loses the part."""
    env = gym.make("ActivePose/TrackOcclusion-v0", object="flange")
    u = env.unwrapped
    obs, info = env.reset(seed=4)
    expert = ScriptedExpert(env, ExpertConfig(anticipation="history", alternatives=alternatives))
    expert.reset(obs, info)
    body = u.ids.object_body
    jumps = []
    for k in range(120):
        twin = _twin(expert)
        act = expert.act(obs)
        saved = u.data.xpos[body].copy()
        u.data.xpos[body] += np.array([0.0, 0.0, 0.001])
        try:
            act_twin = twin.act(obs)
        finally:
            u.data.xpos[body] = saved
        jumps.append(1e3 * float(np.linalg.norm(act_twin[:3] - act[:3])))
        obs, _, term, _, info = env.step(act)
        assert not term, f"the {alternatives} expert lost the part at step {k}: {info}"
    env.close()
    return jumps


def test_soft_expert_labels_move_continuously_with_the_state():
    """``alternatives="soft"`` weighs its ring by the scores every step instead of taking an
    argmax every ``replan_every`` steps: a 1 mm change of where the part is moves every label of an
    occluded episode by a few mm (x2.5 from extrapolating the part's velocity), where the ring's
    argmax jumps by centimetres at a switch; both keep the part in view."""
    soft, ring = _label_jumps("soft"), _label_jumps("ring")
    assert max(soft) < 10.0, f"a 1 mm change moved a soft label by {max(soft):.1f} mm"
    assert max(ring) > 20.0  # the argmax's discontinuity is real on this episode (the test can fail)
    assert np.median(soft) < 4.0


def _blocked_run(cfg: ExpertConfig, seed: int = 10001):
    """The soft expert on circular motion of the peg (benchmarks.tracking's seed 10001): the
    manipulation arm's wrist (link 7) sweeps into the line of sight at step ~95 and hides the part
    completely, while directions 55-90 deg away see all of it (measured)."""
    env = gym.make("ActivePose/TrackCircular-v0", object="peg")
    expert = ScriptedExpert(env, cfg)
    obs, info = env.reset(seed=seed)
    expert.reset(obs, info)
    blocked, steps = 0, 0
    while True:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        steps += 1
        blocked = max(blocked, info["invalid_run"])
        if term or trunc:
            break
    env.close()
    return bool(info["is_success"]), steps, blocked


def test_escape_rings_leave_a_view_blocked_by_the_manipulation_arm():
    """Without escape rings the soft expert's whole 25-deg ring is hidden behind the arm, all its
    weights alike, and it stays put until the pose is lost; with ``escape_rings_deg`` it scores
    wider rings while blocked and turns to a clear view, keeping the part to the episode's end."""
    soft = ExpertConfig(anticipation="history", alternatives="soft")
    ok, steps, _ = _blocked_run(soft)
    assert not ok and steps < 150, "the blocked episode no longer loses the part (the test cannot fail)"
    ok, steps, blocked = _blocked_run(ExpertConfig(anticipation="history", alternatives="soft",
                                                   escape_rings_deg=(55.0, 90.0)))
    assert ok and steps == 200, f"lost the part at step {steps}"
    assert blocked <= 10


def test_occluder_lookahead_leaves_the_view_before_the_arm_blocks_it():
    """Judging each view also with the manipulation arm where its plan puts it 0.6 s ahead, the
    soft expert turns away before the wrist sweeps into the line of sight (same episode)."""
    ok, steps, blocked = _blocked_run(ExpertConfig(anticipation="history", alternatives="soft",
                                                   occluder_lookahead=0.6))
    assert ok and steps == 200, f"lost the part at step {steps}"
    assert blocked <= 10


def test_occluder_lookahead_leaves_the_simulation_as_it_was():
    """Scoring poses the arms and the part where the plan puts them (kinematics only); acting must
    leave the simulated state exactly as it was, or the episode would run on a displaced arm."""
    env = gym.make("ActivePose/TrackCircular-v0", object="peg")
    expert = ScriptedExpert(env, ExpertConfig(anticipation="history", alternatives="soft", occluder_lookahead=0.6))
    obs, info = env.reset(seed=10001)
    expert.reset(obs, info)
    d = env.unwrapped.data
    for _ in range(3):
        qpos, xpos = d.qpos.copy(), d.xpos.copy()
        action = expert.act(obs)
        np.testing.assert_array_equal(d.qpos, qpos)
        np.testing.assert_allclose(d.xpos, xpos, atol=1e-12)
        obs, *_ = env.step(action)
    env.close()


def _off_axis_deg(R, p):
    """Angle between a camera's optical axis (z of ``R``, at the origin) and the direction to ``p``."""
    return np.degrees(np.arccos(np.clip(R[:, 2] @ (p / np.linalg.norm(p)), -1, 1)))


def test_swing_aim_keeps_the_optical_axis_on_the_part_where_look_at_rolls_fast():
    """Near-vertical views: ``look_at``'s upright roll turns by tens of degrees for a small move of
    the target, and a capped slerp towards it spends its step on the roll, leaving the optical axis
    off the part (measured: 32 deg after 10 steps, random motion of the flange, seed 10019).  The
    swing turns the axis first, and rolls towards upright only with what is left of the step."""
    from activepose_envs.geometry import look_at, rotation_angle

    from policies.tracking.expert import _slerp_capped, _swing_capped

    cam = np.zeros(3)
    R0 = look_at(cam, [0.02, 0.0, -0.36])[:3, :3]  # looking almost straight down, upright for that target
    target = np.array([0.0, 0.02, -0.36])  # a 2 cm move of the target: look_at's roll turns ~90 deg
    R_la = look_at(cam, target)[:3, :3]
    assert np.degrees(rotation_angle(R0.T @ R_la)) > 60
    assert _off_axis_deg(_slerp_capped(R0, R_la, 0.2), target) > 1.0  # the slerp's 0.2 rad went mostly into the roll
    R = _swing_capped(R0, cam, target, 0.2, 0.05)
    assert _off_axis_deg(R, target) < 1e-3  # the axis is on the target in one step
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    # a target too far for one step: the axis turns by exactly the cap, towards it, no roll spent
    far = np.array([0.3, 0.0, -0.2])
    R = _swing_capped(R0, cam, far, 0.2, 0.05)
    assert np.isclose(np.degrees(rotation_angle(R0.T @ R)), np.degrees(0.2), atol=1e-6)
    assert _off_axis_deg(R, far) < _off_axis_deg(R0, far)
    # with the budget left over, the image rolls towards upright, by at most max_roll per step
    R_rolled = R0 @ np.array([[np.cos(0.5), -np.sin(0.5), 0], [np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]])
    R = _swing_capped(R_rolled, cam, R0[:, 2], 0.2, 0.05)
    assert np.isclose(rotation_angle(R_rolled.T @ R), 0.05, atol=1e-6)
    assert rotation_angle(R0.T @ R) < rotation_angle(R0.T @ R_rolled)


@pytest.mark.parametrize("kwargs, match", [
    ({"anticipation": "oracle"}, "anticipation must be"),
    ({"alternatives": "grid"}, "alternatives must be"),
    ({"history_frames": 1}, "history_frames must be >= 2"),
    ({"soft_temperature": 0.0}, "soft_temperature must be > 0"),
    ({"soft_gain": 1.5}, "soft_gain must be in"),
    ({"lookahead": -0.1}, "lookahead must be >= 0"),
    ({"occluder_lookahead": -0.5}, "occluder_lookahead must be >= 0"),
    ({"aim": "lookat"}, "aim must be 'look_at' or 'swing'"),
    ({"alternatives": "soft", "escape_rings_deg": (0.0,)}, "escape_rings_deg must be angles"),
    ({"alternatives": "ring", "escape_rings_deg": (55.0,)}, "alternatives='soft' only"),
])
def test_bad_expert_config_is_explained(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ExpertConfig(**kwargs)


def test_escape_rings_parse_from_the_command_line():
    assert parse_escape_rings("55, 90") == (55.0, 90.0)
    assert parse_escape_rings("") == ()
    with pytest.raises(ValueError, match="comma-separated angles in degrees"):
        parse_escape_rings("55,ninety")
