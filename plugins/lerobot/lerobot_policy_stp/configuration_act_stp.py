"""``act_stp``: LeRobot's ACT config with an STP encoder instead of a ResNet."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.policies.act.configuration_act import ACTConfig

from .stp_features import STPOptions, check_visual_normalization

__all__ = ["ACTSTPConfig"]


def _identity_visual() -> Dict[str, NormalizationMode]:
    # Cameras stay in [0, 1]: STP normalises them with its own data config (see STPOptions).
    return {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    }


def post_init_without_resnet_check(cfg: Any, parent: Any) -> None:
    """Run ``parent.__post_init__`` (device, AMP and its own checks) minus "backbone must be a ResNet"."""
    name, cfg.vision_backbone = cfg.vision_backbone, "resnet18"
    try:
        parent.__post_init__(cfg)
    finally:
        cfg.vision_backbone = name
    check_visual_normalization(cfg)


@PreTrainedConfig.register_subclass("act_stp")
@dataclass
class ACTSTPConfig(ACTConfig, STPOptions):
    """ACT on STP patch-token maps.

    The STP fields are :class:`~lerobot_policy_stp.stp_features.STPOptions`. ``pool=2`` gives
    ResNet-18's stride 32 (a 224x224 camera gives 7x7 = 49 tokens, as ResNet does). The ResNet
    fields of ACT (``vision_backbone``, ``pretrained_backbone_weights``,
    ``replace_final_stride_with_dilation``) are unused; no ResNet is built.
    """

    pool: int = 2
    vision_backbone: str = "stp"
    pretrained_backbone_weights: str | None = None
    normalization_mapping: Dict[str, NormalizationMode] = field(default_factory=_identity_visual)

    def __post_init__(self) -> None:
        post_init_without_resnet_check(self, ACTConfig)
