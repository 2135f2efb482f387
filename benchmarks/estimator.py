"""Pose-hypothesis estimator: accuracy, entropy and speed on rendered views.

    python -m benchmarks.estimator [--objects NAMES|PATHS ...] [--views N] [--seed S]
                                   [--noise on|off] [--out DIR]
    python -m benchmarks.estimator --write-bracket PATH   # an unseen CAD file (STL, mm)

Views (:class:`activepose_envs.perception.ViewSampler`): each part rests on a table in one
of its stable poses (trimesh, drawn by probability) with a random yaw; the camera is on
the upper hemisphere (elevation 10-85 deg, area-uniform; any azimuth; a random roll),
0.3-0.5 m away, 640x480 D435 intrinsics, D435 depth noise unless ``--noise off``.
A view's feature is *visible* when the noise-free depth renders of part and twin differ
by > 2 mm on >= 1 % of the mask (and >= 10 px); user CAD has no twin, so only its
overall success is reported.  Success: within 5 mm and 5 deg (top-1), and up to the
twin's symmetry (``symmetric_pose_error`` with ``Part.symmetry_transforms()``).  Entropy
AUROC: how well the normalised entropy ranks feature-hidden above feature-visible views.

Writes ``estimator.md`` / ``estimator.csv`` (per-part summary), ``estimator_views.csv``
(every view) and ``estimator_entropy_<part>.png`` (entropy over the viewing hemisphere)
to ``benchmarks/results/`` or ``--out``.  Timings are wall-clock on a machine shared with
other work: medians and 90th percentiles, per stage.
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import time
from typing import Any

import activepose_envs  # noqa: F401  (GL backend)
import numpy as np
from PIL import Image, ImageDraw

from activepose_envs.depth_noise import D435NoiseConfig
from activepose_envs.geometry import pose_error, symmetric_pose_error
from activepose_envs.objects import library_names, resolve_object
from activepose_envs.perception import EstimatorConfig, RenderCompareEstimator, ViewSampler

from .common import RESULTS_DIR, provenance, write_table
from .metrics import auroc
from .unseen_parts import write_bracket

STAGES = ("prepare", "screen", "icp", "score", "sweep", "refine", "rescore", "cluster")


def _viridis(x: float) -> tuple[int, int, int]:
    anchors = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
    x = float(np.clip(x, 0.0, 1.0)) * (len(anchors) - 1)
    i = min(int(x), len(anchors) - 2)
    c = anchors[i] + (x - i) * (anchors[i + 1] - anchors[i])
    return int(c[0]), int(c[1]), int(c[2])


def plot_hemisphere(rows: list[dict[str, Any]], title: str, path: pathlib.Path) -> None:
    """Entropy of every view over the viewing hemisphere, one disc per resting pose.

    Polar plot: centre = camera straight above, rim = camera at the table plane, angle =
    azimuth in the part's resting frame.  Fill = entropy (dark 0 -> yellow 1); a black
    ring marks feature-visible views, a red cross a top-1 miss up to symmetry.
    """
    stables = sorted({r["stable_index"] for r in rows}, key=lambda s: -sum(r["stable_index"] == s for r in rows))[:3]
    R, pad, top = 170, 30, 46
    W = len(stables) * (2 * R + pad) + pad
    img = Image.new("RGB", (W, 2 * R + top + 70), "white")
    d = ImageDraw.Draw(img)
    d.text((pad, 8), title, fill="black")
    for k, s in enumerate(stables):
        cx, cy = pad + R + k * (2 * R + pad), top + R
        d.ellipse([cx - R, cy - R, cx + R, cy + R], outline="gray")
        for el in (30, 60):
            rr = R * (90 - el) / 90
            d.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], outline=(210, 210, 210))
        sub = [r for r in rows if r["stable_index"] == s]
        d.text((cx - R, cy + R + 4), f"resting pose {s} ({len(sub)} views)", fill="black")
        for r in sub:
            v = np.asarray(r["view_dir_rest"])
            el = np.degrees(np.arcsin(np.clip(v[2], -1, 1)))
            az = np.arctan2(v[1], v[0])
            rr = R * (90 - el) / 90
            x, y = cx + rr * np.cos(az), cy - rr * np.sin(az)
            d.ellipse([x - 7, y - 7, x + 7, y + 7], fill=_viridis(r["entropy"]),
                      outline="black" if r["feature_visible"] else None, width=2)
            if not r["sym_success"]:
                d.line([x - 6, y - 6, x + 6, y + 6], fill="red", width=2)
                d.line([x - 6, y + 6, x + 6, y - 6], fill="red", width=2)
    y0 = 2 * R + top + 34
    for i in range(200):
        d.line([pad + i, y0, pad + i, y0 + 10], fill=_viridis(i / 199))
    d.text((pad, y0 + 14), "entropy 0", fill="black")
    d.text((pad + 160, y0 + 14), "1", fill="black")
    d.text((pad + 230, y0), "black ring: feature visible;  red x: top-1 miss (up to symmetry)", fill="black")
    img.save(path)


def _pct(x: np.ndarray) -> float | str:
    return round(100.0 * float(np.mean(x)), 1) if len(x) else "n/a"


def _stat(x: np.ndarray, f) -> float | str:
    return round(float(f(x)), 3) if len(x) else "n/a"


def run_part(obj: str, views: int, seed: int, noise: D435NoiseConfig | None,
             config: EstimatorConfig) -> tuple[list[dict[str, Any]], float, str]:
    part = resolve_object(obj)
    t0 = time.perf_counter()
    est = RenderCompareEstimator(part, config)
    setup_s = time.perf_counter() - t0
    S = part.symmetry_transforms()
    rng = np.random.default_rng(seed)
    rows: list[dict[str, Any]] = []
    with ViewSampler(part, noise=noise) as sampler:
        for i in range(views):
            v = sampler.sample(rng)
            hyp = est.estimate(v.obs)
            row: dict[str, Any] = {
                "part": part.name, "view": i, "feature_visible": v.feature_visible, "feature_px": v.feature_pixels,
                "mask_px": v.mask_pixels, "feature_frac": v.feature_pixels / max(v.mask_pixels, 1),
                "elevation_deg": float(np.degrees(np.arcsin(np.clip(v.view_dir_rest[2], -1, 1)))),
                "standoff_m": v.standoff, "stable_index": v.stable_index, "view_dir_rest": v.view_dir_rest.tolist(),
                "valid": hyp.valid, "entropy": hyp.entropy, "total_ms": hyp.timings_ms.get("total", np.nan),
            }
            for s in STAGES:
                row[f"{s}_ms"] = hyp.timings_ms.get(s, np.nan)
            if hyp.valid:
                dt, dr = pose_error(hyp.best, v.T_cam_obj)
                sdt, sdr = symmetric_pose_error(hyp.best, v.T_cam_obj, S)
                in_top = any(a <= 0.005 and b <= 5.0 for a, b in (pose_error(T, v.T_cam_obj) for T in hyp.poses))
            else:
                dt = dr = sdt = sdr = np.inf
                in_top = False
            row.update(trans_err_mm=dt * 1e3, rot_err_deg=dr, sym_trans_err_mm=sdt * 1e3, sym_rot_err_deg=sdr,
                       success=bool(dt <= 0.005 and dr <= 5.0), sym_success=bool(sdt <= 0.005 and sdr <= 5.0),
                       correct_in_top_n=bool(in_top))
            rows.append(row)
            print(f"  {part.name} view {i:3d}: vis={v.feature_visible!s:5} ok={row['success']:d} "
                  f"sym={row['sym_success']:d} H={row['entropy']:.2f} {row['total_ms']:.0f} ms")
    return rows, setup_s, part.name


def summarise(rows: list[dict[str, Any]], name: str, setup_s: float) -> list[object]:
    vis = np.array([r["feature_visible"] is True for r in rows])
    hid = np.array([r["feature_visible"] is False for r in rows])
    ok = np.array([r["success"] for r in rows])
    sym = np.array([r["sym_success"] for r in rows])
    H = np.array([r["entropy"] for r in rows])
    ms = np.array([r["total_ms"] for r in rows])
    has_twin = bool(vis.any() or hid.any())
    return [
        name, len(rows), int(vis.sum()) if has_twin else "n/a", _pct(ok[vis]) if has_twin else "n/a",
        _pct(ok[hid]) if has_twin else "n/a", _pct(ok), _pct(sym),
        _stat(H[vis], np.mean) if has_twin else "n/a", _stat(H[vis], np.median) if has_twin else "n/a",
        _stat(H[hid], np.mean) if has_twin else "n/a", _stat(H[hid], np.median) if has_twin else "n/a",
        round(auroc(H[hid], H[vis]), 3) if (vis.any() and hid.any()) else "n/a",
        round(float(np.median(ms)), 1), round(float(np.percentile(ms, 90)), 1), round(setup_s, 2),
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=None,
                    help="library names or CAD paths, space- or comma-separated (default: the library)")
    ap.add_argument("--views", type=int, default=40, help="views per part")
    ap.add_argument("--seed", type=int, default=0, help="part i uses seed + i")
    ap.add_argument("--noise", choices=["on", "off"], default="on")
    ap.add_argument("--out", type=pathlib.Path, default=None)
    ap.add_argument("--write-bracket", type=pathlib.Path, default=None, metavar="PATH",
                    help="write an unseen L-bracket STL (mm) to PATH and exit")
    args = ap.parse_args(argv)
    if args.write_bracket is not None:
        print(write_bracket(args.write_bracket))
        return
    out = pathlib.Path(args.out or RESULTS_DIR)
    out.mkdir(parents=True, exist_ok=True)
    noise = D435NoiseConfig() if args.noise == "on" else None
    config = EstimatorConfig()
    objects = [o for arg in args.objects for o in arg.split(",") if o] if args.objects else library_names()
    all_rows: list[dict[str, Any]] = []
    summary: list[list[object]] = []
    for i, obj in enumerate(objects):
        rows, setup_s, name = run_part(obj, args.views, args.seed + i, noise, config)
        all_rows += rows
        summary.append(summarise(rows, name, setup_s))
        plot_hemisphere(rows, f"{name}: normalised entropy of the top-{config.top_n} hypotheses per view",
                        out / f"estimator_entropy_{name}.png")
    lib_rows = [r for r in all_rows if r["feature_visible"] is not None]
    if len({r["part"] for r in lib_rows}) > 1:
        summary.append(summarise(lib_rows, "all library parts", float("nan")))

    header = ["part", "views", "feature visible", "top-1 % (visible)", "top-1 % (hidden)", "top-1 % (all)",
              "top-1 % up to symmetry (all)", "H mean (visible)", "H median (visible)", "H mean (hidden)",
              "H median (hidden)", "entropy AUROC (hidden > visible)", "ms/view median", "ms/view p90",
              "setup s"]
    intro = "\n".join([
        "# Pose-hypothesis estimator (RenderCompareEstimator)", "",
        provenance("benchmarks.estimator"), "",
        f"{args.views} views per part, camera 0.3-0.5 m on the upper hemisphere (elevation 10-85 deg) around the "
        f"part resting on a table in a stable pose, 640x480 D435 intrinsics, depth noise {args.noise}. "
        "Success = top-1 within 5 mm / 5 deg; 'up to symmetry' uses the twin's symmetry group. Feature visible = "
        "part and twin depth differ by > 2 mm on >= 1 % of the mask (>= 10 px). Entropy: normalised Shannon "
        f"entropy of the top-{config.top_n} weights (temperature {config.temperature}). Times are wall-clock "
        f"with {config.threads} kernel threads on a 2-core machine shared with other work (noisy: medians and "
        "p90); 'setup s' = estimator construction (per-part data from the disk cache when present, numba "
        "kernels from their cache).",
    ])
    # extra sections: per-stage timing, feature-size bins, misses
    lines = ["", "## Time per stage (ms, median over views)", "",
             "| part | " + " | ".join(STAGES) + " | total |", "|" + "---|" * (len(STAGES) + 2)]
    for name in dict.fromkeys(r["part"] for r in all_rows):
        sub = [r for r in all_rows if r["part"] == name]
        vals = [float(np.median([r[f"{s}_ms"] for r in sub])) for s in STAGES]
        lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals)
                     + f" | {float(np.median([r['total_ms'] for r in sub])):.1f} |")
    lines += ["", "## By size of the visible feature (library parts)", "",
              "Share of the mask where part and twin differ by > 2 mm.", "",
              "| feature share | views | top-1 % | top-1 % up to symmetry | H mean |", "|---|---|---|---|---|"]
    bins = [(0.0, 0.0, "0"), (0.0, 0.005, "(0, 0.5 %)"), (0.005, 0.01, "[0.5, 1 %)"), (0.01, 0.03, "[1, 3 %)"),
            (0.03, 9.0, ">= 3 %")]
    for lo, hi, label in bins:
        sub = [r for r in lib_rows if (r["feature_frac"] == 0.0 if hi == 0.0 else lo <= r["feature_frac"] < hi
                                       and not (lo == 0.0 and r["feature_frac"] == 0.0))]
        if not sub:
            continue
        lines.append(f"| {label} | {len(sub)} | {_pct(np.array([r['success'] for r in sub]))} | "
                     f"{_pct(np.array([r['sym_success'] for r in sub]))} | "
                     f"{np.mean([r['entropy'] for r in sub]):.3f} |")
    misses = [r for r in all_rows if not r["sym_success"] or (r["feature_visible"] and not r["success"])]
    lines += ["", f"## Misses ({len(misses)}): top-1 wrong up to symmetry, or wrong on a feature-visible view", ""]
    if misses:
        lines += ["| part | view | feature visible | feature share % | elevation deg | error mm / deg | "
                  "up to symmetry mm / deg | correct pose in top-N | H |", "|---|---|---|---|---|---|---|---|---|"]
        for r in misses:
            lines.append(f"| {r['part']} | {r['view']} | {r['feature_visible']} | {100 * r['feature_frac']:.2f} | "
                         f"{r['elevation_deg']:.0f} | {r['trans_err_mm']:.1f} / {r['rot_err_deg']:.1f} | "
                         f"{r['sym_trans_err_mm']:.1f} / {r['sym_rot_err_deg']:.1f} | {r['correct_in_top_n']} | "
                         f"{r['entropy']:.2f} |")
    pngs = sorted(p.name for p in out.glob("estimator_entropy_*.png"))
    lines += ["", "Plots: " + ", ".join(f"`{p}`" for p in pngs), ""]
    csv_path, md_path = write_table("estimator", header, summary, intro, out, sections=["\n".join(lines)])
    with open(out / "estimator_views.csv", "w", newline="") as f:
        keys = [k for k in all_rows[0] if k != "view_dir_rest"]
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in all_rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k in keys})
    print(md_path.read_text())
    print(f"wrote {md_path}, {csv_path}, {out / 'estimator_views.csv'}")


if __name__ == "__main__":
    main()
