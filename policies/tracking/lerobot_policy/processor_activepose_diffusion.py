"""Pre/post-processors of ``activepose_diffusion``: LeRobot's diffusion ones (found by name).

Relative frames and their scaling happen inside the model (they need the whole observation
history), so the pipelines are LeRobot's defaults: device placement and the (IDENTITY by
default) normaliser.
"""

from __future__ import annotations

from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

from .configuration_activepose_diffusion import ActivePoseDiffusionConfig


def make_activepose_diffusion_pre_post_processors(config: ActivePoseDiffusionConfig, dataset_stats=None):
    """The processor pipelines of an ``activepose_diffusion`` policy (LeRobot's diffusion ones)."""
    return make_diffusion_pre_post_processors(config, dataset_stats)
