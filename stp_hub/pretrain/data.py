"""Frame-pair datasets for STP pre-training and post-pre-training.

STP learns from pairs (current frame, future frame) of one clip. This module holds

* the paper's frame-sampling rule (:class:`FrameSampling`, :func:`sample_pair`),
* the paired augmentation (:class:`PairedTransform`): one RandomResizedCrop box and one
  flip decision, applied to both frames, because a crop or flip that differed between
  the frames would look like motion the model must then "predict",
* a base :class:`PairDataset` that does sampling, augmentation, retries and ImageNet
  normalisation, and four sources that only know how to read frames:
  :class:`VideoFolderDataset`, :class:`FrameFolderDataset`, :class:`EgoClipDataset` and
  :class:`DemoEpisodeDataset`, plus :func:`build_dataset` that picks one from a path.

Determinism: all randomness of item ``i`` in epoch ``e`` comes from generators seeded
with ``(seed, e, i)``, so a sample does not depend on the number of DataLoader workers,
on the order items are drawn in, or on where a run was resumed.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import re
import zipfile
from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Optional, Sequence, Set, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import STPHubError
from ..registry import IMAGENET_MEAN, IMAGENET_STD
from .video import VIDEO_EXTENSIONS, ClipReadError, VideoReaderPool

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
]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]
RNG = Union[np.random.Generator, torch.Generator, None]

#: Image endings :class:`FrameFolderDataset` reads as frames.
IMAGE_EXTENSIONS: Tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
#: Array endings :class:`DemoEpisodeDataset` reads as episodes.
EPISODE_EXTENSIONS: Tuple[str, ...] = (".npy", ".npz")


class DatasetUnreadableError(STPHubError, RuntimeError):
    """Every attempt to read a sample failed: the dataset (not one file) is unreadable."""


# =========================================================================================
# Frame sampling
# =========================================================================================


@dataclass(frozen=True)
class FrameSampling:
    """The paper's rule for choosing (current, future) frame indices in a clip of L frames.

    * long clips (``L > long_clip_min``, 60): ``start ~ U[start_margin, L - end_margin)``
      (``[20, L-30)``), ``future = start + interval``;
    * short clips (``L <= long_clip_min``): ``start ~ U[0, slack + int(alpha L))`` and
      ``future ~ U[int((1 - alpha) L) - slack, L)`` with ``alpha = 0.3``, ``slack = 2``.

    Edge cases the paper leaves open, resolved so every clip with ``L >= 2`` gives a
    valid pair with ``start < future < L``:

    * **future clamp.** In the long rule ``start + interval`` passes the clip end only when
      ``interval > end_margin`` (30; the paper's intervals 4, 8, 16, 24 never do). The
      future index is then clamped to ``L - 1``; the start distribution is kept, so the
      effective interval shrinks for late starts rather than the start being biased.
    * **tiny clips.** For ``L <= 8`` the short rule's ranges overlap (and for ``L = 2`` the
      future range starts at -1), so the start is capped at ``L - 2`` and the future is
      drawn from ``[max(lo, start + 1), L)``: the future frame is always strictly later.

    Note that the short rule ignores ``interval``: a dataset of robot demonstrations of
    <= 60 frames is sampled by the short rule whatever the interval. For post-pre-training
    with an exact interval (the paper uses 4 on MetaWorld, Franka-Kitchen, DMControl and
    Adroit) use :meth:`fixed`.
    """

    interval: int = 16
    long_clip_min: int = 60
    start_margin: int = 20
    end_margin: int = 30
    alpha: float = 0.3
    slack: int = 2

    def __post_init__(self) -> None:
        if int(self.interval) != self.interval or self.interval < 1:
            raise ValueError(f"interval must be a positive integer, got {self.interval!r}.")
        if self.start_margin < 0 or self.end_margin < 0 or self.slack < 0:
            raise ValueError(
                "start_margin, end_margin and slack must be >= 0, got "
                f"{self.start_margin}, {self.end_margin}, {self.slack}."
            )
        if self.long_clip_min < self.start_margin + self.end_margin:
            raise ValueError(
                f"long_clip_min ({self.long_clip_min}) must be >= start_margin + end_margin "
                f"({self.start_margin} + {self.end_margin}); otherwise a clip just above the "
                "threshold has no valid start frame."
            )
        if not 0.0 < self.alpha <= 0.5:
            raise ValueError(f"alpha must be in (0, 0.5], got {self.alpha}.")

    @classmethod
    def fixed(cls, interval: int) -> "FrameSampling":
        """Exact-interval sampling for every clip longer than ``interval`` frames.

        ``start ~ U[0, L - interval)``, ``future = start + interval``; clips of at most
        ``interval`` frames fall back to the short rule. This is what "frame interval 4"
        means for short robot demonstrations, where the paper's short rule would ignore it.
        """
        return cls(interval=interval, long_clip_min=interval, start_margin=0, end_margin=interval)

    def with_interval(self, interval: Optional[int]) -> "FrameSampling":
        """A copy with another interval (``None`` keeps this one)."""
        if interval is None or interval == self.interval:
            return self
        return dataclasses.replace(self, interval=int(interval))

    def is_long(self, length: int) -> bool:
        return length > self.long_clip_min

    def sample(self, length: int, rng: RNG = None) -> Tuple[int, int]:
        """Draw ``(start, future)`` for a clip of ``length`` frames (see the class doc)."""
        L = int(length)
        if L < 2:
            raise ValueError(
                f"a clip of {L} frame(s) cannot give a (current, future) pair; it needs at "
                "least 2 frames. Drop such clips from the dataset."
            )
        if self.is_long(L):
            start = _randint(rng, self.start_margin, L - self.end_margin)
            future = min(start + self.interval, L - 1)
            return start, future
        start_hi = min(self.slack + int(self.alpha * L), L - 1)
        start = _randint(rng, 0, start_hi)
        future_lo = max(int((1.0 - self.alpha) * L) - self.slack, start + 1)
        future = _randint(rng, future_lo, L)
        return start, future


def _randint(rng: RNG, low: int, high: int) -> int:
    """One integer uniform in ``[low, high)`` from a numpy or torch generator."""
    if high <= low:
        raise ValueError(f"empty range [{low}, {high})")
    if rng is None:
        rng = np.random.default_rng()
    if isinstance(rng, torch.Generator):
        return int(torch.randint(low, high, (1,), generator=rng).item())
    return int(rng.integers(low, high))


_DEFAULT_SAMPLING = FrameSampling()


def sample_pair(length: int, interval: Optional[int] = None, rng: RNG = None, *,
                sampling: Optional[FrameSampling] = None) -> Tuple[int, int]:
    """``(start, future)`` frame indices for a clip of ``length`` frames.

    ``interval`` defaults to ``sampling.interval`` (16 with the default
    :class:`FrameSampling`, the paper's pre-training value); pass 4 for post-pre-training on
    robot demonstrations. ``rng`` is a ``numpy.random.Generator`` or ``torch.Generator``
    (a fresh unseeded one when omitted). Raises ``ValueError`` for clips under 2 frames.
    """
    rules = (sampling or _DEFAULT_SAMPLING).with_interval(interval)
    return rules.sample(length, rng)


def check_clip_lengths(lengths: Iterable[int], sampling: Optional[FrameSampling] = None,
                       where: str = "the dataset") -> None:
    """Validate a whole dataset's clip lengths up-front, before hours of training.

    Raises ``ValueError`` when no clip can be sampled (all shorter than 2 frames) or when
    the interval is at least as long as every clip (the future frame would always be
    clamped or drawn by the short rule, so the requested interval is never used). Logs a
    warning when every clip falls under the short rule, which ignores the interval.
    """
    rules = sampling or _DEFAULT_SAMPLING
    lens = np.asarray([int(x) for x in lengths], dtype=np.int64)
    if lens.size == 0:
        raise ValueError(f"{where} has no clips.")
    longest = int(lens.max())
    if longest < 2:
        raise ValueError(
            f"every clip of {where} has fewer than 2 frames (longest has {longest}); a "
            "(current, future) pair needs at least 2."
        )
    if rules.interval >= longest:
        raise ValueError(
            f"the interval {rules.interval} is longer than every clip (longest has {longest} "
            f"frames) in {where}; lower the interval (e.g. interval=4 for robot demos) or "
            "use longer clips."
        )
    if not np.any(lens > rules.long_clip_min):
        logger.warning(
            "every clip of %s has <= %d frames, so the short-clip rule (which ignores the "
            "interval) picks every pair and interval=%d is never used; for an exact interval "
            "use FrameSampling.fixed(%d).",
            where, rules.long_clip_min, rules.interval, rules.interval,
        )
    n_short = int(np.sum(lens < 2))
    if n_short:
        logger.warning("%d clip(s) of %s have fewer than 2 frames and will be skipped.", n_short, where)


# =========================================================================================
# Paired augmentation
# =========================================================================================


def sample_crop_box(height: int, width: int, scale: Tuple[float, float] = (0.8, 1.0),
                    ratio: Tuple[float, float] = (3.0 / 4.0, 4.0 / 3.0),
                    generator: Optional[torch.Generator] = None) -> Tuple[int, int, int, int]:
    """A RandomResizedCrop box ``(top, left, h, w)`` drawn from ``generator``.

    The same algorithm, and the same random stream, as torchvision's
    ``RandomResizedCrop.get_params`` (which only reads the global RNG): a generator seeded
    with ``s`` gives the box ``get_params`` gives after ``torch.manual_seed(s)``.
    """
    area = height * width
    log_ratio = torch.log(torch.tensor(ratio))
    for _ in range(10):
        target_area = area * torch.empty(1).uniform_(scale[0], scale[1], generator=generator).item()
        aspect_ratio = torch.exp(
            torch.empty(1).uniform_(log_ratio[0], log_ratio[1], generator=generator)
        ).item()
        w = int(round(math.sqrt(target_area * aspect_ratio)))
        h = int(round(math.sqrt(target_area / aspect_ratio)))
        if 0 < w <= width and 0 < h <= height:
            i = torch.randint(0, height - h + 1, size=(1,), generator=generator).item()
            j = torch.randint(0, width - w + 1, size=(1,), generator=generator).item()
            return int(i), int(j), h, w
    # Fallback to a central crop, as torchvision does.
    in_ratio = float(width) / float(height)
    if in_ratio < min(ratio):
        w = width
        h = int(round(w / min(ratio)))
    elif in_ratio > max(ratio):
        h = height
        w = int(round(h * max(ratio)))
    else:
        w, h = width, height
    return (height - h) // 2, (width - w) // 2, h, w


class PairedTransform:
    """RandomResizedCrop + horizontal flip with ONE box and ONE flip for both frames.

    ``augment=False`` (evaluation) resizes straight to ``size x size`` (bicubic, no crop, no
    flip), like the authors' loader. Output is float32, normalised with ``mean``/``std``.
    Both frames go through a single ``resized_crop`` call on a (2, 3, H, W) stack, so they
    cannot end up with different boxes.
    """

    def __init__(self, size: int = 224, augment: bool = True,
                 scale: Tuple[float, float] = (0.8, 1.0),
                 ratio: Tuple[float, float] = (3.0 / 4.0, 4.0 / 3.0), hflip_p: float = 0.5,
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        if int(size) < 1:
            raise ValueError(f"size must be a positive number of pixels, got {size}.")
        if not (0 < scale[0] <= scale[1] <= 1.0):
            raise ValueError(f"scale must satisfy 0 < min <= max <= 1, got {scale}.")
        if not (0 < ratio[0] <= ratio[1]):
            raise ValueError(f"ratio must satisfy 0 < min <= max, got {ratio}.")
        if not 0.0 <= hflip_p <= 1.0:
            raise ValueError(f"hflip_p must be a probability, got {hflip_p}.")
        self.size = int(size)
        self.augment = bool(augment)
        self.scale = (float(scale[0]), float(scale[1]))
        self.ratio = (float(ratio[0]), float(ratio[1]))
        self.hflip_p = float(hflip_p)
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)

    def __repr__(self) -> str:
        return (f"PairedTransform(size={self.size}, augment={self.augment}, scale={self.scale}, "
                f"ratio={tuple(round(r, 4) for r in self.ratio)}, hflip_p={self.hflip_p})")

    def geometry(self, height: int, width: int,
                 generator: Optional[torch.Generator] = None) -> Tuple[Tuple[int, int, int, int], bool]:
        """The crop box ``(top, left, h, w)`` and flip decision for one pair."""
        if not self.augment:
            return (0, 0, height, width), False
        box = sample_crop_box(height, width, self.scale, self.ratio, generator)
        flip = bool(torch.rand(1, generator=generator).item() < self.hflip_p)
        return box, flip

    def __call__(self, frames: torch.Tensor,
                 generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """``frames``: uint8 (2, 3, H, W) (current, future). Returns float32 (2, 3, S, S)."""
        from torchvision.transforms import InterpolationMode
        from torchvision.transforms.v2 import functional as F

        if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != torch.uint8:
            raise ValueError(
                f"expected uint8 frames of shape (N, 3, H, W), got {tuple(frames.shape)} "
                f"{frames.dtype}."
            )
        (top, left, h, w), flip = self.geometry(frames.shape[-2], frames.shape[-1], generator)
        out = F.resized_crop(frames, top, left, h, w, [self.size, self.size],
                             interpolation=InterpolationMode.BICUBIC, antialias=True)
        if flip:
            out = F.horizontal_flip(out)
        out = out.to(torch.float32).div_(255.0)
        return out.sub_(self.mean).div_(self.std)


# =========================================================================================
# Base dataset
# =========================================================================================

#: Exceptions that mean "this item cannot be read" (retried) rather than a bug (raised).
_READ_ERRORS: Tuple[type, ...] = (ClipReadError, OSError, ValueError, EOFError, zipfile.BadZipFile)


def _seed_words(*values: int) -> List[int]:
    words = []
    for v in values:
        v = int(v)
        if v < 0:
            raise ValueError(f"seeds, epochs and indices must be >= 0, got {v}.")
        words.append(v)
    return words


class PairDataset(Dataset):
    """Base of the frame-pair sources: sampling, paired augmentation, retries, normalising.

    Subclasses implement ``__len__``, :meth:`clip_length`, :meth:`read_frames` and
    optionally :meth:`describe_item`. Each item is a dict:

    * ``current``, ``future``: float32 (3, S, S), ImageNet-normalised;
    * ``n_failed``: how many unreadable items were skipped to produce this sample;
    * ``index``: the clip actually used (differs from the requested one after a retry);
    * ``frame_indices``: int64 (2,), the (start, future) frame numbers in that clip.

    An item may also be requested as ``dataset[(epoch, i)]``, which overrides
    :meth:`set_epoch` for that call: DataLoader workers started with
    ``persistent_workers=True`` keep their own copy of the dataset and never see a later
    ``set_epoch``, but a sampler that yields ``(epoch, i)`` reaches them.
    """

    def __init__(self, *, size: int = 224, augment: bool = True,
                 interval: Optional[int] = None, sampling: Optional[FrameSampling] = None,
                 scale: Tuple[float, float] = (0.8, 1.0),
                 ratio: Tuple[float, float] = (3.0 / 4.0, 4.0 / 3.0), hflip_p: float = 0.5,
                 seed: int = 0, max_retries: int = 10,
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}.")
        self.sampling = (sampling or _DEFAULT_SAMPLING).with_interval(interval)
        self.transform = PairedTransform(size, augment, scale, ratio, hflip_p, mean, std)
        self.seed = _seed_words(seed)[0]
        self.max_retries = int(max_retries)
        self.epoch = 0
        self._warned: Set[str] = set()

    # -- what a source provides ----------------------------------------------------------
    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def clip_length(self, i: int) -> int:  # pragma: no cover - abstract
        """Number of frames of clip ``i``."""
        raise NotImplementedError

    def read_frames(self, i: int, frame_indices: Sequence[int]) -> List[np.ndarray]:  # pragma: no cover
        """Frames ``frame_indices`` of clip ``i`` as uint8 (H, W, 3) RGB arrays."""
        raise NotImplementedError

    def describe_item(self, i: int) -> str:
        """A human-readable name of clip ``i`` (a path) for warnings and errors."""
        return f"item {i}"

    @property
    def location(self) -> str:
        """Where the dataset lives, for error messages."""
        return getattr(self, "root", type(self).__name__)

    # -- epochs and seeds ----------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose randomness items are drawn with (call before each epoch)."""
        self.epoch = _seed_words(epoch)[0]

    def item_rng(self, i: int, epoch: Optional[int] = None, attempt: int = 0) -> np.random.Generator:
        """The generator of item ``i``'s attempt ``attempt`` in ``epoch``."""
        e = self.epoch if epoch is None else epoch
        return np.random.default_rng(np.random.SeedSequence(_seed_words(self.seed, e, i, attempt)))

    # -- validation ----------------------------------------------------------------------
    def lengths(self) -> List[int]:
        """Every clip's length, 0 for clips that cannot be read (warned once each)."""
        out = []
        for i in range(len(self)):
            try:
                out.append(int(self.clip_length(i)))
            except _READ_ERRORS as exc:
                self._warn_bad(i, exc)
                out.append(0)
        return out

    def validate(self) -> None:
        """Check the whole dataset can be sampled, up-front (see :func:`check_clip_lengths`).

        Raises :class:`DatasetUnreadableError` if no clip can be read at all.
        """
        if len(self) == 0:
            raise DatasetUnreadableError(f"the dataset at {self.location} holds no clips.")
        lens = self.lengths()
        if not any(lens):
            raise DatasetUnreadableError(
                f"none of the {len(lens)} clips of the dataset at {self.location} can be read; "
                "see the warnings above for each file's error."
            )
        check_clip_lengths([x for x in lens if x], self.sampling, where=f"the dataset at {self.location}")

    # -- items ---------------------------------------------------------------------------
    def _warn_bad(self, i: int, exc: BaseException) -> None:
        name = self.describe_item(i)
        if name not in self._warned:
            self._warned.add(name)
            logger.warning("skipping unreadable %s: %s: %s", name, type(exc).__name__, exc)

    def _load(self, i: int, rng: np.random.Generator) -> Tuple[np.ndarray, Tuple[int, int]]:
        length = int(self.clip_length(i))
        start, future = self.sampling.sample(length, rng)
        frames = self.read_frames(i, [start, future])
        if len(frames) != 2:
            raise ClipReadError(f"{self.describe_item(i)}: expected 2 frames, got {len(frames)}.")
        for f in frames:
            if not (isinstance(f, np.ndarray) and f.ndim == 3 and f.shape[2] == 3 and f.dtype == np.uint8):
                desc = f"{f.dtype} {f.shape}" if isinstance(f, np.ndarray) else type(f).__name__
                raise ClipReadError(f"{self.describe_item(i)}: expected uint8 (H, W, 3) RGB frames, got {desc}.")
        if frames[0].shape != frames[1].shape:
            raise ClipReadError(
                f"{self.describe_item(i)}: frames {start} and {future} differ in size "
                f"({frames[0].shape} vs {frames[1].shape})."
            )
        return np.stack(frames), (start, future)

    def __getitem__(self, key: Union[int, Tuple[int, int]]) -> Dict[str, Any]:
        if isinstance(key, tuple):
            epoch, i = int(key[0]), int(key[1])
        else:
            epoch, i = self.epoch, int(key)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"index {i} is out of range for a dataset of {n} clips.")
        i %= n
        tried: List[int] = []
        first_error: Optional[BaseException] = None
        idx = i
        for attempt in range(self.max_retries + 1):
            rng = self.item_rng(i, epoch, attempt)
            if attempt > 0:
                if len(set(tried)) >= n:
                    break
                # Replacement chosen from this attempt's generator, never one that already
                # failed in this call: deterministic, and bounded by the dataset size.
                idx = int(rng.integers(n))
                while idx in tried:
                    idx = int(rng.integers(n))
            try:
                frames, (start, future) = self._load(idx, rng)
            except _READ_ERRORS as exc:
                self._warn_bad(idx, exc)
                if first_error is None:
                    first_error = exc
                tried.append(idx)
                continue
            tgen = torch.Generator().manual_seed(int(rng.integers(2 ** 63 - 1)))
            out = self.transform(torch.from_numpy(frames).permute(0, 3, 1, 2), tgen)
            return {
                "current": out[0],
                "future": out[1],
                "n_failed": len(tried),
                "index": idx,
                "frame_indices": torch.tensor([start, future], dtype=torch.int64),
            }
        assert first_error is not None
        raise DatasetUnreadableError(
            f"all {len(tried)} attempts (the item and {len(tried) - 1} retries) failed: the "
            f"dataset at {self.location} seems unreadable; first error: "
            f"{type(first_error).__name__}: {first_error}"
        ) from first_error


