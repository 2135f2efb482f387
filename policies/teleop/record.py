"""Record tracking demonstrations into a local LeRobotDataset.

    python -m policies.teleop.record --root data/activepose_tracking [--scenarios linear,circular,occlusion,random]
        [--episodes 10] [--object flange] [--seed 0] [--teleop planner|expert|keyboard] [--repo-id local/activepose_tracking]
        [--planner-anticipation plan|history]
        [--state-only] [--max-steps N] [--repair] [--perturb-rot-deg 0] [--perturb-pos-mm 0] [--perturb-tau 0.8]
        [--dagger CHECKPOINT [--takeover-visible 0.5] [--takeover-distance-mm 60]
         [--takeover-off-axis-deg 15] [--takeover-hold 10]]

Per scenario it records ``--episodes`` successful demonstrations (~200 frames at 10 Hz) of
the planning demonstrator (:mod:`policies.tracking.planner`: views over the whole hemisphere
weighed over a look-ahead of the motion), the scripted expert (``--teleop expert``,
:mod:`policies.tracking.expert`: a ring search around the current view) or you (``--teleop
keyboard`` in the MuJoCo viewer). Interrupt
with Ctrl-C at any time: finished episodes are kept, and running the same command again
resumes, appending only what is missing (progress is kept per object and scenario in
``<root>.progress.json``, so several ``--object`` runs into one root make one multi-part
dataset). A hard stop (``kill -9``, an OOM kill, a CI timeout) loses only the episode being
recorded: every "saved" line means that episode is complete on disk, and the next run repairs
the root (dropping the unfinished episode, with a one-line message) and resumes after it. ``--state-only``
records no wrist video (``observation.state``, ``observation.environment_state`` and
``action`` only: what the diffusion tracker trains on; ~10x faster).
``--perturb-rot-deg`` / ``--perturb-pos-mm`` inject DART noise (:mod:`policies.teleop.perturbation`):
the env executes the expert's target disturbed by a smooth random offset while the recorded
``action`` stays the expert's, so the demonstrations show how the expert recovers from aim
errors (what a cloned policy needs closed loop). ``--dagger CHECKPOINT`` records on the
learner's own states instead (:mod:`policies.teleop.dagger`): the trained tracker drives, the
expert labels every frame and takes over for ``--takeover-hold`` steps when the learner is
about to lose the part; every episode is kept (its labels are valid up to a pose-loss).
Open the result with
``lerobot-dataset-viz --repo-id local/activepose_tracking --root <root> --episode-index 0``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import sys
import time

from .dataset import TASKS, DemoRecorder
from .perturbation import ActionPerturbation, PerturbationConfig

from activepose_envs.envs.tracking import SCENARIO_ENV_IDS as SCENARIO_IDS


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _progress_path(root: pathlib.Path) -> pathlib.Path:
    return root.parent / (root.name + ".progress.json")


def _load_progress(path: pathlib.Path) -> dict:
    """The progress file's content (``{}`` when there is none)."""
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not readable JSON ({e}); delete it to count every (part, scenario) "
                         "from zero again") from e


