"""Frame-pair datasets for STP pre-training and post-pre-training (the names, in one place).

STP learns from pairs (current frame, future frame) of one clip. The pieces live in modules
with one job each; this module re-exports them so ``from stp_hub.pretrain.data import ...``
keeps working:

* :mod:`.sampling`: the paper's frame-sampling rule (:class:`FrameSampling`,
  :func:`sample_pair`, :func:`check_clip_lengths`);
* :mod:`.augment`: the paired augmentation (:func:`sample_crop_box`, :class:`PairedTransform`);
* :mod:`.pairs`: the base :class:`PairDataset` (sampling, augmentation, retries, ImageNet
  normalisation, determinism);
* :mod:`.sources`: :class:`VideoFolderDataset`, :class:`FrameFolderDataset`,
  :class:`EgoClipDataset` and :class:`DemoEpisodeDataset` (the episode contract of
  :mod:`stp_hub.io.episodes`);
* :mod:`.detect`: :func:`build_dataset`, which picks a source from a path.
"""

from __future__ import annotations

from ..io.images import natural_key
from .augment import PairedTransform, sample_crop_box
from .detect import _detect_source, build_dataset
from .pairs import DatasetUnreadableError, PairDataset
from .sampling import FrameSampling, check_clip_lengths, sample_pair
from .sources import (
    EPISODE_EXTENSIONS,
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    DemoEpisodeDataset,
    EgoClipDataset,
    FrameFolderDataset,
    VideoFolderDataset,
)
from .video import ClipReadError

__all__ = [
    "FrameSampling",
    "sample_pair",
    "check_clip_lengths",
    "sample_crop_box",
    "PairedTransform",
    "PairDataset",
    "VideoFolderDataset",
    "FrameFolderDataset",
    "EgoClipDataset",
    "DemoEpisodeDataset",
    "build_dataset",
    "ClipReadError",
    "DatasetUnreadableError",
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "EPISODE_EXTENSIONS",
    "natural_key",
    "_detect_source",
]
