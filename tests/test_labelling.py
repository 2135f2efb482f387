"""Parallel self-supervised labelling of the embedded assessor's training views."""

import dataclasses

import numpy as np
import pytest

import activepose_envs  # noqa: F401
from activepose_envs.objects import make_part
from activepose_envs.perception import RenderCompareEstimator
from policies.assessors import labelling
from policies.assessors.embedded import EmbeddedConfig
from policies.assessors.labelling import (LabellingWarning, claimed_views, default_workers, label_training_views,
                                          view_rng)


@pytest.fixture(scope="module")
def peg():
    part = make_part("peg")
    return part, RenderCompareEstimator(part)


def test_two_processes_label_the_same_views_as_one(peg, monkeypatch):
    part, est = peg
    monkeypatch.setattr(labelling, "MIN_VIEWS_PER_WORKER", 4)  # a worker for a handful of views
    one = label_training_views(part, est, 20, seed=3, workers=1)
    two = label_training_views(part, est, 20, seed=3, workers=2)
    assert len(one.index) >= 15  # the peg is in view almost always
    np.testing.assert_array_equal(one.index, two.index)
    np.testing.assert_array_equal(one.crops, two.crops)
    np.testing.assert_array_equal(one.entropy, two.entropy)
    np.testing.assert_array_equal(one.wrong, two.wrong)
    np.testing.assert_array_equal(one.state, two.state)  # the renderer's view state travels with the labels
    assert one.crops.shape[1:] == (224, 224, 3) and one.crops.dtype == np.uint8
    # the state rows: rest pose, twin-rule visibility, feature / mask pixels, elevation, standoff
    assert one.state.shape == (len(one.index), 6)
    settings = labelling.SamplerSettings()
    assert np.all(one.state[:, 0] >= 0) and set(np.unique(one.state[:, 1])) <= {0.0, 1.0}
    assert np.all(one.state[:, 3] >= 20) and np.all(one.state[:, 2] <= one.state[:, 3])
    assert np.all((one.state[:, 4] >= settings.elevation_deg[0] - 1e-6) & (one.state[:, 4] <= settings.elevation_deg[1] + 1e-6))
    assert np.all((one.state[:, 5] >= settings.standoff_m[0] - 1e-9) & (one.state[:, 5] <= settings.standoff_m[1] + 1e-9))
    # view i is the same view whatever else is labelled (its own generator): a prefix is a prefix
    head = label_training_views(part, est, 8, seed=3, workers=1)
    np.testing.assert_array_equal(head.crops, one.crops[:len(head.index)])
    other = label_training_views(part, est, 8, seed=4, workers=1)
    assert not np.array_equal(other.crops[:3], head.crops[:3])


def test_a_failing_worker_is_reported_not_lost(peg, monkeypatch, tmp_path):
    part, est = peg
    monkeypatch.setattr(labelling, "MIN_VIEWS_PER_WORKER", 4)
    crash = tmp_path / "python"  # a worker that claims every block it can, then dies
    crash.write_text("#!/bin/bash\nset -C\nclaims=$(dirname \"$3\")/claims\n"
                     "for b in 0 1 2; do echo -n 1 > \"$claims/$b\" 2>/dev/null; done\n"
                     "echo 'Fatal Python error: worker exploded' >&2\nexit 3\n")
    crash.chmod(0o755)
    monkeypatch.setattr(labelling.sys, "executable", str(crash))
    with pytest.warns(LabellingWarning, match=r"(?s)labelling worker 1 failed \(exit status 3\).*worker exploded"):
        got = label_training_views(part, est, 12, seed=0, workers=2)
    ref = label_training_views(part, est, 12, seed=0, workers=1)
    np.testing.assert_array_equal(got.index, ref.index)  # nothing lost: the same views, the same labels
    np.testing.assert_array_equal(got.entropy, ref.entropy)


def test_a_hanging_worker_is_killed_and_its_views_relabelled(peg, monkeypatch, tmp_path):
    part, est = peg
    monkeypatch.setattr(labelling, "MIN_VIEWS_PER_WORKER", 4)
    monkeypatch.setattr(labelling, "WORKER_GRACE_S", 2.0)
    hang = tmp_path / "python"  # claims the first block, then never finishes
    hang.write_text("#!/bin/bash\nset -C\necho -n 1 > \"$(dirname \"$3\")/claims/0\"\nexec sleep 60\n")
    hang.chmod(0o755)
    monkeypatch.setattr(labelling.sys, "executable", str(hang))
    with pytest.warns(LabellingWarning, match="still running"):
        got = label_training_views(part, est, 8, seed=0, workers=2)
    ref = label_training_views(part, est, 8, seed=0, workers=1)
    np.testing.assert_array_equal(got.index, ref.index)
    np.testing.assert_array_equal(got.crops, ref.crops)


def test_claims_split_the_views_exactly(tmp_path):
    gens = [claimed_views(tmp_path, 10, block=3), claimed_views(tmp_path, 10, block=3)]
    got: list[list[int]] = [[], []]
    live = [True, True]
    while any(live):  # two processes taking turns, one view at a time
        for k in (0, 1):
            if live[k]:
                try:
                    got[k].append(next(gens[k]))
                except StopIteration:
                    live[k] = False
    assert sorted(got[0] + got[1]) == list(range(10)) and not set(got[0]) & set(got[1])
    assert got[0][:3] == [0, 1, 2] and got[1][:3] == [3, 4, 5]  # whole blocks, first come first served


def test_an_estimator_other_processes_cannot_rebuild_runs_here(peg, monkeypatch):
    part, est = peg
    monkeypatch.setattr(labelling, "MIN_VIEWS_PER_WORKER", 2)

    class Counting(RenderCompareEstimator):  # a user's own estimator type
        calls = 0

        def estimate(self, obs, *a, **k):
            type(self).calls += 1
            return super().estimate(obs, *a, **k)

    mine = Counting(part, est.config)
    res = label_training_views(part, mine, 6, seed=3, workers=2)
    assert Counting.calls == 6  # every view labelled by this very object, in this process
    ref = label_training_views(part, est, 6, seed=3, workers=1)
    np.testing.assert_array_equal(res.entropy, ref.entropy)


def test_worker_count_settings(monkeypatch):
    monkeypatch.setenv(labelling.WORKERS_ENV, "3")
    assert default_workers() == 3
    for bad in ("0", "two"):
        monkeypatch.setenv(labelling.WORKERS_ENV, bad)
        with pytest.raises(ValueError, match=labelling.WORKERS_ENV):
            default_workers()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        label_training_views(None, None, 4, seed=0, workers=0)
    with pytest.raises(ValueError, match="label_workers"):
        EmbeddedConfig(label_workers=0)
    # the worker count does not change the model, so it is not part of its cache key
    assert EmbeddedConfig(label_workers=1).digest() == EmbeddedConfig(label_workers=4).digest()
    assert EmbeddedConfig(n_views=10).digest() != EmbeddedConfig().digest()
    r1, r2 = view_rng(0, 5), view_rng(0, 5)
    assert r1.uniform() == r2.uniform() and view_rng(0, 6).uniform() != view_rng(0, 5).uniform()
    assert dataclasses.replace(EmbeddedConfig(), label_workers=2).label_workers == 2
