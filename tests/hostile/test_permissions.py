"""Every file stp_hub writes honours the umask (no 0600 surprises), like any other tool's output."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.hostile._kit import case, run_cli, tiny_sd
from tests.kit.published import TINY, write_encoder_pth

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(params=[case("umask_022", 0o022, expect="files 0644"), case("umask_027", 0o027, expect="files 0640")])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def _modes(root: Path):
    return {str(p.relative_to(root)): stat.S_IMODE(p.stat().st_mode) for p in root.rglob("*") if p.is_file()}


def _assert_modes(root: Path, umask: int):
    want = 0o666 & ~umask
    modes = _modes(root)
    assert modes, "nothing written"
    bad = {k: oct(v) for k, v in modes.items() if v != want}
    assert not bad, f"want {oct(want)}: {bad}"


def test_save_pretrained_and_convert_honour_the_umask(umask, tmp_path, capsys):
    """config.json, model.safetensors, README.md and the converted cache: 0666 & ~umask."""
    from stp_hub import convert, load_stp, save_pretrained

    src = (
        write_encoder_pth(tmp_path / "src" / "enc.pth", tiny_sd(), num_heads=TINY["num_heads"])
        if (tmp_path / "src").mkdir() is None
        else None
    )
    enc = load_stp(src, stp_cache_dir=tmp_path / "cache")
    save_pretrained(enc, tmp_path / "saved")
    convert(src, tmp_path / "converted", stp_cache_dir=tmp_path / "cache")
    for d in ("saved", "converted", "cache"):
        _assert_modes(tmp_path / d, umask)


def test_extract_outputs_honour_the_umask(umask, tmp_path, tiny_model_dir, capsys):
    """.npy + .npy.json, .safetensors and .pt outputs: 0666 & ~umask."""
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(imgs / "a.png")
    out = tmp_path / "out"
    for suffix in (".npy", ".safetensors", ".pt"):
        rc, _, err = run_cli(
            "stp-hub",
            ["extract", str(imgs), "--model", str(tiny_model_dir), "--out", str(out / f"f{suffix}"), "--quiet"],
            capsys,
        )
        assert rc == 0, err
    _assert_modes(out, umask)


def test_feature_cache_files_honour_the_umask(umask, tmp_path, tiny_enc):
    """FeatureCache shards and manifest: 0666 & ~umask."""
    from stp_hub.adapters import FeatureCache

    np.save(tmp_path / "ep.npy", np.zeros((2, 16, 16, 3), np.uint8))
    FeatureCache(tiny_enc, tmp_path / "fc").build([tmp_path / "ep.npy"], progress=False)
    _assert_modes(tmp_path / "fc", umask)
