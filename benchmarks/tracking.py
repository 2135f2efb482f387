"""Active pose tracking in simulation: the paper's Table II layout.

    python -m benchmarks.tracking [--methods pose_servo,world_camera,diffusion,diffusion_paper] [--scenarios linear,circular,occlusion,random]
        [--objects flange,keyed_shaft,bolt_plate,peg] [--trials 20] [--seed 10000] [--workers 2] [--out DIR] [--backend process|ray] [--address auto]
        [--checkpoint policies/tracking/pretrained/diffusion_tracker/pretrained_model] [--tracker-samples 2] [--inference-steps 8]
        [--combine mean|medoid] [--execute prefix|tail] [--executed-tail 5] [--replan-every 2]

Methods: ``pose_servo``, ``world_camera`` (the classical baselines), ``diffusion`` (ours: the
shipped lerobot-train checkpoint executed by :class:`policies.tracking.diffusion.DiffusionTracker`
with its defaults -- two horizons of 8 DDIM steps averaged per call, the first predicted poses
executed, replanned every 2 control steps -- or the execution the flags give),
``diffusion_paper`` (the same checkpoint in the paper's Alg. 2 exactly,
``DiffusionTrackerConfig.paper()``: one 10-step sample, the path through the last k_h = 5 of K = 10
poses, replanned after k_h steps), ``expert`` (the privileged scripted teleoperator, with the
``--expert-*`` options given) and ``planner`` (the privileged planning demonstrator,
:mod:`policies.tracking.planner`: views over the whole hemisphere weighed over a look-ahead of the
plan; the demonstrations are recorded by it). With a diffusion method the run also measures the policy's
inference latency per call (2 torch threads, after the trials) and draws the training curve of
the checkpoint's ``train.log``.

SR = share of episodes with all N = 200 steps free of pose-loss (the tracker invalid for
more than 10 consecutive frames, or the part outside the camera's field of view). Trials
share seeds across methods (paired): trial i of (scenario, object) is the same motion for
every method. The default seeds (10000..) are held out from the demonstrations, which
``policies.teleop.record`` draws from seed 0 up (``--seed 0``): a seed fixes the motion, so
evaluating on recorded seeds would test the tracker on its training episodes (the flange).
A diffusion trial's key includes the checkpoint's content hash, so a new checkpoint never
reuses an old one's trials. The tracker is the env's fast mode (true pose + calibrated noise, gated by
the visibility model). Each finished trial is appended to ``<out>/tracking_trials.jsonl``;
an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import pathlib
import time
from collections import defaultdict

import numpy as np

from .common import (RESULTS_DIR, add_backend_arguments, check_backend_arguments, provenance, run_trials,
                     write_table)
from .metrics import wilson_interval

from activepose_envs.envs.tracking import SCENARIO_ENV_IDS as SCENARIO_IDS
METHOD_LABELS = {"pose_servo": "Pose-Servo", "world_camera": "World-Camera", "expert": "Expert (privileged)",
                 "planner": "Planning demonstrator (privileged)",
                 "diffusion": "Ours (diffusion)", "diffusion_paper": "Ours, the paper's Alg. 2 execution"}
DIFFUSION_METHODS = ("diffusion", "diffusion_paper")
#: Bumped when the planning demonstrator's behaviour changes: its earlier trials are not reused.
PLANNER_TRIALS_VERSION = 5

_ENVS: dict = {}
_TRACKERS: dict = {}


def make_policy(method: str, env, job: dict | None = None):
    from policies.tracking import PoseServoPolicy, ScriptedExpert, WorldCameraPolicy

    job = job or {}
    if method == "pose_servo":
        return PoseServoPolicy()
    if method == "world_camera":
        return WorldCameraPolicy()
    if method == "expert":
        from policies.tracking.expert import expert_config_from_args

        return ScriptedExpert(env, expert_config_from_args(job))
    if method == "planner":
        from policies.tracking.planner import PlannerConfig, PlanningDemonstrator

        return PlanningDemonstrator(env.unwrapped, PlannerConfig(anticipation=job.get("planner_anticipation", "plan")))
    if method in DIFFUSION_METHODS:
        import torch

        from policies.tracking.diffusion import DEFAULT_CHECKPOINT, DiffusionTracker, DiffusionTrackerConfig

        ckpt = str(job.get("checkpoint") or DEFAULT_CHECKPOINT)
        n = int(job.get("tracker_samples", 1))
        steps = job.get("inference_steps")
        combine = job.get("combine", "mean")
        execute, k_h = job.get("execute", "tail"), int(job.get("executed_tail", 5))
        replan = job.get("replan_every")
        key = (ckpt, n, steps, combine, execute, k_h, replan)
        if key not in _TRACKERS:
            torch.set_num_threads(1)  # one thread per worker process
            _TRACKERS[key] = DiffusionTracker(ckpt, DiffusionTrackerConfig(n_samples=n, inference_steps=steps,
                                                                           combine=combine, execute=execute,
                                                                           executed_tail=k_h, replan_every=replan))
        tracker = _TRACKERS[key]
        tracker.seed(job.get("seed", 0))  # paired, reproducible sampling noise per trial
        return tracker
    raise ValueError(f"unknown method {method!r}; choose from {sorted(METHOD_LABELS)}")


def tracker_job(cfg) -> dict:
    """The job fields from which :func:`make_policy` rebuilds ``cfg``'s tracker (a
    ``DiffusionTrackerConfig``): only its departures from the paper's execution, so a trial of the
    paper's execution has none."""
    out: dict = {}
    if cfg.n_samples != 1:
        out["tracker_samples"] = cfg.n_samples
    if cfg.inference_steps is not None:
        out["inference_steps"] = cfg.inference_steps
    if cfg.combine != "mean":
        out["combine"] = cfg.combine
    if (cfg.execute, cfg.executed_tail) != ("tail", 5):
        out.update(execute=cfg.execute, executed_tail=cfg.executed_tail)
    if cfg.replan_every not in (None, cfg.executed_tail):
        out["replan_every"] = cfg.replan_every
    return out


