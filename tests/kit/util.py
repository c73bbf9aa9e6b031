"""Small helpers shared by the pre-training tests."""

from __future__ import annotations

from pathlib import Path


def write_demo_episodes(root: Path, n: int = 12, *, frames: int = 24, size: int = 64, seed: int = 0) -> Path:
    """``n`` generated moving-shape episodes ``ep00.npy ...`` of ``(frames, size, size, 3)`` uint8."""
    import numpy as np

    from stp_hub.pretrain.synthetic import make_moving_shapes_episode

    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        np.save(root / f"ep{i:02d}.npy", make_moving_shapes_episode(frames, size, size, seed=seed + i))
    return root
