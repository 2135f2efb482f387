"""benchmarks.tracking: a trial's job rebuilds exactly the tracker execution it is keyed by."""

from __future__ import annotations

import gymnasium as gym
import pytest

import activepose_envs  # noqa: F401
from benchmarks.tracking import make_policy, tracker_job
from policies.tracking.diffusion import DEFAULT_CHECKPOINT, DiffusionTrackerConfig


@pytest.mark.skipif(not (DEFAULT_CHECKPOINT / "model.safetensors").is_file(), reason="no shipped checkpoint")
@pytest.mark.parametrize("method, cfg", [
    ("diffusion", DiffusionTrackerConfig()),
    ("diffusion_paper", DiffusionTrackerConfig.paper()),
    ("diffusion", DiffusionTrackerConfig(n_samples=3, combine="medoid", inference_steps=5, execute="tail",
                                         executed_tail=4, replan_every=1)),
])
def test_a_trials_job_rebuilds_the_execution_it_is_keyed_by(method, cfg):
    """The worker builds the tracker from the job's fields alone: the paper's execution has none
    (its trials are keyed by the checkpoint digest only), and every other one comes back equal."""
    env = gym.make("ActivePose/TrackLinear-v0", object="flange")
    job = tracker_job(cfg)
    assert (job == {}) == (cfg.trial_tag == "")
    tracker = make_policy(method, env, {**job, "seed": 0})
    assert tracker.config == cfg
    env.close()


def test_an_expert_job_rebuilds_the_expert_its_trials_and_caption_name():
    """An expert trial's job fields (the ``--expert-*`` options that differ from the defaults) build
    exactly that expert in the worker, and the table's caption says which expert its row is."""
    from benchmarks.tracking import expert_caption
    from policies.tracking.expert import ExpertConfig

    opts = {"expert_anticipation": "history", "expert_alternatives": "soft", "expert_escape_rings": "55,90",
            "expert_occluder_lookahead": 0.6, "expert_aim": "swing"}
    env = gym.make("ActivePose/TrackCircular-v0", object="peg")
    expert = make_policy("expert", env, {**opts, "seed": 0})
    assert expert.config == ExpertConfig(anticipation="history", alternatives="soft", escape_rings_deg=(55.0, 90.0),
                                         occluder_lookahead=0.6, aim="swing")
    assert make_policy("expert", env, {"seed": 0}).config == ExpertConfig()
    env.close()
    caption = expert_caption(opts)
    assert "--expert-alternatives soft" in caption and "--expert-occluder-lookahead 0.6" in caption
    assert "default options" in expert_caption({})
