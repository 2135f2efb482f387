"""``python -m activepose_apps.inspect`` / ``activepose-inspect``: record one episode to rerun.

::

    python -m activepose_apps.inspect --env ActivePose/Estimation-v0 --policy activepose --out episode.rrd
    python -m activepose_apps.inspect --env ActivePose/Estimation-v0 --policy entropy_nbv --object peg --seed 3
    python -m activepose_apps.inspect --env ActivePose/PegInHole-v0 --policy activepose --out peg.rrd
    python -m activepose_apps.inspect --env ActivePose/TrackOcclusion-v0 --policy expert --steps 80 --spawn
    python -m activepose_apps.inspect --dataset data/activepose_tracking --episode 3 --out demo3.rrd
    rerun episode.rrd

Policies:

* ``ActivePose/Estimation-v0``: every agent of :func:`policies.estimation.make_agent` --
  ``activepose`` (the default agent: episode posterior, posterior NBV and stop),
  ``activepose_paper`` (Alg. 1 exactly), the baselines ``fixed_view``, ``random_nbv``,
  ``entropy_nbv``, ``assessor_nbv``, the ablations ``activepose_memory``,
  ``activepose_posterior_nbv``, ``activepose_posterior_stop``, ``activepose_stopH``,
  ``activepose_lam<x>`` and the embedded-assessor variants ``activepose_cnn``,
  ``activepose_ex_canonical``, ``activepose_ex_random`` -- with the embedded assessor (trained
  and cached per part on first use, ~2 minutes), its candidate sampler seeded with ``--seed``
  as in ``benchmarks.estimation``; and ``candidates`` (:class:`CandidateTourPolicy`, a viewer
  demonstration that reads the true pose, not an estimator; the default).
* ``ActivePose/PegInHole-v0``: the Table V methods of :mod:`policies.assembly.methods`
  (``activepose``, ``activepose_paper``, ``fixed_view+pose_servo``, ``fixed_view+world_camera``,
  ``random_nbv+pose_servo``, ...; default ``fixed_view+pose_servo``): the estimation agent,
  the scripted grasp and carry, then the insertion with the method's camera policy.
* ``ActivePose/Track*-v0``: ``pose_servo`` (PBVS), ``world_camera`` (the fixed world camera
  tracks; the env is made with ``tracker_camera="world"``), ``planner`` (the privileged planning
  demonstrator that records the demonstrations), ``expert`` (the privileged scripted
  teleoperator, the default) and ``diffusion`` (the shipped diffusion-policy tracker,
  :class:`policies.tracking.diffusion.DiffusionTracker` with its default checkpoint and settings,
  its sampling noise seeded with ``--seed`` as in ``benchmarks.tracking``; loads torch).

An NBV agent logs, after each decision, its hypotheses (translucent meshes coloured by weight,
the weights as a bar chart, the entropy it acts on, ``p_amb``), every candidate view's frustum
coloured by its fused score S with its imagined crop, the chosen view, and a line with the
decision; ``estimation/metrics/{entropy,top_weight,p_amb,view_entropy}`` follow the posterior
over the episode. The diffusion tracker logs each predicted horizon (``tracking/horizon``) and
the targets it executes from it (``tracking/tail``). Generally, a policy that implements
``viz_extras()`` (:class:`activepose_envs.viz.recorder.VizSource`) has its internals logged
after every ``act()`` with ``RerunRecorder.log_extras``.

``--dataset ROOT --episode N`` replays a recorded LeRobotDataset episode in 3D instead
(:mod:`activepose_envs.viz.dataset`: the sensing arm and camera from ``observation.state``, the
part at ``observation.environment_state``, the wrist video frames, the commanded targets).

Image logging (the recording's size): RGB as JPEG (``--jpeg-quality``, default 80) every
``--image-every`` steps; depth as lossless 16-bit PNG and masks every ``--depth-every`` /
``--mask-every`` steps (default: every view in estimation, every 10th control step in tracking
and in the insertion); ``--no-depth`` / ``--no-mask`` drop them.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
from typing import Any, Iterable

import numpy as np
from numpy.typing import NDArray

#: ``ActivePose/Estimation-v0`` agents (``make_agent`` names; also ``activepose_lam<x>``).
ESTIMATION_AGENTS = ("activepose", "activepose_paper", "fixed_view", "random_nbv", "entropy_nbv", "assessor_nbv",
                     "activepose_memory", "activepose_posterior_nbv", "activepose_posterior_stop", "activepose_stopH",
                     "activepose_cnn", "activepose_ex_canonical", "activepose_ex_random", "activepose_cone", "activepose_sum",
                     "activepose_no_orbit")
ESTIMATION_POLICIES = ("candidates",) + ESTIMATION_AGENTS
TRACKING_POLICIES = ("pose_servo", "world_camera", "expert", "planner", "diffusion")
#: ``ActivePose/PegInHole-v0`` methods (:data:`policies.assembly.methods.METHODS`).
ASSEMBLY_POLICIES = ("fixed_view+pose_servo", "fixed_view+world_camera", "random_nbv+pose_servo", "activepose",
                     "activepose_paper", "activepose_stopH", "activepose_cnn", "oracle+pose_servo")


class CandidateTourPolicy:
    """Viewer demonstration for ``Estimation-v0``: visit a few candidate views, then stop.

    It reads PRIVILEGED information (``info["privileged"]["T_base_obj"]`` at reset) and is
    meant only to exercise the recorder: each step it asks the candidate generator G
    (:class:`~activepose_envs.candidates.CandidateGenerator`) for IK-feasible views around the
    true object position, scores each by its novelty S (the smallest angle, in degrees,
    between its optical axis and those of the views already visited) and moves to the most
    novel one. The estimate it sends while moving is the true orientation at the centroid of
    the observed object pixels (masked depth, back-projected: on the visible surface, so
    visibly off the true centre); after ``n_views`` moves, or when G finds nothing or the
    budget is spent, it stops with the true pose (so the episode ends in success).
    """

    def __init__(self, env, n_views: int = 3, seed: int = 0, candidates: int = 8):
        from activepose_envs.candidates import CandidateConfig, CandidateGenerator

        self.env = env.unwrapped
        self.n_views = int(n_views)
        self.rng = np.random.default_rng(seed)
        self.generator = CandidateGenerator(self.env.ik, CandidateConfig(M=candidates))
        self._T_true: NDArray | None = None
        self._visited: list[NDArray] = []
        self._moves = 0
        self._last: dict[str, Any] | None = None

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self._T_true = np.asarray(info["privileged"]["T_base_obj"], dtype=float)
        self._visited = [np.asarray(obs["camera_pose"], dtype=float)]
        self._moves = 0
        self._last = None

    @staticmethod
    def observed_centroid(obs: dict[str, Any]) -> NDArray | None:
        """Centroid (sensing base frame) of the masked depth pixels, or ``None`` if none."""
        m = (np.asarray(obs["mask"]) > 0) & (np.asarray(obs["depth"]) > 0)
        if not m.any():
            return None
        v, u = np.nonzero(m)
        z = np.asarray(obs["depth"], dtype=float)[v, u]
        K = np.asarray(obs["intrinsics"], dtype=float)
        p_cam = np.stack([(u + 0.5 - K[0, 2]) * z / K[0, 0], (v + 0.5 - K[1, 2]) * z / K[1, 1], z], axis=1).mean(0)
        T = np.asarray(obs["camera_pose"], dtype=float)
        return T[:3, :3] @ p_cam + T[:3, 3]

    def act(self, obs: dict[str, Any]) -> dict[str, Any]:
        from activepose_envs.candidates import view_angle_deg
        from activepose_envs.envs import action_from_poses

        if self._T_true is None:
            raise RuntimeError("CandidateTourPolicy.reset(obs, info) must be called first")
        T_cam = np.asarray(obs["camera_pose"], dtype=float)
        self._last = None
        if self._moves >= self.n_views or int(obs["nbv_remaining"]) <= 0:
            return action_from_poses(T_cam, self._T_true, stop=True)
        cs = self.generator.generate(T_cam, self._T_true[:3, 3], self.env.data.qpos, self.rng)
        if not cs.candidates:
            return action_from_poses(T_cam, self._T_true, stop=True)
        poses = [c.T_base_cam for c in cs.candidates]
        scores = np.array([min(view_angle_deg(P, V) for V in self._visited) for P in poses])
        j = int(np.argmax(scores))
        self._last = {"poses": poses, "scores": scores, "chosen": j}
        self._visited.append(poses[j])
        self._moves += 1
        T_est = self._T_true.copy()
        c = self.observed_centroid(obs)
        if c is not None:
            T_est[:3, 3] = c
        return action_from_poses(poses[j], T_est, stop=False)

    def viz_extras(self) -> Iterable[tuple[str, Any]]:
        """The candidate set of the last ``act()`` with its scores and the chosen view."""
        if self._last is not None:
            yield "candidates", self._last


def _is_estimation_agent(name: str) -> bool:
    return name in ESTIMATION_AGENTS or name.startswith("activepose_lam")


def make_estimation_agent(method: str, part, *, assessor=None, estimator=None, workcell_config=None,
                          candidates: int | None = None):
    """An NBV agent by method name (:func:`policies.estimation.make_agent`, plus the embedded-
    assessor variants ``activepose_cnn`` / ``activepose_ex_*``, which run Alg. 1 with that assessor).

    ``assessor`` / ``estimator``: instead of the defaults (the embedded assessor of ``part``, trained
    and cached on first use; ``RenderCompareEstimator(part)``). ``candidates``: M, the candidate
    views scored per NBV step, instead of the method's (12)."""
    import dataclasses

    from policies.estimation import EMBEDDED_ASSESSOR_VARIANTS, ActivePoseAgent, ActivePoseConfig, make_agent
    from policies.estimation.baselines import ACTIVEPOSE_VARIANTS

    if estimator is None:
        from activepose_envs.perception import RenderCompareEstimator

        estimator = RenderCompareEstimator(part)
    base, variant = method, None
    if method in EMBEDDED_ASSESSOR_VARIANTS:
        base, variant = "activepose_paper", EMBEDDED_ASSESSOR_VARIANTS[method]
    if assessor is None and base != "fixed_view":
        from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig

        assessor = EmbeddedAssessor.for_part(part, estimator, EmbeddedConfig(**(variant or {})))
    kw = {} if workcell_config is None else {"workcell_config": workcell_config}
    if candidates is None:
        return make_agent(base, part, assessor=assessor, estimator=estimator, **kw)
    if candidates < 1:
        raise ValueError(f"candidates (M) must be >= 1, got {candidates}")
    if base in ACTIVEPOSE_VARIANTS:  # the variant's own config, with M replaced
        cfg = dataclasses.replace(ACTIVEPOSE_VARIANTS[base](None), M=int(candidates))
        return ActivePoseAgent(part, assessor, estimator, cfg, **kw)
    cfg = ActivePoseConfig(M=int(candidates)) if base.startswith("activepose_lam") else \
        ActivePoseConfig.paper(M=int(candidates))  # the baselines run on the paper's loop
    return make_agent(base, part, assessor=assessor, estimator=estimator, config=cfg, **kw)


