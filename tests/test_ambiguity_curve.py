"""benchmarks.ambiguity_curve: nested training subsets scored on one held-out set; bad input refused."""

import csv

import numpy as np
import pytest

from benchmarks import ambiguity_curve


def test_curve_fits_nested_subsets_and_scores_them_on_the_same_views(tmp_path, monkeypatch):
    monkeypatch.setenv("ACTIVEPOSE_CACHE_DIR", str(tmp_path / "cache"))
    ambiguity_curve.main(["--objects", "peg", "--sizes", "16", "8", "--views", "12", "--out", str(tmp_path)])
    with open(tmp_path / "ambiguity_curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["random views asked"]) for r in rows] == [8, 16]  # sorted, one row per size
    kept = [int(r["random views kept"]) for r in rows]
    crops = [int(r["train crops (+ canonical)"]) for r in rows]
    assert all(k <= n for k, n in zip(kept, (8, 16))) and kept[0] <= kept[1]
    assert crops[1] - crops[0] == kept[1] - kept[0]  # the same canonical views on top of nested random ones
    assert len({(r["held-out ambiguous"], r["held-out wrong"]) for r in rows}) == 1  # one held-out set
    for r in rows:
        for col in ("AUROC entropy label", "AUROC estimator wrong"):
            v = float(r[col])
            assert np.isnan(v) or 0.0 <= v <= 1.0
    assert "learning curve" in (tmp_path / "ambiguity_curve.md").read_text()


@pytest.mark.parametrize("argv, message", [
    (["--objects", "teapot"], "unknown part"),
    (["--sizes", "0"], "--sizes"),
    (["--views", "3"], "--views"),
])
def test_curve_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        ambiguity_curve.main(argv)
    assert message in capsys.readouterr().err
