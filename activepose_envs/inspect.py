"""``python -m activepose_envs.inspect`` / ``activepose-inspect``: record one episode to rerun.

::

    python -m activepose_envs.inspect --env ActivePose/Estimation-v0 --policy candidates --out episode.rrd
    python -m activepose_envs.inspect --env ActivePose/TrackOcclusion-v0 --policy expert --steps 80 --spawn
    rerun episode.rrd

Policies: for ``ActivePose/Track*-v0`` ``pose_servo`` (PBVS), ``world_camera`` (the fixed
world camera tracks; the env is made with ``tracker_camera="world"``), ``expert`` (the
privileged scripted teleoperator) and ``diffusion`` (the shipped diffusion-policy tracker,
:class:`policies.tracking.diffusion.DiffusionTracker` with its default checkpoint and settings,
its sampling noise seeded with ``--seed`` as in ``benchmarks.tracking``;
loads torch); for ``ActivePose/Estimation-v0`` ``candidates``
(:class:`CandidateTourPolicy`, a viewer demonstration, not an estimator).

A policy that implements ``viz_extras()`` (:class:`activepose_envs.viz.recorder.VizSource`)
has its internals logged after every ``act()`` with ``RerunRecorder.log_extras``.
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

ESTIMATION_POLICIES = ("candidates",)
TRACKING_POLICIES = ("pose_servo", "world_camera", "expert", "diffusion")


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
        from .candidates import CandidateConfig, CandidateGenerator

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
        from .candidates import view_angle_deg
        from .envs import action_from_poses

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


def make_env_and_policy(env_id: str, policy: str, *, obj: str = "flange", seed: int = 0, steps: int | None = None,
                        views: int = 3):
    """``(env, policy)`` for one of the supported env/policy pairs (raises ``ValueError``)."""
    import gymnasium as gym

    import activepose_envs  # noqa: F401  (registers the envs)

    if "Estimation" in env_id:
        if policy not in ESTIMATION_POLICIES:
            raise ValueError(f"policy {policy!r} does not apply to {env_id}; choose one of {ESTIMATION_POLICIES}")
        env = gym.make(env_id, object=obj, nbv_budget=max(3, views))
        return env, CandidateTourPolicy(env, n_views=views, seed=seed)
    if env_id.startswith("ActivePose/Track"):
        if policy not in TRACKING_POLICIES:
            raise ValueError(f"policy {policy!r} does not apply to {env_id}; choose one of {TRACKING_POLICIES}")
        from policies.tracking import PoseServoPolicy, ScriptedExpert, WorldCameraPolicy

        from .envs.tracking import TrackingConfig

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
        pol = {"pose_servo": PoseServoPolicy, "world_camera": WorldCameraPolicy}.get(policy)
        return env, (pol() if pol is not None else ScriptedExpert(env, seed=seed))
    raise ValueError(f"unknown env {env_id!r}; use ActivePose/Estimation-v0 or ActivePose/Track*-v0")


def run_episode(recorder, policy, seed: int = 0, max_steps: int | None = None) -> dict[str, Any]:
    """Run one episode of ``policy`` in a :class:`RerunRecorder`-wrapped env; returns a summary."""
    obs, info = recorder.reset(seed=seed)
    policy.reset(obs, info)
    n, ret = 0, 0.0
    while True:
        action = policy.act(obs)
        if hasattr(policy, "viz_extras"):
            for name, data in policy.viz_extras():
                recorder.log_extras(name, data)
        obs, reward, terminated, truncated, info = recorder.step(action)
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="activepose-inspect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="ActivePose/Estimation-v0", help="environment id")
    ap.add_argument("--policy", default=None,
                    help=f"estimation: {', '.join(ESTIMATION_POLICIES)}; tracking: {', '.join(TRACKING_POLICIES)} "
                         "(default: candidates / expert)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help=".rrd file to write (default episode.rrd "
                                                                   "unless --spawn or --serve)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--object", default="flange", help="library part name or a CAD file path")
    ap.add_argument("--steps", type=int, default=None, help="tracking: episode length N (default 200)")
    ap.add_argument("--views", type=int, default=3, help="estimation: candidate views to visit before stopping")
    ap.add_argument("--render-size", type=_size, default=(320, 240), metavar="WxH",
                    help="size of the recorder's own camera renders (default 320x240)")
    ap.add_argument("--image-every", type=int, default=1, help="log camera images every k-th step")
    ap.add_argument("--no-depth", action="store_true", help="do not log depth images")
    viewer = ap.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="stream to a newly spawned native viewer")
    viewer.add_argument("--serve", action="store_true", help="serve over gRPC + web viewer until Ctrl-C")
    args = ap.parse_args(argv)
    if args.serve and args.out is not None:
        ap.error("--serve keeps the recording in the server; drop --out (or use --spawn --out)")
    if args.image_every < 1:
        ap.error("--image-every must be >= 1")
    out = args.out if (args.out is not None or args.spawn or args.serve) else pathlib.Path("episode.rrd")
    policy_name = args.policy or ("candidates" if "Estimation" in args.env else "expert")

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from .viz.recorder import RecorderConfig, RerunRecorder

    try:
        env, policy = make_env_and_policy(args.env, policy_name, obj=args.object, seed=args.seed, steps=args.steps,
                                          views=args.views)
    except ValueError as e:
        ap.error(str(e))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    cfg = RecorderConfig(render_size=args.render_size, image_every=args.image_every, depth=not args.no_depth)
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
