"""Image files: the one extension list, the one reader, the one natural sort and the one finder.

Every part of stp_hub that reads image files from disk (the ``stp-hub`` CLI, the feature
cache's image-folder episodes, the pre-training frame folders) goes through this module, so
"which files are images" and "how an image file becomes RGB pixels" have one answer.
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, List, Sequence, Tuple, Union

from ..errors import STPHubError

if TYPE_CHECKING:  # numpy is imported by read_image only, so the CLI's file finding stays cheap
    import numpy as np

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["IMAGE_EXTENSIONS", "ImageReadError", "ImageInputError", "is_image_file", "open_image",
           "read_image", "natural_key", "image_files", "find_images"]

#: File endings read as images (all decoded by Pillow).
IMAGE_EXTENSIONS: Tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".gif",
                                     ".ppm", ".pgm")

_DIGITS = re.compile(r"(\d+)")


class ImageReadError(STPHubError, ValueError):
    """An image file that is missing or cannot be decoded."""


class ImageInputError(STPHubError, FileNotFoundError):
    """Image inputs (files, folders, globs) that name no image file."""


def is_image_file(name: Union[str, Path]) -> bool:
    """Whether ``name`` ends in one of :data:`IMAGE_EXTENSIONS` (case-insensitive)."""
    return os.fspath(name).lower().endswith(IMAGE_EXTENSIONS)


def open_image(path: PathLike) -> Any:
    """Open an image file as a fully loaded RGB PIL image.

    Raises :class:`ImageReadError` (a ``ValueError``) naming the file for a missing,
    truncated or undecodable file, never Pillow's own error.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            return im.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ImageReadError(f"cannot read image {os.fspath(path)}: {e}") from None


def read_image(path: PathLike) -> "np.ndarray":
    """An image file as a uint8 ``(H, W, 3)`` RGB array (see :func:`open_image`)."""
    import numpy as np

    return np.asarray(open_image(path))


def natural_key(name: str) -> Tuple[Any, ...]:
    """Sort key that orders ``frame2.png`` before ``frame10.png`` (digits compared as numbers)."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in _DIGITS.split(name))


def image_files(folder: PathLike) -> List[Path]:
    """The image files directly inside ``folder`` (hidden files skipped), naturally sorted."""
    d = Path(folder)
    files = [p for p in d.iterdir() if p.is_file() and is_image_file(p.name) and not p.name.startswith(".")]
    return sorted(files, key=lambda p: natural_key(p.name))


def find_images(inputs: Sequence[str]) -> List[Path]:
    """Expand files, directories (recursively) and globs into a de-duplicated list of paths.

    Order: inputs in the order given; within a directory or glob, sorted paths. A file named
    explicitly is kept whatever its ending (the reader reports it if it is not an image).
    Raises :class:`ImageInputError` for an input that names nothing.
    """
    out: List[Path] = []
    seen = set()

    def add(p: Path) -> None:
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            out.append(p)

    for item in inputs:
        p = Path(item).expanduser()
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and is_image_file(q.name))
            if not found:
                raise ImageInputError(f"no images ({', '.join(IMAGE_EXTENSIONS[:4])}, ...) found under {p}")
            for q in found:
                add(q)
        elif p.is_file():
            add(p)
        elif any(c in item for c in "*?["):
            matches = sorted(Path(m) for m in glob.glob(os.path.expanduser(item), recursive=True))
            files = [m for m in matches if m.is_file()]
            if not files:
                raise ImageInputError(f"the pattern {item!r} matches no files")
            for q in files:
                add(q)
        else:
            raise ImageInputError(f"input {item!r} does not exist")
    return out
