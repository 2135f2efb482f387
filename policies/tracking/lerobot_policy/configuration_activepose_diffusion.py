"""Config of the ``activepose_diffusion`` LeRobot policy type (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig


@PreTrainedConfig.register_subclass("activepose_diffusion")
@dataclass
class ActivePoseDiffusionConfig(DiffusionConfig):
    """LeRobot's :class:`DiffusionConfig` with the tracker's frames and execution (paper defaults).

    Attributes (beyond LeRobot's):
        translation_scale: metres per unit of the model's position inputs and outputs. Positions
            relative to the current flange stay within about +-0.5 m over a horizon (the expert
            moves <= 3.5 cm per step), so 0.6 keeps the action horizon inside the diffusion
            sampler's clip range [-1, 1].
        action_translation_scale: metres per unit of the *action* positions (relative to the
            current flange). ``None``: ``translation_scale`` (checkpoints made before it existed).
            Those positions are small (median ~1 cm, 99th percentile ~0.1 m, max ~0.17 m in the
            demonstrations), so at 0.6 m per unit they use ~2 % of the sampler's [-1, 1] range
            and a model error of 0.03 units is 18 mm; 0.15 spreads them over the range, as
            Diffusion Policy's min/max action normalisation does (measured at 0.15 / 0.5 after
            6,000 steps: no better closed loop or open loop than the legacy scaling,
            ``benchmarks/results/tracking.md``; so the default stays legacy).
        action_rotation_scale: with ``relative_frame="flange"``, the action's R6D is given as its
            deviation from the identity divided by this (``None``: 1, R6D as is). The flange turns
            by a few degrees over a horizon, so its R6D differs from the identity's by ~0.05.
        workspace_center: where the current flange position is measured from (sensing-base
            frame, metres; the middle of the demonstrations' flange positions).
        relative_frame: ``"translation"``: positions relative to the current flange position along
            the base axes, rotations absolute R6D; ``"flange"``: whole poses (positions and
            rotations) in the current flange frame, so the model sees the part and its own motion
            as the camera does (the current flange pose itself is given absolutely in both);
            ``"object"``: the flange's axes, centred on the part's last observed position, so the
            targets are where the camera should be *relative to the part* (about the viewing
            distance away, along the viewing direction) rather than a step from where it is: a
            bias in the model then offsets the view instead of accumulating as drift (the part's
            current position is given absolutely, the flange's relative to it). Its action
            positions are ~0.2-0.5 m, so ``action_translation_scale`` must be >= 0.5 m to stay
            inside the sampler's [-1, 1] clip range.
        executed_tail: ``k_h``, how many of the last predicted poses ``select_action`` executes
            (must equal ``n_action_steps``, the length of LeRobot's action queue).
        n_samples: horizons ``select_action`` (``lerobot-eval``) samples per call and averages
            (positions and R6D, re-orthonormalised) before taking the tail. 1: the paper's single
            sample; ``DiffusionTrackerConfig``'s default execution is 2 horizons of 8 DDIM steps
            (``--policy.n_samples=2 --policy.num_inference_steps=8``). Only execution is affected.
        observation_stride: dataset frames between two observed frames. 1: the dataset is at the
            control rate and the ``K`` predicted poses are one control period apart. ``s > 1``: the
            dataset was resampled to ``s`` times the control rate (``policies.teleop.resample
            --factor s``); the ``H`` observed frames stay one control period apart (``s`` frames,
            as the policy sees them at run time) while the horizon's poses are ``1 / s`` period
            apart, so with ``s = K / k_h`` (2 for the paper's K = 10, k_h = 5) the last ``k_h``
            poses span the next ``k_h`` control periods and Alg. 2's tail executes them on time.
        use_ema: keep an exponential moving average of the weights while training (as the
            original Diffusion Policy does; LeRobot's diffusion policy keeps none) and save *it*
            as the checkpoint's weights. Only training is affected: a checkpoint loads and acts
            the same either way (resuming a run starts from the averaged weights).
        ema_power, ema_max_decay: the average's warm-up, ``decay = min(ema_max_decay,
            1 - (1 + step) ** -ema_power)`` (Diffusion Policy's 0.75 and 0.9999: ~0.999 at 10k steps).

    Normalisation: positions are scaled by the model itself (relative positions cannot use the
    dataset's absolute min/max); R6D entries are in [-1, 1] and the validity flag in {0, 1}
    already, so ``normalization_mapping`` defaults to IDENTITY for STATE, ENV and ACTION.
    Defaults: ``H = n_obs_steps = 5``; ``horizon = 14 = (H - 1) + K`` with ``K = 10`` future
    poses (LeRobot's horizon starts at the oldest observed frame; the one-level U-Net
    ``down_dims=(128,)`` needs a horizon divisible by 2); ``k_h = 5``; DDIM, 10 inference steps
    of 100 training steps; epsilon prediction (Eq. 5).
    """

    n_obs_steps: int = 5
    horizon: int = 14
    n_action_steps: int = 5
    drop_n_last_frames: int = 5
    down_dims: tuple[int, ...] = (128,)
    diffusion_step_embed_dim: int = 64
    noise_scheduler_type: str = "DDIM"
    num_train_timesteps: int = 100
    num_inference_steps: int | None = 10
    prediction_type: str = "epsilon"
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    translation_scale: float = 0.6
    action_translation_scale: float | None = None
    action_rotation_scale: float | None = None
    workspace_center: tuple[float, float, float] = (0.35, -0.18, 0.48)
    executed_tail: int = 5
    n_samples: int = 1
    relative_frame: str = "translation"
    observation_stride: int = 1
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.translation_scale <= 0:
            raise ValueError(f"translation_scale must be > 0 metres, got {self.translation_scale}")
        for name in ("action_translation_scale", "action_rotation_scale"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be > 0 (or None for the legacy scaling), got {v}")
        if self.action_rotation_scale is not None and self.relative_frame == "translation":
            raise ValueError("action_rotation_scale scales the action's rotation relative to the current flange: "
                             "it needs relative_frame='flange' or 'object'")
        if self.relative_frame not in ("translation", "flange", "object"):
            raise ValueError(f"relative_frame must be 'translation' (positions relative to the current flange, "
                             f"base-frame axes, absolute R6D), 'flange' (whole poses in the current flange "
                             f"frame) or 'object' (the flange's axes at the part's position), got {self.relative_frame!r}")
        if self.relative_frame == "object" and self.action_position_scale < 0.5:
            raise ValueError(f"relative_frame='object' puts the action positions ~0.2-0.5 m from the part: "
                             f"action_translation_scale must be >= 0.5 m (the sampler clips to [-1, 1]), "
                             f"got {self.action_position_scale}")
        if not 0.0 < self.ema_power <= 1.0 or not 0.0 <= self.ema_max_decay < 1.0:
            raise ValueError(f"EMA warm-up needs 0 < ema_power <= 1 and 0 <= ema_max_decay < 1, got "
                             f"ema_power={self.ema_power}, ema_max_decay={self.ema_max_decay}")
        if not isinstance(self.observation_stride, int) or self.observation_stride < 1:
            raise ValueError(f"observation_stride must be an integer >= 1 (dataset frames per control period), "
                             f"got {self.observation_stride!r}")
        if len(self.workspace_center) != 3:
            raise ValueError(f"workspace_center must be (x, y, z) in metres, got {self.workspace_center}")
        K = self.prediction_horizon
        if K < 1:
            raise ValueError(f"horizon {self.horizon} must exceed n_obs_steps - 1 = {self.n_obs_steps - 1}")
        if not isinstance(self.n_samples, int) or self.n_samples < 1:
            raise ValueError(f"n_samples must be an integer >= 1 (horizons averaged per call), got {self.n_samples!r}")
        if not 1 <= self.executed_tail <= K:
            raise ValueError(f"executed_tail (k_h) must be in [1, K={K}], got {self.executed_tail}")
        if self.n_action_steps != self.executed_tail:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must equal executed_tail k_h "
                             f"({self.executed_tail}): select_action queues the k_h executed targets")

    @property
    def observation_delta_indices(self) -> list:
        """The ``H`` observed frames, ``observation_stride`` dataset frames apart, ending at the current one."""
        s = self.observation_stride
        return list(range((1 - self.n_obs_steps) * s, 1, s))

    @property
    def action_position_scale(self) -> float:
        """Metres per unit of the action positions (``action_translation_scale`` or the legacy one)."""
        return self.translation_scale if self.action_translation_scale is None else self.action_translation_scale

    @property
    def prediction_horizon(self) -> int:
        """``K``: the future poses of a sampled horizon (``horizon - (n_obs_steps - 1)``)."""
        return self.horizon - self.n_obs_steps + 1
