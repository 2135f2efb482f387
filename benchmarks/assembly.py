"""Peg-in-hole assembly, end to end: the paper's Table V in simulation.

    python -m benchmarks.assembly [--methods fixed_view+world_camera,fixed_view+pose_servo,random_nbv+pose_servo,activepose]
        [--trials 20] [--seed 0] [--workers 1] [--out DIR] [--checkpoint PATH] [--activepose-camera diffusion|pose_servo]
        [--placement lying|lying_high_entropy] [--backend process|ray] [--address auto]

``--methods oracle+pose_servo`` adds a privileged reference row (the true pose handed over):
what the grasp, carry and insertion achieve without estimation errors.

Each trial is one ``ActivePose/PegInHole-v0`` episode (:mod:`policies.assembly.methods`): the
method's estimation agent resolves the peg's pose on the table with the wrist camera, the
manipulation arm grasps it from that estimate, carries it over the socket and the pose-based
insertion controller inserts it on the poses the method's camera perceives (the world camera,
or the wrist camera moved by Pose-Servo / the diffusion tracker). Success = peg seated (tip
within 2 mm of the hole floor, aligned) with peak contact force below 80 N. Every failed
trial names its cause (wrong grasp pose, pose-loss, insertion jam, socket out of view,
timeout). Trials share seeds across methods (paired: trial i has the same peg placement,
first view, socket pose and noise seeds for every method). Finished trials are appended to
``<out>/assembly_trials.jsonl``; an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import pathlib
import time
from collections import Counter

from .common import (RESULTS_DIR, add_backend_arguments, check_backend_arguments, provenance, run_trials,
                     write_table)
from .metrics import wilson_interval

DEFAULT_METHODS = "fixed_view+world_camera,fixed_view+pose_servo,random_nbv+pose_servo,activepose"
LABELS = {"fixed_view+world_camera": "Fixed-View + World-Camera", "fixed_view+pose_servo": "Fixed-View + Pose-Servo",
          "random_nbv+pose_servo": "Random-NBV + Pose-Servo", "activepose": "ActivePose (posterior NBV + diffusion tracker)",
          "activepose_paper": "ActivePose, Alg. 1 (NBV + diffusion tracker)",
          "activepose_stopH": "ActivePose, stop needs p_amb < tau and H < 0.15 (NBV + diffusion tracker; ablation)",
          "activepose_cnn": "ActivePose, assessor + polar CNN (NBV + diffusion tracker; ablation)",
          "oracle+pose_servo": "Reference: true pose handed over + Pose-Servo (privileged)"}
CAUSES = ("wrong grasp pose", "pose-loss", "insertion jam", "socket out of view", "timeout")

_CACHE: dict = {}


def _setup(method_name: str, job: dict):
    """Env, estimation agent and camera policy of a method (built once per worker process)."""
    import gymnasium as gym

    import activepose_envs  # noqa: F401
    from policies.assembly.methods import METHODS, make_camera_policy, make_estimation_agent

    placement = job.get("placement", "lying")
    key = (method_name, job.get("activepose_camera"), job.get("checkpoint"), placement)
    if key not in _CACHE:
        m = METHODS[method_name]
        env = gym.make("ActivePose/PegInHole-v0", tracker_camera=m.tracker_camera, placement=placement,
                       disable_env_checker=True)
        camera = m.camera
        if method_name == "activepose" and job.get("activepose_camera"):
            camera = job["activepose_camera"]
        if camera == "diffusion":
            import torch

            torch.set_num_threads(1)
        agent = make_estimation_agent(m.estimation, env.unwrapped.part, env.unwrapped.workcell.config)
        _CACHE[key] = (env, agent, make_camera_policy(camera, job.get("checkpoint")), camera)
    return _CACHE[key]


#: Bumped when a change outside this file makes earlier trials incomparable; only trials of
#: the current version are resumed and tabulated. 2: the assessor judges real crops in its
#: training distribution (ObjectScene lighting fix) and the estimator's final polish (v1 trials
#: in git history). 3: the tracking view is chosen over the full circle of
#: azimuths and, when the camera-first view sees < 30 % of the socket, after the carry (v2
#: trials stay in the jsonl, not tabulated).
#: 4: for that carry the camera also waits at its home posture when the carry would hit it
#: where it was (v3: commit 759e7fe's table, same session). 5: the embedded assessor is trained
#: on 840 views (was 360), so every method whose estimation asks it (Random-NBV, ActivePose) is
#: rerun; the others did not change and keep their version 4 trials (:data:`METHOD_VERSIONS`).
#: 6: the manipulation arm's insertion steps avoid collisions (mink's CollisionAvoidanceLimit in
#: ``ArmIK.step_towards``; a low socket had link 5 pressed on the table and the peg dragged into a
#: jam), which every method's insertion runs: all rerun. 7: they avoid the static geometry only
#: (in 6 also the sensing arm, so the manipulation arm gave way to a nearby camera). 8: the insertion controller goes on descending when the socket's
#: walls hide the peg inside the hole (``InsertionConfig.blind_depth``; it held until the env
#: called a pose-loss). 9: those steps leave the socket out of the
#: avoided geometry (the hand was kept 5 mm off its top: 73 of v8's 514 seated trials stopped at
#: 28.2-28.4 of 30 mm, one at 27.9 failed). 10: the first tracking
#: view is searched at more camera distances when the nominal one sees too little of the socket
#: (``PegInHoleConfig.tracking_standoffs``; seed 21's socket was never tracked by any wrist-camera
#: method). 11: that wider search only for the view chosen after the
#: carry (before it, the nominal distance; v10 took 52 cm views before the carry that the
#: hand then hid the peg from: seeds 36, 54). 12: the embedded
#: assessor's geometry stage (``EmbeddedConfig.view_state``, on by default): the methods whose
#: estimation asks the assessor (Random-NBV, ActivePose and its variants) are rerun; the others
#: keep their version 11 trials. 13: ``activepose`` is the default posterior agent (Alg. 1 is
#: ``activepose_paper``); the Alg. 1-based methods keep their version 12 trials. 14: the default
#: agent's G samples the whole hemisphere (``ActivePoseConfig.candidate_sampling``): ``activepose``
#: is rerun; ``activepose_paper`` keeps its version 13 trials. 15: the default agent refines its
#: posterior before it stops and screens G's poses (``refine_before_stop``, ``candidate_screening``):
#: ``activepose`` is rerun, the others keep their trials. 16: the estimate phase's camera moves
#: follow collision-checked joint paths (``EstimationEnv(motion="planned")``, the default; before,
#: a straight joint path could push through the manipulation arm): every method that moves the
#: camera is rerun; Fixed-View and the oracle, which never move it, keep their version 11 trials.
#: 17: the camera reaches its survey view along a clear joint path only (a straight move had left
#: the sensing arm pressed on the manipulation arm: v16 seeds 10 and 63 of the ambiguous start, the
#: peg did not come up), and a grasp or lift whose IK fails is tried again with the camera parked
#: at home (v16 seed 58): the hand-over of every method changed, so all are rerun. 18: where no
#: straight or home route is clear the camera's route is sampled (RRT-Connect; v17 seeds 28, 51
#: and 56: the camera was left beside the manipulation arm, the grasp's hand could not pass it),
#: the contact checks select contacts as arrays, and the default agent redraws G rather than move
#: where it predicts to see nothing: all are rerun. 19: the survey view's sampled camera routes
#: share one budget of 1,200 samples over all its candidate views (the worst case was a full
#: search per view).
RESULTS_VERSION = 19
#: Methods whose trials an earlier version still stands for (nothing they run changed since).
METHOD_VERSIONS: dict[str, int] = {}


def version_of(method: str) -> int:
    """The results version of ``method``'s trials (:data:`RESULTS_VERSION` unless carried over)."""
    return METHOD_VERSIONS.get(method, RESULTS_VERSION)


