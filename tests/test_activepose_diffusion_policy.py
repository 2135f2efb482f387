"""The ``activepose_diffusion`` LeRobot policy type: relative frames and Alg. 2 execution in select_action."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from activepose_envs.geometry import axis_angle_to_matrix, make_pose, pose_to_vec9, vec9_to_pose
from policies.tracking.diffusion import receding_horizon_targets
from policies.tracking.lerobot_policy import ActivePoseDiffusionConfig

lerobot_configs = pytest.importorskip("lerobot.configs.types")
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_pre_post_processors  # noqa: E402
from lerobot.policies.utils import populate_queues  # noqa: E402

STATE, ENV, ACTION = "observation.state", "observation.environment_state", "action"


def _policy(seed: int = 0, **config):
    torch.manual_seed(seed)
    cfg = ActivePoseDiffusionConfig(**config,
        input_features={STATE: PolicyFeature(FeatureType.STATE, (9,)), ENV: PolicyFeature(FeatureType.ENV, (10,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (9,))}, device="cpu")
    policy = get_policy_class("activepose_diffusion")(cfg)
    return policy.eval()


def _history(rng: np.random.Generator, offset=np.zeros(3), n: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """A flange moving along x watching a part 0.35 m below it; shifted by ``offset`` (metres)."""
    R = axis_angle_to_matrix(rng.normal(size=3), 0.4)
    ee = [pose_to_vec9(make_pose(R, np.array([0.3 + 0.02 * k, -0.2, 0.5]) + offset)) for k in range(n)]
    obj = [np.r_[pose_to_vec9(make_pose(np.eye(3), np.array([0.35 + 0.02 * k, -0.25, 0.15]) + offset)), 1.0]
           for k in range(n)]
    return (torch.tensor(np.stack(ee), dtype=torch.float32)[None],
            torch.tensor(np.stack(obj), dtype=torch.float32)[None])


def test_model_frame_is_invariant_to_where_the_scene_is_except_the_current_flange_position():
    policy = _policy(relative_frame="translation")
    rng = np.random.default_rng(0)
    s0, e0 = _history(rng)
    s1, e1 = _history(np.random.default_rng(0), offset=np.array([0.12, -0.05, 0.03]))
    a0 = s0[:, -1:].repeat(1, 14, 1)
    a1 = s1[:, -1:].repeat(1, 14, 1)
    m0, ref0 = policy.diffusion.to_model_frame({STATE: s0, ENV: e0, ACTION: a0})
    m1, ref1 = policy.diffusion.to_model_frame({STATE: s1, ENV: e1, ACTION: a1})
    torch.testing.assert_close(m0[ENV], m1[ENV])
    torch.testing.assert_close(m0[ACTION], m1[ACTION])
    torch.testing.assert_close(m0[STATE][:, :-1], m1[STATE][:, :-1])
    torch.testing.assert_close(m0[STATE][:, -1, 3:], m1[STATE][:, -1, 3:])  # rotation stays absolute
    # ... while the current flange position, centred and scaled, tells where in the reach it is
    scale = policy.config.translation_scale
    torch.testing.assert_close((m1[STATE][:, -1, :3] - m0[STATE][:, -1, :3]) * scale,
                               torch.tensor([[0.12, -0.05, 0.03]]))
    assert torch.all(m0[ENV][..., :3].abs() <= 1.0) and torch.all(m0[STATE][..., :3].abs() <= 1.0)


def test_sampled_future_is_in_the_base_frame_and_select_action_executes_its_tail():
    policy = _policy(relative_frame="translation")
    pre, post = make_pre_post_processors(policy.config, dataset_stats=None)
    s, e = _history(np.random.default_rng(1))
    noise = torch.randn(1, policy.config.horizon, 9, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        future = policy.diffusion.sample_future({STATE: s, ENV: e}, noise=noise)
    assert future.shape == (1, 10, 9)
    # The same denoising in the model frame, mapped back by hand: positions = ref + scale * sample.
    rel, ref = policy.diffusion.to_model_frame({STATE: s, ENV: e})
    with torch.no_grad():
        cond = policy.diffusion._prepare_global_conditioning(rel)
        raw = policy.diffusion.conditional_sample(1, global_cond=cond, noise=noise)[:, 4:14]
    torch.testing.assert_close(future[..., :3], raw[..., :3] * policy.config.translation_scale + ref[:, None])
    torch.testing.assert_close(future[..., 3:], raw[..., 3:])

    # select_action (lerobot-eval's path) queues Alg. 2's k_h targets: the last k_h of the K poses,
    # time-parameterised from the current flange pose (the observation queue holds the 4 older frames).
    policy.reset()
    for k in range(5):
        frame = pre({STATE: s[:, k], ENV: e[:, k]})
        if k < 4:
            policy._queues = populate_queues(policy._queues, {STATE: frame[STATE], ENV: frame[ENV]})
    first = policy.select_action({STATE: frame[STATE], ENV: frame[ENV]}, noise=noise)
    queued = [first[0].numpy()] + [a[0].numpy() for a in policy._queues[ACTION]]
    expected = receding_horizon_targets(vec9_to_pose(s[0, -1].double().numpy()),
                                        future[0].double().numpy(), policy.config.executed_tail)
    np.testing.assert_allclose(np.stack(queued), expected, atol=1e-5)
    np.testing.assert_allclose(expected[-1, :3], future[0, -1, :3].numpy(), atol=1e-5)  # ends on bTe^{t+K}


def test_select_action_with_several_samples_executes_the_tail_of_their_mean():
    """``n_samples=3`` (``lerobot-eval --policy.n_samples=3``): the 3 horizons are denoised in one
    batch and averaged (R6D re-orthonormalised), and the k_h targets are that mean's tail."""
    policy = _policy(relative_frame="flange", n_samples=3)
    s, e = _history(np.random.default_rng(4))
    torch.manual_seed(11)
    with torch.no_grad():
        got = policy.diffusion.generate_actions({STATE: s, ENV: e})
    torch.manual_seed(11)
    with torch.no_grad():
        three = policy.diffusion.sample_future({STATE: s.repeat(3, 1, 1), ENV: e.repeat(3, 1, 1)})
    assert not torch.allclose(three[0], three[1])  # three different samples
    mean = three.double().mean(dim=0).numpy()
    mean = pose_to_vec9(vec9_to_pose(mean))
    expected = receding_horizon_targets(vec9_to_pose(s[0, -1].double().numpy()), mean, policy.config.executed_tail)
    assert got.shape == (1, 5, 9)
    np.testing.assert_allclose(got[0].numpy(), expected, atol=1e-4)
    with pytest.raises(ValueError, match="single sample"):
        policy.diffusion.generate_actions({STATE: s, ENV: e}, noise=torch.zeros(1, 14, 9))
    with pytest.raises(ValueError, match="n_samples"):
        _policy(n_samples=0)


