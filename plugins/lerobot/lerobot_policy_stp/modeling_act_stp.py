"""``ACTSTPPolicy``: LeRobot's ACT with STP feature maps where the ResNet was.

ACT reads ``backbone(img)["feature_map"]`` per camera, adds a 2-D sine position embedding
computed from the map's shape and projects with a 1x1 conv; all of that is kept, only the map
comes from STP. The ACT model is built without its image parts (so no ResNet is constructed and
thrown away) and they are then added for STP's channel count.
"""

from __future__ import annotations

import copy
from typing import Any

from lerobot.configs.types import FeatureType
from lerobot.policies.act.modeling_act import ACT, ACTPolicy, ACTSinusoidalPositionEmbedding2d, ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import nn

from .configuration_act_stp import ACTSTPConfig
from .stp_features import STPCheckpointMixin, STPFeatureMaps, check_cameras, load_policy_encoder

__all__ = ["ACTSTPPolicy", "build_act"]


def build_act(config: ACTSTPConfig, features: STPFeatureMaps) -> ACT:
    """LeRobot's ``ACT`` whose image path starts at ``features`` (no ResNet is built)."""
    no_cameras = copy.copy(config)  # shallow: ACT.__init__ only reads it
    no_cameras.input_features = {k: v for k, v in config.input_features.items() if v.type is not FeatureType.VISUAL}
    model = ACT(no_cameras)
    model.config = config
    model.backbone = features
    model.encoder_img_feat_input_proj = nn.Conv2d(features.num_channels, config.dim_model, kernel_size=1)
    model.encoder_cam_feat_pos_embed = ACTSinusoidalPositionEmbedding2d(config.dim_model // 2)
    return model


class ACTSTPPolicy(STPCheckpointMixin, ACTPolicy):
    """ACT with a (frozen by default) STP encoder; saves and reloads through stp_hub's source and hash."""

    config_class = ACTSTPConfig
    name = "act_stp"

    def __init__(self, config: ACTSTPConfig, **kwargs: Any) -> None:
        PreTrainedPolicy.__init__(self, config)  # not ACTPolicy.__init__: it would build a ResNet
        config.validate_features()
        self.config = config
        encoder = load_policy_encoder(config)
        check_cameras({k: tuple(ft.shape[1:]) for k, ft in config.image_features.items()}, encoder.patch_size, config)
        self.model = build_act(config, STPFeatureMaps(encoder, config, config.device))
        if config.temporal_ensemble_coeff is not None:
            self.temporal_ensembler = ACTTemporalEnsembler(config.temporal_ensemble_coeff, config.chunk_size)
        self.reset()
