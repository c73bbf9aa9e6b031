"""swap_act_backbone checks the cameras of a LeRobot ACT config at swap time (no LeRobot needed).

The stand-in has what the swap reads from LeRobot's ``ACT``: ``backbone``, the 1x1
``encoder_img_feat_input_proj`` and ``config.image_features`` (``PolicyFeature``-like objects
whose ``shape`` is ``(C, H, W)``).
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from torch import nn

from stp_hub import STPHubError, load_stp
from stp_hub.adapters.act import swap_act_backbone
from tests.kit.published import TINY, random_state_dict, write_encoder_pth


@pytest.fixture(scope="module")
def tiny_encoder(tmp_path_factory):
    sd = random_state_dict("encoder", seed=5, **TINY)
    return load_stp(write_encoder_pth(tmp_path_factory.mktemp("swap") / "tiny.pth", sd))


def _act(*shapes):
    feats = {f"observation.images.cam{i}": SimpleNamespace(shape=s) for i, s in enumerate(shapes)}
    return SimpleNamespace(
        backbone=nn.Identity(),
        encoder_img_feat_input_proj=nn.Conv2d(512, 32, 1),
        config=SimpleNamespace(image_features=feats),
    )


def test_swap_refuses_a_camera_that_is_not_a_patch_multiple(tiny_encoder):
    model = _act((3, 224, 224), (3, 100, 150))
    with pytest.raises(STPHubError, match=r"'observation.images.cam1' is 100x150.*resize=\(96, 144\)") as e:
        swap_act_backbone(model, tiny_encoder)
    assert isinstance(e.value, ValueError)
    assert isinstance(model.backbone, nn.Identity), "a refused swap must leave the model as it was"


def test_swap_accepts_it_with_resize(tiny_encoder):
    model = _act((3, 224, 224), (3, 100, 150))
    backbone = swap_act_backbone(model, tiny_encoder, resize=(96, 144))
    assert model.backbone is backbone and model.encoder_img_feat_input_proj.in_channels == TINY["embed_dim"]
