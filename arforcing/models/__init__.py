"""NWM-compatible CDiT denoiser, its named sizes and checkpoint I/O (see docs/design.md)."""

from arforcing.models.cdit import CDiT, CDiTConfig
from arforcing.models.conditioning import Conditioning
from arforcing.models.registry import CDIT_SIZES, CDiT_models, model_config, size_name

__all__ = ["CDiT", "CDiTConfig", "Conditioning", "CDIT_SIZES", "CDiT_models", "model_config", "size_name"]