# =========================================================================================
# Sources
# =========================================================================================

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> Tuple[Any, ...]:
    """Sort key that orders ``2.png`` before ``10.png``."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in _DIGITS.split(name))


def _has_ext(name: str, exts: Sequence[str]) -> bool:
    return name.lower().endswith(tuple(exts))


def _walk_files(root: str, exts: Sequence[str]) -> List[str]:
    found = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        dirnames.sort()
        for f in filenames:
            if _has_ext(f, exts) and not f.startswith("."):
                found.append(os.path.join(dirpath, f))
    return sorted(found, key=natural_key)


def _read_image(path: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"))
    except FileNotFoundError as exc:
        raise ClipReadError(f"{path}: frame file is missing.") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ClipReadError(f"{path}: cannot decode image: {exc}") from exc


class VideoFolderDataset(PairDataset):
    """Every video file (``.mp4 .mkv .avi .mov .webm``) under ``root``, recursively, is a clip.

    Frames are addressed exactly with PyAV (see :mod:`stp_hub.pretrain.video`): frame
    counts come from the packet index, not container metadata, and B-frames are handled.
    ``root`` may also be one video file. ``validate=True`` demuxes every file up-front
    (cached, and carried into DataLoader workers); pass ``validate=False`` for very large
    folders. ``max_open`` containers are kept open per worker.
    """

    def __init__(self, root: PathLike, *, extensions: Sequence[str] = VIDEO_EXTENSIONS,
                 max_open: int = 4, decode_threads: int = 1, validate: bool = True,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.root = os.fspath(root)
        if os.path.isfile(self.root):
            self.files = [self.root]
        elif os.path.isdir(self.root):
            self.files = _walk_files(self.root, extensions)
        else:
            raise FileNotFoundError(f"no such video file or folder: {self.root}")
        if not self.files:
            raise FileNotFoundError(
                f"no video files ({' '.join(extensions)}) under {self.root}; point root at the "
                "folder that holds them."
            )
        self.pool = VideoReaderPool(max_open=max_open, decode_threads=decode_threads)
        if validate:
            self.validate()

    def __len__(self) -> int:
        return len(self.files)

    def describe_item(self, i: int) -> str:
        return self.files[i]

    def clip_length(self, i: int) -> int:
        return self.pool.n_frames(self.files[i])

    def read_frames(self, i: int, frame_indices: Sequence[int]) -> List[np.ndarray]:
        return self.pool.read(self.files[i], frame_indices)

    def close(self) -> None:
        """Close the open video containers of this process."""
        self.pool.close()


class FrameFolderDataset(PairDataset):
    """Each leaf directory of image frames under ``root`` is one clip.

    Frames are ordered naturally (``2.png`` before ``10.png``). A leaf directory is one with
    no sub-directories holding images; ``root`` itself counts when it holds frames directly.
    """

    def __init__(self, root: PathLike, *, extensions: Sequence[str] = IMAGE_EXTENSIONS,
                 validate: bool = True, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.root = os.fspath(root)
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"no such frame folder: {self.root}")
        self.clips: List[Tuple[str, List[str]]] = []
        for dirpath, dirnames, filenames in os.walk(self.root, followlinks=True):
            dirnames.sort()
            frames = sorted((f for f in filenames if _has_ext(f, extensions) and not f.startswith(".")),
                            key=natural_key)
            if frames:
                self.clips.append((dirpath, frames))
        self.clips.sort(key=lambda c: natural_key(os.path.relpath(c[0], self.root)))
        clip_dirs = {os.path.normpath(d) for d, _ in self.clips}
        top = os.path.normpath(self.root)
        for d in clip_dirs:
            parent = d
            while parent != top and os.path.dirname(parent) != parent:
                parent = os.path.dirname(parent)
                if parent in clip_dirs:
                    raise ValueError(
                        f"{parent} holds frames and also sub-folders of frames; every clip must "
                        "be a leaf folder. Move its frames into a sub-folder of their own."
                    )
        if not self.clips:
            raise FileNotFoundError(
                f"no image frames ({' '.join(extensions)}) under {self.root}; expected one "
                "sub-folder of frames per clip."
            )
        if validate:
            self.validate()

    def __len__(self) -> int:
        return len(self.clips)

    def describe_item(self, i: int) -> str:
        return self.clips[i][0]

    def clip_length(self, i: int) -> int:
        return len(self.clips[i][1])

    def read_frames(self, i: int, frame_indices: Sequence[int]) -> List[np.ndarray]:
        d, names = self.clips[i]
        return [_read_image(os.path.join(d, names[int(n)])) for n in frame_indices]


class EgoClipDataset(PairDataset):
    """EgoClip frames listed by a CSV manifest.

    Columns: ``video_uid, narration_source, narration_ind, clip_text, length``; frame
    ``k`` of a row lives at ``{root}/{video_uid}/{narration_source}_{narration_ind}_clip/
    {frame_idx}.png`` with ``frame_idx = k + base``. Neither the paper nor the manifest spec
    says whether ``frame_idx`` starts at 0 or 1, so ``frame_index_base=None`` (default)
    detects it per clip from what is on disk (``0.png`` present: 0-based, else ``1.png``:
    1-based) and caches the answer; pass 0 or 1 to skip the check. ``length`` is trusted as
    the number of frames, so no directory is listed. ``root`` defaults to the CSV's folder.
    """

    REQUIRED_COLUMNS = ("video_uid", "narration_source", "narration_ind", "clip_text", "length")

    def __init__(self, manifest_csv: PathLike, root: Optional[PathLike] = None, *,
                 frame_index_base: Optional[int] = None, image_ext: str = ".png",
                 validate: bool = True, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.manifest = os.fspath(manifest_csv)
        self.root = os.fspath(root) if root is not None else os.path.dirname(os.path.abspath(self.manifest))
        if frame_index_base not in (None, 0, 1):
            raise ValueError(f"frame_index_base must be None (detect), 0 or 1, got {frame_index_base!r}.")
        self.frame_index_base = frame_index_base
        self.image_ext = image_ext
        if not os.path.isfile(self.manifest):
            raise FileNotFoundError(f"no such EgoClip manifest: {self.manifest}")
        self.dirs: List[str] = []
        self.texts: List[str] = []
        lengths: List[int] = []
        with open(self.manifest, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [c for c in self.REQUIRED_COLUMNS if c not in header]
            if missing:
                raise ValueError(
                    f"{self.manifest} lacks the column(s) {', '.join(missing)}; an EgoClip "
                    f"manifest needs {', '.join(self.REQUIRED_COLUMNS)} (found: {', '.join(header) or 'none'})."
                )
            reader.fieldnames = header
            for row_no, row in enumerate(reader, start=2):
                try:
                    length = int(float(row["length"]))
                except (TypeError, ValueError):
                    raise ValueError(
                        f"{self.manifest}, line {row_no}: length {row['length']!r} is not a "
                        "number of frames."
                    ) from None
                clip_dir = os.path.join(
                    self.root, row["video_uid"].strip(),
                    f"{row['narration_source'].strip()}_{row['narration_ind'].strip()}_clip",
                )
                self.dirs.append(clip_dir)
                self.texts.append(row["clip_text"])
                lengths.append(length)
        if not self.dirs:
            raise ValueError(f"{self.manifest} lists no clips.")
        self._lengths = np.asarray(lengths, dtype=np.int64)
        self._bases: Dict[int, int] = {}
        if validate:
            check_clip_lengths(self._lengths, self.sampling, where=f"the manifest {self.manifest}")

    def __len__(self) -> int:
        return len(self.dirs)

    def describe_item(self, i: int) -> str:
        return self.dirs[i]

    def clip_length(self, i: int) -> int:
        return int(self._lengths[i])

    def frame_base(self, i: int) -> int:
        """Whether clip ``i``'s frame files start at 0 or 1 (detected once, then cached)."""
        if self.frame_index_base is not None:
            return self.frame_index_base
        base = self._bases.get(i)
        if base is None:
            d = self.dirs[i]
            if os.path.exists(os.path.join(d, f"0{self.image_ext}")):
                base = 0
            elif os.path.exists(os.path.join(d, f"1{self.image_ext}")):
                base = 1
            else:
                raise ClipReadError(
                    f"{d}: neither 0{self.image_ext} nor 1{self.image_ext} exists, so the clip's "
                    "frames are missing (or named differently from {frame_idx}.png)."
                )
            self._bases[i] = base
        return base

    def frame_path(self, i: int, n: int) -> str:
        return os.path.join(self.dirs[i], f"{int(n) + self.frame_base(i)}{self.image_ext}")

    def read_frames(self, i: int, frame_indices: Sequence[int]) -> List[np.ndarray]:
        return [_read_image(self.frame_path(i, n)) for n in frame_indices]