class AgentPolicy:
    """An NBV agent (:class:`policies.estimation.NBVAgent`) in the ``reset`` / ``act`` /
    ``viz_extras`` protocol of :func:`run_episode`, its candidate sampler seeded with the
    episode's seed as ``agent.run(env, seed)`` does (so a benchmark trial replays)."""

    def __init__(self, agent, seed: int | None = None):
        self.agent = agent
        self.seed = seed

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.agent.reset(obs, info, seed=self.seed)

    def act(self, obs: dict[str, Any]) -> dict[str, Any]:
        return self.agent.act(obs)

    def observe(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.agent.trace.info = info

    def viz_extras(self) -> Iterable[tuple[str, Any]]:
        yield from self.agent.viz_extras()


class _OracleAct:
    """The privileged reference of ``oracle+pose_servo``: the true pose, at once (evaluation only)."""

    def __init__(self) -> None:
        self._T: NDArray | None = None

    def reset(self, obs: dict[str, Any], info: dict[str, Any], seed: int | None = None) -> None:
        self._T = np.asarray(info["privileged"]["T_base_obj"], dtype=float)

    def act(self, obs: dict[str, Any]) -> dict[str, Any]:
        from activepose_envs.envs import action_from_poses

        return action_from_poses(obs["camera_pose"], self._T, stop=True)


class PegInHolePolicy:
    """One ``ActivePose/PegInHole-v0`` episode of a Table V method, step by step (what
    :func:`policies.assembly.methods.run_episode` runs in one call): the estimation agent acts
    until it stops (the env then grasps and carries), then the camera policy and the pose-based
    insertion controller act each control step. ``viz_extras`` are the agent's while estimating
    and the camera tracker's (e.g. the diffusion tracker's horizon) while inserting."""

    def __init__(self, env, agent, camera_policy, controller=None, seed: int | None = None):
        from policies.assembly.insertion import PoseInsertionController

        self.env = env.unwrapped  # its ``phase`` says who acts
        self.agent = agent
        self.camera_policy = camera_policy
        self.controller = controller or PoseInsertionController()
        self.seed = seed
        self.inserting = False

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.inserting = False
        self.agent.reset(obs, info, seed=self.seed)

    def act(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self.env.phase == "estimate":
            return self.agent.act(obs)
        if not self.inserting:
            raise RuntimeError("PegInHolePolicy.observe(obs, info) must see the hand-over before the insertion")
        return {"camera": self.camera_policy.act(obs), "tcp": self.controller.act(obs)}

    def observe(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        estimating = self.env.phase == "estimate"
        if hasattr(self.agent, "trace") and (estimating or not self.inserting):
            self.agent.trace.info = info
        if not estimating and not self.inserting:  # the hand-over: the insertion starts
            self.controller.reset(obs, info)
            self.camera_policy.reset(obs, info)
            self.inserting = True

    def viz_extras(self) -> Iterable[tuple[str, Any]]:
        if not self.inserting:
            if hasattr(self.agent, "viz_extras"):
                yield from self.agent.viz_extras()
            return
        tracker = getattr(self.camera_policy, "tracker", self.camera_policy)
        if hasattr(tracker, "viz_extras"):
            yield from tracker.viz_extras()


def make_env_and_policy(env_id: str, policy: str, *, obj: str = "flange", seed: int = 0, steps: int | None = None,
                        views: int = 3, image_size: tuple[int, int] | None = None, candidates: int | None = None,
                        assessor=None, estimator=None, placement: str | None = None):
    """``(env, policy)`` for one of the supported env/policy pairs (raises ``ValueError``).

    ``placement``: ``Estimation-v0``'s placement (default: the env's, ``high_entropy``).
    ``views``: the NBV budget L of ``Estimation-v0`` (the candidate tour visits that many views);
    ``steps``: tracking episode length N, or the insertion's step limit in ``PegInHole-v0``;
    ``image_size``: the wrist image size of ``Estimation-v0`` / ``PegInHole-v0``;
    ``candidates``, ``assessor``, ``estimator``: the NBV agent's (:func:`make_estimation_agent`).
    """
    import gymnasium as gym

    import activepose_envs  # noqa: F401  (registers the envs)

    size_kw: dict[str, Any] = {} if image_size is None else {"image_size": tuple(image_size)}
    if "PegInHole" in env_id:
        if policy not in ASSEMBLY_POLICIES:
            raise ValueError(f"policy {policy!r} does not apply to {env_id}; choose one of {ASSEMBLY_POLICIES}")
        from policies.assembly.methods import METHODS, make_camera_policy

        from activepose_envs.envs.peg_in_hole import PegInHoleConfig

        m = METHODS[policy]
        kw: dict[str, Any] = dict(size_kw, tracker_camera=m.tracker_camera, nbv_budget=views, disable_env_checker=True)
        if steps is not None:
            kw["config"] = PegInHoleConfig(max_insert_steps=int(steps))
        env = gym.make(env_id, **kw)
        u = env.unwrapped
        if m.estimation == "oracle":
            agent: Any = _OracleAct()
        else:
            agent = make_estimation_agent(m.estimation, u.part, assessor=assessor, estimator=estimator,
                                          workcell_config=u.workcell.config, candidates=candidates)
        camera = make_camera_policy(m.camera)
        tracker = getattr(camera, "tracker", None)
        if hasattr(tracker, "seed") and callable(tracker.seed):
            tracker.seed(seed)  # the diffusion tracker's sampling noise
        return env, PegInHolePolicy(env, agent, camera, seed=seed)
    if "Estimation" in env_id:
        if policy not in ESTIMATION_POLICIES and not _is_estimation_agent(policy):
            raise ValueError(f"policy {policy!r} does not apply to {env_id}; choose one of {ESTIMATION_POLICIES} "
                             "or activepose_lam<x>")
        if placement is not None:
            size_kw["placement"] = placement
        if policy == "candidates":
            env = gym.make(env_id, object=obj, nbv_budget=max(3, views), **size_kw)
            return env, CandidateTourPolicy(env, n_views=views, seed=seed)
        env = gym.make(env_id, object=obj, nbv_budget=views, **size_kw)
        u = env.unwrapped
        agent = make_estimation_agent(policy, u.part, assessor=assessor, estimator=estimator,
                                      workcell_config=u.workcell.config, candidates=candidates)
        return env, AgentPolicy(agent, seed=seed)
    if env_id.startswith("ActivePose/Track"):
        if policy not in TRACKING_POLICIES:
            raise ValueError(f"policy {policy!r} does not apply to {env_id}; choose one of {TRACKING_POLICIES}")
        from policies.tracking import PoseServoPolicy, ScriptedExpert, WorldCameraPolicy

        from activepose_envs.envs.tracking import TrackingConfig

        kwargs: dict[str, Any] = {"object": obj}
        if steps is not None:
            kwargs["config"] = TrackingConfig(n_steps=steps)
            kwargs["max_episode_steps"] = steps  # the registered TimeLimit is 200
        if policy == "world_camera":
            kwargs["tracker_camera"] = "world"
        env = gym.make(env_id, **kwargs)
        if policy == "diffusion":
            from policies.tracking.diffusion import DiffusionTracker

            return env, DiffusionTracker(seed=seed)  # the sampling noise benchmarks.tracking gives this trial
        if policy == "planner":
            from policies.tracking.planner import PlanningDemonstrator

            return env, PlanningDemonstrator(env.unwrapped)
        pol = {"pose_servo": PoseServoPolicy, "world_camera": WorldCameraPolicy}.get(policy)
        return env, (pol() if pol is not None else ScriptedExpert(env, seed=seed))
    raise ValueError(f"unknown env {env_id!r}; use ActivePose/Estimation-v0, ActivePose/PegInHole-v0 or "
                     "ActivePose/Track*-v0")


def run_episode(recorder, policy, seed: int = 0, max_steps: int | None = None) -> dict[str, Any]:
    """Run one episode of ``policy`` in a :class:`RerunRecorder`-wrapped env; returns a summary.

    After each ``act()`` the policy's ``viz_extras()`` (if any) are logged; after each step a
    policy with ``observe(obs, info)`` is shown the new observation and info."""
    obs, info = recorder.reset(seed=seed)
    policy.reset(obs, info)
    n, ret = 0, 0.0
    while True:
        action = policy.act(obs)
        if hasattr(policy, "viz_extras"):
            for name, data in policy.viz_extras():
                recorder.log_extras(name, data)
        obs, reward, terminated, truncated, info = recorder.step(action)
        if hasattr(policy, "observe"):
            policy.observe(obs, info)
        n += 1
        ret += float(reward)
        if terminated or truncated or (max_steps is not None and n >= max_steps):
            break
    return {"steps": n, "return": ret, "success": bool(info.get("is_success", False)),
            "terminated": bool(terminated), "truncated": bool(truncated)}


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    if not (0 < w <= 640 and 0 < h <= 480):
        raise argparse.ArgumentTypeError("render size must be within the 640x480 offscreen buffer")
    return w, h


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    from activepose_envs.camera import validate_image_size

    try:
        return validate_image_size((w, h))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def recorder_config(args: argparse.Namespace):
    """The :class:`~activepose_envs.viz.recorder.RecorderConfig` of the command's image flags."""
    from activepose_envs.viz.recorder import RecorderConfig

    return RecorderConfig(render_size=args.render_size, image_every=args.image_every, depth=not args.no_depth,
                          mask=not args.no_mask, depth_every=args.depth_every, mask_every=args.mask_every,
                          jpeg_quality=args.jpeg_quality, compress_depth=not args.raw_depth)


def _replay(ap: argparse.ArgumentParser, args: argparse.Namespace, out: pathlib.Path | None) -> int:
    """``--dataset ROOT --episode N``: one recorded episode in 3D (:mod:`activepose_envs.viz.dataset`)."""
    if args.serve:
        ap.error("--dataset writes an .rrd (--out) or streams to a spawned viewer (--spawn); --serve is not supported")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from policies.media import configure_video_backend

    configure_video_backend()  # one line, not torchcodec's traceback, where FFmpeg's libraries are missing
    from activepose_envs.viz.dataset import ReplayConfig, replay_episode

    t0 = time.perf_counter()
    try:
        cfg = ReplayConfig(object=args.object, jpeg_quality=args.jpeg_quality, image_every=args.image_every)
        summary = replay_episode(args.dataset, args.episode, out, repo_id=args.repo_id, config=cfg, spawn=args.spawn)
    except (FileNotFoundError, ValueError) as e:
        ap.error(str(e))
    print(f"{args.dataset} episode {args.episode}: {summary['frames']} frames"
          f"{' with wrist video' if summary['video'] else ''}, task {summary['task']!r} "
          f"({time.perf_counter() - t0:.1f} s)")
    if out is not None:
        print(f"rerun {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="activepose-inspect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="ActivePose/Estimation-v0", help="environment id")
    ap.add_argument("--policy", default=None,
                    help=f"estimation: {', '.join(ESTIMATION_POLICIES)}, activepose_lam<x>; peg-in-hole: "
                         f"{', '.join(ASSEMBLY_POLICIES)}; tracking: {', '.join(TRACKING_POLICIES)} "
                         "(default: candidates / fixed_view+pose_servo / expert)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help=".rrd file to write (default episode.rrd "
                                                                   "unless --spawn or --serve)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--object", default="flange", help="library part name or a CAD file path")
    ap.add_argument("--steps", type=int, default=None,
                    help="tracking: episode length N (default 200); peg-in-hole: insertion step limit (default 250)")
    ap.add_argument("--placement", default=None,
                    help="estimation: where the part rests (high_entropy, the env's default; random; hidden_feature)")
    ap.add_argument("--views", type=int, default=3,
                    help="estimation: the NBV budget L (the candidate tour visits that many views)")
    ap.add_argument("--candidates", type=int, default=None, metavar="M",
                    help="NBV agents: candidate views scored per step (default: the method's, 12)")
    ap.add_argument("--image-size", type=_image_size, default=None, metavar="WxH",
                    help="estimation / peg-in-hole: the wrist image size (default 640x480)")
    ap.add_argument("--render-size", type=_size, default=(320, 240), metavar="WxH",
                    help="size of the recorder's own camera renders (default 320x240)")
    ap.add_argument("--image-every", type=int, default=1, help="log RGB images every k-th step (default 1)")
    ap.add_argument("--jpeg-quality", type=int, default=80, help="JPEG quality of the logged RGB images (1-100)")
    ap.add_argument("--depth-every", type=int, default=None,
                    help="log depth every k-th step (default: every view in estimation, every 10th step otherwise)")
    ap.add_argument("--mask-every", type=int, default=None, help="log masks every k-th step (default: with depth)")
    ap.add_argument("--raw-depth", action="store_true", help="log depth as raw uint16 buffers, not PNG")
    ap.add_argument("--no-depth", action="store_true", help="do not log depth images")
    ap.add_argument("--no-mask", action="store_true", help="do not log object masks")
    ap.add_argument("--dataset", type=pathlib.Path, default=None, metavar="ROOT",
                    help="replay an episode of a recorded LeRobotDataset (tracking demonstrations) instead of "
                         "running an env; --object names the part to draw")
    ap.add_argument("--episode", type=int, default=0, help="--dataset: the episode index (default 0)")
    ap.add_argument("--repo-id", default=None, help="--dataset: its repo id (default local/<ROOT folder name>)")
    viewer = ap.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="stream to a newly spawned native viewer")
    viewer.add_argument("--serve", action="store_true", help="serve over gRPC + web viewer until Ctrl-C")
    args = ap.parse_args(argv)
    if args.serve and args.out is not None:
        ap.error("--serve keeps the recording in the server; drop --out (or use --spawn --out)")
    for flag in ("image_every", "depth_every", "mask_every"):
        v = getattr(args, flag)
        if v is not None and v < 1:
            ap.error(f"--{flag.replace('_', '-')} must be >= 1")
    if not 1 <= args.jpeg_quality <= 100:
        ap.error("--jpeg-quality must be in [1, 100]")
    out = args.out if (args.out is not None or args.spawn or args.serve) else pathlib.Path("episode.rrd")
    if args.dataset is not None:
        return _replay(ap, args, out)
    policy_name = args.policy or ("candidates" if "Estimation" in args.env else
                                  "fixed_view+pose_servo" if "PegInHole" in args.env else "expert")

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from activepose_envs.viz.recorder import RerunRecorder

    try:
        env, policy = make_env_and_policy(args.env, policy_name, obj=args.object, seed=args.seed, steps=args.steps,
                                          views=args.views, image_size=args.image_size, candidates=args.candidates,
                                          placement=args.placement)
    except ValueError as e:
        ap.error(str(e))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    cfg = recorder_config(args)
    app = f"activepose_{args.env.split('/')[-1].split('-')[0].lower()}"
    rec = RerunRecorder(env, path=out, spawn=args.spawn, serve=args.serve, application_id=app, config=cfg)
    t0 = time.perf_counter()
    try:
        summary = run_episode(rec, policy, seed=args.seed)
    finally:
        if not args.serve:
            rec.close()
    dt = time.perf_counter() - t0
    print(f"{args.env} / {policy_name}, seed {args.seed}: {summary['steps']} steps, return {summary['return']:.2f}, "
          f"success={summary['success']} ({dt:.1f} s)")
    if out is not None:
        print(f"rerun {out}")
    if args.serve:
        print(f"serving: native viewer `rerun {rec.serve_url}`, web viewer {rec.web_url} (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
