"""``DiffusionSTPPolicy``: LeRobot's Diffusion Policy with STP feature maps and a matching SpatialSoftmax.

``DiffusionModel``'s sampling, loss and conditioning are inherited; only its construction
differs: one shared STP encoder (``diffusion.stp``) and per-camera (or one shared) keypoint heads
``SpatialSoftmax((embed_dim, h, w)) -> Linear -> ReLU`` in ``diffusion.rgb_encoder``, where LeRobot
puts its ResNet encoders. Camera images go through LeRobot's ``resize_shape`` / crop first.
"""

from __future__ import annotations

from typing import Any, Tuple

import torch
import torchvision
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalUnet1d,
    DiffusionModel,
    DiffusionPolicy,
    SpatialSoftmax,
    _make_noise_scheduler,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.import_utils import require_package
from torch import Tensor, nn

from .configuration_diffusion_stp import DiffusionSTPConfig
from .stp_features import STPCheckpointMixin, STPFeatureMaps, check_cameras, load_policy_encoder

__all__ = ["DiffusionSTPPolicy", "DiffusionSTPModel", "STPKeypointHead"]


def stp_input_size(config: DiffusionSTPConfig, camera_hw: Tuple[int, int]) -> Tuple[int, int]:
    """What reaches STP from a camera: LeRobot's crop, else its resize, else the camera size."""
    if config.crop_shape is not None:
        return (int(config.crop_shape[0]), int(config.crop_shape[1]))
    if config.resize_shape is not None:
        return (int(config.resize_shape[0]), int(config.resize_shape[1]))
    return camera_hw


class STPKeypointHead(nn.Module):
    """One camera's ``(B, 3, H, W)`` [0, 1] images -> ``(B, 2 * num_kp)`` keypoint features.

    LeRobot's ``DiffusionRgbEncoder`` with the ResNet replaced by the shared STP feature maps
    (held by reference: they are registered once, on the model).
    """

    def __init__(self, config: DiffusionSTPConfig, features: STPFeatureMaps, map_hw: Tuple[int, int]) -> None:
        super().__init__()
        self._features = (features,)  # a tuple: not a submodule, so the encoder is not in this state dict twice
        self.resize = torchvision.transforms.Resize(config.resize_shape) if config.resize_shape is not None else None
        self.do_crop = config.crop_shape is not None
        if self.do_crop:
            self.center_crop = torchvision.transforms.CenterCrop(config.crop_shape)
            self.maybe_random_crop = (
                torchvision.transforms.RandomCrop(config.crop_shape) if config.crop_is_random else self.center_crop
            )
        num_kp = config.spatial_softmax_num_keypoints
        self.pool = SpatialSoftmax((features.num_channels, *map_hw), num_kp=num_kp)
        self.feature_dim = num_kp * 2
        self.out = nn.Linear(num_kp * 2, self.feature_dim)
        self.relu = nn.ReLU()

    def forward(self, x: Tensor) -> Tensor:
        if self.resize is not None:
            x = self.resize(x)
        if self.do_crop:
            x = self.maybe_random_crop(x) if self.training else self.center_crop(x)
        fmap = self._features[0](x)["feature_map"]
        return self.relu(self.out(torch.flatten(self.pool(fmap), start_dim=1)))


class DiffusionSTPModel(DiffusionModel):
    """``DiffusionModel`` built on STP feature maps (no ResNet is constructed)."""

    def __init__(self, config: DiffusionSTPConfig, features: STPFeatureMaps, map_hw: Tuple[int, int]) -> None:
        nn.Module.__init__(self)  # not DiffusionModel.__init__: it builds one ResNet per camera
        self.config = config
        self.rgb_encoder: nn.Module
        num_images = len(config.image_features)
        global_cond_dim = config.robot_state_feature.shape[0]
        if num_images:
            if config.use_separate_rgb_encoder_per_camera:
                heads = [STPKeypointHead(config, features, map_hw) for _ in range(num_images)]
                self.rgb_encoder = nn.ModuleList(heads)
            else:
                heads = [STPKeypointHead(config, features, map_hw)]
                self.rgb_encoder = heads[0]
            global_cond_dim += heads[0].feature_dim * num_images
        if config.env_state_feature:
            global_cond_dim += config.env_state_feature.shape[0]
        self.unet = DiffusionConditionalUnet1d(config, global_cond_dim=global_cond_dim * config.n_obs_steps)
        if config.compile_model:
            self.unet = torch.compile(self.unet, mode=config.compile_mode)
        self.noise_scheduler = _make_noise_scheduler(
            config.noise_scheduler_type,
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type=config.prediction_type,
        )
        self.num_inference_steps = (
            self.noise_scheduler.config.num_train_timesteps
            if config.num_inference_steps is None
            else config.num_inference_steps
        )
        # registered last: LeRobot takes the sampling dtype from the model's first parameter, and a
        # frozen encoder may be bf16
        self.stp = features


class DiffusionSTPPolicy(STPCheckpointMixin, DiffusionPolicy):
    """Diffusion Policy with a (frozen by default) STP encoder; saves and reloads through its source and hash."""

    config_class = DiffusionSTPConfig
    name = "diffusion_stp"

    def __init__(self, config: DiffusionSTPConfig, **kwargs: Any) -> None:
        require_package("diffusers", extra="diffusion")
        PreTrainedPolicy.__init__(self, config)  # not DiffusionPolicy.__init__: it would build ResNets
        config.validate_features()
        self.config = config
        self._queues = None
        encoder = load_policy_encoder(config)
        field = (
            "crop_shape"
            if config.crop_shape is not None
            else ("resize_shape" if config.resize_shape is not None else None)
        )
        map_hw = check_cameras(
            {k: stp_input_size(config, tuple(ft.shape[1:])) for k, ft in config.image_features.items()},
            encoder.patch_size,
            config,
            size_field=field,
        )
        self.diffusion = DiffusionSTPModel(config, STPFeatureMaps(encoder, config, config.device), map_hw)
        self.reset()
