"""Fixtures of the LeRobot plugin tests: the plugin's own venv, and subprocesses run in it.

LeRobot >= 0.5 needs Python 3.12 and pins its own torch, so the plugin lives in a separate venv
(``bash plugins/lerobot/setup_venv.sh``). The tests here run under the main pytest and drive that
venv through real subprocesses: ``lerobot-train``, ``lerobot-eval`` and ``python script.py``.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Dict, List, Sequence

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = Path(__file__).resolve().parent / "scripts"
DEFAULT_VENV = REPO / ".venv-lerobot"
SETUP = "bash plugins/lerobot/setup_venv.sh"


class LeRobotVenv:
    """Runs commands of the LeRobot venv with a hermetic environment (offline, own caches)."""

    def __init__(self, root: Path, home: Path) -> None:
        self.root = root
        self.bin = root / "bin"
        self.env: Dict[str, str] = {
            **os.environ,
            "HF_HUB_OFFLINE": "1",
            "HF_DATASETS_OFFLINE": "1",
            "WANDB_MODE": "disabled",
            "HF_HOME": str(home / "hf"),
            "HF_LEROBOT_HOME": str(home / "lerobot"),
            "STP_HUB_CACHE": str(home / "stp_cache"),
            "SDL_VIDEODRIVER": "dummy",
            "PYTHONWARNINGS": "ignore::DeprecationWarning",
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2"),
        }
        self.env.pop("PYTHONPATH", None)

    def run(
        self, args: Sequence[str], *, timeout: float = 300, cwd: Path | None = None, check: bool = True
    ) -> subprocess.CompletedProcess:
        exe, *rest = list(args)
        cmd = [str(self.bin / exe), *map(str, rest)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=self.env, cwd=str(cwd or REPO))
        if check and proc.returncode != 0:
            raise AssertionError(
                f"{' '.join(cmd)} exited {proc.returncode}\n--- stdout (tail)\n{proc.stdout[-4000:]}"
                f"\n--- stderr (tail)\n{proc.stderr[-6000:]}"
            )
        return proc

    def script(self, name: str, *args: object, timeout: float = 300) -> subprocess.CompletedProcess:
        return self.run(["python", SCRIPTS / name, *args], timeout=timeout)


def find_venv() -> Path | None:
    root = Path(os.environ.get("STP_LEROBOT_VENV") or DEFAULT_VENV)
    py = root / "bin" / "python"
    if not py.exists():
        return None
    ok = subprocess.run(
        [str(py), "-c", "import lerobot, lerobot_policy_stp, stp_hub"], capture_output=True, timeout=120
    )
    return root if ok.returncode == 0 else None


@pytest.fixture(scope="session")
def lerobot_venv(tmp_path_factory) -> LeRobotVenv:
    root = find_venv()
    if root is None:
        where = os.environ.get("STP_LEROBOT_VENV") or DEFAULT_VENV
        msg = (
            f"no LeRobot venv with lerobot + lerobot_policy_stp at {where}: build it with `{SETUP}` "
            "(or point STP_LEROBOT_VENV at one)"
        )
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " -- CI=true, so a missing venv is a failure", pytrace=False)
        pytest.skip(msg)
    return LeRobotVenv(root, tmp_path_factory.mktemp("lerobot_home"))


def losses(log: str) -> List[float]:
    """The per-step training losses that ``lerobot-train`` logs (``step:N ... loss:X``)."""
    import re

    return [float(m.group(1)) for m in re.finditer(r"step:\S+ .*? loss:([-+0-9.eE]+|nan|inf)", log)]
