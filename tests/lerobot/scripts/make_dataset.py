"""Write a small, memorisable LeRobotDataset with PushT's feature names (run in the LeRobot venv).

``python make_dataset.py ROOT REPO_ID {image,video} [--episodes N] [--frames T] [--size S]``

Each frame shows a bright square on a dark field; the state is its position in [-1, 1] and the
action is the next position, so a policy that reads the image (or the state) can memorise it.
The names match gym-pusht's (``observation.image`` 96x96, ``observation.state`` 2-D,
``action`` 2-D), so ``lerobot-eval --env.type=pusht`` can run the trained policy.
"""

from __future__ import annotations

import argparse

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def square(pos: np.ndarray, size: int) -> np.ndarray:
    img = np.full((size, size, 3), 20, np.uint8)
    c = ((pos + 1) / 2 * (size - 16)).astype(int)
    img[c[1]:c[1] + 16, c[0]:c[0] + 16] = (230, 200, 40)
    return img


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("repo_id")
    ap.add_argument("storage", choices=["image", "video"])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", type=int, default=96)
    a = ap.parse_args()
    features = {
        "observation.image": {"dtype": a.storage, "shape": (a.size, a.size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    ds = LeRobotDataset.create(repo_id=a.repo_id, root=a.root, fps=10, features=features,
                               use_videos=a.storage == "video")
    for ep in range(a.episodes):
        t = np.linspace(0, 2 * np.pi, a.frames + 1)
        path = np.stack([np.cos(t + ep), np.sin(2 * t + ep) * 0.8], 1).astype(np.float32) * 0.9
        for i in range(a.frames):
            ds.add_frame({"observation.image": square(path[i], a.size), "observation.state": path[i],
                          "action": path[i + 1], "task": "follow the square"})
        ds.save_episode()
    ds.finalize()
    reopened = LeRobotDataset(a.repo_id, root=a.root)
    print(f"dataset {a.repo_id} at {a.root}: {reopened.num_episodes} episodes, {reopened.num_frames} frames, "
          f"{a.storage} storage")


if __name__ == "__main__":
    main()
