"""``make demo`` / ``activepose-demo``: one full ActivePose estimation episode on embedded defaults.

The part is placed at an ambiguous start (``placement="high_entropy"``: the first view hides
its disambiguating feature); the ActivePose agent (paper Alg. 1) estimates the pose, asks
the embedded assessor whether the view is ambiguous, and if so imagines the M = 12
IK-feasible candidate views, scores them with ``S = lambda * H + (1 - lambda) * p_amb`` and
moves the wrist camera to the best one, until the view is unambiguous or the budget L = 3 is
spent. Every step prints p_amb, the entropy, the chosen view and its score; the episode
ends with the final pose error. Everything is saved for inspection: a rerun recording
(wrist RGB-D, hypotheses coloured by weight, candidate frustums with their imagined views,
the chosen NBV) and PNGs of every real view.

Then one tracking episode (``ActivePose/TrackLinear-v0``) runs with the shipped
diffusion-policy checkpoint (``policies/tracking/pretrained/diffusion_tracker``, made by ``lerobot-train``)
and its outcome is printed (``--skip-tracking`` leaves it out).

On a fresh machine the first run trains and caches the part's embedded assessor (about a
minute or two on 2 cores); later runs start at once.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np


def _depth_png(depth: np.ndarray) -> np.ndarray:
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        t = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        out[..., 0] = (255 * (1 - t)).astype(np.uint8)
        out[..., 1] = (255 * (1 - np.abs(2 * t - 1))).astype(np.uint8)
        out[..., 2] = (255 * t).astype(np.uint8)
        out[~valid] = 0
    return out


def run_estimation_demo(obj: str = "flange", seed: int = 0, out: pathlib.Path = pathlib.Path("outputs/demo"),
                        placement: str = "high_entropy", max_seed_tries: int = 10) -> dict:
    """Run (and record) one ActivePose episode; returns a summary dict."""
    import gymnasium as gym
    from PIL import Image

    import activepose_envs  # noqa: F401
    from activepose_envs.viz import RerunRecorder
    from policies.estimation import ActivePoseAgent

    out.mkdir(parents=True, exist_ok=True)
    base_env = gym.make("ActivePose/Estimation-v0", object=obj, placement=placement, render_mode="rgb_array")
    part = base_env.unwrapped.part
    print(f"part '{part.name}' ({part.max_extent * 1000:.0f} mm, feature: {part.feature or 'n/a'}); "
          f"placement: {placement}")
    print("loading the estimator and the embedded assessor (trained and cached on first use) ...", flush=True)
    agent = ActivePoseAgent(part, estimator=base_env.unwrapped.estimator)
    cfg = agent.config
    print(f"ActivePose: tau={cfg.tau}, M={cfg.M}, lambda={cfg.lam}, L={cfg.L}")

    # An ambiguous start: the first seed (from `seed`) whose first view the assessor judges ambiguous.
    chosen_seed = None
    for s in range(seed, seed + max_seed_tries):
        obs, info = base_env.reset(seed=s)
        hyp, T, H, p = agent.estimate_view(obs)
        if p >= cfg.tau:
            chosen_seed = s
            break
        print(f"  seed {s}: first view judged unambiguous (p_amb={p:.2f}, H={H:.2f}); trying the next seed")
    if chosen_seed is None:
        chosen_seed = seed
        print(f"  no ambiguous start in {max_seed_tries} seeds; running seed {seed} anyway")

    rrd = out / "estimation.rrd"
    env = RerunRecorder(base_env, path=rrd, application_id="activepose_demo")
    obs, info = env.reset(seed=chosen_seed)
    agent.reset(obs, info, seed=chosen_seed)
    step = 0
    images: list[pathlib.Path] = []
    while True:
        stem = out / f"view{step}"
        Image.fromarray(obs["rgb"]).save(f"{stem}_rgb.png")
        Image.fromarray(_depth_png(obs["depth"])).save(f"{stem}_depth.png")
        Image.fromarray(env.render()).save(f"{stem}_world.png")
        images += [pathlib.Path(f"{stem}_{k}.png") for k in ("rgb", "depth", "world")]
        action = agent.act(obs)
        for name, data in agent.viz_extras():
            env.log_extras(name, data)
        v = agent.trace.views[-1]
        line = f"view {step}: p_amb={v.p_amb:.3f}  H={v.entropy:.3f}  -> {v.decision}"
        if v.decision == "move":
            c = v.candidates[v.chosen]
            d = c.T_base_cam[:3, 3] - (v.T_base_obj[:3, 3] if v.T_base_obj is not None else 0)
            line += (f": view {v.chosen} of {len(v.candidates)} candidates (S={c.score:.3f}: H={c.entropy:.3f}, "
                     f"p_amb={c.p_amb:.3f}), {np.linalg.norm(d) * 100:.0f} cm from the part; "
                     f"NBV evaluation {v.timings_ms.get('nbv_evaluation', float('nan')):.0f} ms")
        print(line, flush=True)
        obs, _, term, trunc, info = env.step(action)
        step += 1
        if term or trunc:
            break
    env.close()
    err = info["pose_error"]
    summary = {"seed": chosen_seed, "moves": agent.trace.moves, "success": bool(info["is_success"]),
               "trans_mm": err["trans_mm"], "rot_deg": err["rot_deg"], "rrd": str(rrd)}
    print(f"final pose error: {err['trans_mm']:.2f} mm, {err['rot_deg']:.2f} deg after {agent.trace.moves} NBV "
          f"move(s) -> {'SUCCESS' if summary['success'] else 'FAILURE'} (5 mm / 5 deg)")
    print(f"saved {len(images)} images to {out.resolve()}/ (view*_rgb/depth/world.png)")
    print(f"rerun recording: {rrd.resolve()}\n  open it with: rerun {rrd}")
    agent.close()
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="flange", help="library part name or a CAD file path")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--placement", default="high_entropy", help="placement strategy (random, high_entropy)")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs/demo"))
    ap.add_argument("--scenario", default="linear", help="tracking scenario (linear, circular, occlusion, random)")
    ap.add_argument("--skip-tracking", action="store_true", help="run only the estimation episode")
    args = ap.parse_args(argv)
    print("== active pose estimation (ActivePose, embedded assessor) ==")
    run_estimation_demo(args.object, args.seed, args.out, args.placement)
    if not args.skip_tracking:
        from policies.tracking.demo import run_tracking_demo

        print(f"\n== active pose tracking ({args.scenario}, shipped diffusion-policy checkpoint) ==")
        # 10000 + seed: a motion the demonstrations (recorded from seed 0 up) never showed the tracker
        run_tracking_demo(scenario=args.scenario, object=args.object, seed=10_000 + args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
