"""``ActivePoseDiffusionPolicy``: LeRobot's diffusion policy in translation-relative frames,
executed as the paper's receding-horizon tracker (see the package docstring)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from diffusers.training_utils import EMAModel
from torch import Tensor

from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .configuration_activepose_diffusion import ActivePoseDiffusionConfig


def r6d_to_matrix_torch(r6d: Tensor) -> Tensor:
    """``(..., 6)`` R6D (first two columns) -> ``(..., 3, 3)`` rotation by Gram-Schmidt (as
    :func:`activepose_envs.geometry.r6d_to_matrix`)."""
    a1, a2 = r6d[..., :3], r6d[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / a2p.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], dim=-1)


def matrix_to_r6d_torch(R: Tensor) -> Tensor:
    """``(..., 3, 3)`` rotation -> ``(..., 6)`` R6D ``[c0, c1]``."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


class ActivePoseDiffusionModel(DiffusionModel):
    """:class:`DiffusionModel` whose inputs and outputs are poses relative to the current flange
    (``config.relative_frame``: its position only, or its whole SE(3) frame) or to the part's
    current position in the flange's axes (``"object"``)."""

    config: ActivePoseDiffusionConfig

    def _reference(self, state: Tensor, env_state: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(p_ref (B, 3), R_ref (B, 3, 3))``: the origin of the model's frame (the current flange
        position, or for ``relative_frame="object"`` the part's last observed position, from
        ``env_state``) and the rotation of its axes (the flange's own for ``"flange"`` and
        ``"object"``, else the base frame's)."""
        if self.config.relative_frame == "object":
            if env_state is None:
                raise ValueError("relative_frame='object' needs the environment state (the part's pose)")
            ref = env_state[:, -1, :3]
        else:
            ref = state[:, -1, :3]
        if self.config.relative_frame in ("flange", "object"):
            R = r6d_to_matrix_torch(state[:, -1, 3:9])
        else:
            R = torch.eye(3, dtype=state.dtype, device=state.device).expand(len(state), 3, 3)
        return ref, R

    def _to_ref(self, x: Tensor, ref: Tensor, R: Tensor, action: bool = False) -> Tensor:
        """Poses ``x`` ``(B, T, >=9)`` (xyz + R6D + extras) expressed in the reference frame and scaled
        (``action``: with the action scales)."""
        cfg = self.config
        out = x.clone()
        Rt = R.transpose(-1, -2)[:, None]
        scale = cfg.action_position_scale if action else cfg.translation_scale
        out[..., :3] = (Rt @ (x[..., :3] - ref[:, None])[..., None])[..., 0] / scale
        if cfg.relative_frame in ("flange", "object"):
            out[..., 3:9] = matrix_to_r6d_torch(Rt @ r6d_to_matrix_torch(x[..., 3:9]))
            if action and cfg.action_rotation_scale is not None:
                out[..., 3:9] = (out[..., 3:9] - self._identity_r6d(x)) / cfg.action_rotation_scale
        return out

    @staticmethod
    def _identity_r6d(x: Tensor) -> Tensor:
        return torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=x.dtype, device=x.device)

    def from_model_frame(self, x: Tensor, ref: Tensor, R: Tensor) -> Tensor:
        """Inverse of the action mapping: model-frame poses ``(B, T, 9)`` -> base-frame xyz + R6D."""
        cfg = self.config
        out = x.clone()
        out[..., :3] = (R[:, None] @ (x[..., :3] * cfg.action_position_scale)[..., None])[..., 0] + ref[:, None]
        if cfg.relative_frame in ("flange", "object"):
            r6d = x[..., 3:9]
            if cfg.action_rotation_scale is not None:
                r6d = r6d * cfg.action_rotation_scale + self._identity_r6d(x)
            out[..., 3:9] = matrix_to_r6d_torch(R[:, None] @ r6d_to_matrix_torch(r6d))
        return out

    def to_model_frame(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
        """Express ``batch`` (raw poses, ``(B, n_obs, .)`` histories, optional ``(B, horizon, 9)``
        action) in the model's frame; returns it and the frame's origins ``(B, 3)`` (``p_e^t``, or the part's).

        The frame's own origin (zero in its own frame) is replaced by where it is: the current
        flange position (``"translation"``, ``"flange"``) or the part's (``"object"``) centred on
        ``workspace_center`` and scaled; the current flange's rotation (the identity in its own
        axes) by its absolute R6D."""
        out, ref, _ = self._in_model_frame(batch)
        return out, ref

    def _in_model_frame(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """:meth:`to_model_frame` plus the reference axes ``R_ref`` ``(B, 3, 3)``."""
        cfg = self.config
        state = batch[OBS_STATE]
        ref, R = self._reference(state, batch.get(OBS_ENV_STATE))
        center = torch.as_tensor(cfg.workspace_center, dtype=state.dtype, device=state.device)
        out = dict(batch)
        st = self._to_ref(state, ref, R)
        origin = (ref - center) / cfg.translation_scale
        if cfg.relative_frame != "object":
            st[:, -1, :3] = origin
        st[:, -1, 3:9] = state[:, -1, 3:9]
        out[OBS_STATE] = st
        if OBS_ENV_STATE in batch:
            env = self._to_ref(batch[OBS_ENV_STATE], ref, R)
            if cfg.relative_frame == "object":  # the flange is seen from the part: where the part is
                env[:, -1, :3] = origin
            out[OBS_ENV_STATE] = env
        if ACTION in batch:
            out[ACTION] = self._to_ref(batch[ACTION], ref, R, action=True)
        return out, ref, R

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        return super().compute_loss(self.to_model_frame(batch)[0])

    def sample_future(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                      generator: torch.Generator | None = None) -> Tensor:
        """DDIM-sample the ``K`` future flange poses ``(B, K, 9)`` in the base frame (raw xyz + R6D)."""
        rel, ref, R = self._in_model_frame(batch)
        B, n_obs = rel[OBS_STATE].shape[:2]
        cond = self._prepare_global_conditioning(rel)
        sample = self.conditional_sample(B, global_cond=cond, generator=generator, noise=noise)
        future = sample[:, n_obs - 1:n_obs - 1 + self.config.prediction_horizon]
        return self.from_model_frame(future, ref, R)

    def generate_actions(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The ``k_h`` flange targets of Alg. 2 ``(B, k_h, 9)``: the last ``k_h`` sampled poses,
        time-parameterised from the current flange pose (see ``receding_horizon_targets``); with
        ``config.n_samples > 1`` the tail of the mean of that many sampled horizons."""
        from activepose_envs.geometry import vec9_to_pose
        from policies.tracking.diffusion import receding_horizon_targets

        n = self.config.n_samples
        if n > 1:
            if noise is not None:
                raise ValueError("noise can be given for a single sample per call only (config.n_samples=1)")
            B = batch[OBS_STATE].shape[0]
            rep = {k: (v.repeat_interleave(n, dim=0) if isinstance(v, Tensor) and v.shape[:1] == (B,) else v)
                   for k, v in batch.items()}
            futures = self.sample_future(rep).reshape(B, n, -1, 9)
            mean = futures.mean(dim=1)  # R6D mean, re-orthonormalised (small spread: a good rotation mean)
            future = torch.cat([mean[..., :3], matrix_to_r6d_torch(r6d_to_matrix_torch(mean[..., 3:9]))], dim=-1)
        else:
            future = self.sample_future(batch, noise=noise)
        future = future.detach().cpu().numpy().astype(np.float64)
        current = batch[OBS_STATE][:, -1].detach().cpu().numpy().astype(np.float64)
        targets = [receding_horizon_targets(vec9_to_pose(c), f, self.config.executed_tail)
                   for c, f in zip(current, future)]
        return torch.as_tensor(np.stack(targets), dtype=batch[OBS_STATE].dtype, device=batch[OBS_STATE].device)


class ActivePoseDiffusionPolicy(DiffusionPolicy):
    """LeRobot policy ``activepose_diffusion`` (registered by :mod:`policies.tracking.lerobot_policy`)."""

    config_class = ActivePoseDiffusionConfig
    name = "activepose_diffusion"

    def __init__(self, config: ActivePoseDiffusionConfig, **kwargs):
        super().__init__(config, **kwargs)
        self.diffusion = ActivePoseDiffusionModel(config)
        # diffusers' EMAModel (the one Diffusion Policy uses), created by the first update(): a
        # plain attribute, not a submodule, so it is neither optimised nor in state_dict()
        self._ema: EMAModel | None = None

    @property
    def ema(self) -> EMAModel | None:
        """The moving average of the weights (``None`` before the first training step or with
        ``use_ema=False``)."""
        return self._ema

    def update(self) -> None:
        """Called by ``lerobot-train`` after every optimiser step: updates the weight average."""
        if not self.config.use_ema:
            return
        if self._ema is None:
            self._ema = EMAModel(self.diffusion.parameters(), decay=self.config.ema_max_decay,
                                 use_ema_warmup=True, power=self.config.ema_power)
        self._ema.step(self.diffusion.parameters())

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Saves the averaged weights when there is an average (the raw ones otherwise)."""
        if self._ema is None:
            return super()._save_pretrained(save_directory, state_dict=state_dict)
        if state_dict is not None:
            raise ValueError("a pre-gathered state dict (FSDP) cannot carry the weight average: train with "
                             "--policy.use_ema=false")
        params = list(self.diffusion.parameters())
        self._ema.store(params)
        self._ema.copy_to(params)
        try:
            super()._save_pretrained(save_directory)
        finally:
            self._ema.restore(params)
