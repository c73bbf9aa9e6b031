"""The README's Python snippets run as written, against a loopback hub with random weights."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.kit.hubserver import FakeHub, run_hf_client

ROOT = Path(__file__).resolve().parents[2]


def readme_python_blocks() -> list:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_python_snippets():
    assert len(readme_python_blocks()) >= 2


@pytest.mark.slow
def test_readme_python_snippets_run(vitb_files, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    (work / "examples").symlink_to(ROOT / "examples")
    code = "\n\n".join(readme_python_blocks())
    with FakeHub({"yangjiange/STP": {"stp_vitb_encoder.pth": vitb_files["encoder"]}}) as hub:
        proc = run_hf_client(
            code, hub, tmp_path / "hf", cwd=work, timeout=600, extra_env={"STP_HUB_CACHE": str(tmp_path / "stp")}
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "torch.Size([2, 768]) torch.float32" in proc.stdout
    assert "torch.Size([8, 768])" in proc.stdout