def _save_progress(path: pathlib.Path, progress: dict) -> None:
    """Write the progress file atomically (a kill leaves the old or the new content, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(progress, indent=1))
    os.replace(tmp, path)


def reconcile_progress(progress: dict, num_episodes: int) -> list[str]:
    """Make the progress counts agree with a dataset that holds ``num_episodes`` episodes, in place.

    Each ``progress[part/scenario]`` entry holds ``saved`` (episodes kept), ``next_seed``,
    ``episodes`` (the dataset indices of its episodes) and, while an episode is being recorded,
    ``pending`` (its ``seed`` and the ``episode_index`` it gets when saved). After a hard stop a
    pending episode the dataset holds is counted (the stop came between saving it and writing
    the progress), and episodes the dataset no longer holds (dropped by the repair) are
    uncounted so that they are recorded again. Returns one message per change.
    """
    msgs = []
    for key, entry in progress.items():
        if not isinstance(entry, dict):
            continue
        pending = entry.pop("pending", None)
        if pending is not None and pending["episode_index"] < num_episodes:
            entry["episodes"] = entry.get("episodes", []) + [pending["episode_index"]]
            entry["saved"] = entry.get("saved", 0) + 1
            entry["next_seed"] = max(entry.get("next_seed", 0), pending["seed"] + 1)
            msgs.append(f"{key}: seed {pending['seed']} was saved as episode {pending['episode_index']} "
                        "before the stop; counted")
        episodes = entry.get("episodes", [])
        kept = [i for i in episodes if i < num_episodes]
        # Counts without indices (progress files of older recorders) are trusted unless nothing survived.
        saved = 0 if num_episodes == 0 else entry.get("saved", 0) - (len(episodes) - len(kept))
        if saved != entry.get("saved", 0):
            msgs.append(f"{key}: {entry.get('saved', 0) - saved} counted episode(s) are not in the dataset; "
                        "they will be recorded again")
            entry["saved"], entry["episodes"] = max(0, saved), kept
    return msgs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=pathlib.Path, required=True)
    ap.add_argument("--repo-id", default="local/activepose_tracking")
    ap.add_argument("--scenarios", default="linear,circular,occlusion,random")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--object", default="flange")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=None,
                    help="record only the first N control steps of each episode's motion (e.g. its start)")
    ap.add_argument("--max-tries", type=int, default=40, help="per scenario, for the expert's failures")
    ap.add_argument("--teleop", choices=["planner", "expert", "keyboard"], default="planner",
                    help="who demonstrates: the planning demonstrator (default), the scripted expert, or you")
    ap.add_argument("--planner-anticipation", choices=["plan", "history"], default="plan",
                    help="planner: read the manipulation arm's plan (default) or extrapolate its observed joints")
    ap.add_argument("--state-only", action="store_true", help="no wrist video (poses and actions only)")
    ap.add_argument("--perturb-rot-deg", type=float, default=0.0,
                    help="DART: 1-sigma per axis of the executed aim offset (degrees; 0 = none)")
    ap.add_argument("--perturb-pos-mm", type=float, default=0.0,
                    help="DART: 1-sigma per axis of the executed position offset (mm; 0 = none)")
    ap.add_argument("--perturb-tau", type=float, default=0.8, help="DART: correlation time of the offset (s)")
    ap.add_argument("--dagger", type=pathlib.Path, default=None, metavar="CHECKPOINT",
                    help="DAgger: this trained tracker (a pretrained_model folder) drives, the expert labels")
    ap.add_argument("--takeover-visible", type=float, default=0.5,
                    help="DAgger: the expert takes over below this visible fraction of the part")
    ap.add_argument("--takeover-distance-mm", type=float, default=60.0,
                    help="DAgger: ... or when the viewing distance is this far from the expert's standoff")
    ap.add_argument("--takeover-off-axis-deg", type=float, default=15.0,
                    help="DAgger: ... or when the part is this far off the optical axis")
    ap.add_argument("--takeover-hold", type=int, default=10, help="DAgger: steps the expert keeps control")
    ap.add_argument("--repair", action="store_true",
                    help="only repair a root left by a hard stop (drop the unfinished episode) and exit")
    from policies.tracking.expert import add_expert_arguments, expert_config_from_args

    add_expert_arguments(ap)
    args = ap.parse_args(argv)
    if args.repair:
        from .dataset import repair_dataset

        if not (args.root / "meta" / "info.json").is_file():
            ap.error(f"--repair: {args.root} is not a LeRobot dataset (no meta/info.json)")
        try:
            report = repair_dataset(args.root)
        except ValueError as e:
            ap.error(f"--repair: {e}")
        print(report.summary() if report else f"{args.root}: nothing to repair (every episode is complete)")
        return 0
    if args.max_steps is not None and args.max_steps < 1:
        ap.error(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.max_steps is not None and args.teleop == "keyboard":
        ap.error("--max-steps applies to the scripted expert's episodes, not --teleop keyboard")
    try:
        perturb_cfg = PerturbationConfig(rot_deg=args.perturb_rot_deg, pos_m=args.perturb_pos_mm / 1000.0,
                                         tau_s=args.perturb_tau)
    except ValueError as e:
        ap.error(str(e))
    if perturb_cfg.enabled and args.teleop == "keyboard":
        ap.error("--perturb-* disturbs the demonstrator's targets; it cannot be used with --teleop keyboard")
    perturbation = ActionPerturbation(perturb_cfg) if perturb_cfg.enabled else None
    takeover = None
    if args.dagger is not None:
        from .dagger import DAggerExecutor, TakeoverConfig

        if perturbation is not None or args.teleop == "keyboard":
            ap.error("--dagger runs the learner with the demonstrator as labeller; it cannot be combined "
                     "with --perturb-* or --teleop keyboard")
        try:
            takeover = TakeoverConfig(min_visible=args.takeover_visible,
                                      max_distance_error=args.takeover_distance_mm / 1000.0,
                                      max_off_axis_deg=args.takeover_off_axis_deg, hold_steps=args.takeover_hold)
        except ValueError as e:
            ap.error(str(e))

    import gymnasium as gym

    import activepose_envs  # noqa: F401
    from policies.tracking import ScriptedExpert
    try:
        expert_cfg = expert_config_from_args(args)
    except ValueError as e:
        ap.error(f"--expert-*: {e}")

    def demonstrator(env, seed: int):
        """The ``--teleop`` demonstrator for one episode."""
        if args.teleop == "planner":
            from policies.tracking.planner import PlannerConfig, PlanningDemonstrator

            return PlanningDemonstrator(env, PlannerConfig(anticipation=args.planner_anticipation))
        return ScriptedExpert(env, expert_cfg, seed=seed)

    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = set(scenarios) - set(SCENARIO_IDS)
    if unknown:
        ap.error(f"unknown scenarios {sorted(unknown)}; choose from {sorted(SCENARIO_IDS)}")
    learner = None
    if takeover is not None:
        from policies.tracking import DiffusionTracker

        try:
            learner = DiffusionTracker(args.dagger, seed=args.seed)
        except (FileNotFoundError, ValueError) as e:
            ap.error(f"--dagger: {e}")
    try:
        from policies.media import configure_video_backend

        configure_video_backend()  # one line, not torchcodec's traceback, where FFmpeg's libraries are missing
        recorder = DemoRecorder(args.root, args.repo_id, image_size=None if args.state_only else (224, 224))
    except (ValueError, FileExistsError) as e:
        ap.error(str(e))
    # lerobot may install its own SIGINT/SIGTERM handlers (lerobot.utils.process) that only set
    # a flag; restore Python's so Ctrl-C raises KeyboardInterrupt here and the dataset is
    # finalised with every finished episode.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    progress_file = _progress_path(args.root)
    try:
        progress = _load_progress(progress_file)
    except ValueError as e:
        ap.error(str(e))
    for msg in reconcile_progress(progress, recorder.num_episodes):
        print(f"progress: {msg}", file=sys.stderr, flush=True)
    from activepose_envs.progress import progress_bar

    for sc in scenarios:
        if f"{args.object}/{sc}" not in progress and args.object == "flange" and sc in progress:
            progress[f"{args.object}/{sc}"] = progress.pop(sc)  # progress files before multi-part datasets: flange only
    bar = progress_bar(sum(max(0, args.episodes - progress.get(f"{args.object}/{sc}", {}).get("saved", 0))
                           for sc in scenarios), f"recording {args.object}", unit="episode")

    sim_s, t_start = 0.0, time.perf_counter()  # simulated seconds of every episode tried, and the wall clock

    def say(msg: str) -> None:
        bar.clear()
        print(msg, flush=True)
        bar.refresh()

    try:
        for sc in scenarios:
            env = gym.make(SCENARIO_IDS[sc], object=args.object,
                           obs_type="pixels_state" if recorder.with_images else "state")
            key = f"{args.object}/{sc}"
            done = progress.get(key, {"saved": 0, "next_seed": args.seed * 1000})
            tries = 0
            while done["saved"] < args.episodes and tries < args.max_tries:
                seed = done["next_seed"]
                episode_index = recorder.num_episodes
                progress[key] = {**done, "pending": {"seed": seed, "episode_index": episode_index}}
                _save_progress(progress_file, progress)
                if args.teleop == "keyboard":
                    from .keyboard import run_interactive

                    run_interactive(env, recorder, seed, TASKS[sc])
                    out_saved = True
                elif learner is not None:
                    expert = demonstrator(env, seed)
                    executor = DAggerExecutor(learner, expert, takeover)
                    out = recorder.record_episode(env, expert, seed=seed, task=TASKS[sc], keep_failed=True,
                                                  executor=executor, max_steps=args.max_steps)
                    out_saved = out.saved
                    st = executor.stats
                    say(f"{args.object} {sc}: seed {seed}: saved ({out.frames} frames, "
                        f"{'success' if out.success else 'pose-loss'}; expert drove {100 * st.expert_fraction:.0f} %, "
                        f"{st.takeovers} take-overs {st.reasons})")
                else:
                    out = recorder.record_episode(env, demonstrator(env, seed), seed=seed, task=TASKS[sc],
                                                  perturbation=perturbation, max_steps=args.max_steps)
                    out_saved = out.saved
                    say(f"{args.object} {sc}: seed {seed}: {'saved' if out.saved else 'discarded (pose-loss)'} "
                        f"({out.frames} frames)")
                tries += 1
                if args.teleop != "keyboard":
                    sim_s += out.frames / env.unwrapped.config.control_hz
                done["next_seed"] = seed + 1
                if out_saved:
                    bar.update(1)
                    done["saved"] += 1
                    done["episodes"] = done.get("episodes", []) + [episode_index]
                progress[key] = done
                _save_progress(progress_file, progress)
            env.close()
            if done["saved"] < args.episodes:
                print(f"warning: {sc}: only {done['saved']} successful demonstrations in {tries} tries", file=sys.stderr)
    except KeyboardInterrupt:
        print("\ninterrupted: finished episodes are kept; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        bar.close()
        recorder.finalize()
    wall = time.perf_counter() - t_start
    if sim_s > 0:
        print(f"recorded {sim_s:.0f} simulated s (every episode tried) in {wall:.0f} s: "
              f"{sim_s / max(wall, 1e-9):.1f}x real time")
    print(f"dataset: {args.root.resolve()} ({recorder.num_episodes} episodes)")
    print(f"view it: lerobot-dataset-viz --repo-id {args.repo_id} --root {args.root} --episode-index 0")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
