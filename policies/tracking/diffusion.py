"""The diffusion-policy camera tracker (paper Sec. IV-B, Alg. 2) around LeRobot's diffusion model.

Training is LeRobot's own (``scripts/train_tracker.sh`` runs ``lerobot-train --policy.type=
activepose_diffusion``, the plugin in :mod:`policies.tracking.lerobot_policy`: LeRobot's diffusion
model with every position relative to the current flange); this module executes a trained model
(that plugin's, or a stock LeRobot ``diffusion`` checkpoint in base-frame poses):

* Observation ``O_t``: the last ``H`` frames of ``observation.state`` (``bTe``, the sensing flange
  in the base frame) and ``observation.environment_state`` (``bTo`` from the tracker plus its
  validity), xyz + R6D, exactly the dataset features the model was trained on.
* The model samples a horizon by DDIM denoising. LeRobot's horizon starts at the oldest observed
  frame, so the ``K`` future poses ``bTe^{t+1:t+K}`` are ``horizon[H-1 : H-1+K]`` (the action at
  frame ``t`` is the flange target reached at ``t+1``).
* The paper's execution (Alg. 2, ``DiffusionTrackerConfig.paper()``): unlike LeRobot's
  ``select_action`` (the *first* ``n_action_steps``), keep the *last* ``k_h`` poses
  ``bTe^{t+K-k_h+1:t+K}``, time-parameterise the path from the current ``bTe`` through them over
  ``k_h`` control periods (uniform in a combined translation + rotation arc length), execute it
  step by step (the env's IK servos each target) and then replan.
* The default (``DiffusionTrackerConfig()``): the first predicted poses, at the control instants
  they were predicted for, replanned after 2 of them, two horizons averaged per call; it tracks
  random motion far better than the paper's execution on our simulated Table II (see
  :class:`DiffusionTrackerConfig`).
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activepose_envs.geometry import interpolate_pose, pose_to_vec9, rotation_log, vec9_to_pose

#: The checkpoint shipped with the project (made by scripts/train_tracker.sh).
#: The shipped checkpoint (installed with the package; its README.md and train.log beside it).
DEFAULT_CHECKPOINT = pathlib.Path(__file__).resolve().parent / "pretrained" / "diffusion_tracker" / "pretrained_model"

@functools.lru_cache(maxsize=8)
def _digest_of(weights: pathlib.Path, size: int, mtime_ns: int) -> str:
    return hashlib.sha256(weights.read_bytes()).hexdigest()[:12]


def checkpoint_digest(checkpoint: str | os.PathLike | None = None) -> str:
    """First 12 hex digits of the SHA-256 of a checkpoint's ``model.safetensors`` (default: the
    shipped one): what benchmark trial keys and records name a checkpoint by. Hashed once per
    file version and process. ``FileNotFoundError`` when the weights are missing."""
    weights = pathlib.Path(checkpoint or DEFAULT_CHECKPOINT) / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"no diffusion checkpoint at {weights.parent} (model.safetensors missing)")
    st = weights.stat()
    return _digest_of(weights.resolve(), st.st_size, st.st_mtime_ns)


STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"


@dataclass(frozen=True)
class DiffusionTrackerConfig:
    """Receding-horizon execution of the trained model (``H=5, K=10, k_h=5`` as in the paper).

    **Default vs the paper.** :meth:`paper` is Alg. 2 exactly: one horizon of the checkpoint's 10
    DDIM steps per call, the path through its *last* ``k_h = 5`` poses executed over ``k_h`` control
    periods, then replanned (``execute="tail"``, ``replan_every=None``). The default executes the
    horizon's first predicted poses instead and replans after 2 of them (``execute="prefix"``,
    ``replan_every=2``), with two horizons of 8 DDIM steps averaged per call: on the shipped
    checkpoint's 320 held-out Table II trials (``benchmarks/results/tracking.md``) it keeps the part
    in view in random motion far more often (the tail is 0.5 s of open loop, and the model's
    prediction of how far the part goes in random motion falls short), at one call per 2 control
    steps. Both are rows of that table.

    ``rotation_weight`` (m/rad) weighs rotation against translation in the arc length that
    time-parameterises the executed tail; ``device`` is where the model runs.
    ``n_samples``: horizons denoised per call (one batch), combined before execution --
    1 is the paper's single sample; more trade latency for less sampling jitter (the model's
    spread grows from ~9 mm at the first to ~31 mm at the last predicted pose). ``combine``: how
    they become one: ``"mean"`` (positions, and R6D re-orthonormalised) or ``"medoid"`` (the
    sampled horizon closest to all the others, summed position distance over its poses: one
    consistent sample, an outlier never chosen). ``inference_steps``: DDIM denoising steps per
    call (``None``: the checkpoint's ``num_inference_steps``, 10 for the plugin's default);
    latency grows linearly with it. ``execute``: ``"tail"`` (the paper's Alg. 2: the path through
    the last ``k_h`` poses, so the camera reaches the horizon's last pose after ``k_h`` steps) or
    ``"prefix"`` (Diffusion Policy's and LeRobot's: the first ``k_h`` poses, each at the
    step it was predicted for). ``replan_every``: control steps executed before the next call
    (``None``: all ``k_h``, the paper's ``t <- t + k_h``); a smaller value re-denoises sooner from
    a fresh history and drops the rest of the segment (receding horizon in the MPC sense: more
    calls, a faster reaction to motion the history did not show).

    Timing: a checkpoint trained at the control rate (``observation_stride = 1``) predicts poses one
    control period apart, so the tail reaches ``bTe^{t+K}`` after ``k_h`` steps, ``K - k_h`` steps
    ahead of the demonstrations' timing. One trained on a dataset resampled to ``s`` times the
    control rate (``observation_stride = s``, :mod:`policies.teleop.resample`) predicts them ``1/s``
    period apart: with ``s = K / k_h`` the tail spans exactly the next ``k_h`` periods, and the
    prefix takes every ``s``-th pose (those at the control instants).
    """

    history: int = 5  # H
    prediction_horizon: int = 10  # K
    executed_tail: int = 5  # k_h
    rotation_weight: float = 0.1
    device: str = "cpu"
    n_samples: int = 2
    combine: str = "mean"
    inference_steps: int | None = 8
    execute: str = "prefix"
    replan_every: int | None = 2

    def __post_init__(self) -> None:
        if self.history < 1:
            raise ValueError(f"history H must be >= 1, got {self.history}")
        if not 1 <= self.executed_tail <= self.prediction_horizon:
            raise ValueError(
                f"executed_tail k_h must be in [1, K={self.prediction_horizon}], got {self.executed_tail}")
        if self.rotation_weight < 0:
            raise ValueError(f"rotation_weight must be >= 0, got {self.rotation_weight}")
        if self.n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {self.n_samples}")
        if self.combine not in ("mean", "medoid"):
            raise ValueError(f"combine must be 'mean' or 'medoid', got {self.combine!r}")
        if self.execute not in ("tail", "prefix"):
            raise ValueError(f"execute must be 'tail' (the paper's last k_h poses) or 'prefix' (the first k_h), "
                             f"got {self.execute!r}")
        if self.replan_every is not None and not 1 <= self.replan_every <= self.executed_tail:
            raise ValueError(f"replan_every must be in [1, k_h={self.executed_tail}] (or None for k_h), "
                             f"got {self.replan_every}")
        if self.inference_steps is not None and self.inference_steps < 1:
            raise ValueError(f"inference_steps must be >= 1 (or None for the checkpoint's), got {self.inference_steps}")

    @classmethod
    def paper(cls, **overrides: Any) -> "DiffusionTrackerConfig":
        """The paper's Alg. 2 exactly: one horizon of the checkpoint's DDIM steps per call, the path
        through its last ``k_h`` poses executed over ``k_h`` steps, then replanned
        (``trial_tag == ""``); ``overrides`` set other fields (``device``, ...)."""
        return cls(**{"n_samples": 1, "inference_steps": None, "execute": "tail", "replan_every": None, **overrides})

    @property
    def trial_tag(self) -> str:
        """What a benchmark trial key adds to the checkpoint digest for this execution: ``""`` for
        the paper's (:meth:`paper`: one sample, the checkpoint's DDIM steps, tail of ``k_h = 5``,
        replanned after all of it), else e.g. ``"n2-ddim8-prefix5-replan2"`` (the default);
        ``|`` never occurs in it."""
        parts = []
        if self.n_samples != 1:
            parts.append(f"n{self.n_samples}" + ("-medoid" if self.combine == "medoid" else ""))
        if self.inference_steps is not None:
            parts.append(f"ddim{self.inference_steps}")
        if (self.execute, self.executed_tail) != ("tail", 5):
            parts.append(f"{self.execute}{self.executed_tail}")
        if self.replan_every not in (None, self.executed_tail):
            parts.append(f"replan{self.replan_every}")
        return "-".join(parts)


def tail_segment(horizon: NDArray, executed_tail: int) -> NDArray:
    """The last ``k_h`` poses ``(k_h, 9)`` of a predicted horizon ``(K, 9)`` (Alg. 2, line 7)."""
    horizon = np.asarray(horizon, dtype=float)
    if horizon.ndim != 2 or horizon.shape[1] != 9:
        raise ValueError(f"horizon must have shape (K, 9) (xyz + R6D per pose), got {horizon.shape}")
    if not 1 <= executed_tail <= len(horizon):
        raise ValueError(f"executed_tail must be in [1, {len(horizon)}], got {executed_tail}")
    return horizon[len(horizon) - executed_tail:]


def receding_horizon_targets(T_current: NDArray, horizon: NDArray, executed_tail: int,
                             rotation_weight: float = 0.1) -> NDArray:
    """Flange targets ``(k_h, 9)`` for the next ``k_h`` control steps (Alg. 2, lines 7-8).

    The path runs from ``T_current`` (4x4) through the last ``k_h`` poses of ``horizon``
    (``(K, 9)``, xyz + R6D); it is sampled at ``k_h`` instants equally spaced in arc length
    (translation + ``rotation_weight`` x rotation angle), so the last target is the horizon's
    final pose ``bTe^{t+K}``.
    """
    tail = vec9_to_pose(tail_segment(horizon, executed_tail))
    way = [np.asarray(T_current, dtype=float)] + list(tail)
    seg = np.array([np.linalg.norm(b[:3, 3] - a[:3, 3])
                    + rotation_weight * float(np.linalg.norm(rotation_log(a[:3, :3].T @ b[:3, :3])))
                    for a, b in zip(way[:-1], way[1:])])
    total = float(seg.sum())
    if total < 1e-12:
        return np.stack([pose_to_vec9(way[-1])] * executed_tail)
    cum = np.r_[0.0, np.cumsum(seg)]
    out = []
    for j in range(1, executed_tail + 1):
        s = total * j / executed_tail
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        u = 1.0 if seg[i] < 1e-12 else float(np.clip((s - cum[i]) / seg[i], 0.0, 1.0))
        out.append(pose_to_vec9(interpolate_pose(way[i], way[i + 1], u)))
    return np.stack(out)


def medoid_costs(horizons: NDArray) -> NDArray:
    """``(n,)``: for each of ``n`` sampled horizons ``(n, K, >=3)``, the sum over the other horizons of
    their summed per-pose position distance to it (the medoid has the smallest)."""
    p = np.asarray(horizons, dtype=float)[..., :3]
    d = np.linalg.norm(p[:, None] - p[None, :], axis=-1).sum(axis=-1)  # (n, n)
    return d.sum(axis=1)


class DiffusionTracker:
    """A trained LeRobot diffusion policy executed as the paper's receding-horizon tracker.

    ``DiffusionTracker(checkpoint)`` loads ``<checkpoint>/{config.json, model.safetensors,
    policy_preprocessor.json, ...}`` (a ``pretrained_model`` folder written by ``lerobot-train``).
    Follows the :class:`~policies.tracking.base.TrackingPolicy` protocol:
    ``reset(obs, info)`` then ``act(obs) -> (9,)`` flange target each control step.
    """

    def __init__(self, checkpoint: str | os.PathLike = DEFAULT_CHECKPOINT,
                 config: DiffusionTrackerConfig = DiffusionTrackerConfig(), seed: int | None = 0):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        from . import lerobot_policy  # noqa: F401  (registers the activepose_diffusion policy type)

        path = pathlib.Path(checkpoint)
        if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
            raise FileNotFoundError(
                f"{path} is not a LeRobot pretrained_model folder (config.json + model.safetensors); "
                "train one with scripts/train_tracker.sh or use the shipped policies/tracking/pretrained/diffusion_tracker/pretrained_model")
        self.config = config
        self.checkpoint = path
        policy_type = PreTrainedConfig.from_pretrained(path).type
        if policy_type not in ("activepose_diffusion", "diffusion"):
            raise ValueError(f"{path} holds a {policy_type!r} policy; DiffusionTracker runs 'activepose_diffusion' "
                             "(scripts/train_tracker.sh) or LeRobot's 'diffusion' checkpoints")
        self.policy = get_policy_class(policy_type).from_pretrained(path)
        self.policy.to(config.device)
        self.policy.eval()
        pc = self.policy.config
        if config.inference_steps is not None:
            train_steps = self.policy.diffusion.noise_scheduler.config.num_train_timesteps
            if config.inference_steps > train_steps:
                raise ValueError(f"inference_steps={config.inference_steps} exceeds the checkpoint's "
                                 f"{train_steps} training timesteps")
            self.policy.diffusion.num_inference_steps = config.inference_steps
        H, K = config.history, config.prediction_horizon
        if pc.n_obs_steps != H:
            raise ValueError(f"the checkpoint conditions on n_obs_steps={pc.n_obs_steps} frames, config.history={H}")
        if pc.horizon < H - 1 + K:
            raise ValueError(f"the checkpoint's horizon {pc.horizon} covers {pc.horizon - H + 1} future poses, "
                             f"fewer than K={K}")
        #: dataset frames per control period of the checkpoint's data (1: trained at the control rate)
        self.observation_stride = int(getattr(pc, "observation_stride", 1))
        if config.execute == "prefix" and self.observation_stride * config.executed_tail > K:
            raise ValueError(f"execute='prefix' takes every {self.observation_stride}-th of the K={K} predicted poses "
                             f"(observation_stride={self.observation_stride}): k_h={config.executed_tail} control "
                             f"steps need K >= {self.observation_stride * config.executed_tail}")
        missing = {STATE_KEY, ENV_KEY} - set(pc.input_features)
        if missing or pc.image_features:
            raise ValueError(f"expected a state-only policy on {STATE_KEY} + {ENV_KEY}; inputs are "
                             f"{sorted(pc.input_features)}")
        self.preprocessor, self.postprocessor = make_pre_post_processors(pc, pretrained_path=str(path))
        self._torch = torch
        self._generator = torch.Generator(device=config.device)
        if seed is not None:
            self._generator.manual_seed(seed)
        self._hist: deque = deque(maxlen=H)
        self._queue: deque = deque()
        self.last_horizon: NDArray | None = None
        self.n_calls = 0

    # ------------------------------------------------------------------ model
    def predict_horizon(self, states: NDArray, env_states: NDArray) -> NDArray:
        """Denoise the ``K`` future flange poses ``(K, 9)`` from ``H`` frames of history.

        ``states`` ``(H, 9)``: ``bTe`` history, oldest first; ``env_states`` ``(H, 10)``:
        ``bTo`` + validity history.
        """
        torch = self._torch
        H, K = self.config.history, self.config.prediction_horizon
        states = np.asarray(states, dtype=np.float32)
        env_states = np.asarray(env_states, dtype=np.float32)
        if states.shape != (H, 9) or env_states.shape != (H, 10):
            raise ValueError(f"history must be ({H}, 9) states and ({H}, 10) environment states, got "
                             f"{states.shape} and {env_states.shape}")
        batch = {STATE_KEY: torch.from_numpy(states)[None], ENV_KEY: torch.from_numpy(env_states)[None]}
        batch = self.preprocessor(batch)
        n = self.config.n_samples
        with torch.no_grad():
            model = self.policy.diffusion
            obs = {STATE_KEY: batch[STATE_KEY].expand(n, -1, -1), ENV_KEY: batch[ENV_KEY].expand(n, -1, -1)}
            if hasattr(model, "sample_future"):  # activepose_diffusion: relative frames, inside the model
                future = model.sample_future(obs, generator=self._generator)[:, :K]
            else:  # LeRobot's diffusion: base-frame poses, normalised by the processors
                cond = model._prepare_global_conditioning(obs)
                future = model.conditional_sample(n, global_cond=cond, generator=self._generator)[:, H - 1:H - 1 + K]
            future = self.postprocessor(future)
        self.n_calls += 1
        out = future.cpu().numpy().astype(np.float64)
        if n == 1:
            return out[0]
        if self.config.combine == "medoid":
            return out[int(np.argmin(medoid_costs(out)))]
        mean = out.mean(axis=0)  # R6D mean, re-orthonormalised (small spread: a good rotation mean)
        return pose_to_vec9(vec9_to_pose(mean))

    def seed(self, seed: int) -> None:
        """Re-seed the diffusion sampling noise (reproducible, paired trials)."""
        self._generator.manual_seed(int(seed))

    # --------------------------------------------------------------- protocol
    def reset(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> None:
        """Start an episode: the history is filled with copies of the first frame (as LeRobot does)."""
        self._hist.clear()
        self._queue.clear()
        frame = self._frame(obs)
        for _ in range(self.config.history):
            self._hist.append(frame)
        self.last_horizon = None

    @staticmethod
    def _frame(obs: dict[str, Any]) -> tuple[NDArray, NDArray]:
        try:
            s = np.asarray(obs["agent_pos"], dtype=np.float64)
            e = np.asarray(obs["environment_state"], dtype=np.float64)
        except KeyError as exc:
            raise KeyError(f"a tracking observation needs 'agent_pos' and 'environment_state', missing {exc}") from None
        if s.shape != (9,) or e.shape != (10,):
            raise ValueError(f"agent_pos must be (9,) and environment_state (10,), got {s.shape} and {e.shape}")
        return s, e

    def act(self, obs: dict[str, Any]) -> NDArray[np.float64]:
        """The flange target for this control step; replans every ``replan_every`` (default ``k_h``) steps."""
        if not self._hist:
            raise RuntimeError("DiffusionTracker.reset(obs, info) must be called first")
        frame = self._frame(obs)
        self._hist.append(frame)
        if not self._queue:
            states = np.stack([f[0] for f in self._hist])
            envs = np.stack([f[1] for f in self._hist])
            self.last_horizon = self.predict_horizon(states, envs)
            if self.config.execute == "prefix":
                s = self.observation_stride  # the poses at the next k_h control instants
                targets = self.last_horizon[s - 1::s][:self.config.executed_tail]
            else:
                targets = receding_horizon_targets(vec9_to_pose(frame[0]), self.last_horizon,
                                                   self.config.executed_tail, self.config.rotation_weight)
            self._queue.extend(targets[:self.config.replan_every or self.config.executed_tail])
        return self._queue.popleft()

    # --------------------------------------------------------------- inspection
    def viz_extras(self):
        """For :class:`~activepose_envs.viz.RerunRecorder` (``activepose-inspect``), right after
        :meth:`act`: on a step that denoised a new horizon, ``("horizon", {"predicted": (K, 9),
        "executed": (n, 9)})`` -- the ``K`` predicted flange poses and the targets this call
        executes from them (the ``k_h`` prefix poses or tail targets, the first ``replan_every``
        of them), sensing base frame; nothing on the steps in between (the last horizon stays
        shown). Reads the tracker's state only; its decisions are unchanged."""
        if self.last_horizon is None or getattr(self, "_viz_calls", -1) == self.n_calls:
            return
        self._viz_calls = self.n_calls
        cfg = self.config
        if cfg.execute == "prefix":
            s = self.observation_stride
            targets = self.last_horizon[s - 1::s][:cfg.executed_tail]
        else:  # the path from the flange pose of the call (the newest history frame) through the tail
            targets = receding_horizon_targets(vec9_to_pose(self._hist[-1][0]), self.last_horizon,
                                               cfg.executed_tail, cfg.rotation_weight)
        yield "horizon", {"predicted": np.array(self.last_horizon),
                          "executed": np.array(targets[:cfg.replan_every or cfg.executed_tail])}


__all__ = ["DiffusionTracker", "DiffusionTrackerConfig", "DEFAULT_CHECKPOINT", "checkpoint_digest", "medoid_costs",
           "receding_horizon_targets",
           "tail_segment"]
