"""Open-loop fit of a diffusion tracker to recorded demonstrations.

    python -m benchmarks.tracker_fit --dataset-root data/heldout --repo-id local/heldout
        [--checkpoint policies/tracking/pretrained/diffusion_tracker/pretrained_model ...] [--every 5] [--episodes N]
        [--seed 0] [--out benchmarks/results/tracker_fit.md]
        [--ridge-train-root data/train --ridge-train-repo-id local/train | --ridge-holdout 4]

Closed-loop success (``benchmarks.tracking``) mixes how well the model fits the expert with how
its errors compound. This measures the first: at every ``--every``-th frame ``t`` of each
recorded episode (a LeRobotDataset of ``policies.teleop.record``), the tracker denoises its
``K`` future flange poses from the *recorded* ``H``-frame history, and they are compared with the
recorded actions ``a[t .. t+K-1]`` (the expert's targets; ``a[t]`` is the target reached at
``t+1``). Reported: median and 90th-percentile position error (mm) and rotation error (deg) at
the first and the last predicted pose, next to how far the expert moves over the horizon; and
per task (scenario) how far the model's last pose moves the flange against the expert's target
and its *gain*, the model's displacement projected on the expert's over the expert's length (1:
as far in the same direction; a conditional-mean predictor of an unpredictable target shrinks it).
Use episodes the checkpoint was not trained on (seeds outside its demonstrations') for a
held-out number, and its own demonstrations for the training fit.

``--ridge-train-*`` adds how predictable the targets are from the policy's inputs at all: a
ridge regression from the same ``H``-frame history (every pose in the current flange frame) to
the ``K`` targets, fitted on that dataset (every 2nd frame) and scored like a checkpoint, beside
"hold" (every target = the current flange pose, whose error at ``t+K`` is the expert's motion).
A diffusion sample of a perfectly fitted model is expected at about sqrt(2) x the regression's
error where the targets scatter around a mean. ``--ridge-holdout N`` fits the regression on the
dataset's own episodes except every N-th and scores it on every N-th, per task (scenario): how
predictable one demonstrator's targets are, to compare demonstrators recorded on the same seeds.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from benchmarks.common import provenance, write_markdown


def _load(repo_id: str, root: pathlib.Path) -> dict[str, np.ndarray]:
    """The recorded ``state``, ``env`` (environment state), ``action`` and ``episode`` columns."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    hf = ds.hf_dataset.with_format("numpy")
    return {"fps": float(ds.meta.fps), "state": np.asarray(hf["observation.state"], dtype=np.float64),
            "env": np.asarray(hf["observation.environment_state"], dtype=np.float64),
            "action": np.asarray(hf["action"], dtype=np.float64),
            "episode": np.asarray(hf["episode_index"]), "task_index": np.asarray(hf["task_index"]),
            "tasks": {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}}


def _window_rows(episode: np.ndarray, H: int, K: int, every: int, episodes=None, stride: int = 1):
    """``(history rows (H,), t row, target rows (K,))`` of every ``every``-th window of each episode
    (of the ``episodes`` given, default all) that has ``H`` frames before (``stride`` rows apart: a
    model's ``observation_stride``) and ``K`` targets from ``t``."""
    for e in np.unique(episode) if episodes is None else episodes:
        idx = np.where(episode == e)[0]
        for j in range((H - 1) * stride, len(idx) - K + 1, every):
            yield idx[j - (H - 1) * stride:j + 1:stride], idx[j], idx[j:j + K]


