"""``diffusion_stp``: LeRobot's Diffusion Policy config with an STP encoder instead of a ResNet."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

from .configuration_act_stp import post_init_without_resnet_check
from .stp_features import STPOptions

__all__ = ["DiffusionSTPConfig"]


def _identity_visual() -> Dict[str, NormalizationMode]:
    # Cameras stay in [0, 1]: STP normalises them with its own data config (see STPOptions).
    return {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.MIN_MAX,
        "ACTION": NormalizationMode.MIN_MAX,
    }


@PreTrainedConfig.register_subclass("diffusion_stp")
@dataclass
class DiffusionSTPConfig(DiffusionConfig, STPOptions):
    """Diffusion Policy on STP patch-token maps, one ``SpatialSoftmax`` sized for them.

    LeRobot's image pipeline is kept: camera -> ``resize_shape`` -> ``crop_shape`` -> STP (then
    STP's own ``resize``, ``pool``). The keypoint head is ``SpatialSoftmax((C, h, w))`` with
    ``C = embed_dim`` (768 for ViT-B) and ``(h, w)`` the STP map size; with
    ``use_separate_rgb_encoder_per_camera`` each camera has its own head on the one shared encoder.
    ``crop_shape`` defaults to None (LeRobot's 84x84 is not a multiple of STP's patch size).
    """

    crop_shape: tuple[int, int] | None = None
    vision_backbone: str = "stp"
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = False
    normalization_mapping: Dict[str, NormalizationMode] = field(default_factory=_identity_visual)

    def __post_init__(self) -> None:
        post_init_without_resnet_check(self, DiffusionConfig)
