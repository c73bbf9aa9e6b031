"""Write the example's small, memorisable LeRobotDataset (run in the LeRobot venv).

``python make_dataset.py ROOT REPO_ID {image,video}``

The dataset is ``examples/lerobot/train_act_stp.py``'s (one builder for both): a square moving
along a curve, state = its position, action = the next position, with gym-pusht's feature names
(``observation.image`` 96x96, ``observation.state`` 2-D, ``action`` 2-D), so ``lerobot-eval
--env.type=pusht`` can run a policy trained on it.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "lerobot" / "train_act_stp.py"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("repo_id")
    ap.add_argument("storage", choices=["image", "video"])
    a = ap.parse_args()
    spec = importlib.util.spec_from_file_location("train_act_stp", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    ds = example.make_dataset(Path(a.root), a.repo_id, video=a.storage == "video")
    print(f"dataset {a.repo_id} at {a.root}: {ds.num_episodes} episodes, {ds.num_frames} frames, {a.storage} storage")


if __name__ == "__main__":
    main()