def _npy_header(fh: Any) -> Tuple[Tuple[int, ...], bool, np.dtype, int]:
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape), bool(fortran), np.dtype(dtype), fh.tell()


def _episode_layout(shape: Tuple[int, ...], dtype: np.dtype, path: str) -> bool:
    """Validate an episode's shape; True when it is channels-first (T, 3, H, W)."""
    if dtype.hasobject:
        raise ClipReadError(f"{path}: holds Python objects; episodes must be plain uint8 arrays.")
    if len(shape) != 4 or (shape[-1] != 3 and shape[1] != 3):
        raise ClipReadError(
            f"{path}: expected an episode of shape (T, H, W, 3) (or (T, 3, H, W)), got {shape}."
        )
    if dtype != np.uint8:
        raise ClipReadError(
            f"{path}: expected uint8 frames, got {dtype}; convert with "
            "(x * 255).round().astype(np.uint8) if they are floats in [0, 1]."
        )
    return shape[-1] != 3


class DemoEpisodeDataset(PairDataset):
    """Robot demonstrations, one ``.npy`` / ``.npz`` array of shape (T, H, W, 3) uint8 per file.

    ``paths_or_dir`` is a folder (searched recursively) or a list of files. ``.npy`` files
    are memory-mapped, so only the two sampled frames are read. In ``.npz`` files the array
    is ``key``, or else the only array, or else the one named ``images``/``frames``/``obs``;
    only its header and the two frames are read (whole-array decompression is avoided, but
    a compressed member is still inflated up to the frame). Channels-first (T, 3, H, W)
    arrays are accepted. Pickled objects are never loaded (``allow_pickle=False``).
    """

    DEFAULT_KEYS = ("images", "frames", "obs")

    def __init__(self, paths_or_dir: Union[PathLike, Sequence[PathLike]], *,
                 key: Optional[str] = None, validate: bool = True, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.key = key
        if isinstance(paths_or_dir, (str, os.PathLike)):
            p = os.fspath(paths_or_dir)
            self.root = p
            if os.path.isdir(p):
                self.files = _walk_files(p, EPISODE_EXTENSIONS)
            elif os.path.isfile(p):
                self.files = [p]
            else:
                raise FileNotFoundError(f"no such episode file or folder: {p}")
        else:
            self.files = [os.fspath(x) for x in paths_or_dir]
            self.root = os.path.commonpath(self.files) if self.files else "<empty list>"
            for f in self.files:
                if not _has_ext(f, EPISODE_EXTENSIONS):
                    raise ValueError(f"{f}: episodes must be .npy or .npz files.")
        if not self.files:
            raise FileNotFoundError(f"no .npy or .npz episodes under {self.root}.")
        self._lengths: Dict[int, int] = {}
        if validate:
            self.validate()

    def __len__(self) -> int:
        return len(self.files)

    def describe_item(self, i: int) -> str:
        return self.files[i]

    def _npz_member(self, zf: zipfile.ZipFile, path: str) -> str:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        if self.key is not None:
            if self.key not in names:
                raise ClipReadError(f"{path}: has no array {self.key!r}; it holds {names}.")
            return self.key + ".npy"
        if len(names) == 1:
            return names[0] + ".npy"
        for k in self.DEFAULT_KEYS:
            if k in names:
                return k + ".npy"
        raise ClipReadError(
            f"{path}: holds several arrays {names} and none is named images, frames or obs; "
            "pass key= to say which one holds the frames."
        )

    def _open_npy(self, path: str) -> np.ndarray:
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError as exc:
            raise ClipReadError(f"{path}: episode file is missing.") from exc
        except (ValueError, OSError, EOFError) as exc:
            raise ClipReadError(f"{path}: cannot load as a .npy array: {exc}") from exc
        _episode_layout(arr.shape, arr.dtype, path)
        return arr

    def clip_length(self, i: int) -> int:
        n = self._lengths.get(i)
        if n is None:
            path = self.files[i]
            if path.lower().endswith(".npy"):
                n = int(self._open_npy(path).shape[0])
            else:
                n = self._with_npz(path, lambda fh, shape, fortran, dtype, off: int(shape[0]))
            self._lengths[i] = n
        return n

    def _with_npz(self, path: str, fn: Any) -> Any:
        try:
            with zipfile.ZipFile(path) as zf:
                member = self._npz_member(zf, path)
                with zf.open(member) as fh:
                    shape, fortran, dtype, offset = _npy_header(fh)
                    _episode_layout(shape, dtype, path)
                    return fn(fh, shape, fortran, dtype, offset)
        except FileNotFoundError as exc:
            raise ClipReadError(f"{path}: episode file is missing.") from exc
        except (zipfile.BadZipFile, ValueError, EOFError, KeyError) as exc:
            raise ClipReadError(f"{path}: cannot read as a .npz archive: {exc}") from exc

    def read_frames(self, i: int, frame_indices: Sequence[int]) -> List[np.ndarray]:
        path = self.files[i]
        idx = [int(n) for n in frame_indices]
        if path.lower().endswith(".npy"):
            arr = self._open_npy(path)
            for n in idx:
                if not 0 <= n < arr.shape[0]:
                    raise IndexError(f"{path}: frame {n} out of range for {arr.shape[0]} frames.")
            frames = [np.array(arr[n]) for n in idx]  # copies just these frames off the map
            chw = _episode_layout(arr.shape, arr.dtype, path)
        else:
            def grab(fh: Any, shape: Tuple[int, ...], fortran: bool, dtype: np.dtype,
                     offset: int) -> List[np.ndarray]:
                if fortran:
                    raise ClipReadError(f"{path}: Fortran-ordered arrays are not supported; save with np.ascontiguousarray.")
                per = int(np.prod(shape[1:])) * dtype.itemsize
                got: Dict[int, np.ndarray] = {}
                for n in sorted(set(idx)):  # ascending: a compressed member is read forward once
                    if not 0 <= n < shape[0]:
                        raise IndexError(f"{path}: frame {n} out of range for {shape[0]} frames.")
                    fh.seek(offset + n * per)
                    buf = fh.read(per)
                    if len(buf) != per:
                        raise ClipReadError(f"{path}: truncated at frame {n}.")
                    got[n] = np.frombuffer(buf, dtype=dtype).reshape(shape[1:]).copy()
                return [got[n] for n in idx], _episode_layout(shape, dtype, path)

            frames, chw = self._with_npz(path, grab)
        if chw:
            frames = [np.ascontiguousarray(f.transpose(1, 2, 0)) for f in frames]
        return frames


# =========================================================================================
# Picking a source from a path
# =========================================================================================

_SOURCES = {
    "video": VideoFolderDataset,
    "frames": FrameFolderDataset,
    "egoclip": EgoClipDataset,
    "demos": DemoEpisodeDataset,
}


def _detect_source(path: str) -> str:
    if os.path.isfile(path):
        low = path.lower()
        if low.endswith(".csv"):
            return "egoclip"
        if low.endswith(EPISODE_EXTENSIONS):
            return "demos"
        if low.endswith(VIDEO_EXTENSIONS):
            return "video"
        raise ValueError(
            f"cannot tell what kind of dataset {path} is: a file must be an EgoClip manifest "
            f"(.csv), an episode ({' '.join(EPISODE_EXTENSIONS)}) or a video "
            f"({' '.join(VIDEO_EXTENSIONS)})."
        )
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no such dataset file or folder: {path}")
    n_video = n_episode = n_image = 0
    for _, dirnames, filenames in os.walk(path, followlinks=True):
        for f in filenames:
            if _has_ext(f, VIDEO_EXTENSIONS):
                n_video += 1
            elif _has_ext(f, EPISODE_EXTENSIONS):
                n_episode += 1
            elif _has_ext(f, IMAGE_EXTENSIONS):
                n_image += 1
    kinds = [(k, n) for k, n in (("video", n_video), ("demos", n_episode), ("frames", n_image)) if n]
    if len(kinds) == 1:
        return kinds[0][0]
    if not kinds:
        raise ValueError(
            f"cannot tell what kind of dataset {path} is: it holds no videos "
            f"({' '.join(VIDEO_EXTENSIONS)}), episodes ({' '.join(EPISODE_EXTENSIONS)}) or "
            f"image frames ({' '.join(IMAGE_EXTENSIONS)}). For EgoClip pass the manifest .csv."
        )
    found = ", ".join(f"{n} {k} file(s)" for k, n in kinds)
    raise ValueError(
        f"cannot tell what kind of dataset {path} is: it holds {found}. Say which with "
        f"source='video'|'frames'|'demos' or a prefix such as 'video:{path}'."
    )


def build_dataset(spec: Union[PathLike, Sequence[PathLike]], *, source: Optional[str] = None,
                  **kwargs: Any) -> PairDataset:
    """Build the frame-pair dataset that ``spec`` points at.

    ``spec`` is a path (a folder of videos, a folder of frame folders, an EgoClip ``.csv``
    manifest, a folder of ``.npy``/``.npz`` episodes, or a single such file), optionally
    prefixed with the source kind (``video:``, ``frames:``, ``egoclip:``, ``demos:``), or a
    list of episode files. ``source=`` names the kind explicitly. Other keyword arguments go
    to the dataset (``size``, ``interval``, ``augment``, ``seed``, ``root`` for EgoClip, ...).
    """
    if not isinstance(spec, (str, os.PathLike)):
        if source not in (None, "demos"):
            raise ValueError(f"a list of files can only be a 'demos' source, not {source!r}.")
        return DemoEpisodeDataset(list(spec), **kwargs)
    path = os.fspath(spec)
    head, sep, tail = path.partition(":")
    if sep and head in _SOURCES:
        if source is not None and source != head:
            raise ValueError(f"{path!r} names the source {head!r} but source={source!r} was passed.")
        source, path = head, tail
    kind = source or _detect_source(path)
    if kind not in _SOURCES:
        raise ValueError(f"unknown source {kind!r}; choose one of {', '.join(_SOURCES)}.")
    return _SOURCES[kind](path, **kwargs)
