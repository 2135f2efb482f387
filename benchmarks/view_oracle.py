"""The view oracle of Table I: how often a resolving view is among G's candidates, per way of sampling G.

    python -m benchmarks.view_oracle [--placements high_entropy,random] [--objects ...] [--trials 20] [--seed 0]
        [--samplings cone,hemisphere] [--out DIR]

For each trial of the estimation benchmark (the same (object, placement, seed) configurations
and first views as ``benchmarks.estimation``) it draws G's candidates around the first view with
the true pose (``CandidateConfig(sampling=...)``, the same candidate-sampler seed for every
sampling) and asks whether one of them resolves the part by the twin rule of
:mod:`activepose_envs.resolvability`. This bounds what any agent that moves once from the first
view can reach with that G; the benchmark's own oracle rows use the paper's cone. Writes
``view_oracle.md`` / ``.csv``.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from .common import RESULTS_DIR, provenance, write_table
from .parts import DEFAULT_OBJECTS, object_label, resolve_objects


def within_g(env, part, samplings: list[str], seed: int, cache: dict) -> dict[str, bool] | None:
    """Per sampling: is a resolving view among G's candidates around the first view of ``seed``?
    ``None`` when the placement cannot be drawn for this part."""
    from activepose_envs.candidates import CandidateConfig, CandidateGenerator
    from activepose_envs.kinematics import CameraIK
    from activepose_envs.object_scene import ObjectScene, ObjectSceneConfig
    from activepose_envs.resolvability import part_symmetries, some_view_resolves

    u = env.unwrapped
    try:
        obs, info = env.reset(seed=seed)
    except RuntimeError:
        return None
    if "S" not in cache:
        cache["S"] = part_symmetries(part)
        cache["scene"] = ObjectScene(part.mesh, ObjectSceneConfig(max_size=(u.width, u.height)))
        ik = CameraIK(u.workcell)
        cache["gens"] = {s: CandidateGenerator(ik, CandidateConfig(sampling=s)) for s in samplings}
        cache["centre"] = np.r_[part.mesh.bounds.mean(axis=0), 1.0]
    T_obj = info["privileged"]["T_base_obj"]
    T_cam = np.asarray(obs["camera_pose"], dtype=float)
    qpos = u.data.qpos.copy()
    if not len(cache["S"]):
        return {s: True for s in samplings}  # nothing to tell apart: no candidates needed
    out = {}
    for s, gen in cache["gens"].items():
        cset = gen.generate(T_cam, (T_obj @ cache["centre"])[:3], qpos, np.random.default_rng(seed))
        out[s] = some_view_resolves(cache["scene"], [c.T_base_cam for c in cset.candidates], T_obj, u.T_base_world,
                                    cache["S"], u.intrinsics)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--placements", default="high_entropy,random")
    ap.add_argument("--objects", default=DEFAULT_OBJECTS)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samplings", default="cone,hemisphere")
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    import gymnasium as gym

    import activepose_envs  # noqa: F401
    from activepose_envs.candidates import SAMPLINGS
    from activepose_envs.objects import resolve_object
    from activepose_envs.progress import progress_bar

    prov = provenance("benchmarks.view_oracle")
    samplings = [s.strip() for s in args.samplings.split(",") if s.strip()]
    bad = set(samplings) - set(SAMPLINGS)
    if bad:
        ap.error(f"unknown samplings {sorted(bad)}; choose from {SAMPLINGS}")
    placements = [p.strip() for p in args.placements.split(",") if p.strip()]
    objects = resolve_objects(args.objects)
    rows = []
    with progress_bar(len(placements) * len(objects) * args.trials, "view oracle", unit="trial") as bar:
        for pl in placements:
            pooled = {s: [] for s in samplings}
            for o in objects:
                part = resolve_object(o)
                env = gym.make("ActivePose/Estimation-v0", object=part, placement=pl)
                cache: dict = {}
                got = {s: [] for s in samplings}
                for seed in range(args.seed, args.seed + args.trials):
                    r = within_g(env, part, samplings, seed, cache)
                    bar.update(1)
                    if r is None:
                        break
                    for s in samplings:
                        got[s].append(r[s])
                env.close()
                if got[samplings[0]]:
                    rows.append([pl, object_label(o), len(got[samplings[0]])]
                                + [round(100 * float(np.mean(got[s])), 1) for s in samplings])
                    for s in samplings:
                        pooled[s] += got[s]
            if pooled[samplings[0]]:
                rows.append([pl, "all", len(pooled[samplings[0]])]
                            + [round(100 * float(np.mean(pooled[s])), 1) for s in samplings])
    intro = "\n".join(["# View oracle: a resolving view among G's candidates (Table I's ceiling for one move)", "",
                       prov, "",
                       f"Trials: seeds {args.seed}..{args.seed + args.trials - 1} per (object, placement), the "
                       "estimation benchmark's configurations and first views. Per sampling of G (M = 12, "
                       "0.30-0.50 m, >= 20 deg elevation): % of trials with a candidate around the first view "
                       "(true pose) that resolves the part by the twin rule (activepose_envs.resolvability)."])
    write_table("view_oracle", ["placement", "object", "trials"] + [f"within G ({s}) %" for s in samplings],
                rows, intro, args.out)
    print((args.out / "view_oracle.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
