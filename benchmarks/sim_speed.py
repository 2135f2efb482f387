"""Simulation speed: physics, rendering, IK, candidate generation and env steps.

    python -m benchmarks.sim_speed [--object flange] [--repeats 30] [--seed 0] [--out DIR]

Targets on 2 cores: wrist RGB-D at 640x480 >= 40 fps, a feasible IK solve <= 2 ms, G with
M = 12 <= 100 ms (issue #2); tracking env >= 200 steps/s without pixels, >= 30 steps/s with
a 224x224 wrist image (issue #6).
"""

from __future__ import annotations

import argparse
import pathlib
import time

import activepose_envs  # noqa: F401  (GL backend)
import gymnasium as gym
import mujoco
import numpy as np

from activepose_envs.candidates import CandidateGenerator
from activepose_envs.envs import action_from_poses
from activepose_envs.geometry import look_at
from activepose_envs.rendering import Renderer

from .common import provenance, time_calls, write_table


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="flange")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)

    env = gym.make("ActivePose/Estimation-v0", object=args.object, placement="random")  # reset cost of any pose
    u = env.unwrapped
    obs, info = env.reset(seed=args.seed)
    model, data = u.model, u.data
    rows: list[list[object]] = []

    def add(metric: str, samples_s: np.ndarray, unit: str, target: str = "") -> None:
        med = float(np.median(samples_s))
        if unit == "fps" or unit == "steps/s":
            value, p90 = 1.0 / med, 1.0 / float(np.percentile(samples_s, 90))
        else:
            value, p90 = med * 1e3, float(np.percentile(samples_s, 90)) * 1e3
        rows.append([metric, round(value, 2), round(p90, 2), unit, len(samples_s), target])
        print(f"{metric:48s} {value:10.2f} {unit:8s} (p90 {p90:.2f}) {target}")

    # Physics.
    d2 = mujoco.MjData(model)
    d2.qpos[:] = data.qpos
    d2.ctrl[:] = data.ctrl
    n_phys = 2000
    t = time_calls(lambda: [mujoco.mj_step(model, d2) for _ in range(n_phys)], max(3, args.repeats // 10), 1)
    add("physics steps (2 ms each)", t / n_phys, "steps/s")

    # Rendering.
    r = Renderer(model)
    cams = {"wrist": u.workcell.ids.wrist_cam, "world": u.workcell.ids.world_cam}
    modes = {
        "RGB": dict(rgb=True, depth=False),
        "depth": dict(rgb=False, depth=True),
        "segmentation": dict(rgb=False, depth=False, segmentation=True),
        "RGB-D (one pass)": dict(rgb=True, depth=True),
        "RGB-D + mask": dict(rgb=True, depth=True, segmentation=True),
    }
    for cam_name, cam in cams.items():
        for (w, h) in [(640, 480), (224, 224)]:
            for mode, kw in modes.items():
                t = time_calls(lambda: r.render(data, cam, w, h, **kw), args.repeats)
                target = ">= 40 fps" if (cam_name == "wrist" and (w, h) == (640, 480) and mode == "RGB-D (one pass)") else ""
                add(f"{cam_name} {mode} {w}x{h}", t, "fps", target)
    r.close()

    # IK: feasible and infeasible targets.
    ik = u.ik
    rng = np.random.default_rng(args.seed)
    feas, infeas = [], []
    p_obj = info["privileged"]["T_base_obj"][:3, 3]
    G = CandidateGenerator(ik)
    poses = G.sample_poses(obs["camera_pose"], p_obj, 200, rng)
    for T in poses:
        res = ik.solve(T, data.qpos)
        (feas if res.feasible else infeas).append(res.time_ms / 1e3)
        if len(feas) >= args.repeats * 2 and len(infeas) >= 10:
            break
    unreachable = [u.T_base_world @ look_at([1.4 + 0.1 * k, 0.3 * np.sin(k), 0.5], [0.1, 0.0, 0.0]) for k in range(10)]
    for T in unreachable:
        infeas.append(ik.solve(T, data.qpos).time_ms / 1e3)
    add("IK solve, feasible target", np.array(feas), "ms", "<= 2 ms")
    add("IK solve, infeasible target (stall detection)", np.array(infeas), "ms")

    # Candidate generation G (M = 12).
    gen_t = []
    for k in range(max(5, args.repeats // 3)):
        cs = G.generate(obs["camera_pose"], p_obj, data.qpos, np.random.default_rng(k))
        gen_t.append(cs.time_ms / 1e3)
    add("candidate generation G, M=12", np.array(gen_t), "ms", "<= 100 ms")

    # Env steps: a move to a feasible candidate (IK + simulated arm motion + observation).
    step_t, obs_t = [], []

    for k in range(max(5, args.repeats // 3)):
        obs, info = env.reset(seed=args.seed + k)
        T_obj = info["privileged"]["T_base_obj"]
        cs = G.generate(obs["camera_pose"], T_obj[:3, 3], u.data.qpos, np.random.default_rng(k))
        t0 = time.perf_counter()
        env.step(action_from_poses(cs.candidates[0].T_base_cam, T_obj, False))
        step_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.step(action_from_poses(obs["camera_pose"], T_obj, True))
        obs_t.append(time.perf_counter() - t0)
    add("env step: NBV move (IK + arm motion + RGB-D-mask obs)", np.array(step_t), "steps/s")
    add("env step: stop (scoring + RGB-D-mask obs)", np.array(obs_t), "steps/s")
    env.close()

    # Tracking envs: 0.1 s control steps (50 physics steps, sensing IK, manip servo, tracker).
    from policies.tracking import PoseServoPolicy

    for obs_type, target in (("state", ">= 200 steps/s"), ("pixels_state", ">= 30 steps/s")):
        tenv = gym.make("ActivePose/TrackRandom-v0", object=args.object, obs_type=obs_type)
        pol = PoseServoPolicy()
        samples = []
        for k in range(3):
            o, inf = tenv.reset(seed=args.seed + k)
            pol.reset(o, inf)
            for _ in range(60):
                a = pol.act(o)
                t0 = time.perf_counter()
                o, _, term, trunc, inf = tenv.step(a)
                samples.append(time.perf_counter() - t0)
                if term or trunc:
                    break
        tenv.close()
        label = "no pixels" if obs_type == "state" else "224x224 wrist RGB"
        add(f"tracking env step ({label})", np.array(samples), "steps/s", target)

    intro = (
        "# Simulation speed\n\n"
        + provenance("benchmarks.sim_speed")
        + "\n\nMedian over the samples (p90 beside it). Renders with shadows and MSAA off. "
        "'RGB-D (one pass)' reads colour and depth from one render; '+ mask' adds a segmentation pass. "
        "An NBV move simulates the arm along its minimum-jerk trajectory (~1-4 s of sim time).\n"
    )
    header = ["metric", "median", "p90", "unit", "samples", "target"]
    csv_p, md_p = write_table("sim_speed", header, rows, intro, args.out)
    print(f"wrote {md_p} and {csv_p}")


if __name__ == "__main__":
    main()
