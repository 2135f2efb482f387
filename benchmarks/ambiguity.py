"""Ambiguity-assessor benchmark: how well p_amb predicts the estimator's ambiguity.

    python -m benchmarks.ambiguity [--objects ...] [--assessor embedded|vlm] [--views N] [--seed S] [--out DIR]
                                   [--train-views N] [--env-views N] [--noise-draws R] [--no-ablations] [--reuse]
                                   [--no-cnn] [--latency-only] [--tabulate]

Per part (default: the four library parts and two unseen CAD parts written as STLs in
millimetres to a temp dir: the benchmark's L-bracket (no symmetry, hardly ever
ambiguous) and a near-symmetric hexagonal bar whose one small pocket breaks its
symmetry (:func:`write_hex_bar`), on held-out ViewSampler views (seed ``1000 + S + i``,
disjoint from the training seed): AUROC of ``p_amb`` against the entropy-derived labels
(``H >= label_threshold``), AUROC for predicting that the estimator's top hypothesis is
wrong (> 5 mm or > 5 deg, plain pose error) -- next to the AUROC the estimator's own
entropy ``H`` reaches on that task (a reference: what the estimate itself knows) --
calibration (expected calibration error over 10 equal-width bins, and a
reliability-diagram PNG), the median latency of one ``assess`` call on a batch of 12
crops (and per crop), and the training time (trained afresh unless ``--reuse``; the
machine's load average is written beside it).
The ``env`` columns repeat AUROC and ECE on ``--env-views`` crops of the real wrist camera of
``ActivePose/Estimation-v0`` (half random, half high-entropy placements, env seeds ``5000 + i``):
the whole workcell rendered, the images the NBV agent's assessor actually judges, labelled the
same way from the estimator's estimate on that observation (wrong: > 5 mm or > 5 deg from the
true pose, the env's success rule).
**Sensor-noise ceiling** (``--noise-draws R``, default 5): every held-out view is estimated
again on R fresh draws of the D435 depth noise (:meth:`ViewSampler.redraw_noise`: the same
pose, the identical RGB crop, only the depth noise differs).  An image-only model sees the
same crop for every draw, so it cannot predict which way a noise draw tips the estimate;
the columns say how much of the label is noise: the fraction of draws whose entropy label
differs from the first draw's ("label flips"), the AUROC that the estimator's *own* entropy
from an independent draw reaches against the first draw's labels ("ceiling" columns: what
the estimator itself achieves on the same task with a different noise sample), the
"image-only oracle" (each view's own rate of the label over the R redraws, used as the score
against the first draw's label: what the best possible image-only assessor, which can know no
more than a view's probability of being ambiguous or wrong, would reach; estimated from R draws,
so slightly below it), and the
assessor's AUROC against noise-averaged labels (mean H over the 1 + R draws >= threshold;
wrong in at least half of the draws) and against the estimator's labels on the view's
noise-free depth (one more estimate per view).  95% intervals of the single-draw AUROCs are
percentile bootstraps over views (2,000 resamples, seed 0).
Next to the entropy label, the **ambiguous-or-wrong** label (``H >= label_threshold`` or the top-1
estimate wrong: the label the embedded model is trained on, ``EmbeddedConfig.error_label``) and the
count of *confident wrong* views (wrong although ``H`` is below the threshold: e.g. a bolt plate
lying face down, its distinguishing hole against the table, estimated as one of its four symmetric
poses with confidence -- the entropy label calls such a view unambiguous).
``ambiguity_views.csv`` keeps every held-out view's ``p_amb``, labels, rendered state and
noise-redraw rates, for analyses that need no rerun.
The ablation columns train on only the 2+2 canonical exemplars U/A, or on 2+2 random
canonical views from the low/high-entropy halves (the paper's text-only / random-exemplar
VLM variants' analogues).  Writes ``ambiguity.md/.csv``, ``ambiguity_views.csv`` and
``ambiguity_reliability.png``. The **headline** table at the top of ``ambiguity.md`` is the AUROC
against the noise-averaged entropy label (with ``--noise-draws`` > 0), the single-draw AUROC beside
it; ``--tabulate`` rebuilds ``ambiguity.md`` from an earlier run's ``ambiguity.csv``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import tempfile
import time
import warnings

import numpy as np
from PIL import Image, ImageDraw

from .common import LIBRARY, RESULTS_DIR, provenance, write_table
from .metrics import auroc, bootstrap_auroc, top1_wrong
from .unseen_parts import write_bracket, write_hex_bar

def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> tuple[float, list[tuple[float, float, int]]]:
    """ECE and (mean p, observed rate, count) per equal-width bin."""
    idx = np.clip((p * bins).astype(int), 0, bins - 1)
    out, ece = [], 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            out.append((float(p[m].mean()), float(y[m].mean()), int(m.sum())))
            ece += m.sum() / len(p) * abs(p[m].mean() - y[m].mean())
        else:
            out.append((float("nan"), float("nan"), 0))
    return float(ece), out


def draw_reliability(panels: list[tuple[str, list[tuple[float, float, int]], float]], path: pathlib.Path) -> None:
    W, H, pad = 260, 280, 30
    img = Image.new("RGB", (W * len(panels), H), "white")
    d = ImageDraw.Draw(img)
    for k, (name, bins, ece) in enumerate(panels):
        x0, y0, s = k * W + pad, 40, W - 2 * pad
        d.rectangle([x0, y0, x0 + s, y0 + s], outline="black")
        d.line([x0, y0 + s, x0 + s, y0], fill=(160, 160, 160))
        n_max = max([c for _, _, c in bins] + [1])
        for b, (mp, rate, c) in enumerate(bins):
            if c == 0:
                continue
            bx0, bx1 = x0 + s * b / len(bins), x0 + s * (b + 1) / len(bins)
            d.rectangle([bx0 + 2, y0 + s - s * rate, bx1 - 2, y0 + s], fill=(90, 140, 220), outline=(40, 70, 140))
            d.rectangle([bx0 + 2, y0 + s - 6 * c / n_max, bx1 - 2, y0 + s], fill=(240, 160, 60))
            cx, cy = x0 + s * mp, y0 + s - s * rate
            d.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill="red")
        d.text((x0, 8), f"{name}", fill="black")
        d.text((x0, 22), f"ECE {ece:.3f}  (x: p_amb, y: ambiguous rate)", fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def noise_redraws(part, estimator, views, draws: int, seed: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Entropy and top-1-wrong of ``estimator`` on ``draws`` fresh depth-noise draws of each of
    ``views`` ([(SyntheticView, hypotheses)]) -> (H, wrong) of shape (len(views), draws), and on
    the noise-free depth of each view -> (H, wrong) of shape (len(views),); NaN where an estimate
    is invalid.  Nothing is computed (all NaN) for ``draws <= 0``."""
    from activepose_envs.perception.views import ViewSampler

    n = len(views)
    H, W = np.full((n, max(draws, 0)), np.nan), np.full((n, max(draws, 0)), np.nan)
    Hc, Wc = np.full(n, np.nan), np.full(n, np.nan)
    if draws <= 0 or not views:
        return H, W, Hc, Wc

    def label(h, v) -> tuple[float, float]:
        if not h.valid:
            return np.nan, np.nan
        return float(h.entropy), float(top1_wrong(h.best, v.T_cam_obj))

    rng = np.random.default_rng(seed)
    K = views[0][0].obs.intrinsics
    with ViewSampler(part, intrinsics=K) as vs, ViewSampler(part, intrinsics=K, noise=None) as clean:
        for i, (v, _) in enumerate(views):
            for r in range(draws):
                H[i, r], W[i, r] = label(estimator.estimate(vs.redraw_noise(v, rng).obs), v)
            Hc[i], Wc[i] = label(estimator.estimate(clean.render(v.T_cam_obj, v.T_cam_table).obs), v)
    return H, W, Hc, Wc