def _checkpoint_tag(checkpoint: str | None) -> str:
    """Content hash of the diffusion checkpoint a method uses, plus how it is executed when that is
    not the paper's (``DiffusionTrackerConfig.trial_tag``, e.g. ``+n2-ddim8-prefix5-replan2``): part
    of its trials' keys, so trials of another checkpoint or execution are never reused."""
    from policies.tracking.diffusion import DiffusionTrackerConfig, checkpoint_digest

    try:
        digest = checkpoint_digest(checkpoint)
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from None
    execution = DiffusionTrackerConfig().trial_tag  # make_camera_policy's tracker runs the defaults
    return digest + (f"+{execution}" if execution else "")


def _runs_of_version(log: str, version: int, placement: str = "lying") -> str:
    """The entries of ``assembly_runs.md`` that added trials of results ``version`` (entries
    written before the version was logged belong to version 2 or older) with the peg's
    ``placement`` (its ``--placement``; entries without one: ``lying``)."""
    import re

    entries = [e.strip() for e in re.split(r"\n(?=\d+ trial\(s\) )", "\n" + log) if e.strip()]
    keep = []
    for e in entries:
        m = re.match(r"\d+ trial\(s\) \(results version (\d+)\)", e)
        p = re.search(r"--placement[ =]([\w-]+)", e)
        if (int(m.group(1)) if m else 2) == version and (p.group(1) if p else "lying") == placement:
            keep.append(e)
    return "\n\n".join(keep)


