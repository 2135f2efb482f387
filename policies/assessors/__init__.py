"""Ambiguity assessors: map an object-centred 224x224 RGB crop to p_amb in [0, 1]."""

from .base import AmbiguityAssessor, Exemplars
from .embedded import EmbeddedAssessor, EmbeddedConfig
from .polar_cnn import PolarCNNConfig
from .vlm import PromptVariant, VLMAssessor, VLMConfig, VLMError

__all__ = ["AmbiguityAssessor", "Exemplars", "EmbeddedAssessor", "EmbeddedConfig", "PolarCNNConfig", "VLMAssessor",
           "VLMConfig", "VLMError", "PromptVariant"]
