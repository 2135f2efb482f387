"""``ActivePoseDiffusionPolicy``: LeRobot's diffusion policy in translation-relative frames,
executed as the paper's receding-horizon tracker (see the package docstring)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .configuration_activepose_diffusion import ActivePoseDiffusionConfig


class ActivePoseDiffusionModel(DiffusionModel):
    """:class:`DiffusionModel` whose inputs and outputs are positions relative to the current flange."""

    config: ActivePoseDiffusionConfig

    def to_model_frame(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
        """Express ``batch`` (raw poses, ``(B, n_obs, .)`` histories, optional ``(B, horizon, 9)``
        action) in the model's frame; returns it and the reference positions ``p_e^t`` ``(B, 3)``."""
        cfg = self.config
        state = batch[OBS_STATE]
        ref = state[:, -1, :3]
        s = cfg.translation_scale
        center = torch.as_tensor(cfg.workspace_center, dtype=state.dtype, device=state.device)
        out = dict(batch)
        st = state.clone()
        st[:, :, :3] = (state[:, :, :3] - ref[:, None]) / s
        st[:, -1, :3] = (ref - center) / s
        out[OBS_STATE] = st
        if OBS_ENV_STATE in batch:
            env = batch[OBS_ENV_STATE].clone()
            env[..., :3] = (env[..., :3] - ref[:, None]) / s
            out[OBS_ENV_STATE] = env
        if ACTION in batch:
            act = batch[ACTION].clone()
            act[..., :3] = (act[..., :3] - ref[:, None]) / s
            out[ACTION] = act
        return out, ref

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        return super().compute_loss(self.to_model_frame(batch)[0])

    def sample_future(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                      generator: torch.Generator | None = None) -> Tensor:
        """DDIM-sample the ``K`` future flange poses ``(B, K, 9)`` in the base frame (raw xyz + R6D)."""
        rel, ref = self.to_model_frame(batch)
        B, n_obs = rel[OBS_STATE].shape[:2]
        cond = self._prepare_global_conditioning(rel)
        sample = self.conditional_sample(B, global_cond=cond, generator=generator, noise=noise)
        future = sample[:, n_obs - 1:n_obs - 1 + self.config.prediction_horizon].clone()
        future[..., :3] = future[..., :3] * self.config.translation_scale + ref[:, None]
        return future

    def generate_actions(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The ``k_h`` flange targets of Alg. 2 ``(B, k_h, 9)``: the last ``k_h`` sampled poses,
        time-parameterised from the current flange pose (see ``receding_horizon_targets``)."""
        from activepose_envs.geometry import vec9_to_pose
        from policies.tracking.diffusion import receding_horizon_targets

        future = self.sample_future(batch, noise=noise).detach().cpu().numpy().astype(np.float64)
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