def _moved(x: torch.Tensor, G: np.ndarray) -> torch.Tensor:
    """Poses ``x`` (B, T, >=9) with the rigid motion ``G`` (4x4) applied to each (extras kept)."""
    out = x.clone()
    T = vec9_to_pose(x[..., :9].double().numpy())
    out[..., :9] = torch.tensor(pose_to_vec9(G @ T), dtype=x.dtype)
    return out


def test_flange_frame_sees_the_scene_as_the_camera_does_and_maps_back_exactly():
    """relative_frame="flange": moving and turning the whole scene (flange, part and targets
    together) changes nothing the model sees except the current flange's own absolute pose, and
    sampled horizons come back to the base frame through the current flange pose."""
    policy = _policy(relative_frame="flange")
    s, e = _history(np.random.default_rng(2))
    a = torch.cat([s, s + 0.01 * torch.randn_like(s), s[:, :4]], dim=1)  # 14 targets near the flange
    G = make_pose(axis_angle_to_matrix(np.array([0.3, -1.0, 0.4]), 0.9), np.array([0.1, 0.05, -0.04]))
    m0, _ = policy.diffusion.to_model_frame({STATE: s, ENV: e, ACTION: a})
    m1, _ = policy.diffusion.to_model_frame({STATE: _moved(s, G), ENV: _moved(e, G), ACTION: _moved(a, G)})
    torch.testing.assert_close(m0[ENV], m1[ENV], atol=1e-5, rtol=0)
    torch.testing.assert_close(m0[ACTION], m1[ACTION], atol=1e-5, rtol=0)
    torch.testing.assert_close(m0[STATE][:, :-1], m1[STATE][:, :-1], atol=1e-5, rtol=0)
    assert not torch.allclose(m0[STATE][:, -1], m1[STATE][:, -1], atol=1e-3)  # where the flange is
    torch.testing.assert_close(m0[STATE][:, -1, 3:], s[:, -1, 3:])  # its absolute R6D
    # The part seen from the flange: 0.35 m below a tilted flange, i.e. not along the base -z axis.
    p_rel = m0[ENV][0, -1, :3].double().numpy() * policy.config.translation_scale
    R_e = vec9_to_pose(s[0, -1].double().numpy())[:3, :3]
    np.testing.assert_allclose(R_e @ p_rel, e[0, -1, :3].double().numpy() - s[0, -1, :3].double().numpy(), atol=1e-5)
    _check_round_trip_and_sampling(policy, s, e, a, m0,
                                   lambda raw: np.c_[raw[:, :3] * policy.config.translation_scale, raw[:, 3:]])