def fit_errors(checkpoint: str, repo_id: str, root: pathlib.Path, every: int = 5,
               episodes: int | None = None, seed: int = 0) -> dict:
    """Open-loop errors of ``checkpoint`` on the dataset (see the module docstring)."""
    import torch

    from activepose_envs.geometry import rotation_log, vec9_to_pose
    from policies.tracking.diffusion import DiffusionTracker, checkpoint_digest

    from activepose_envs.envs.tracking import TrackingConfig

    tracker = DiffusionTracker(checkpoint, seed=seed)
    H, K = tracker.config.history, tracker.config.prediction_horizon
    d = _load(repo_id, root)
    stride = tracker.observation_stride
    if abs(d["fps"] - stride * TrackingConfig.control_hz) > 1e-6:
        raise ValueError(f"{checkpoint} was trained on data at {stride} x the {TrackingConfig.control_hz:g} Hz control "
                         f"rate (observation_stride={stride}); {root} is at {d['fps']:g} fps: evaluate it on data at "
                         f"{stride * TrackingConfig.control_hz:g} fps (python -m policies.teleop.resample --factor {stride})")
    st, es, ac = d["state"], d["env"], d["action"]
    chosen = np.unique(d["episode"])[:episodes]
    rows = []
    t0 = time.perf_counter()
    with torch.no_grad():
        for hist, t, targets in _window_rows(d["episode"], H, K, every * stride, chosen, stride):
            P = vec9_to_pose(tracker.predict_horizon(st[hist], es[hist]))
            T = vec9_to_pose(ac[targets])
            dp = np.linalg.norm(P[:, :3, 3] - T[:, :3, 3], axis=1) * 1e3
            dr = np.degrees([np.linalg.norm(rotation_log(a[:3, :3].T @ b[:3, :3])) for a, b in zip(P, T)])
            cur = vec9_to_pose(st[t])[:3, 3]
            de, dm = T[-1, :3, 3] - cur, P[-1, :3, 3] - cur
            gain = float(dm @ de / max(float(de @ de), 1e-12))
            rows.append((dp[0], dp[-1], dr[0], dr[-1], np.linalg.norm(de) * 1e3, np.linalg.norm(dm) * 1e3, gain,
                         d["task_index"][t]))
    if not rows:
        raise ValueError(f"{root}: no (selected) episode is longer than H + K - 1 = {H + K - 1} frames")
    r = np.asarray(rows)
    med, p90 = np.median(r, axis=0), np.percentile(r, 90, axis=0)
    by_task = {}
    for ti in np.unique(r[:, 7]).astype(int):
        q = r[r[:, 7] == ti]
        by_task[d["tasks"].get(ti, str(ti))] = {"windows": len(q), "expert_motion_mm": float(np.median(q[:, 4])),
                                                "model_motion_mm": float(np.median(q[:, 5])),
                                                "gain": float(np.median(q[:, 6])), "pos_last_mm": float(np.median(q[:, 1]))}
    return {"checkpoint": checkpoint, "digest": checkpoint_digest(checkpoint), "windows": len(r),
            "episodes": len(chosen), "pos_first_mm": med[0], "pos_last_mm": med[1],
            "pos_last_p90_mm": p90[1], "rot_first_deg": med[2], "rot_last_deg": med[3],
            "rot_last_p90_deg": p90[3], "expert_motion_mm": med[4], "model_motion_mm": med[5], "gain": med[6],
            "by_task": by_task, "seconds": time.perf_counter() - t0}