def run_one(job: dict) -> dict:
    """One episode (runs in a worker process; envs are cached per process)."""
    import gymnasium as gym

    import activepose_envs  # noqa: F401

    key = (job["method"], job["scenario"], job["object"])
    if key not in _ENVS:
        kwargs = {"tracker_camera": "world"} if job["method"] == "world_camera" else {}
        _ENVS[key] = gym.make(SCENARIO_IDS[job["scenario"]], object=job["object"], **kwargs)
    env = _ENVS[key]
    policy = make_policy(job["method"], env, job)
    from policies.tracking.base import run_episode

    calls0 = getattr(policy, "n_calls", None)
    res = run_episode(env, policy, job["seed"])
    steps, act_s = res.steps, res.policy_s
    out = {**job, "success": res.success, "steps": steps, "cause": res.cause,
           "env_steps_per_s": steps / max(res.wall_s - act_s, 1e-9), "policy_ms": act_s / steps * 1e3,
           "real_time_x": steps / env.unwrapped.config.control_hz / max(res.wall_s, 1e-9)}
    if calls0 is not None:  # a model called once per k_h steps: latency per model call
        calls = max(policy.n_calls - calls0, 1)
        out["policy_calls"] = calls
        out["policy_ms_per_call"] = act_s / calls * 1e3
    return out


