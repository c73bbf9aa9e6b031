"""The behaviour-cloning example runs end to end (smoke mode) and clears its threshold."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "bc_frozen_features.py"


def load_example():
    spec = importlib.util.spec_from_file_location("bc_frozen_features", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_smoke_run_succeeds_above_threshold(tmp_path):
    env = {
        **os.environ,
        "STP_HUB_CACHE": str(tmp_path / "stp_cache"),
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(EXAMPLE.parents[1]), os.environ.get("PYTHONPATH")])),
    }
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), "--smoke", "--threads", "1", "--workdir", str(tmp_path / "w")],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    m = re.search(
        r"RESULT success_rate=([\d.]+) threshold=([\d.]+) untrained_success_rate=([\d.]+) "
        r"proprio_only_success_rate=([\d.]+)",
        proc.stdout,
    )
    assert m, proc.stdout
    rate, threshold, untrained, blind = map(float, m.groups())
    assert threshold == load_example().SUCCESS_THRESHOLD == 0.8
    assert rate >= threshold
    # the task is meaningful: without training, or without the image, the policy fails
    assert untrained <= 0.1 and blind <= 0.3
    assert "plumbing, not the representation" in proc.stdout
    assert (tmp_path / "w" / "features" / "manifest.json").is_file()


def test_smoke_mode_from_the_environment(monkeypatch):
    ex = load_example()
    monkeypatch.setenv("STP_HUB_SMOKE", "1")
    args = ex.parse_args([])
    assert args.smoke and args.baselines
    monkeypatch.setenv("STP_HUB_SMOKE", "0")
    assert not ex.parse_args([]).smoke
