"""Fixtures of the evaluation tier: real MetaWorld, rendered headless (EGL), and a tiny random encoder."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

pytest.importorskip("metaworld", reason='the evaluation tests need the eval extra: pip install -e ".[eval]"')

TASK = "button-press-topdown-v3"
#: Small settings: 64x64 frames without shadows, short episodes.
SIZE = (64, 64)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A random tiny STP encoder in the published layout (32x32 input), as a file load_stp reads."""
    from tests.kit.published import TINY, random_state_dict, write_encoder_pth

    arch = dict(TINY, img=32)
    path = tmp_path_factory.mktemp("tiny") / "tiny_stp.pth"
    write_encoder_pth(path, random_state_dict("encoder", seed=3, **arch))
    return path


@pytest.fixture(scope="session")
def tiny_encoder(tiny_model):
    import stp_hub

    return stp_hub.load_stp(tiny_model)


def make(camera: str = "top_cap2", horizon: int = 150, **kw):
    from stp_hub.evaluation.suites import metaworld

    return metaworld.make_env(TASK, camera=camera, size=SIZE, horizon=horizon, fast_render=True, **kw)