def redraw_rates(Hr: np.ndarray, Wr: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Each view's rate of the entropy label (``H >= threshold``) and of a wrong top-1 over its redraws
    ``Hr``/``Wr`` (views x draws), invalid redraws (NaN) left out; NaN for a view with none."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a view with no valid redraw: NaN (mean of nothing)
        return np.nanmean(np.where(np.isnan(Hr), np.nan, Hr >= threshold), axis=1), np.nanmean(Wr, axis=1)


def noise_columns(p: np.ndarray, H0: np.ndarray, W0: np.ndarray, Hr: np.ndarray, Wr: np.ndarray,
                  Hc: np.ndarray, Wc: np.ndarray, threshold: float) -> dict[str, float]:
    """The sensor-noise columns (module docstring) from the assessor's ``p``, the first draw's
    entropy/wrong ``H0``/``W0``, the redraws ``Hr``/``Wr`` (views x draws) and the noise-free
    estimates ``Hc``/``Wc`` (NaN = no valid estimate)."""
    nan = float("nan")
    undefined = {k: nan for k in ("flips", "ceil_ent", "ceil_wrong", "oracle_ent", "oracle_wrong", "auroc_ent_avg",
                                  "auroc_wrong_rate", "auroc_ent_clean", "auroc_wrong_clean")}
    y0, w0 = H0 >= threshold, np.asarray(W0, bool)
    flips, ce, cw = [], [], []
    for r in range(Hr.shape[1]):
        ok = ~np.isnan(Hr[:, r])
        if not ok.any():
            continue
        h = Hr[ok, r]
        flips.append(np.mean((h >= threshold) != y0[ok]))
        ce.append(auroc(h[y0[ok]], h[~y0[ok]]))
        cw.append(auroc(h[w0[ok]], h[~w0[ok]]))
    if not flips:  # no redraws, or none gave a valid estimate
        return undefined
    Hall = np.column_stack([H0, Hr])
    Wall = np.column_stack([np.asarray(W0, float), Wr])
    y_avg = np.nanmean(Hall, axis=1) >= threshold
    w_rate = np.nanmean(Wall, axis=1) >= 0.5
    ok = ~np.isnan(Hc)
    yc, wc, pc = Hc[ok] >= threshold, Wc[ok] > 0.5, p[ok]
    ce_ok, cw_ok = [c for c in ce if not np.isnan(c)], [c for c in cw if not np.isnan(c)]
    # the image-only oracle: each view's own rate of the label over the redraws (what a model that
    # sees only the view could at best know: its probability of the label) against the first draw's
    r_ent, r_wrong = redraw_rates(Hr, Wr, threshold)
    ok_e, ok_w = ~np.isnan(r_ent), ~np.isnan(r_wrong)
    return {"flips": float(np.mean(flips)), "ceil_ent": float(np.mean(ce_ok)) if ce_ok else nan,
            "ceil_wrong": float(np.mean(cw_ok)) if cw_ok else nan,
            "oracle_ent": auroc(r_ent[ok_e & y0], r_ent[ok_e & ~y0]),
            "oracle_wrong": auroc(r_wrong[ok_w & w0], r_wrong[ok_w & ~w0]),
            "auroc_ent_avg": auroc(p[y_avg], p[~y_avg]), "auroc_wrong_rate": auroc(p[w_rate], p[~w_rate]),
            "auroc_ent_clean": auroc(pc[yc], pc[~yc]), "auroc_wrong_clean": auroc(pc[wc], pc[~wc])}


def env_view_metrics(part, estimator, model, n: int, label_threshold: float, seed0: int = 5000) -> dict[str, float]:
    """AUROC (entropy label, estimator wrong) and ECE of ``model`` on ``n`` real wrist-camera
    crops of ``ActivePose/Estimation-v0`` (alternating random / high-entropy placements)."""
    return score_env_views(model, env_views(part, estimator, n, seed0), label_threshold)


def env_views(part, estimator, n: int, seed0: int = 5000) -> tuple[list, list, list]:
    """(crops, entropies, top-1 wrong) of up to ``n`` real wrist-camera observations of
    ``ActivePose/Estimation-v0`` (alternating random / high-entropy placements, env seeds
    ``seed0 + i``; views with < 20 mask pixels or an invalid estimate skipped)."""
    import gymnasium as gym

    from activepose_envs.perception import Observation
    from activepose_envs.perception.crops import object_crop

    crops, H, wrong = [], [], []
    envs = {pl: gym.make("ActivePose/Estimation-v0", object=part, placement=pl, disable_env_checker=True)
            for pl in ("random", "high_entropy")}
    try:
        for i in range(n):
            env = envs["random" if i % 2 == 0 else "high_entropy"]
            obs, info = env.reset(seed=seed0 + i)
            if int(np.asarray(obs["mask"]).sum()) < 20:
                continue
            o = Observation.from_env(obs)
            hyp = estimator.estimate(o)
            if not hyp.valid:
                continue
            T_est = np.asarray(obs["camera_pose"]) @ hyp.best
            crops.append(object_crop(o.rgb, o.mask))
            H.append(float(hyp.entropy))
            wrong.append(top1_wrong(T_est, info["privileged"]["T_base_obj"]))  # as the env scores success
    finally:
        for env in envs.values():
            env.close()
    return crops, H, wrong


def score_env_views(model, views: tuple[list, list, list], label_threshold: float) -> dict[str, float]:
    """:func:`env_view_metrics` of ``model`` on views from :func:`env_views`."""
    crops, H, wrong = views
    if not crops:
        return {"n": 0, "auroc_ent": float("nan"), "auroc_wrong": float("nan"), "ece": float("nan"),
                "n_amb": 0, "n_wrong": 0}
    p = np.asarray(model.assess(np.stack(crops)), float)
    y, w = np.asarray(H) >= label_threshold, np.asarray(wrong, bool)
    return {"n": len(crops), "n_amb": int(y.sum()), "n_wrong": int(w.sum()), "auroc_ent": auroc(p[y], p[~y]),
            "auroc_wrong": auroc(p[w], p[~w]), "ece": reliability(p, y.astype(float))[0]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=None,
                    help="library names or CAD paths (default: library + L-bracket + hex bar)")
    ap.add_argument("--assessor", choices=["embedded", "vlm"], default="embedded")
    ap.add_argument("--views", type=int, default=300,
                    help="held-out evaluation views per part (default 300: 95%% AUROC intervals of about +-0.03-0.05)")
    ap.add_argument("--train-views", type=int, default=None, help="override EmbeddedConfig.n_views")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--env-views", type=int, default=40,
                    help="real wrist-camera crops per part from Estimation-v0 (0: skip the env columns)")
    ap.add_argument("--noise-draws", type=int, default=5,
                    help="extra depth-noise draws per held-out view for the sensor-noise ceiling (0: skip)")
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="load cached embedded models (default: train afresh)")
    ap.add_argument("--latency-only", action="store_true",
                    help="only time assess() (wall and CPU) of the cached embedded models -> ambiguity_latency.md")
    ap.add_argument("--no-cnn", action="store_true",
                    help="skip the '+CNN' columns (the model with the optional polar CNN stacked on the features)")
    ap.add_argument("--tabulate", action="store_true",
                    help="rewrite ambiguity.md from the ambiguity.csv in --out (no new measurement; the run's "
                         "provenance is kept and this tabulation is added to it)")
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    if args.tabulate:
        tabulate(args.out or RESULTS_DIR)
        return

    import activepose_envs  # noqa: F401  (selects the GL backend)
    from activepose_envs.objects import resolve_object
    from activepose_envs.perception import RenderCompareEstimator
    from activepose_envs.perception.canonical import CanonicalConfig, canonical_views
    from policies.assessors.base import Exemplars
    from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig, render_labelled_views

    if args.assessor == "vlm" and not (os.environ.get("OPENAI_API_KEY") and os.environ.get("OPENAI_BASE_URL")):
        print("benchmarks.ambiguity: --assessor vlm needs OPENAI_API_KEY and OPENAI_BASE_URL; neither a key nor an "
              "endpoint is set here, so the VLM benchmark is SKIPPED (nothing written).")
        return

    if args.latency_only:
        args.reuse = True
    objects = list(args.objects or LIBRARY)
    if args.objects is None:

        tmp = pathlib.Path(tempfile.mkdtemp())
        objects += [str(write_bracket(tmp / "l_bracket_mm.stl")), str(write_hex_bar(tmp / "hex_bar_mm.stl"))]
    cfg = EmbeddedConfig()
    if args.train_views is not None:
        cfg = dataclasses.replace(cfg, n_views=args.train_views)
    out = pathlib.Path(args.out or RESULTS_DIR)
    if args.latency_only:
        return _latency_table(objects, cfg, args, out)
    rows, panels, cnn_panels = [], [], []
    view_rows: list[list] = []
    for i, obj in enumerate(objects):
        part = resolve_object(obj)
        est = RenderCompareEstimator(part)
        t0 = time.perf_counter()
        if args.assessor == "embedded":
            load0 = os.getloadavg()[0]
            model = EmbeddedAssessor.for_part(part, est, cfg, use_cache=args.reuse)
            train_s = float(model.info.get("train_s", time.perf_counter() - t0))
            load = 0.5 * (load0 + os.getloadavg()[0])
        else:
            from policies.assessors.vlm import VLMAssessor

            cv = canonical_views(part, est, CanonicalConfig())
            model = VLMAssessor(Exemplars(tuple(cv.crops[cv.U]), tuple(cv.crops[cv.A])))
            train_s = float("nan")
            load = os.getloadavg()[0]
        crops, H, views = render_labelled_views(part, est, args.views, 1000 + args.seed + i, cfg, keep_views=True)
        p = np.asarray(model.assess(crops), float)
        y = H >= cfg.label_threshold
        wrong = np.array([top1_wrong(h.best, v.T_cam_obj) for v, h in views])
        ece, bins = reliability(p, y.astype(float))
        Hr, Wr, Hc, Wc = noise_redraws(part, est, views, args.noise_draws, 3000 + args.seed + i)
        nc = noise_columns(p, H, wrong, Hr, Wr, Hc, Wc, cfg.label_threshold)
        ci_ent, ci_wrong = bootstrap_auroc(p, y), bootstrap_auroc(p, wrong)
        either = y | wrong  # the assessor's own training label: ambiguous, or the estimate is wrong
        ci_either = bootstrap_auroc(p, either)
        view_rows += per_view_rows(part.name, views, p, H, wrong, Hr, Wr, Hc, cfg.label_threshold)
        lat_ms = call_latency_ms(model, crops)
        stacked = None
        if args.assessor == "embedded" and not args.no_cnn:
            stacked = _stacked_variant(part, est, model, cfg, crops, H, y, wrong, Hr, Wr, Hc, Wc)
            cnn_panels.append((part.name, *reliability(stacked["p"], y.astype(float))[::-1]))
        abl = {}
        if args.assessor == "embedded" and not args.no_ablations:
            for mode in ("canonical", "random"):
                m2 = EmbeddedAssessor.for_part(part, est, dataclasses.replace(cfg, exemplars=mode))
                q = m2.assess(crops)
                abl[mode] = (auroc(q[y], q[~y]), auroc(q[wrong], q[~wrong]))
        name = part.name
        panels.append((name, bins, ece))
        fv = [v.feature_visible for v, _ in views]
        row = [name, len(H), int(y.sum()), int(wrong.sum()), auroc(p[y], p[~y]), auroc(p[wrong], p[~wrong]),
               auroc(H[wrong], H[~wrong]), ece, float(p.mean()), float(y.mean()), lat_ms, lat_ms / 12, train_s,
               float(model.info.get("fit_s", float("nan"))), bool(model.info.get("canonical_from_cache", False)),
               round(load, 1), int(model.info.get("n_crops", 0))]
        if args.assessor == "embedded" and cfg.view_state:
            row += [*_hand_only_variant(part, est, model, cfg, crops, y, wrong), float(getattr(model, "state_weight", 0.0))]
        if None not in fv:
            fv = np.asarray(fv, bool)
            row.insert(7, auroc(p[~fv], p[fv]))
        else:
            row.insert(7, float("nan"))
        row[6:6] = [f"{ci_ent[0]:.2f}-{ci_ent[1]:.2f}", f"{ci_wrong[0]:.2f}-{ci_wrong[1]:.2f}",
                    int((~y & wrong).sum()), auroc(p[either], p[~either]), f"{ci_either[0]:.2f}-{ci_either[1]:.2f}",
                    nc["flips"],
                    nc["ceil_ent"], nc["ceil_wrong"], nc["oracle_ent"], nc["oracle_wrong"], nc["auroc_ent_avg"], nc["auroc_wrong_rate"],
                    nc["auroc_ent_clean"], nc["auroc_wrong_clean"]]
        if args.env_views > 0:
            envv = env_views(part, est, args.env_views)
            ev = score_env_views(model, envv, cfg.label_threshold)
            row += [ev["n"], ev["n_amb"], ev["n_wrong"], ev["auroc_ent"], ev["auroc_wrong"], ev["ece"]]
        if stacked is not None:
            row += [stacked[k] for k in ("auroc_ent", "auroc_wrong", "ci_ent", "ci_wrong", "auroc_ent_avg",
                                         "auroc_wrong_rate", "ece", "ms_call", "fit_s", "cnn_weight")]
            if args.env_views > 0:
                ev2 = score_env_views(stacked["model"], envv, cfg.label_threshold)
                row += [ev2["auroc_ent"], ev2["auroc_wrong"], ev2["ece"]]
        if abl:
            row += [abl["canonical"][0], abl["canonical"][1], abl["random"][0], abl["random"][1]]
        rows.append(row)
        print(" | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row), flush=True)
        # the table after every part, so an interrupted run still leaves its finished rows
        header = ["part", "views", "ambiguous (H>=thr)", "top-1 wrong", "AUROC entropy label", "AUROC estimator wrong",
                  "95% CI entropy", "95% CI wrong", "confident wrong (H<thr, top-1 wrong)",
                  "AUROC ambiguous-or-wrong label", "95% CI ambiguous-or-wrong", "label flips (noise redraw)", "ceiling entropy (H, other draw)",
                  "ceiling wrong (H, other draw)",
                  "image-only oracle entropy", "image-only oracle wrong", "AUROC entropy (noise-avg label)", "AUROC wrong (rate >= 0.5)",
                  "AUROC entropy (noise-free label)", "AUROC wrong (noise-free)",
                  "(ref: AUROC of H for wrong)", "AUROC feature hidden", "ECE", "mean p_amb", "ambiguous rate",
                  "ms/call (M=12) median", "ms/crop", "train s", "of which fit s", "canonical views cached",
                  "load avg (train)", "train crops"]
        if args.assessor == "embedded" and cfg.view_state:
            header += ["hand-only AUROC entropy label", "hand-only AUROC estimator wrong", "geometry stage weight"]
        if args.env_views > 0:
            header += ["env views", "env ambiguous", "env top-1 wrong", "env AUROC entropy label",
                       "env AUROC estimator wrong", "env ECE"]
        if stacked is not None:
            header += ["+CNN AUROC entropy label", "+CNN AUROC estimator wrong", "+CNN 95% CI entropy",
                       "+CNN 95% CI wrong", "+CNN AUROC entropy (noise-avg label)", "+CNN AUROC wrong (rate >= 0.5)",
                       "+CNN ECE", "+CNN ms/call (M=12) median", "+CNN fit s", "+CNN stacking weight"]
            if args.env_views > 0:
                header += ["+CNN env AUROC entropy label", "+CNN env AUROC estimator wrong", "+CNN env ECE"]
        if abl:
            header += ["AUROC ent (2+2 canonical)", "AUROC wrong (2+2 canonical)", "AUROC ent (2+2 random)",
                       "AUROC wrong (2+2 random)"]
        intro = "\n".join([
            f"# Ambiguity assessor ({args.assessor})", "", provenance("benchmarks.ambiguity"), "",
            f"Held-out views: {args.views} per part, ViewSampler seed 1000 + {args.seed} + i (training uses seed "
            f"{cfg.seed}), camera 0.3-0.5 m on the upper hemisphere, stable resting poses, D435 depth noise. "
            f"Entropy label: estimator H >= {cfg.label_threshold}. Estimator wrong: top-1 > 5 mm or > 5 deg "
            "(plain pose error); (ref: AUROC of H for wrong) is the estimator's own normalised entropy used as that "
            "predictor, on the same views. AUROC feature hidden: ViewSampler's twin rule (n/a without a twin). ECE: 10 "
            "equal-width bins against the entropy label. Latency: median wall-clock of one assess() call on 12 "
            "crops, and that / 12 (2-core machine shared with other jobs: noisy). Train s: rendering + estimator "
            f"labelling + fitting for {cfg.n_views} random views + the {cfg.canonical_K} canonical views (canonical "
            "views reused from their cache when present, see the column), measured in this run unless --reuse; "
            "'load avg' is the 1-minute load average of this 2-core machine during training (other engineers' jobs: "
            "above 2 the wall-clock times are inflated). Reliability diagram: ambiguity_reliability.png. NaN = a class "
            "is empty (no positives), so the AUROC is undefined. "
            f"Sensor-noise columns ({args.noise_draws} extra depth-noise draws per view, seed 3000 + {args.seed} + i): "
            "label flips = fraction of redraws whose entropy label differs from the first draw's; ceiling = AUROC of "
            "the estimator's own H from an independent draw against the first draw's labels (what the estimator "
            "itself reaches with another noise sample; the crop an image model sees is identical in every draw); "
            "image-only oracle = AUROC of each view's own rate of the label over the redraws (its probability of "
            "being ambiguous / wrong, which is all a model that sees only the view can know) against the first "
            "draw's labels: what the best image-only assessor would reach (estimated from the redraws, so a little "
            "below it); noise-avg label = mean H over all draws >= threshold; wrong rate = wrong in >= half the draws; "
            "noise-free label = the estimator's H (and top-1 error) on the same view's depth without noise. "
            "95% CI: percentile bootstrap over views (2,000 resamples). Confident wrong: views whose estimate is "
            "wrong although its entropy is below the threshold (labelled unambiguous by the entropy label); "
            "ambiguous-or-wrong label: H >= threshold or top-1 wrong, the label the embedded model is trained on "
            "(error_label). Per-view scores and labels: ambiguity_views.csv.",
            "",
            f"Embedded model (per part, self-supervised): n_views={cfg.n_views}, label_threshold="
            f"{cfg.label_threshold}, label_softness={cfg.label_softness}, error_label={cfg.error_label} "
            f"(error_tol={cfg.error_tol}), feature_sets={list(cfg.feature_sets)}, l2_grid={list(cfg.l2_grid)}, "
            f"calib_folds={cfg.calib_folds}, view_state={cfg.view_state} (state_l2={cfg.state_l2}); see "
            "policies/assessors/embedded.py and view_state.py. 'hand-only' columns: the same training crops fitted "
            "with view_state=False (the hand-feature logistic model alone, the default before 2026-12-18); geometry "
            "stage weight: the stacking weight of the geometry stage's logit (0: not fitted or dropped).",
        ])
        if stacked is not None:
            intro += ("\n\n'+CNN' columns: the same part's model with the optional polar CNN stacked on the hand "
                      "features (`EmbeddedConfig(cnn=PolarCNNConfig())`, policies/assessors/polar_cnn.py), fitted on "
                      "the same labelled training crops (fit s: its whole fit, CNN included), scored on the same "
                      "held-out and env views; reliability diagram: ambiguity_reliability_cnn.png.")
        write_table("ambiguity", header, rows, intro + "\n\n" + headline_section(header, rows), out)
        write_view_table(view_rows, out / "ambiguity_views.csv")
        draw_reliability(panels, out / "ambiguity_reliability.png")
        if cnn_panels:
            draw_reliability(cnn_panels, out / "ambiguity_reliability_cnn.png")
    print(f"wrote {out / 'ambiguity.md'}")


#: The headline of the assessor's quality: AUROC of p_amb against the noise-averaged entropy label
#: (mean H over the first draw and ``--noise-draws`` redraws >= threshold). One draw of the depth
#: noise flips up to 13 % of a part's labels while the crop an image model sees stays the same, so
#: a single draw is no ground truth to hold an image model to; it stays beside it.
HEADLINE_LABEL = "AUROC entropy (noise-avg label)"
HEADLINE_TARGET = 0.9


def headline_section(header: list[str], rows: list[list]) -> str:
    """The headline table (markdown) from the wide table's ``header`` / ``rows``: per part the AUROC
    against the noise-averaged entropy label, the single-draw one beside it, the label flips and
    the image-only oracle, and whether the headline meets :data:`HEADLINE_TARGET`."""
    col = {h: i for i, h in enumerate(header)}
    noise = HEADLINE_LABEL in col
    head = HEADLINE_LABEL if noise else "AUROC entropy label"
    cols = [("part", "part"), (head, "AUROC, noise-averaged entropy label (headline)" if noise
                               else "AUROC, single-draw entropy label (run had no noise redraws)")]
    if noise:
        cols += [("AUROC entropy label", "AUROC, single-draw entropy label"),
                 ("label flips (noise redraw)", "label flips under a noise redraw"),
                 ("image-only oracle entropy", "image-only oracle (single-draw label)")]
    cols += [("AUROC estimator wrong", "AUROC, estimator wrong")]
    cols = [(k, t) for k, t in cols if k in col]
    lines = [f"## Headline: AUROC of p_amb against the {'noise-averaged' if noise else 'single-draw'} entropy label",
             "", f"Target: >= {HEADLINE_TARGET} on every part, the unseen CAD files included.", "",
             "| " + " | ".join(t for _, t in cols) + f" | >= {HEADLINE_TARGET} |", "|" + "---|" * (len(cols) + 1)]
    for r in rows:
        v = r[col[head]]
        ok = isinstance(v, (int, float)) and np.isfinite(v) and v >= HEADLINE_TARGET
        cells = [f"{x:.3f}" if isinstance(x, float) else str(x) for x in (r[col[k]] for k, _ in cols)]
        lines.append("| " + " | ".join(cells) + f" | {'yes' if ok else 'no'} |")
    return "\n".join(lines) + "\n\n## All columns\n"


def _csv_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def tabulate(out: pathlib.Path) -> pathlib.Path:
    """Rewrite ``<out>/ambiguity.md`` from ``<out>/ambiguity.csv`` with the headline table (no new
    measurement). The intro and provenance of the run that wrote the csv are kept, and one line
    naming this tabulation is added to them."""
    import csv

    out = pathlib.Path(out)
    csv_path, md_path = out / "ambiguity.csv", out / "ambiguity.md"
    if not csv_path.is_file() or not md_path.is_file():
        raise SystemExit(f"--tabulate needs {csv_path} and {md_path} from an earlier run; run the benchmark first")
    with open(csv_path, newline="") as f:
        table = list(csv.reader(f))
    header, rows = table[0], [[_csv_value(x) for x in r] for r in table[1:]]
    text = md_path.read_text()
    ends = [k for k in (text.find("\n## Headline"), text.find("\n| part |")) if k >= 0]
    intro = text[:min(ends)] if ends else text
    lines = [ln for ln in intro.rstrip().split("\n") if not ln.startswith("- tabulated again")]
    k = max((i for i, ln in enumerate(lines) if ln.startswith("- machine:")), default=len(lines) - 1)
    stamp = provenance("benchmarks.ambiguity").split("\n")
    lines.insert(k + 1, f"- tabulated again from ambiguity.csv: {stamp[0][2:]}, {stamp[1][2:]}, {stamp[2][2:]}")
    write_table("ambiguity", header, rows, "\n".join(lines) + "\n\n" + headline_section(header, rows), out)
    return md_path


VIEW_COLUMNS = ("part", "view", "p_amb", "entropy", "ambiguous", "top1_wrong", "feature_visible", "stable_index",
                "elevation_deg", "standoff_m", "redraw_ambiguous_rate", "redraw_wrong_rate", "noise_free_entropy")


def per_view_rows(part_name: str, views, p: np.ndarray, H: np.ndarray, wrong: np.ndarray, Hr: np.ndarray,
                  Wr: np.ndarray, Hc: np.ndarray, threshold: float) -> list[list]:
    """One row of :data:`VIEW_COLUMNS` per held-out view: the assessor's ``p_amb``, the labels of
    the first draw, the view's rendered state and its noise-redraw rates (NaN without redraws)."""
    from policies.assessors.view_state import state_row

    r_amb, r_wrong = redraw_rates(Hr, Wr, threshold)
    out = []
    for i, (v, _) in enumerate(views):
        s = state_row(v)
        out.append([part_name, i, float(p[i]), float(H[i]), bool(H[i] >= threshold), bool(wrong[i]),
                    "" if v.feature_visible is None else bool(v.feature_visible), int(s[0]), round(float(s[4]), 2),
                    round(float(s[5]), 4), float(r_amb[i]), float(r_wrong[i]), float(Hc[i])])
    return out


def write_view_table(rows: list[list], path: pathlib.Path) -> None:
    """``ambiguity_views.csv``: :data:`VIEW_COLUMNS`, one row per held-out view of every part so far."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(VIEW_COLUMNS)
        w.writerows(rows)


def call_latency_ms(model, crops: np.ndarray) -> float:
    """Median wall-clock ms of ``model.assess`` on 30 batches of 12 of ``crops`` (the first two,
    warm-up, dropped), from the model's own ``last_latency_s``."""
    lat = []
    for r in range(30):
        b = crops[np.arange(12) % len(crops) if r == 0 else np.random.default_rng(r).integers(0, len(crops), 12)]
        model.assess(b)
        lat.append(getattr(model, "last_latency_s", np.nan))
    return 1e3 * float(np.median(lat[2:]))


def _stacked_variant(part, est, model, cfg, crops, H, y, wrong, Hr, Wr, Hc, Wc) -> dict:
    """The model with the polar CNN stacked on the hand features (``cfg`` + ``cnn=PolarCNNConfig()``),
    fitted on ``model``'s training crops when it was trained in this run (else loaded from the cache
    or trained), cached, and scored on the same held-out views."""
    from policies.assessors.polar_cnn import PolarCNNConfig

    m, fit_s = _variant_model(part, est, model, dataclasses.replace(cfg, cnn=PolarCNNConfig()))
    p = np.asarray(m.assess(crops), float)
    nc = noise_columns(p, H, wrong, Hr, Wr, Hc, Wc, cfg.label_threshold)
    ci_e, ci_w = bootstrap_auroc(p, y), bootstrap_auroc(p, wrong)
    return {"model": m, "p": p, "auroc_ent": auroc(p[y], p[~y]), "auroc_wrong": auroc(p[wrong], p[~wrong]),
            "ci_ent": f"{ci_e[0]:.2f}-{ci_e[1]:.2f}", "ci_wrong": f"{ci_w[0]:.2f}-{ci_w[1]:.2f}",
            "auroc_ent_avg": nc["auroc_ent_avg"], "auroc_wrong_rate": nc["auroc_wrong_rate"],
            "ece": reliability(p, y.astype(float))[0], "ms_call": call_latency_ms(m, crops), "fit_s": fit_s,
            "cnn_weight": m.cnn_weight}


def _variant_model(part, est, model, vcfg):
    """(the part's model under config ``vcfg``, its fit seconds): refitted on ``model``'s training
    crops (and view states) when ``model`` was trained in this run, and cached; else loaded from
    the cache or trained (fit seconds NaN)."""
    from policies.assessors.embedded import EmbeddedAssessor, cache_path, fit_from_crops

    td = getattr(model, "training_data", None)
    if td is None:
        return EmbeddedAssessor.for_part(part, est, vcfg), float("nan")
    t0 = time.perf_counter()
    m = fit_from_crops(td.crops, td.entropies, vcfg, seed=vcfg.seed, states=td.states)
    fit_s = time.perf_counter() - t0
    m.save(cache_path(part, vcfg, est))
    return m, fit_s


def _hand_only_variant(part, est, model, cfg, crops, y, wrong) -> tuple[float, float]:
    """AUROC (entropy label, wrong) of the hand-feature model alone (``view_state=False``: the default
    before the geometry stage), on the same training crops as ``model`` (:func:`_variant_model`)."""
    m, _ = _variant_model(part, est, model, dataclasses.replace(cfg, view_state=False))
    q = np.asarray(m.assess(crops), float)
    return auroc(q[y], q[~y]), auroc(q[wrong], q[~wrong])


def _latency_table(objects: list[str], cfg, args: argparse.Namespace, out: pathlib.Path) -> None:
    """Wall-clock and process CPU time of one assess() call on 12 crops, per part (cached models)."""
    from activepose_envs.objects import resolve_object
    from activepose_envs.perception import RenderCompareEstimator
    from policies.assessors.embedded import EmbeddedAssessor, render_labelled_views

    rows = []
    for i, obj in enumerate(objects):
        part = resolve_object(obj)
        est = RenderCompareEstimator(part)
        model = EmbeddedAssessor.for_part(part, est, cfg, use_cache=True)
        crops, _, _ = render_labelled_views(part, est, 16, 2000 + args.seed + i, cfg)
        batch = crops[np.arange(12) % len(crops)]
        wall, cpu = [], []
        for r in range(60):
            c0, w0 = time.process_time(), time.perf_counter()
            model.assess(batch)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
        w, c = 1e3 * np.median(wall[5:]), 1e3 * np.median(cpu[5:])
        rows.append([part.name, bool(model.from_cache), w, w / 12, c, c / 12, round(os.getloadavg()[0], 1)])
        print(rows[-1], flush=True)
    header = ["part", "model from cache", "wall ms/call (M=12) median", "wall ms/crop", "CPU ms/call (both threads)",
              "CPU ms/crop", "load avg"]
    intro = "\n".join([
        "# Embedded assessor latency", "", provenance("benchmarks.ambiguity"), "",
        "One assess() call on a batch of 12 crops (the NBV's M = 12 candidates), 60 calls after the model is "
        "loaded, first 5 dropped, medians. Wall = perf_counter; CPU = process_time (both feature threads "
        "summed), which is far less inflated than the wall clock when other jobs share the 2 cores (see the "
        "load average).",
    ])
    write_table("ambiguity_latency", header, rows, intro, out)


if __name__ == "__main__":
    main(sys.argv[1:])
