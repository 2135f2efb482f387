"""Active pose estimation in simulation: the paper's Tables I, III and IV.

    python -m benchmarks.estimation [--methods fixed_view,random_nbv,entropy_nbv,assessor_nbv,activepose_paper,activepose]
        [--ablations] [--placements high_entropy,random,hidden_feature] [--objects flange,keyed_shaft,bolt_plate,peg,<cad.stl>]
        [--trials 25] [--seed 0] [--workers 2] [--assessor embedded|vlm] [--timing N] [--out DIR]
        [--motion straight|planned] [--backend process|ray] [--address auto]

A trial is one ``ActivePose/Estimation-v0`` episode (D435 noise on, NBV budget L = 3) of
one (object, placement, seed); every method runs on the same seeds (paired: same placement,
same first view, same depth noise, same candidate sampler seed). SR = the final pose within
5 mm and 5 deg of the truth (plain pose error, as the env scores it); #NBV = executed NBV
moves per trial. ``activepose`` is the default agent (episode posterior, posterior NBV, posterior
stop; :mod:`policies.estimation.agent`), ``activepose_paper`` the paper's Alg. 1. A placement a part
cannot be drawn in (``hidden_feature`` of a part without near-symmetries) is reported and skipped.
``--ablations`` adds Table III's rows: each of the default agent's three changes alone on top of
Alg. 1, lambda in {0.3, 0.9} (0 and 1 are
Assessor-NBV and Entropy-NBV), and the embedded assessor trained on the 2+2 canonical
exemplars only or on 2+2 random ones (with ``--assessor vlm``: the text-only prompt and
random exemplars), ActivePose stopping only when also H < 0.15, and ActivePose with the embedded
assessor's optional polar CNN stacked on its features (``activepose_cnn``). ``--timing N`` measures Table IV on N ambiguous views per object in this
process (no caching). ``--motion`` is the env's joint paths (``ActivePose/Estimation-v0``'s
``motion``): ``planned`` (default) collision-checked, ``straight`` executed even where they cross the
other arm; trials of each mode are kept apart (records that name no mode ran straight).

Methods that see the same image compute the same estimate; a per-trial memo of the
estimator (keyed by the image bytes) lets the methods of one trial share that work, so all
methods of a trial run in the same worker. Each finished trial is appended to
``<out>/estimation_trials.jsonl``; an interrupted run resumes without losing or repeating
a trial.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import time
from collections import defaultdict
from typing import Any

import numpy as np

from activepose_envs.envs.estimation import DEFAULT_MOTION, MOTION_MODES
from policies.estimation.baselines import EMBEDDED_ASSESSOR_VARIANTS

from .common import (RESULTS_DIR, add_backend_arguments, check_backend_arguments, provenance, run_trials,
                     write_table)
from .metrics import sign_test, wilson_interval
from .parts import DEFAULT_OBJECTS, object_label, resolve_objects

BASE_METHODS = ["fixed_view", "random_nbv", "entropy_nbv", "assessor_nbv", "activepose_paper", "activepose"]
TABLE_I_EXTRA = ["activepose_stopH"]  # a variant of the paper's agent, shown in Table I too
#: Table III: the default agent's changes, one at a time on top of the paper's Alg. 1
CHANGE_ABLATIONS = ["activepose_memory", "activepose_posterior_nbv", "activepose_posterior_stop", "activepose_cone",
                    "activepose_no_orbit"]
ABLATIONS_EMBEDDED = CHANGE_ABLATIONS + ["activepose_lam0.3", "activepose_lam0.9", "activepose_ex_canonical", "activepose_ex_random",
                      "activepose_stopH", "activepose_cnn"]
ABLATIONS_VLM = CHANGE_ABLATIONS + ["activepose_lam0.3", "activepose_lam0.9", "activepose_text_only", "activepose_random_exemplars",
                 "activepose_stopH"]
LABELS = {
    "fixed_view": "Fixed-View", "random_nbv": "Random-NBV", "entropy_nbv": "Entropy-NBV",
    "assessor_nbv": "Assessor-NBV (lambda=0)", "activepose_paper": "ActivePose (paper Alg. 1)",
    "activepose": "ActivePose (ours: posterior)",
    "activepose_memory": "Alg. 1 + episode posterior (memory) only",
    "activepose_posterior_nbv": "Alg. 1 + posterior NBV scoring only",
    "activepose_posterior_stop": "Alg. 1 + posterior stop only",
    "activepose_cone": "ours with the paper's cone G (no hemisphere)",
    "activepose_lam0.3": "ActivePose lambda=0.3", "activepose_lam0.9": "ActivePose lambda=0.9",
    "activepose_ex_canonical": "ActivePose, embedded on 2+2 canonical exemplars",
    "activepose_ex_random": "ActivePose, embedded on 2+2 random exemplars",
    "activepose_text_only": "ActivePose, VLM text-only prompt",
    "activepose_random_exemplars": "ActivePose, VLM random exemplars",
    "activepose_stopH": "Alg. 1, stop needs p_amb < tau and H < 0.15",
    "activepose_cnn": "ActivePose, embedded assessor + polar CNN (stacked)",
    "activepose_sum": "ours, the views' scores summed (not averaged)",
    "activepose_no_orbit": "ours without orbit evidence",
}


PLACEMENTS = "high_entropy,random,hidden_feature"

#: Ablations that are ActivePose with another assessor: method -> EmbeddedConfig fields / VLM prompt.
EMBEDDED_VARIANTS = EMBEDDED_ASSESSOR_VARIANTS
VLM_VARIANTS = {"activepose_text_only": "text_only", "activepose_random_exemplars": "random_exemplars"}
ASSESSOR_VARIANTS = {**EMBEDDED_VARIANTS, **VLM_VARIANTS}


class MemoEstimator:
    """A pose estimator that remembers its answers for identical images (one trial's worth).
    Its answers are the wrapped estimator's, so it shares that estimator's caches (``behaves_as``)."""

    def __init__(self, estimator):
        self.estimator = estimator
        self.behaves_as = estimator
        self.config = getattr(estimator, "config", None)
        self._memo: dict[bytes, Any] = {}
        self.hits = self.misses = 0

    def _key(self, obs) -> bytes:
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(obs.depth).tobytes())
        h.update(np.packbits(obs.mask).tobytes())
        K = obs.intrinsics
        h.update(np.array([K.width, K.height, K.fx, K.fy, K.cx, K.cy]).tobytes())
        return h.digest()

    def estimate(self, obs):
        k = self._key(obs)
        if k in self._memo:
            self.hits += 1
            return self._memo[k]
        self.misses += 1
        out = self.estimator.estimate(obs)
        self._memo[k] = out
        return out

    def track(self, previous_pose, obs):
        return self.estimator.track(previous_pose, obs)

    def score_poses(self, obs, poses, **kwargs):
        return self.estimator.score_poses(obs, poses, **kwargs)

    def clear(self) -> None:
        self._memo.clear()


def build_assessor(part, estimator, kind: str, method: str, seed: int = 0):
    """The assessor a method uses: embedded (default, or an exemplar ablation) or the VLM."""
    from policies.assessors.embedded import EmbeddedAssessor, EmbeddedConfig

    if kind == "embedded":
        return EmbeddedAssessor.for_part(part, estimator, EmbeddedConfig(**EMBEDDED_VARIANTS.get(method, {})))
    if kind == "vlm":
        from activepose_envs.perception.canonical import canonical_views
        from policies.assessors.base import Exemplars
        from policies.assessors.vlm import PromptVariant, VLMAssessor

        cv = canonical_views(part, estimator)
        ex = Exemplars(tuple(cv.crops[i] for i in cv.U), tuple(cv.crops[i] for i in cv.A))
        order = np.argsort(cv.entropies)
        half = len(order) // 2
        pools = Exemplars(tuple(cv.crops[i] for i in order[:half]), tuple(cv.crops[i] for i in order[half:]))
        variant = PromptVariant(VLM_VARIANTS[method]) if method in VLM_VARIANTS else PromptVariant.EXEMPLARS
        return VLMAssessor(ex, variant=variant, random_pools=pools, seed=seed)
    raise ValueError(f"--assessor must be 'embedded' or 'vlm', got {kind!r}")


_CACHE: dict = {}


def _setup(obj: str, placement: str, assessor_kind: str, motion: str = DEFAULT_MOTION):
    """Per worker process: the env of the placement, and per object the shared (memoised)
    estimator, its assessors and one agent per method (an agent does not depend on the
    placement: sharing them across placements keeps a worker's memory to one set per part)."""
    import gymnasium as gym

    import activepose_envs  # noqa: F401
    from activepose_envs.objects import resolve_object
    from activepose_envs.perception import RenderCompareEstimator

    key = (obj, assessor_kind)
    if key not in _CACHE:
        part = resolve_object(obj)
        est = MemoEstimator(RenderCompareEstimator(part))
        _CACHE[key] = {"part": part, "est": est, "agents": {}, "assessors": {}, "envs": {}}
    ctx = _CACHE[key]
    if (placement, motion) not in ctx["envs"]:
        ctx["envs"][placement, motion] = gym.make("ActivePose/Estimation-v0", object=ctx["part"], placement=placement,
                                                  motion=motion, report_resolvable=True)
    ctx["env"] = ctx["envs"][placement, motion]
    return ctx


def _agent(ctx: dict, method: str, assessor_kind: str):
    from policies.estimation import make_agent

    if method not in ctx["agents"]:
        assessor = None
        if method != "fixed_view":
            ak = method if method in ASSESSOR_VARIANTS else "default"
            if ak not in ctx["assessors"]:
                ctx["assessors"][ak] = build_assessor(ctx["part"], ctx["est"].estimator, assessor_kind, method)
            assessor = ctx["assessors"][ak]
        base = "activepose_paper" if method in ASSESSOR_VARIANTS else method
        ctx["agents"][method] = make_agent(base, ctx["part"], assessor=assessor, estimator=ctx["est"])
    return ctx["agents"][method]


#: Bumped when a change outside this file makes earlier trials incomparable; only trials of
#: the current version are resumed and tabulated. 2: the embedded assessor is trained on
#: renders lit like the workcell (v1 trials: the ObjectScene lighting bug, kept in git
#: history). 3: the embedded assessor is trained on 840 views (was 360): every method
#: but Fixed-View asks it (the stop rule p_amb < tau), so they are rerun; Fixed-View's version 2
#: trials still stand (:data:`CARRIED`). 4: the embedded assessor's geometry stage
#: (``EmbeddedConfig.view_state``, on by default): again every method but Fixed-View is rerun.
#: 5: placements that say what they are (``high_entropy`` only resolvable configurations,
#: ``hidden_feature`` new, ``random`` reports resolvability), ``activepose`` is the posterior
#: agent and ``activepose_paper`` Alg. 1: nothing earlier carries over. 6: resolvability over 128
#: directions at 0.3 m reached at 0.3-0.5 m (was 64 at 0.4 m), the posterior's polished poses and
#: profile scores: rerun.
RESULTS_VERSION = 6
#: Earlier versions whose trials of these methods still stand (nothing they run changed since).
CARRIED: dict[int, tuple[str, ...]] = {}
#: Methods changed since :data:`RESULTS_VERSION`: their trials need this version (the others'
#: stand). 7: the posterior agent checks the joint path of a candidate in its own model (the env
#: executes that path and stops where the arm is blocked) and reports every move as unresolved.
#: 8: the default agent's G samples the whole hemisphere (``candidate_sampling="hemisphere"``).
#: 9: the default agent refines its posterior before it stops (``refine_before_stop``) and its G
#: screens poses out of reach (``candidate_screening``). 10 (8 for the posterior-NBV ablation):
#: when every candidate of a draw scores as unseen, G draws again and the agent stops rather than
#: move where it predicts to see nothing (``redraw_unseen``; v9 keyed shaft high-entropy seed 0
#: chose such a view and had six moves refused). 11: the default agent's posterior weighs a part's
#: symmetric twins by orbit evidence (``PosteriorConfig.orbit``) and its look-ahead asks which twins a
#: candidate tells apart. 12: it stops when no candidate of any draw would tell a weighted twin
#: apart (``stop_no_gain``). 13: such a stop on a sure posterior is reported as resolved. 14: and it
#: does not stop while a candidate it cannot reach from here (path blocked) would tell one apart.
METHOD_VERSIONS: dict[str, int] = {"activepose": 14, "activepose_posterior_nbv": 8, "activepose_cone": 14,
                                   "activepose_no_orbit": 10}


#: Bumped per placement when what the placement draws changes (every method's trials of it are
#: rerun, the other placements' stand). hidden_feature 2: configurations no *set* of reachable
#: views resolves (before: no single view; some of those are resolved by combining views).
PLACEMENT_VERSIONS: dict[str, int] = {"hidden_feature": 2}


def placement_version(placement: str) -> int:
    return PLACEMENT_VERSIONS.get(placement, 1)


def version_of(method: str) -> int:
    """The results version a trial of ``method`` must have to be current."""
    return METHOD_VERSIONS.get(method, RESULTS_VERSION)


def current_record(r: dict) -> dict | None:
    """``r`` with only its current method results (each of its method's version, or carried over
    from an earlier version by :data:`CARRIED`), or ``None`` when none is current."""
    v = r.get("version", 1)
    if r.get("placement_version", 1) != placement_version(r.get("placement", "")):
        return None
    keep = {m: res for m, res in r["methods"].items()
            if res.get("version", v) == version_of(m) or m in CARRIED.get(v, ())}
    return {**r, "methods": keep} if keep else None


def oracle_within_g(ctx: dict, seed: int) -> dict:
    """The view oracle of one trial: is there a resolving view among G's candidates around the
    first view (the true pose, the twin rule of :mod:`activepose_envs.resolvability`), and is the
    configuration resolvable from anywhere reachable (``info["resolvable"]``)?"""
    from activepose_envs.object_scene import ObjectScene, ObjectSceneConfig
    from activepose_envs.resolvability import part_symmetries, some_view_resolves
    from policies.estimation import make_agent

    env = ctx["env"].unwrapped
    obs, info = env.reset(seed=seed)
    if "oracle" not in ctx:
        ctx["oracle"] = {"agent": make_agent("activepose_paper", ctx["part"], assessor=_NO_ASSESS, estimator=ctx["est"]),
                         "S": part_symmetries(ctx["part"]),
                         "scene": ObjectScene(ctx["part"].mesh, ObjectSceneConfig(max_size=(env.width, env.height)))}
    o = ctx["oracle"]
    agent = o["agent"]
    agent.reset(seed=seed)
    T_obj = info["privileged"]["T_base_obj"]
    T_cam = np.asarray(obs["camera_pose"], dtype=float)
    cset = agent.generator.generate(T_cam, (T_obj @ agent._centre)[:3], agent._agent_qpos(obs, T_obj), agent.rng)
    within = some_view_resolves(o["scene"], [c.T_base_cam for c in cset.candidates], T_obj, env.T_base_world, o["S"],
                                env.intrinsics)
    return {"resolvable": info.get("resolvable"), "within_G": within, "n_candidates": len(cset.candidates)}


class _NoAssessor:
    def assess(self, crops):  # pragma: no cover - the oracle never assesses
        raise RuntimeError("the view oracle does not assess ambiguity")


_NO_ASSESS = _NoAssessor()


def _view_error(T_base_obj, info: dict) -> list[float] | None:
    """[mm, deg] of a view's estimate against the true pose (evaluation only: for offline study
    of stop rules), ``None`` without an estimate."""
    if T_base_obj is None:
        return None
    from activepose_envs.geometry import pose_error

    dt, dr = pose_error(np.asarray(T_base_obj), np.asarray(info["privileged"]["T_base_obj"]))
    return [round(float(dt) * 1e3, 2), round(float(dr), 2)]


def _motion(r: dict) -> str:
    """The env motion mode of a job or trial record (``"straight"`` where it names none: such records
    were written before the env planned its paths)."""
    return r.get("motion", "straight")


def run_trial(job: dict) -> dict:
    """All methods of one (object, placement, seed) trial, in this worker process."""
    ctx = _setup(job["object"], job["placement"], job["assessor"], _motion(job))
    ctx["est"].clear()
    out = {"key": job["key"], "object": object_label(job["object"]), "placement": job["placement"],
           "seed": job["seed"], "assessor": job["assessor"], "version": RESULTS_VERSION, "methods": {}}
    if placement_version(job["placement"]) != 1:
        out["placement_version"] = placement_version(job["placement"])
    if _motion(job) != "straight":
        out["motion"] = job["motion"]
    try:
        out["oracle"] = oracle_within_g(ctx, job["seed"])
    except RuntimeError as e:  # e.g. hidden_feature of a part every configuration of which is resolvable
        out["skipped"] = str(e)
        return out
    for m in job["methods"]:
        agent = _agent(ctx, m, job["assessor"])
        t0 = time.perf_counter()
        tr = agent.run(ctx["env"], seed=job["seed"])
        info = tr.info
        out["methods"][m] = {
            "version": version_of(m),
            "success": bool(info.get("is_success", False)),
            "pose_correct": bool(info.get("pose_correct", False)),
            "correct_up_to_symmetry": bool(info.get("pose_correct_up_to_symmetry", False)),
            "reported_ambiguous": bool(info.get("reported_ambiguous", False)),
            "confident_wrong": bool(info.get("confident_wrong", False)),
            "resolvable": info.get("resolvable"),
            "moves": tr.moves,
            "rejected_moves": tr.rejected_moves,
            "lost_moves": tr.lost_moves,
            "final_entropy": float(tr.final_entropy),
            "trans_mm": float(info["pose_error"]["trans_mm"]),
            "rot_deg": float(info["pose_error"]["rot_deg"]),
            "sym_rot_deg": float(info["pose_error"]["sym_rot_deg"]),
            "nbv_ms": [v.timings_ms["nbv_evaluation"] for v in tr.views if "nbv_evaluation" in v.timings_ms],
            "views": [{"p_amb": v.p_amb, "H": v.entropy, "H_view": v.view_entropy, "decision": v.decision,
                       "lost": v.lost_reason, "err": _view_error(v.T_base_obj, info),
                       "chosen": v.chosen, "n_candidates": len(v.candidates),
                       "chosen_S": (v.candidates[v.chosen].score if v.chosen is not None else None)}
                      for v in tr.views],
            "wall_s": time.perf_counter() - t0,
        }
    out["estimator_memo"] = {"hits": ctx["est"].hits, "misses": ctx["est"].misses}
    return out


# ----------------------------------------------------------------------------- Table IV
TIMING_KEYS = ("estimate", "assess", "posterior", "candidates", "imagine_renders", "imagined_estimates",
               "posterior_predict", "imagined_assess", "nbv_evaluation")


def measure_timing(objects: list[str], n: int, seed: int, assessor_kind: str,
                   methods: tuple[str, ...] = ("activepose", "activepose_paper"), motion: str = DEFAULT_MOTION) -> list[dict]:
    """Table IV components on ``n`` ambiguous first views per object and method (this process,
    no memo). The NBV cycle is the decision, the move and the new view's estimate (with the
    posterior update where the agent keeps one), end to end: one estimate per cycle (the first
    view's estimate is the previous cycle's, so it is left out of the decision). ``refine``: the
    posterior's search before a stop, on the new views where the agent stopped."""
    import gymnasium as gym

    import activepose_envs  # noqa: F401
    from activepose_envs.objects import resolve_object
    from activepose_envs.perception import RenderCompareEstimator
    from policies.estimation import make_agent

    from activepose_envs.progress import progress_bar

    rows = []
    pooled: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    bar = progress_bar(len(objects) * len(methods) * n, "Table IV timing", unit="cycle")
    for obj in objects:
        part = resolve_object(obj)
        est = RenderCompareEstimator(part)
        assessor = build_assessor(part, est, assessor_kind, "activepose")
        env = gym.make("ActivePose/Estimation-v0", object=part, placement="high_entropy", motion=motion)
        for method in methods:
            agent = make_agent(method, part, assessor, est)
            rec: dict[str, list[float]] = defaultdict(list)
            s = seed
            while len(rec["nbv_evaluation"]) < n and s < seed + 10 * n:
                obs, info = env.reset(seed=s)
                agent.reset(obs, info, seed=s)
                s += 1
                t0 = time.perf_counter()
                action = agent.act(obs)
                v = agent.trace.views[-1]
                if v.decision != "move":
                    continue
                for k in TIMING_KEYS:
                    rec[k].append(v.timings_ms.get(k, float("nan")))
                t1 = time.perf_counter()
                obs, _, term, trunc, info = env.step(action)
                t2 = time.perf_counter()
                agent.act(obs)  # the new view: estimate, assess, posterior update (then its own decision)
                tm = agent.trace.views[-1].timings_ms
                view_keys = ("estimate", "assess", "posterior")
                first_view_ms = sum(v.timings_ms.get(k, 0.0) for k in view_keys)
                new_view_ms = sum(tm.get(k, 0.0) for k in view_keys)
                rec["arm_motion_step"].append((t2 - t1) * 1e3)
                rec["sim_motion_s"].append(float(info.get("motion", {}).get("duration_s", float("nan"))))
                rec["nbv_cycle"].append((t2 - t0) * 1e3 - first_view_ms + new_view_ms)
                if "refine" in tm:
                    rec["refine"].append(tm["refine"])
                bar.update(1)
            agent.close()
            rows.append(_timing_row(object_label(obj), method, rec))
            for k, v in rec.items():
                pooled[method][k].extend(v)
        env.close()
    bar.close()
    # every measured cycle of every part together
    rows += [_timing_row("all parts", method, pooled[method]) for method in methods if pooled[method]]
    return rows


def _timing_row(obj: str, method: str, rec: dict[str, list[float]]) -> dict:
    return {"object": obj, "method": method, "n": len(rec["nbv_evaluation"]),
            **{k: float(np.nanmedian(v)) if v and not np.all(np.isnan(v)) else float("nan") for k, v in rec.items()}}


# ----------------------------------------------------------------------------- tables
def _collect(records: list[dict], methods: list[str]) -> dict:
    """(method, placement, object) -> list of per-trial results, deduplicated by seed."""
    by: dict[tuple[str, str, str], dict[int, dict]] = defaultdict(dict)
    for r in records:
        for m, res in r["methods"].items():
            if m in methods:
                by[(m, r["placement"], r["object"])][r["seed"]] = res
    return by


def _oracle_by(records: list[dict]) -> dict:
    """(placement, object, seed) -> the trial's view oracle (:func:`oracle_within_g`)."""
    return {(r["placement"], r["object"], r["seed"]): r["oracle"] for r in records if r.get("oracle")}


def sign_tests(by: dict, placement: str, objs: list[str], ours: str, others: list[str]) -> list[list]:
    """Paired sign tests of ``ours`` against each method on one placement: trials only ours
    solves, only the other solves, and the two-sided binomial p-value."""
    rows = []
    for m in others:
        pairs = [(by[(ours, placement, o)][sd]["success"], by[(m, placement, o)][sd]["success"])
                 for o in objs for sd in by[(ours, placement, o)] if sd in by[(m, placement, o)]]
        if not pairs:
            continue
        win = sum(a and not b for a, b in pairs)
        loss = sum(b and not a for a, b in pairs)
        p = sign_test(win, loss)
        rows.append([LABELS.get(m, m), placement, len(pairs), win, loss, f"{p:.3g}"])
    return rows


def _sr_cell(rs: list[dict]) -> str:
    if not rs:
        return "-"
    k = sum(r["success"] for r in rs)
    return f"{100 * k / len(rs):.1f}"


def _sr_ci(rs: list[dict]) -> str:
    if not rs:
        return "-"
    k = sum(r["success"] for r in rs)
    lo, hi = wilson_interval(k, len(rs))
    return f"{100 * k / len(rs):.1f} [{100 * lo:.0f}-{100 * hi:.0f}]"


def bar_chart(path: pathlib.Path, groups: list[str], series: list[str], values: dict, cis: dict, title: str) -> None:
    """A grouped bar chart (SR per method, one group per placement) with 95% CI whiskers (PIL)."""
    from PIL import Image, ImageDraw

    W, H, pad_l, pad_b, pad_t = 980, 460, 60, 120, 40
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    d.text((pad_l, 10), title, fill="black")
    plot_h = H - pad_b - pad_t
    for y in range(0, 101, 20):
        yy = pad_t + plot_h * (1 - y / 100)
        d.line([(pad_l, yy), (W - 20, yy)], fill=(225, 225, 225))
        d.text((20, yy - 6), f"{y}%", fill="black")
    palette = [(120, 120, 120), (230, 159, 0), (86, 180, 233), (0, 158, 115), (213, 94, 0), (204, 121, 167),
               (0, 114, 178), (240, 228, 66), (100, 60, 160), (40, 40, 40), (160, 200, 90)]
    gw = (W - pad_l - 20) / max(1, len(groups))
    bw = gw * 0.8 / max(1, len(series))
    for gi, g in enumerate(groups):
        x0 = pad_l + gi * gw + gw * 0.1
        d.text((x0, H - pad_b + 8), g, fill="black")
        for si, s in enumerate(series):
            v = values.get((g, s))
            if v is None:
                continue
            xa = x0 + si * bw
            ya = pad_t + plot_h * (1 - v / 100)
            d.rectangle([xa, ya, xa + bw - 2, pad_t + plot_h], fill=palette[si % len(palette)])
            lo, hi = cis[(g, s)]
            xm = xa + bw / 2 - 1
            d.line([(xm, pad_t + plot_h * (1 - hi / 100)), (xm, pad_t + plot_h * (1 - lo / 100))], fill="black")
    for si, s in enumerate(series):
        y = H - pad_b + 30 + 14 * (si % 6)
        x = pad_l + 330 * (si // 6)
        d.rectangle([x, y, x + 10, y + 10], fill=palette[si % len(palette)])
        d.text((x + 16, y - 1), LABELS.get(s, s), fill="black")
    img.save(path)


def results_stem(motion: str) -> str:
    """File stem of a motion mode's tables: ``estimation`` for the env's default motion, else
    ``estimation_<motion>`` (each mode's Tables I, III and IV, runs and timing stand apart)."""
    return "estimation" if motion == DEFAULT_MOTION else f"estimation_{motion}"


MOTION_TEXT = {"planned": "collision-checked joint paths; a move no clear path reaches is refused",
               "straight": "straight joint paths, executed even where they cross the manipulation arm or the table"}


def _run_motion(run) -> str:
    """The motion mode of an ``<stem>_runs.json`` entry (a dict; older entries are the provenance
    text alone, which names ``--motion`` only where it was not the default of its day)."""
    if isinstance(run, dict):
        return run["motion"]
    return "planned" if "--motion planned" in run else "straight"


def _run_text(run) -> str:
    return run["provenance"] if isinstance(run, dict) else run


def write_results(records: list[dict], placements: list[str], objects: list[str], timing: list[dict] | None,
                  out: pathlib.Path, args: argparse.Namespace, prov: str, timing_prov: str = "",
                  stem: str = "estimation") -> pathlib.Path:
    """Tables from every finished trial of ``records`` (all runs into the same jsonl), written to
    ``<out>/<stem>.md/.csv`` and ``<stem>_sr.png``."""
    motion = getattr(args, "motion", DEFAULT_MOTION)
    present = {m for r in records for m in r["methods"]}
    methods = [m for m in LABELS if m in present]
    by = _collect(records, methods)
    objs = [object_label(o) for o in objects]
    n_trials = {(p, o): len({r["seed"] for r in records if r["placement"] == p and r["object"] == o})
                for p in placements for o in objs}
    main_methods = [m for m in methods if m in BASE_METHODS + TABLE_I_EXTRA]
    abl_methods = [m for m in methods if m not in BASE_METHODS]
    if abl_methods:  # with the references: the paper's agent, ours, and lambda = 0 / 1
        abl_methods = [m for m in ("activepose_paper", "activepose", "assessor_nbv", "entropy_nbv")
                       if m in methods] + abl_methods
    header = ["method", "placement"] + objs + ["trials", "avg SR [95% CI]", "SR resolvable", "confident wrong %",
                                               "#NBV", "lost moves"]
    rows, values, cis = [], {}, {}
    oracle = _oracle_by(records)
    for p in placements:
        for m in main_methods:
            cells = [_sr_cell(list(by[(m, p, o)].values())) for o in objs]
            allr = [r for o in objs for r in by[(m, p, o)].values()]
            if not allr:
                continue
            k = sum(r["success"] for r in allr)
            values[(p, m)] = 100 * k / len(allr)
            lo, hi = wilson_interval(k, len(allr))
            cis[(p, m)] = (100 * lo, 100 * hi)
            res = [r for r in allr if r.get("resolvable")]
            rows.append([LABELS[m], p] + cells + [
                len(allr), _sr_ci(allr), f"{_sr_cell(res)} (n={len(res)})" if p == "random" else "-",
                f"{100 * np.mean([r.get('confident_wrong', False) for r in allr]):.1f}",
                f"{np.mean([r['moves'] for r in allr]):.2f}", f"{np.mean([r.get('lost_moves', 0) for r in allr]):.2f}"])
        for kind, label in (("within_G", "oracle: a resolving view within G"),
                            ("resolvable", "oracle: resolvable anywhere reachable")):
            cells, allv = [], []
            for o in objs:
                v = [bool(x[kind]) for (pp, oo, _), x in oracle.items() if pp == p and oo == o and x.get(kind) is not None]
                allv += v
                cells.append(f"{100 * np.mean(v):.1f}" if v else "-")
            if allv:
                rows.append([label, p] + cells + [len(allv), f"{100 * np.mean(allv):.1f}", "-", "-", "-", "-"])
    abl_rows = []
    for p in placements:
        ran = [m for m in abl_methods if any(by[(m, p, o)] for o in objs)]
        # Paired: only the (object, seed) trials every row of this placement has.
        common = {(o, sd) for o in objs for sd in by[(ran[0], p, o)]} if ran else set()
        for m in ran[1:]:
            common &= {(o, sd) for o in objs for sd in by[(m, p, o)]}
        for m in ran:
            allr = [by[(m, p, o)][sd] for o, sd in sorted(common)]
            if not allr:
                continue
            abl_rows.append([LABELS.get(m, m), p, len(allr), _sr_ci(allr), f"{np.mean([r['moves'] for r in allr]):.2f}",
                             f"{np.mean([r['rejected_moves'] for r in allr]):.2f}"])
    intro = "\n".join([
        "# Active pose estimation (paper Tables I, III, IV; simulation)", "",
        prov,
        "- trials: seeds 0.. per (object, placement), the same seeds for every method (paired); finished trials "
        "per (placement, object): " + ", ".join(f"{p}/{o} {n_trials[(p, o)]}" for p in placements for o in objs),
        f"- assessor: {args.assessor}; D435 depth noise on; NBV budget L = 3; M = 12, tau = 0.5, lambda = 0.6",
        f"- arm motion between views: `{motion}` ({MOTION_TEXT[motion]})"
        + ("" if motion == DEFAULT_MOTION else f"; the env's default, `{DEFAULT_MOTION}`, is tabulated in "
           f"{results_stem(DEFAULT_MOTION)}.md"),
        "- placements: high_entropy = an ambiguous first view of a configuration some reachable view resolves; "
        "hidden_feature = one no *set* of reachable views resolves, some twin told apart by none of them "
        "(success: right up to the part's symmetry *and* reported ambiguous); random = any stable pose (SR "
        "resolvable: on the trials some reachable view resolves). Resolvable: activepose_envs.resolvability "
        "(twin rule against every near-symmetry, 128 hemisphere directions at 0.3 m, reached by IK at "
        "0.3-0.5 m; a view between those directions can tell apart what none of them does).",
        f"- objects: {', '.join(objs)} (unseen CAD parts are not in the library: "
        f"{', '.join(o for o, l in zip(objects, objs) if o != l) or 'none'})", "",
        "SR (%) = final pose within 5 mm and 5 deg of the truth (plain pose error; hidden_feature: see above). "
        "Confident wrong = wrong and not reported ambiguous. #NBV = executed NBV moves per trial; lost moves = "
        "moves after which the real view gave no valid estimate. Oracle rows: share of trials with a resolving "
        "view among G's candidates around the first view / anywhere reachable. 95% Wilson intervals on the "
        f"average over all objects. PNG: {stem}_sr.png.", "",
        "## Table I: success rate per object and placement", "",
    ])
    text = ""  # the sections after Table I
    st_rows = []
    if "activepose" in methods:
        for p in placements:
            st_rows += sign_tests(by, p, objs, "activepose", [m for m in main_methods if m != "activepose"])
    if st_rows:
        text += ("\n## Paired sign tests: ActivePose (ours) against each method (trials only ours solves / only "
                 "the other solves; two-sided binomial p)\n\n| against | placement | paired trials | ours only | "
                 "other only | p |\n|---|---|---|---|---|---|\n")
        text += "\n".join("| " + " | ".join(map(str, r)) + " |" for r in st_rows) + "\n"
    others = [f"{results_stem(m)}.md" for m in MOTION_MODES
              if m != motion and (out / f"{results_stem(m)}.md").is_file()]
    elsewhere = f" Other motion modes: {', '.join(others)}." if others else ""
    if not abl_rows:
        text += (f"\n## Table III: ablations\n\nNo ablation trials under `{motion}` motion in these records "
                 f"(`--ablations` or `--methods activepose_memory,...` adds them).{elsewhere}\n")
    else:
        text += ("\n## Table III: ablations (all objects pooled; per placement only the (object, seed) trials "
                 "that every row ran, so the rows are paired)\n\n")
        text += "| method | placement | trials | SR [95% CI] | #NBV | env-refused moves |\n|---|---|---|---|---|---|\n"
        text += "\n".join("| " + " | ".join(map(str, r)) + " |" for r in abl_rows) + "\n"
    if not timing:
        text += (f"\n## Table IV: runtime\n\nNot measured under `{motion}` motion (`--trials 0 --timing N` "
                 f"measures it).{elsewhere}\n")
    else:
        keys = list(TIMING_KEYS) + ["arm_motion_step", "sim_motion_s", "nbv_cycle", "refine"]
        text += ("\n## Table IV: runtime (medians, ms; this machine, 2 cores; `--timing` views of the high-entropy "
                 "placement)\n\nestimate = estimator on one 640x480 view; assess = one assessor call (1 crop); "
                 "posterior = the episode posterior's update with the view; candidates = G with IK; "
                 "imagine_renders / imagined_estimates = Alg. 1's M = 12 imagined renders and the estimator on "
                 "them (2 threads); posterior_predict = the posterior look-ahead (each candidate imagined under up "
                 "to 3 hypotheses, every hypothesis scored on each); imagined_assess = the assessor on the "
                 "imagined crops; nbv_evaluation = all candidates scored; arm_motion_step = env.step of the move "
                 "(IK + simulated min-jerk motion + rendering); sim_motion_s = simulated seconds of that motion; "
                 "nbv_cycle = decision + move + the new view's estimate (and posterior update), end to end, one "
                 "estimate per cycle (the current view's estimate belongs to the previous cycle); refine = the posterior's local search before a stop, where the "
                 "new view stopped (not part of a cycle that moves). Rows 'all parts': the median over every "
                 "measured view of every part.\n\n"
                 + timing_prov + "\n\n")
        text += "| object | method | n | " + " | ".join(keys) + " |\n|" + "---|" * (len(keys) + 3) + "\n"
        for r in timing:
            text += f"| {r['object']} | {LABELS.get(r.get('method', 'activepose_paper'), r.get('method'))} | " \
                    f"{r['n']} | " + " | ".join(
                        f"{r.get(k, float('nan')):.{2 if k == 'sim_motion_s' else 0}f}" for k in keys) + " |\n"
    _, md = write_table(stem, header, rows, intro, out, sections=[text] if text else [])
    if values:
        bar_chart(out / f"{stem}_sr.png", placements, main_methods, values, cis,
                  "Estimation SR by placement (95% CI), " + ", ".join(objs))
    return md


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default=",".join(BASE_METHODS))
    ap.add_argument("--ablations", action="store_true", help="add Table III's ablation methods")
    ap.add_argument("--placements", default=PLACEMENTS)
    ap.add_argument("--objects", default=DEFAULT_OBJECTS, help="library names, CAD paths, or 'unseen'")
    ap.add_argument("--trials", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--assessor", default="embedded", choices=["embedded", "vlm"])
    ap.add_argument("--motion", default=DEFAULT_MOTION, choices=list(MOTION_MODES),
                    help="the env's joint paths (ActivePose/Estimation-v0's motion); trials of each mode are "
                         "resumed and tabulated apart, also in one --out directory")
    ap.add_argument("--timing", type=int, default=0, help="measure Table IV on this many ambiguous views per object")
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR)
    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    check_backend_arguments(ap, args)
    import activepose_envs  # noqa: F401  (selects MUJOCO_GL, which the provenance names)

    prov = provenance("benchmarks.estimation")  # at the start: the code that runs the trials
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.ablations:
        methods += [m for m in (ABLATIONS_VLM if args.assessor == "vlm" else ABLATIONS_EMBEDDED) if m not in methods]
    from policies.estimation.baselines import AGENTS

    for m in methods:
        if m not in AGENTS and m not in LABELS:
            raise SystemExit(f"unknown method {m!r}; choose from {sorted(LABELS)}")
    placements = [p.strip() for p in args.placements.split(",") if p.strip()]
    objects = resolve_objects(args.objects)
    jobs = [{"key": f"{object_label(o)}|{p}|{s}|{args.assessor}|{','.join(methods)}", "object": o, "placement": p,
             "seed": s, "methods": methods, "assessor": args.assessor, "motion": args.motion}
            for s in range(args.seed, args.seed + args.trials) for p in placements for o in objects]
    # Seed-major order: a run stopped early still has about as many trials in every cell.
    # Trials whose methods were already run under another method list are reused per method.
    out_jsonl = args.out / "estimation_trials.jsonl"
    from .common import load_done

    records_now = {k: r for k, r in load_done(out_jsonl).items() if _motion(r) == args.motion}
    done = {k: c for k, r in records_now.items() if (c := current_record(r)) is not None}
    have = defaultdict(set)
    for r in done.values():
        for m in r["methods"]:
            have[(r["object"], r["placement"], r["seed"], r["assessor"])].add(m)
    for r in records_now.values():  # a placement the part cannot be drawn in: skipped for every method
        if r.get("skipped"):
            have[(r["object"], r["placement"], r["seed"], r["assessor"])].update(methods)
    for j in jobs:
        missing = [m for m in methods if m not in have[(object_label(j["object"]), j["placement"], j["seed"], j["assessor"])]]
        j["methods"] = missing
        j["key"] = (f"{object_label(j['object'])}|{j['placement']}|{j['seed']}|{j['assessor']}|{','.join(missing)}"
                    f"|v{max([RESULTS_VERSION] + [version_of(m) for m in missing])}"
                    + (f"|p{placement_version(j['placement'])}" if placement_version(j["placement"]) != 1 else "")
                    + (f"|{args.motion}" if args.motion != "straight" else ""))
    jobs = [j for j in jobs if j["methods"]]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = results_stem(args.motion)
    runs_path = args.out / f"{stem}_runs.json"
    runs = [r for r in (json.loads(runs_path.read_text()) if runs_path.is_file() else [])
            if _run_motion(r) == args.motion]
    if jobs:
        runs.append({"motion": args.motion, "provenance": prov})
        runs_path.write_text(json.dumps(runs, indent=1))
    run_trials(jobs, run_trial, out_jsonl, workers=args.workers, label="estimation trials", backend=args.backend,
               address=args.address)
    records = [r for r in (current_record(x) for x in load_done(out_jsonl).values()) if r is not None
               and r["assessor"] == args.assessor and _motion(r) == args.motion
               and r["object"] in {object_label(o) for o in objects} and r["placement"] in placements]
    timing_path = args.out / f"{stem}_timing.json"
    if args.timing:
        timing = measure_timing(objects, args.timing, 10_000 + args.seed, args.assessor, motion=args.motion)
        timing_path.write_text(json.dumps({"provenance": prov, "rows": timing}, indent=1))
        timing_prov = prov
    elif timing_path.is_file():  # Table IV of an earlier --timing run
        saved = json.loads(timing_path.read_text())
        timing, timing_prov = saved["rows"], saved["provenance"]
    else:
        timing, timing_prov = None, ""
    md = write_results(records, placements, objects, timing, args.out, args,
                       "\n".join(["Runs that produced these trials (each appends to estimation_trials.jsonl):", ""]
                                 + [_run_text(r).replace("\n", "\n  ") for r in runs])
                       if runs else prov, timing_prov, stem=stem)
    print(md.read_text())


if __name__ == "__main__":
    main()
