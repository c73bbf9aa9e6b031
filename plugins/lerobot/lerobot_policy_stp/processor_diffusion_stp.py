"""Pre/post-processors of ``diffusion_stp``: Diffusion's, with cameras left in [0, 1] for STP."""

from __future__ import annotations

from typing import Any

from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

from .configuration_diffusion_stp import DiffusionSTPConfig
from .stp_features import check_visual_normalization

__all__ = ["make_diffusion_stp_pre_post_processors"]


def make_diffusion_stp_pre_post_processors(config: DiffusionSTPConfig, dataset_stats: Any = None) -> Any:
    """Diffusion's pipelines; ``normalization_mapping['VISUAL']`` must be IDENTITY (see act_stp's)."""
    check_visual_normalization(config)
    return make_diffusion_pre_post_processors(config, dataset_stats=dataset_stats)