def run_one(job: dict) -> dict:
    from policies.assembly.methods import run_episode

    env, agent, camera_policy, camera = _setup(job["method"], job)
    if hasattr(getattr(camera_policy, "tracker", None), "seed"):
        camera_policy.tracker.seed(job["seed"])  # paired, reproducible diffusion sampling
    t0 = time.perf_counter()
    rec = run_episode(env, agent, camera_policy, seed=job["seed"])
    rec.update(key=job["key"], method=job["method"], seed=job["seed"], camera=camera, version=version_of(job["method"]),
               agent=type(agent).__name__, wall_s=time.perf_counter() - t0, checkpoint_tag=job.get("checkpoint_tag", ""),
               placement=job.get("placement", "lying"))
    ckpt = getattr(getattr(camera_policy, "tracker", None), "checkpoint", None)
    if ckpt is not None:  # which diffusion checkpoint (path + content hash)
        from policies.tracking.diffusion import checkpoint_digest

        rec["checkpoint"] = f"{ckpt} (model.safetensors sha256 {checkpoint_digest(ckpt)})"
    return rec


def summarise(results: list[dict], methods: list[str]) -> tuple[list[str], list[list], list[str]]:
    header = ["method", "trials", "SR", "95% CI", "estimation SR", "mean #NBV", *CAUSES, "mean peak force (N)",
              "camera", "s/trial"]
    rows, failures = [], []
    variants = sorted({(r["method"], r.get("camera", "")) for r in results},
                      key=lambda v: (methods.index(v[0]) if v[0] in methods else 99, v[1]))
    for m, cam in variants:
        rs = [r for r in results if r["method"] == m and r.get("camera", "") == cam]
        if not rs or m not in methods:
            continue
        label = LABELS.get(m, m)
        if m == "activepose" and cam != "diffusion":
            label = f"ActivePose NBV + {cam} (diffusion tracker not used)"
        k = sum(r["is_success"] for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        causes = Counter(r["failure_cause"] for r in rs if not r["is_success"])
        rows.append([label, len(rs), k / len(rs), f"[{lo:.2f}, {hi:.2f}]",
                     sum(r["estimation_success"] for r in rs) / len(rs),
                     sum(r["nbv_moves"] for r in rs) / len(rs), *[causes.get(c, 0) for c in CAUSES],
                     sum(r["peak_force_n"] for r in rs) / len(rs), rs[0].get("camera", "?"),
                     sum(r["wall_s"] for r in rs) / len(rs)])
        for r in sorted(rs, key=lambda r: r["seed"]):
            if not r["is_success"]:
                why = [f"insertion: {r['insertion_outcome']}"] if r.get("insertion_outcome") not in (
                    None, r["failure_cause"]) else []
                why += [r["grasp_reason"]] if r.get("grasp_reason") else []
                extra = f" ({'; '.join(why)})" if why else ""
                g_deg = r.get("grasp_error_deg")
                failures.append(f"| {label} | {r['seed']} | {r['failure_cause']}{extra} | "
                                f"{'yes' if r['estimation_success'] else 'no'} | "
                                f"{'-' if g_deg is None else f'{g_deg:.1f}'} | {r['seat']['insertion_mm']:.1f} | "
                                f"{'yes' if r['socket_in_world_view'] else 'no'} |")
    return header, rows, failures


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default=DEFAULT_METHODS)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR)
    ap.add_argument("--checkpoint", default=None, help="diffusion tracker pretrained_model folder (default: shipped)")
    ap.add_argument("--activepose-camera", default=None, choices=["diffusion", "pose_servo"],
                    help="override ActivePose's insertion-phase camera policy (default: diffusion)")
    ap.add_argument("--placement", default="lying", choices=["lying", "lying_high_entropy"],
                    help="the peg's start: any lying pose (default) or an ambiguous first view of one "
                         "(writes assembly_lying_high_entropy.md)")
    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    check_backend_arguments(ap, args)
    from policies.assembly.methods import METHODS

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"unknown method(s) {unknown}; choose from {sorted(METHODS)}")
    if args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    def camera_of(m: str) -> str:
        return (args.activepose_camera or METHODS[m].camera) if m == "activepose" else METHODS[m].camera

    tag = {m: (_checkpoint_tag(args.checkpoint) if camera_of(m) == "diffusion" else "") for m in methods}
    where = "" if args.placement == "lying" else f"|{args.placement}"  # the default keeps its trial keys
    jobs = [{"key": f"{m}|{s}|{args.activepose_camera if m == 'activepose' else ''}|{tag[m]}|v{version_of(m)}{where}",
             "method": m, "seed": s, "checkpoint": args.checkpoint, "activepose_camera": args.activepose_camera,
             "checkpoint_tag": tag[m], "placement": args.placement}
            for m in methods for s in range(args.seed, args.seed + args.trials)]
    from .common import load_done

    args.out.mkdir(parents=True, exist_ok=True)
    jsonl = args.out / "assembly_trials.jsonl"
    finished = load_done(jsonl)
    n_new = Counter(version_of(j["method"]) for j in jobs if j["key"] not in finished)
    runs_log = args.out / "assembly_runs.md"
    for v, n in sorted(n_new.items()):  # the provenance of every run that added trials (earlier ones are read back)
        with open(runs_log, "a") as f:
            f.write(f"\n{n} trial(s) (results version {v}) added by:\n" + provenance("benchmarks.assembly") + "\n")
    run_trials(jobs, run_one, jsonl, args.workers, "assembly", backend=args.backend, address=args.address)
    # The table: every finished trial of these methods and seeds, all camera variants of a
    # method (e.g. ActivePose with the diffusion tracker and with Pose-Servo) as their own rows.
    # (the checkpoint is hashed only when a diffusion-tracked trial is looked at; checkpoint_digest
    # caches the hash per file size and mtime)
    def trial_tag(r: dict) -> str:  # records written before the tag had its own field keep it in the key
        return r["checkpoint_tag"] if "checkpoint_tag" in r else r["key"].split("|")[3]

    def current(r: dict) -> bool:  # this version, these methods and seeds; diffusion trials of this checkpoint
        return (r.get("version", 1) == version_of(r["method"]) and r["method"] in methods
                and r.get("placement", "lying") == args.placement
                and args.seed <= r["seed"] < args.seed + args.trials
                and (r.get("camera") != "diffusion" or trial_tag(r) == _checkpoint_tag(args.checkpoint)))

    results = [r for r in load_done(jsonl).values() if current(r)]
    header, rows, failures = summarise(results, methods)
    runs = "\n\n".join(filter(None, (_runs_of_version(runs_log.read_text(), v, args.placement)
                                      for v in sorted({version_of(m) for m in methods})))) if runs_log.is_file() else ""
    runs = runs or provenance("benchmarks.assembly")
    intro = "\n".join([
        "# Peg-in-hole assembly (paper Table V, simulation)",
        "",
        "Runs that produced these trials (a run reads the finished trials of earlier ones back from "
        "`assembly_trials.jsonl`):",
        "",
        runs,
        "",
        f"- trials: {args.trials} per method, seeds {args.seed}..{args.seed + args.trials - 1} (paired across methods)",
        f"- placement: `{args.placement}`" + (" (the peg lying, first seen from a high-entropy canonical view of its "
                                              "lying resting poses: an ambiguous start, as the paper's)"
                                              if args.placement == "lying_high_entropy" else " (any lying pose)"),
        "- env: `ActivePose/PegInHole-v0` (D-peg lying on the table, socket with 1 mm clearance per side at a random "
        "pose, part of the region outside the world camera's view); SR = seated within 2 mm of the floor, aligned, "
        "peak contact force < 80 N; 95% Wilson intervals",
        "- failure-cause columns count the failed trials by their root cause (a wrong grasp pose takes precedence "
        "over what it then caused in the insertion)",
        *([f"- diffusion-tracked rows: checkpoint `{_checkpoint_tag(args.checkpoint)}` (model.safetensors "
           "content hash + the tracker's execution, `DiffusionTrackerConfig.trial_tag`)"]
          if any(camera_of(m) == "diffusion" for m in methods) else []),
    ])
    name = "assembly" if args.placement == "lying" else f"assembly_{args.placement}"
    failed = ("\n## Failed trials\n\n| method | seed | cause | estimate within 5 mm / 5 deg | grasp error (deg) | "
              "insertion (mm) | socket in world view |\n|---|---|---|---|---|---|---|\n"
              + "\n".join(failures) + ("\n" if failures else "(none)\n"))
    _, md = write_table(name, header, rows, intro, args.out, sections=[failed])
    print(md.read_text())


if __name__ == "__main__":
    main()