def _windows(root: pathlib.Path, repo_id: str, H: int, K: int,
             every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Features ``(N, 19 H + 12)`` and targets ``(N, K, 9)`` of every ``every``-th window: the ``H``
    flange and part poses (part validity included) and the ``K`` targets in the current flange
    frame, plus the current flange pose (position centred on the plugin's ``workspace_center``,
    R6D) absolutely; and each window's episode index and task."""
    from activepose_envs.geometry import invert, pose_to_vec9, vec9_to_pose
    from policies.tracking.lerobot_policy import ActivePoseDiffusionConfig

    d = _load(repo_id, root)
    st, es = vec9_to_pose(d["state"]), d["env"]
    eo, ac = vec9_to_pose(es[:, :9]), vec9_to_pose(d["action"])
    center = np.r_[ActivePoseDiffusionConfig.workspace_center, np.zeros(6)]
    X, Y, E, T = [], [], [], []
    for hist, t, targets in _window_rows(d["episode"], H, K, every):
        inv = invert(st[t])
        f = [pose_to_vec9(inv @ st[hist]).ravel(), pose_to_vec9(inv @ eo[hist]).ravel(), es[hist, 9],
             pose_to_vec9(st[t]) - center, [1.0]]
        X.append(np.concatenate(f))
        Y.append(pose_to_vec9(inv @ ac[targets]))
        E.append(int(d["episode"][t]))
        T.append(d["tasks"].get(int(d["task_index"][t]), str(int(d["task_index"][t]))))
    if not X:
        raise ValueError(f"{root}: no episode is longer than H + K - 1 = {H + K - 1} frames")
    return np.asarray(X), np.asarray(Y), np.asarray(E), np.asarray(T)


def _ridge(X: np.ndarray, Y: np.ndarray, regularisation: float) -> np.ndarray:
    """Ridge weights from features ``X`` to the targets' positions ``Y[..., :3]`` (flattened)."""
    A = X.T @ X + regularisation * np.eye(X.shape[1])
    return np.linalg.solve(A, X.T @ Y[..., :3].reshape(len(Y), -1))


def _scores(P: np.ndarray, Y: np.ndarray) -> dict:
    d = np.linalg.norm(P - Y[..., :3], axis=-1) * 1e3
    return {"pos_first_mm": float(np.median(d[:, 0])), "pos_last_mm": float(np.median(d[:, -1])),
            "pos_last_p90_mm": float(np.percentile(d[:, -1], 90)), "mse_mm2": float(np.mean(d ** 2))}


def predictability_holdout(data: tuple[str, pathlib.Path], holdout: int = 4, H: int = 5, K: int = 10,
                           every: int = 5, regularisation: float = 1e-2) -> dict:
    """"hold" and a ridge regression (as :func:`predictability`) fitted on the dataset's windows of
    every episode except every ``holdout``-th (episode index % holdout == holdout - 1; all frames)
    and scored on every ``every``-th window of those held out: overall and per task."""
    if holdout < 2:
        raise ValueError(f"holdout={holdout}: hold out every N-th episode with N >= 2")
    X, Y, E, T = _windows(data[1], data[0], H, K, 1)
    test = E % holdout == holdout - 1
    if test.all() or not test.any():
        raise ValueError(f"{data[1]}: {len(np.unique(E))} episode(s): too few to hold out every {holdout}th "
                         f"and fit on the rest (record at least {holdout} episodes)")
    W = _ridge(X[~test], Y[~test], regularisation)
    episodes, first = np.unique(E, return_index=True)  # windows come episode by episode
    position = np.arange(len(E)) - first[np.searchsorted(episodes, E)]
    te = test & (position % every == 0)
    Xte, Yte, Tte = X[te], Y[te], T[te]
    P = (Xte @ W).reshape(len(Xte), K, 3)
    out = {"windows": len(Xte), "train_windows": int((~test).sum()),
           "train_episodes": len(np.unique(E[~test])), "test_episodes": len(np.unique(E[test])),
           "hold": _scores(np.zeros_like(Yte[..., :3]), Yte), "ridge": _scores(P, Yte), "by_task": {}}
    for task in sorted(set(Tte)):
        m = Tte == task
        out["by_task"][task] = {"windows": int(m.sum()), "hold": _scores(np.zeros_like(Yte[m][..., :3]), Yte[m]),
                                "ridge": _scores(P[m], Yte[m])}
    return out


def predictability(train: tuple[str, pathlib.Path], test: tuple[str, pathlib.Path], H: int = 5, K: int = 10,
                   every: int = 10, regularisation: float = 1e-2) -> dict:
    """Position errors (mm) at ``t+1`` and ``t+K`` on ``test`` of "hold" and of a ridge regression
    fitted on ``train`` (``(repo_id, root)`` each); see the module docstring."""
    Xtr, Ytr = _windows(train[1], train[0], H, K, 2)[:2]
    Xte, Yte = _windows(test[1], test[0], H, K, every)[:2]
    W = _ridge(Xtr, Ytr, regularisation)
    out = {"windows": len(Xte), "train_windows": len(Xtr)}
    for name, P in (("hold", np.zeros_like(Yte[..., :3])), ("ridge", (Xte @ W).reshape(len(Xte), K, 3))):
        out[name] = _scores(P, Yte)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset-root", type=pathlib.Path, required=True)
    ap.add_argument("--repo-id", required=True)
    ap.add_argument("--checkpoint", action="append", default=None,
                    help="pretrained_model folder (repeat to compare; default: the shipped one)")
    ap.add_argument("--every", type=int, default=5, help="evaluate every N-th frame (>= 1)")
    ap.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    ap.add_argument("--seed", type=int, default=0, help="the diffusion sampling noise")
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="also write this markdown table (replacing the file)")
    ap.add_argument("--ridge-train-root", type=pathlib.Path, default=None,
                    help="also score a ridge regression fitted on this dataset (how predictable the targets are)")
    ap.add_argument("--ridge-train-repo-id", default=None)
    ap.add_argument("--ridge-holdout", type=int, default=None, metavar="N",
                    help="also score a ridge regression fitted on this dataset's episodes except every N-th, "
                         "on every N-th, per task")
    args = ap.parse_args(argv)
    if (args.ridge_train_root is None) != (args.ridge_train_repo_id is None):
        ap.error("--ridge-train-root and --ridge-train-repo-id go together")
    if args.ridge_holdout is not None and args.ridge_train_root is not None:
        ap.error("--ridge-holdout fits on the dataset itself: leave out --ridge-train-root")
    if args.ridge_holdout is not None and args.ridge_holdout < 2:
        ap.error("--ridge-holdout must be >= 2 (every N-th episode is held out)")
    if args.every < 1:
        ap.error("--every must be >= 1")
    if args.episodes is not None and args.episodes < 1:
        ap.error("--episodes must be >= 1")
    for root in (args.dataset_root, args.ridge_train_root):
        if root is not None and not (root / "meta" / "info.json").is_file():
            ap.error(f"{root} is not a LeRobot dataset (no meta/info.json)")
    from policies.tracking.diffusion import DEFAULT_CHECKPOINT

    checkpoints = args.checkpoint
    if checkpoints is None:  # the shipped one, unless only the regression was asked for
        only_ridge = args.ridge_train_root is not None or args.ridge_holdout is not None
        checkpoints = [] if only_ridge else [str(DEFAULT_CHECKPOINT)]
    results = []
    for ckpt in checkpoints:
        try:
            res = fit_errors(ckpt, args.repo_id, args.dataset_root, args.every, args.episodes, args.seed)
        except (FileNotFoundError, ValueError) as e:
            ap.error(str(e))
        results.append(res)
    lines = [
        "| checkpoint | digest | episodes | windows | pos err t+1 (mm, median) | pos err t+K (median) | (p90) "
        "| rot err t+1 (deg, median) | rot err t+K (median) | (p90) | expert motion over the horizon (mm, median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(f"| `{r['checkpoint']}` | {r['digest']} | {r['episodes']} | {r['windows']} | {r['pos_first_mm']:.1f} "
                     f"| {r['pos_last_mm']:.1f} | {r['pos_last_p90_mm']:.1f} | {r['rot_first_deg']:.2f} "
                     f"| {r['rot_last_deg']:.2f} | {r['rot_last_p90_deg']:.2f} | {r['expert_motion_mm']:.1f} |")
    if args.ridge_train_root is not None:
        pr = predictability((args.ridge_train_repo_id, args.ridge_train_root), (args.repo_id, args.dataset_root),
                            every=args.every)
        for name, label in (("hold", "hold (targets = the current flange pose)"),
                            ("ridge", f"ridge regression fitted on `{args.ridge_train_root}` ({pr['train_windows']} windows)")):
            r = pr[name]
            lines.append(f"| {label} | - | - | {pr['windows']} | {r['pos_first_mm']:.1f} | {r['pos_last_mm']:.1f} "
                         f"| {r['pos_last_p90_mm']:.1f} | - | - | - | - |")
    if args.ridge_holdout is not None:
        try:
            pr = predictability_holdout((args.repo_id, args.dataset_root), args.ridge_holdout, every=args.every)
        except ValueError as e:
            ap.error(str(e))
        lines += ["", f"Ridge regression fitted on {pr['train_episodes']} episodes ({pr['train_windows']} windows), "
                  f"scored on the {pr['test_episodes']} held out (every {args.ridge_holdout}-th episode); position error (mm):",
                  "", "| task | windows | hold t+K (median) | ridge t+1 (median) | ridge t+K (median) | (p90) |",
                  "|---|---|---|---|---|---|"]
        for task, b in [*pr["by_task"].items(), ("all", pr)]:
            lines.append(f"| {task} | {b.get('windows', pr['windows'])} | {b['hold']['pos_last_mm']:.1f} "
                         f"| {b['ridge']['pos_first_mm']:.1f} | {b['ridge']['pos_last_mm']:.1f} "
                         f"| {b['ridge']['pos_last_p90_mm']:.1f} |")
    if results:
        lines += ["", "Flange displacement over the horizon per task (the model's last predicted pose vs the "
                  "expert's target a[t+K-1], both from the flange at t; gain = the model's displacement projected "
                  "on the expert's, / the expert's: 1 = as far in the same direction, medians):", "",
                  "| checkpoint | task | windows | expert (mm) | model (mm) | gain | pos err t+K (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for r in results:
            for task, b in r["by_task"].items():
                lines.append(f"| {r['digest']} | {task} | {b['windows']} | {b['expert_motion_mm']:.1f} "
                             f"| {b['model_motion_mm']:.1f} | {b['gain']:.2f} | {b['pos_last_mm']:.1f} |")
    table = "\n".join(lines)
    print(table)
    if args.out is not None:
        head = provenance("benchmarks.tracker_fit")
        write_markdown(args.out, f"# Open-loop fit of the diffusion tracker\n\n{head}\n- dataset: `{args.dataset_root}` "
                                 f"(`{args.repo_id}`), every {args.every}th frame, sampling seed {args.seed}\n\n{table}\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
