"""Learning curve of the embedded ambiguity assessor: held-out AUROC vs the number of training views.

    python -m benchmarks.ambiguity_curve [--objects flange bolt_plate] [--sizes 90 180 270 360 720 1080]
                                         [--views 100] [--seed 0] [--out DIR]

Per part, ``max(--sizes)`` random ViewSampler views are rendered and labelled by the estimator
exactly as :func:`policies.assessors.embedded.train_embedded` does (its own code path, with
``n_views = max(sizes)``: the first ``EmbeddedConfig().n_views`` of them are the default model's
training views: view i has its own generator), plus the 48 canonical views. The model is then fitted
(:func:`~policies.assessors.embedded.fit_from_crops`, the default config) on the first ``n`` random
views + the canonical ones for every ``n`` in ``--sizes`` (nested subsets) and scored on the same
held-out views as :mod:`benchmarks.ambiguity` (seed ``1000 + S + i``, ``i`` the part's index in its
default object list): AUROC against the entropy label and against "the estimator's top-1 is wrong"
(> 5 mm or > 5 deg), with 95 % percentile-bootstrap intervals (2,000 resamples over views).
``label s/view`` is ``train_embedded``'s wall time in this run divided by ``max(sizes)`` (rendering
+ labelling per random view, in the default labelling processes; what more views cost in the <= 2 minute training budget). Writes ``ambiguity_curve.md/.csv``.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time

import numpy as np

from .common import LIBRARY, RESULTS_DIR, provenance, write_table
from .metrics import auroc, bootstrap_auroc, top1_wrong


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=["flange", "bolt_plate"],
                    help=f"library parts ({', '.join(LIBRARY)})")
    ap.add_argument("--sizes", nargs="+", type=int, default=[90, 180, 270, 360, 720, 1080])
    ap.add_argument("--views", type=int, default=100, help="held-out views per part")
    ap.add_argument("--seed", type=int, default=0, help="held-out seed offset, as benchmarks.ambiguity --seed")
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    unknown = [o for o in args.objects if o not in LIBRARY]
    if unknown:
        ap.error(f"unknown part(s) {unknown}: the held-out seeds follow benchmarks.ambiguity's order {LIBRARY}")
    if not args.sizes or min(args.sizes) < 1:
        ap.error("--sizes must be positive view counts")
    if args.views < 10:
        ap.error("--views must be >= 10")

    from activepose_envs.objects import resolve_object
    from activepose_envs.perception.estimator import RenderCompareEstimator
    from policies.assessors.embedded import EmbeddedConfig, fit_from_crops, render_labelled_views, train_embedded

    base = EmbeddedConfig()
    n_max = max(args.sizes)
    rows = []
    for name in args.objects:
        part = resolve_object(name)
        est = RenderCompareEstimator(part)
        t0 = time.perf_counter()
        full = train_embedded(part, est, dataclasses.replace(base, n_views=n_max))
        label_s = (time.perf_counter() - t0) / n_max
        td = full.training_data
        rnd, can = np.flatnonzero(td.source == 0), np.flatnonzero(td.source == 1)
        crops, H, views = render_labelled_views(part, est, args.views, 1000 + args.seed + LIBRARY.index(name), base,
                                                keep_views=True)
        y = H >= base.label_threshold
        wrong = np.array([top1_wrong(h.best, v.T_cam_obj) for v, h in views])
        for n in sorted(set(args.sizes)):
            idx = np.r_[rnd[:n], can]  # the random views are kept in the order the rng drew them
            t1 = time.perf_counter()
            model = fit_from_crops(td.crops[idx], td.entropies[idx], base, seed=base.seed,
                                   states=None if td.states is None else td.states[idx])
            fit_s = time.perf_counter() - t1
            p = np.asarray(model.assess(crops), float)
            ce, cw = bootstrap_auroc(p, y), bootstrap_auroc(p, wrong)
            rows.append([name, n, int(min(n, len(rnd))), len(idx), int(y.sum()), int(wrong.sum()),
                         auroc(p[y], p[~y]), f"{ce[0]:.2f}-{ce[1]:.2f}", auroc(p[wrong], p[~wrong]),
                         f"{cw[0]:.2f}-{cw[1]:.2f}", label_s, fit_s])
            print(f"{name}: {n} views -> AUROC entropy {rows[-1][6]:.3f}, wrong {rows[-1][8]:.3f}", flush=True)
    header = ["part", "random views asked", "random views kept", "train crops (+ canonical)", "held-out ambiguous",
              "held-out wrong", "AUROC entropy label", "95% CI entropy", "AUROC estimator wrong", "95% CI wrong",
              "label s/view", "fit s"]
    intro = "\n".join([
        "# Embedded ambiguity assessor: learning curve",
        "",
        provenance("benchmarks.ambiguity_curve"),
        "",
        f"Held-out views: {args.views} per part, ViewSampler seed 1000 + {args.seed} + (index in {list(LIBRARY)}), "
        "the views of `ambiguity.md`. Training: the first n random views (seed "
        f"{base.seed}, nested; n = {base.n_views} is the default model) + the canonical views, labelled and "
        "fitted as `train_embedded` does. Targets: AUROC >= 0.9 (entropy label), >= 0.85 (estimator wrong). "
        "95% CI: percentile bootstrap over the held-out views (2,000 resamples). label s/view: train_embedded's "
        "wall time for the largest size / that size (rendering + estimator labelling in EmbeddedConfig().label_workers "
        "processes, the machine's cores by default).",
    ])
    write_table("ambiguity_curve", header, rows, intro, args.out)
    print(f"wrote {args.out / 'ambiguity_curve.md'}")


if __name__ == "__main__":
    main()