def measure_latency(checkpoint: str | None, config=None, n: int = 50, threads: int = 2) -> dict:
    """Inference latency (ms) of one diffusion-policy call (``config``'s horizons denoised in one
    batch; default: ``DiffusionTrackerConfig()``), ``threads`` torch threads."""
    import torch

    from policies.tracking.diffusion import DEFAULT_CHECKPOINT, DiffusionTracker, DiffusionTrackerConfig

    from .common import time_calls

    torch.set_num_threads(threads)
    tracker = DiffusionTracker(checkpoint or DEFAULT_CHECKPOINT, config or DiffusionTrackerConfig())
    rng = np.random.default_rng(0)
    s = rng.normal(size=(5, 9)).astype(np.float32)
    e = rng.normal(size=(5, 10)).astype(np.float32)
    t = time_calls(lambda: tracker.predict_horizon(s, e), n, warmup=3) * 1e3
    return {"threads": threads, "calls": n, "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90))}


def plot_training_curve(log: pathlib.Path, png: pathlib.Path) -> int:
    """Draw the loss vs epoch of a ``lerobot-train`` log (its ``epch:... loss:...`` lines) to ``png``; returns #points.

    A log of several runs one after the other (a checkpoint trained in stages, each started from the
    last's weights) is drawn as one curve, each run's epochs counted on from where the last ended,
    with a vertical line where a new run begins (its epoch count restarts)."""
    import re

    from PIL import Image, ImageDraw

    text = log.read_text(errors="replace").replace("\r", "\n")
    # lerobot prints "step:1K ... epch:5.00 loss:0.031": the epoch has the finer resolution.
    raw = [(float(m.group(1)), float(m.group(2))) for m in re.finditer(r"epch:([0-9.]+) loss:([0-9.]+)", text)]
    pts, starts, offset, last = [], [], 0.0, None
    for e, loss in raw:
        if last is not None and e < last:  # a new run
            offset += last
            starts.append(offset)
        last = e
        pts.append((offset + e, loss))
    pts = sorted(set(pts))
    if len(pts) < 2:
        return len(pts)
    W, H, m = 640, 400, 60
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    xs = np.array([p[0] for p in pts], float)
    ys = np.log10(np.array([p[1] for p in pts], float))
    x0, x1, y0, y1 = 0.0, xs.max(), np.floor(ys.min() * 2) / 2, np.ceil(ys.max() * 2) / 2
    X = lambda x: m + (x - x0) / max(x1 - x0, 1e-9) * (W - 2 * m)  # noqa: E731
    Y = lambda y: H - m - (y - y0) / max(y1 - y0, 1e-9) * (H - 2 * m)  # noqa: E731
    d.rectangle([m, m, W - m, H - m], outline="black")
    for yy in np.arange(y0, y1 + 1e-9, 0.5):
        d.line([m, Y(yy), W - m, Y(yy)], fill=(220, 220, 220))
        d.text((5, Y(yy) - 6), f"{10 ** yy:.3g}", fill="black")
    for xx in np.linspace(0, x1, 6):
        d.text((X(xx) - 12, H - m + 5), f"{xx:.1f}", fill="black")
    for i, xb in enumerate(starts):
        d.line([X(xb), m, X(xb), H - m], fill=(90, 90, 200))
        d.text((X(xb) + 4, m + 4), f"run {i + 2}", fill=(90, 90, 200))
    d.line([(X(x), Y(y)) for x, y in zip(xs, ys)], fill=(200, 30, 30), width=2)
    d.text((m, 20), f"lerobot-train loss (epsilon MSE, log scale) vs epoch: {log.name}", fill="black")
    d.text((W // 2 - 60, H - 25), "epoch" + (" (runs one after the other)" if starts else ""), fill="black")
    png.parent.mkdir(parents=True, exist_ok=True)
    img.save(png)
    return len(pts)


def expert_caption(opts: dict) -> str:
    """What the table's expert row is: the scripted teleoperator with the run's ``--expert-*`` options."""
    flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in opts.items())
    what = (f"run with `{flags}`" if flags else
            "with its default options (it aims ahead on the manipulation plan and picks among random directions)")
    return ("The expert is the privileged scripted teleoperator (`policies.tracking.expert.ScriptedExpert`) "
            f"{what}, shown as a reference, not a baseline; the expert that recorded the shipped checkpoint's "
            "demonstrations is named in `policies/tracking/pretrained/diffusion_tracker/README.md`.")


def main(argv: list[str] | None = None) -> None:
    from policies.tracking.diffusion import DiffusionTrackerConfig  # (no torch import until a tracker loads)

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default="pose_servo,world_camera,diffusion,diffusion_paper")
    ap.add_argument("--scenarios", default="linear,circular,occlusion,random")
    ap.add_argument("--objects", default="flange,keyed_shaft,bolt_plate,peg")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10000,
                    help="first trial seed (default 10000: held out from the recorded demonstrations)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR)
    ap.add_argument("--checkpoint", default=None, help="diffusion tracker pretrained_model folder (default: shipped)")
    ap.add_argument("--tracker-samples", type=int, default=DiffusionTrackerConfig.n_samples,
                    help="diffusion horizons averaged per call (DiffusionTrackerConfig.n_samples, default "
                         f"{DiffusionTrackerConfig.n_samples}; 1 = the paper's single sample)")
    ap.add_argument("--combine", choices=["mean", "medoid"], default="mean",
                    help="how --tracker-samples horizons become one (DiffusionTrackerConfig.combine)")
    ap.add_argument("--inference-steps", type=int, default=DiffusionTrackerConfig.inference_steps,
                    help=f"DDIM steps per diffusion call (default {DiffusionTrackerConfig.inference_steps}; "
                         "0 = the checkpoint's num_inference_steps, 10, the paper's)")
    ap.add_argument("--execute", choices=["tail", "prefix"], default=DiffusionTrackerConfig.execute,
                    help="diffusion: execute the last k_h predicted poses (the paper's) or the first ones "
                         f"(default {DiffusionTrackerConfig.execute!r})")
    ap.add_argument("--executed-tail", type=int, default=DiffusionTrackerConfig.executed_tail,
                    help="diffusion: k_h, poses executed per call")
    ap.add_argument("--replan-every", type=int, default=DiffusionTrackerConfig.replan_every,
                    help="diffusion: control steps executed per call (0 = k_h, the paper's; default "
                         f"{DiffusionTrackerConfig.replan_every})")
    ap.add_argument("--planner-anticipation", choices=["plan", "history"], default="plan",
                    help="planner: read the manipulation arm's plan (default) or extrapolate its observed joints")
    from policies.tracking.expert import EXPERT_OPTION_DEFAULTS, add_expert_arguments, expert_config_from_args

    add_expert_arguments(ap)
    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    check_backend_arguments(ap, args)
    if any(m.startswith("diffusion") for m in args.methods.split(",")):
        from policies.media import configure_video_backend

        configure_video_backend()  # one line, not torchcodec's traceback, where FFmpeg's libraries are missing
    methods = [m for m in args.methods.split(",") if m]
    scenarios = [s for s in args.scenarios.split(",") if s]
    objects = [o for o in args.objects.split(",") if o]
    for m in methods:
        if m not in METHOD_LABELS:
            ap.error(f"unknown method {m!r}; choose from {sorted(METHOD_LABELS)}")
    for s in scenarios:
        if s not in SCENARIO_IDS:
            ap.error(f"unknown scenario {s!r}")
    ckpt_tag, tracker_cfgs = "", {}
    if any(m in DIFFUSION_METHODS for m in methods):
        from policies.tracking.diffusion import checkpoint_digest

        try:
            ckpt_tag = "|" + checkpoint_digest(args.checkpoint)
        except FileNotFoundError as e:
            ap.error(str(e))
        if args.tracker_samples < 1:
            ap.error("--tracker-samples must be >= 1")
        if args.inference_steps is not None and args.inference_steps < 0:
            ap.error("--inference-steps must be >= 1 (or 0 for the checkpoint's)")
        if args.inference_steps == 0:
            args.inference_steps = None
        if args.replan_every == 0:
            args.replan_every = None
        try:  # the tracker's own bounds on k_h (1..K) and replan_every
            tracker_cfgs["diffusion"] = DiffusionTrackerConfig(
                n_samples=args.tracker_samples, combine=args.combine, inference_steps=args.inference_steps,
                execute=args.execute, executed_tail=args.executed_tail, replan_every=args.replan_every)
        except ValueError as e:
            ap.error(f"--executed-tail / --replan-every: {e}")
        tracker_cfgs["diffusion_paper"] = DiffusionTrackerConfig.paper()
        if "diffusion_paper" in methods and "diffusion" in methods and \
                tracker_cfgs["diffusion"].trial_tag == tracker_cfgs["diffusion_paper"].trial_tag:
            ap.error("with these flags 'diffusion' is the paper's execution: drop 'diffusion_paper' from --methods")
    try:  # the expert's options fail here, not in a worker process
        expert_config_from_args(args)
    except ValueError as e:
        ap.error(f"--expert-*: {e}")
    expert_opts = {k: getattr(args, k) for k, v in EXPERT_OPTION_DEFAULTS.items()
                   if getattr(args, k) != v}  # the default expert keeps its trial keys
    expert_tag = "".join(f"|occ{v}" if k == "expert_occluder_lookahead" else f"|{v}" for k, v in expert_opts.items())
    def method_fields(m: str) -> tuple[str, dict]:
        """A method's trial-key suffix and the job fields that build its policy."""
        if m == "expert":
            return expert_tag, expert_opts
        if m == "planner":
            if args.planner_anticipation == "plan":
                return f"|v{PLANNER_TRIALS_VERSION}", {}
            return f"|v{PLANNER_TRIALS_VERSION}|{args.planner_anticipation}", {"planner_anticipation": args.planner_anticipation}
        if m not in DIFFUSION_METHODS:
            return "", {}
        cfg = tracker_cfgs[m]  # every departure from the paper's execution keys its own trials
        tag = ckpt_tag + "".join(f"|{part}" for part in cfg.trial_tag.split("-") if part)
        return tag, {**({"checkpoint": args.checkpoint} if args.checkpoint else {}), **tracker_job(cfg)}

    jobs = []
    for m in methods:
        tag, fields = method_fields(m)
        # both diffusion methods key their trials "diffusion|...": the paper's execution reads back
        # the trials run as "diffusion" with the equivalent flags, and vice versa
        prefix = "diffusion" if m in DIFFUSION_METHODS else m
        jobs += [{"key": f"{prefix}|{s}|{o}|{args.seed + i}{tag}", "method": m, "scenario": s, "object": o,
                  "seed": args.seed + i, **fields}
                 for s in scenarios for o in objects for i in range(args.trials)]
    results = run_trials(jobs, run_one, args.out / "tracking_trials.jsonl", args.workers, "tracking",
                         backend=args.backend, address=args.address)
    method_of = {j["key"]: j["method"] for j in jobs}
    results = [{**r, "method": method_of[r["key"]]} for r in results]

    by = defaultdict(list)
    for r in results:
        by[(r["method"], r["scenario"], r["object"])].append(r)
    header = ["method"] + [f"{s} {o}" for s in scenarios for o in objects] + [f"{s} avg" for s in scenarios] + ["all avg"]
    rows, csv_rows = [], []
    for m in methods:
        row = [METHOD_LABELS[m]]
        for s in scenarios:
            for o in objects:
                rs = by[(m, s, o)]
                k = sum(r["success"] for r in rs)
                row.append(f"{100 * k / len(rs):.0f}")
                lo, hi = wilson_interval(k, len(rs))
                csv_rows.append([m, s, o, len(rs), k, round(k / len(rs), 4), round(lo, 4), round(hi, 4),
                                 round(float(np.median([r["env_steps_per_s"] for r in rs])), 1),
                                 ";".join(f"{c}:{sum(r['cause'] == c for r in rs)}" for c in ("left_fov", "invalid>10"))])
        for s in scenarios:
            rs = [r for o in objects for r in by[(m, s, o)]]
            k = sum(r["success"] for r in rs)
            lo, hi = wilson_interval(k, len(rs))
            row.append(f"{100 * k / len(rs):.1f} [{100 * lo:.0f}-{100 * hi:.0f}]")
        rs = [r for r in results if r["method"] == m]
        k = sum(r["success"] for r in rs)
        row.append(f"{100 * k / len(rs):.1f}")
        rows.append(row)
    # The expert's act() itself runs the env's IK and visibility model: only the other methods time the env.
    steps = [r["env_steps_per_s"] for r in results if r["method"] != "expert"]
    speed = f"median {np.median(steps):.0f} steps/s" if steps else "not measured (expert only)"
    extra = ""
    rt = [r for r in results if r["method"] == "planner" and "real_time_x" in r]
    if rt:
        x = np.array([r["real_time_x"] for r in rt])
        extra += (f"- planning demonstrator speed, the env's step included: median {np.median(x):.1f}x real time per "
                  f"trial (p10 {np.percentile(x, 10):.1f}x, {len(x)} trials, "
                  f"{args.workers if args.backend == 'process' else 'Ray'} workers at once); policy median "
                  f"{np.median([r['policy_ms'] for r in rt]):.1f} ms per control step\n")
    diffusion_methods = [m for m in methods if m in DIFFUSION_METHODS]
    if diffusion_methods:
        from policies.tracking.diffusion import DEFAULT_CHECKPOINT

        ckpt = pathlib.Path(args.checkpoint or DEFAULT_CHECKPOINT)
        shown = ckpt.relative_to(pathlib.Path.cwd()) if ckpt.is_relative_to(pathlib.Path.cwd()) else ckpt
        extra += f"- diffusion tracker: checkpoint `{shown}`\n"
        for m in diffusion_methods:
            cfg = tracker_cfgs[m]
            per_call = [r["policy_ms_per_call"] for r in results if r["method"] == m and "policy_ms_per_call" in r]
            lat = measure_latency(str(ckpt), cfg)
            n_h = ("one horizon" if cfg.n_samples == 1 else
                   f"{cfg.n_samples} horizons, {'the medoid' if cfg.combine == 'medoid' else 'averaged'}")
            n_run = cfg.replan_every or cfg.executed_tail
            run = (f"{n_run} steps of the path through the last {cfg.executed_tail} poses executed per call"
                   if cfg.execute == "tail" else f"the first {n_run} predicted poses executed per call")
            extra += (f"  - {METHOD_LABELS[m]} (`{cfg.trial_tag or 'paper'}`): DDIM {cfg.inference_steps or 10} steps, "
                      f"{n_h}, {run}; latency per call median {lat['median_ms']:.1f} ms, p90 {lat['p90_ms']:.1f} ms "
                      f"over {lat['calls']} calls with {lat['threads']} torch threads (dedicated run after the trials); "
                      f"inside the trials (1 thread per worker, "
                      f"{args.workers if args.backend == 'process' else 'Ray'} workers) median "
                      f"{np.median(per_call) if per_call else float('nan'):.1f} ms per call, one call per "
                      f"{n_run} steps\n")
        log = ckpt.parent / "train.log"
        if log.is_file():
            png = args.out / "tracking_training_curve.png"
            n = plot_training_curve(log, png)
            extra += f"- training curve: `{png.name}` ({n} logged points of `{log.name}`)\n"
    intro = (
        "# Active pose tracking (paper Table II layout, simulation)\n\n"
        + provenance("benchmarks.tracking")
        + f"\n- trials: {args.trials} per (method, scenario, object), seeds {args.seed}..{args.seed + args.trials - 1}, "
        "paired across methods\n"
        f"- env speed (no pixels, excluding policy time): {speed}\n"
        + extra + "\n"
        "SR (%) per scenario and object; scenario averages with 95% Wilson intervals. "
        + (expert_caption(expert_opts) if "expert" in methods else "") + "\n"
    )
    _, md = write_table("tracking", header, rows, intro, args.out)
    import csv

    with open(args.out / "tracking.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "scenario", "object", "trials", "successes", "sr", "ci95_lo", "ci95_hi",
                    "env_steps_per_s", "failure_causes"])
        w.writerows(csv_rows)
    print(f"wrote {md} and {args.out / 'tracking.csv'}")


if __name__ == "__main__":
    main()