def _check_round_trip_and_sampling(policy, s, e, a, m, raw_to_frame):
    """The action horizon ``a`` round-trips through the model frame (``m`` = its to_model_frame),
    and sample_future is the raw sample mapped back: ``T_base_frame @ raw_to_frame(raw)``, the
    model frame's pose in the base frame (the current flange's, or its axes at the part)."""
    ref, R = policy.diffusion._reference(s, e)
    back = policy.diffusion.from_model_frame(m[ACTION], ref, R)
    np.testing.assert_allclose(vec9_to_pose(back.double().numpy()), vec9_to_pose(a.double().numpy()), atol=1e-5)
    noise = torch.randn(1, policy.config.horizon, 9, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        future = policy.diffusion.sample_future({STATE: s, ENV: e}, noise=noise)
        cond = policy.diffusion._prepare_global_conditioning(m)
        raw = policy.diffusion.conditional_sample(1, global_cond=cond, noise=noise)[:, 4:14].double().numpy()
    T_frame = make_pose(R[0].double().numpy(), ref[0].double().numpy())
    expected = T_frame @ vec9_to_pose(raw_to_frame(raw[0]))
    np.testing.assert_allclose(vec9_to_pose(future[0].double().numpy()), expected, atol=1e-5)


def test_object_frame_gives_targets_relative_to_the_part_and_maps_back_exactly():
    """relative_frame="object": the model's origin is the part's last observed position and its
    axes the flange's, so a whole-scene motion changes only the absolute flange rotation and part
    position it is told; a camera holding its view of the part has the same targets wherever the
    part is; sampled horizons come back through the part's position and the flange's axes."""
    policy = _policy(relative_frame="object")
    s, e = _history(np.random.default_rng(5))
    a = torch.cat([s, s + 0.01 * torch.randn_like(s), s[:, :4]], dim=1)
    G = make_pose(axis_angle_to_matrix(np.array([-0.2, 0.7, 1.0]), 0.8), np.array([-0.08, 0.1, 0.02]))
    m0, _ = policy.diffusion.to_model_frame({STATE: s, ENV: e, ACTION: a})
    m1, _ = policy.diffusion.to_model_frame({STATE: _moved(s, G), ENV: _moved(e, G), ACTION: _moved(a, G)})
    torch.testing.assert_close(m0[ACTION], m1[ACTION], atol=1e-5, rtol=0)
    torch.testing.assert_close(m0[STATE][:, :, :3], m1[STATE][:, :, :3], atol=1e-5, rtol=0)
    torch.testing.assert_close(m0[ENV][:, :-1], m1[ENV][:, :-1], atol=1e-5, rtol=0)
    torch.testing.assert_close(m0[STATE][:, -1, 3:], s[:, -1, 3:])  # the flange's absolute R6D
    scale = policy.config.translation_scale
    center = torch.tensor(policy.config.workspace_center)
    torch.testing.assert_close(m0[ENV][:, -1, :3] * scale + center, e[:, -1, :3])  # where the part is
    # The current flange seen from the part, in the flange's axes: R_e^T (p_e - p_o).
    R_e = vec9_to_pose(s[0, -1].double().numpy())[:3, :3]
    np.testing.assert_allclose(R_e @ (m0[STATE][0, -1, :3].double().numpy() * scale),
                               (s[0, -1, :3] - e[0, -1, :3]).double().numpy(), atol=1e-5)
    # Holding the view: targets = the current flange; translate the part 5 cm and the targets with
    # it: the model sees the same targets (the flange-frame model sees ones 5 cm away).
    shift = torch.tensor([0.05, 0.0, 0.0])
    hold = s[:, -1:].repeat(1, 14, 1)
    moved = {STATE: s.clone(), ENV: e.clone(), ACTION: hold.clone()}
    moved[ENV][:, -1, :3] += shift
    moved[ACTION][..., :3] += shift
    h0, _ = policy.diffusion.to_model_frame({STATE: s, ENV: e, ACTION: hold})
    h1, _ = policy.diffusion.to_model_frame(moved)
    torch.testing.assert_close(h0[ACTION], h1[ACTION], atol=1e-5, rtol=0)
    _check_round_trip_and_sampling(policy, s, e, a, m0,
                                   lambda raw: np.c_[raw[:, :3] * policy.config.translation_scale, raw[:, 3:]])


def test_config_rejects_an_action_queue_that_is_not_the_executed_tail():
    with pytest.raises(ValueError, match="n_action_steps"):
        ActivePoseDiffusionConfig(n_action_steps=8, executed_tail=5)
    with pytest.raises(ValueError, match="executed_tail"):
        ActivePoseDiffusionConfig(n_action_steps=11, executed_tail=11)
    with pytest.raises(ValueError, match="translation_scale"):
        ActivePoseDiffusionConfig(translation_scale=0.0)
    with pytest.raises(ValueError, match="relative_frame"):
        ActivePoseDiffusionConfig(relative_frame="camera")
    with pytest.raises(ValueError, match="ema_max_decay"):
        ActivePoseDiffusionConfig(ema_max_decay=1.0)


def test_training_keeps_a_weight_average_and_the_checkpoint_holds_it(tmp_path):
    """What lerobot-train does per step (optimiser step, then policy.update()) and at a checkpoint
    (save_pretrained): the saved weights are the warmed-up moving average, the live ones untouched."""
    policy = _policy(relative_frame="flange").train()
    params = list(policy.diffusion.parameters())
    start = [p.detach().clone() for p in params]
    opt = torch.optim.SGD(params, lr=1.0)
    steps = []
    for _ in range(3):  # deterministic "gradient steps": every weight moves by +1
        opt.zero_grad()
        for p in params:
            p.grad = -torch.ones_like(p)
        opt.step()
        policy.update()
        steps.append([p.detach().clone() for p in params])
    # diffusers' warm-up: decay 0 at the first update (a copy), then 1 - (1 + s) ** -0.75, s = 1, 2
    d1, d2 = 1 - 2 ** -0.75, 1 - 3 ** -0.75
    avg = lambda i: d2 * (d1 * steps[0][i] + (1 - d1) * steps[1][i]) + (1 - d2) * steps[2][i]  # noqa: E731
    policy.save_pretrained(tmp_path)
    for i, p in enumerate(params):  # training goes on from its own weights
        torch.testing.assert_close(p.detach(), start[i] + 3)
    loaded = type(policy).from_pretrained(tmp_path)
    for i, p in enumerate(loaded.diffusion.parameters()):
        torch.testing.assert_close(p.detach(), avg(i))
    assert loaded.ema is None  # an inference load has no average of its own
    # use_ema=False keeps no average (so the raw weights are what save_pretrained writes)
    raw = _policy(relative_frame="flange", use_ema=False)
    raw.update()
    assert raw.ema is None


def test_action_scales_spread_the_horizon_over_the_sampler_range_and_map_back_exactly():
    """action_translation_scale / action_rotation_scale: the action horizon (targets within a few
    cm and degrees of the flange) fills much more of the sampler's [-1, 1] range than with the
    legacy scale, round-trips exactly, and a sampled horizon is the raw sample mapped back."""
    legacy = _policy(relative_frame="flange")
    scaled = _policy(relative_frame="flange", action_translation_scale=0.15, action_rotation_scale=0.5)
    s, e = _history(np.random.default_rng(5))
    a = torch.cat([s, s + 0.01 * torch.randn_like(s), s[:, :4]], dim=1)
    m_l, _ = legacy.diffusion.to_model_frame({STATE: s, ENV: e, ACTION: a})
    m_s, _ = scaled.diffusion.to_model_frame({STATE: s, ENV: e, ACTION: a})
    torch.testing.assert_close(m_l[ENV], m_s[ENV])  # observations are scaled as before
    torch.testing.assert_close(m_s[ACTION][..., :3], m_l[ACTION][..., :3] * 4.0, atol=1e-5, rtol=1e-5)
    dev_l = (m_l[ACTION][..., 3:9] - torch.tensor([1.0, 0, 0, 0, 1.0, 0])).abs().max()
    torch.testing.assert_close(m_s[ACTION][..., 3:9].abs().max(), dev_l * 2.0, atol=1e-5, rtol=1e-4)
    _check_round_trip_and_sampling(scaled, s, e, a, m_s, lambda raw: np.c_[
        raw[:, :3] * 0.15, raw[:, 3:] * 0.5 + np.array([1.0, 0, 0, 0, 1.0, 0])])
    with pytest.raises(ValueError, match="relative_frame='object' puts the action positions"):
        _policy(relative_frame="object", action_translation_scale=0.15)
    with pytest.raises(ValueError, match="relative_frame='flange' or 'object'"):
        _policy(action_rotation_scale=0.5)
    with pytest.raises(ValueError, match="action_translation_scale"):
        _policy(relative_frame="flange", action_translation_scale=0.0)
