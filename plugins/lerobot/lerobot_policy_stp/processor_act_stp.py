"""Pre/post-processors of ``act_stp``: ACT's, with cameras left in [0, 1] for STP's own normalisation."""

from __future__ import annotations

from typing import Any

from lerobot.policies.act.processor_act import make_act_pre_post_processors

from .configuration_act_stp import ACTSTPConfig
from .stp_features import check_visual_normalization

__all__ = ["make_act_stp_pre_post_processors"]


def make_act_stp_pre_post_processors(config: ACTSTPConfig, dataset_stats: Any = None) -> Any:
    """ACT's pipelines; ``normalization_mapping['VISUAL']`` must be IDENTITY, so the dataset's camera
    stats are never applied and STP sees [0, 1] pixels normalised with its data config."""
    check_visual_normalization(config)
    return make_act_pre_post_processors(config, dataset_stats=dataset_stats)
