"""The post-pre-training example runs end to end (generated demos, offline) and its loss goes down."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "post_pretrain_on_demos.py"


@pytest.mark.slow
def test_post_pretrain_example_smoke(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}  # the smoke run must need no network
    res = subprocess.run(
        [sys.executable, str(EXAMPLE), "--smoke", "--out", str(tmp_path / "work")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 40
    # Measured: 2.45 -> 0.69 (mean of the first / last 3 steps); a working loop more than halves it.
    assert summary["final_loss"] < 0.5 * summary["initial_loss"], summary
    assert summary["features_shape"] == [8, 64] and summary["features_finite"]
    enc_dir = Path(summary["encoder_dir"])
    assert (enc_dir / "model.safetensors").is_file() and (enc_dir / "config.json").is_file()
    assert (Path(summary["run_dir"]) / "last.pth").is_file()
