"""Atomic file writes: a temp file in the same folder, fsync, one rename over the target.

A reader (or a process killed mid-write) sees the old file or the new one, never half of one,
and nothing the user owns is truncated first. Every writer in stp_hub goes through
:func:`atomic_path`; the hidden temp names match :func:`is_temp_file`, so a run that was
killed mid-write can find and remove what it left.
"""

from __future__ import annotations

import os
import re
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, List, Union

PathLike = Union[str, "os.PathLike[str]"]
_TEMP = re.compile(r"^\..+\.tmp(\.[A-Za-z0-9]+)?$")
_WRITER = re.compile(r"^\..+?\.(\d+)(?:\.\d+)?\.tmp(?:\.[A-Za-z0-9]+)?$")  # .NAME.PID[.THREAD].tmp[.EXT]


def is_temp_file(path: PathLike) -> bool:
    """Whether ``path`` is one of the hidden temp files an interrupted write can leave."""
    return bool(_TEMP.match(Path(path).name))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # someone else's process, or a platform that cannot tell: leave its file
    return True


def remove_stale_temp_files(folder: PathLike) -> List[Path]:
    """Delete the temp files in ``folder`` whose writing process is gone (killed mid-write).

    Files of a live process (a concurrent writer) are left alone. Returns what was removed.
    """
    removed: List[Path] = []
    d = Path(folder)
    if not d.is_dir():
        return removed
    for p in d.iterdir():
        m = _WRITER.match(p.name)
        if m and p.is_file() and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            try:
                p.unlink()
                removed.append(p)
            except OSError:  # pragma: no cover - permissions, or a race with another cleaner
                pass
    return removed


def fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: PathLike, *, suffix: str = "", durable_dir: bool = False) -> Iterator[Path]:
    """Yield a temp path next to ``path``; when the block succeeds, fsync it and rename it over ``path``.

    On any error the temp file is removed and ``path`` is untouched. ``suffix`` keeps an
    extension some writers insist on (``".onnx"``); ``durable_dir`` also fsyncs the folder, for
    files a resume depends on.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp{suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        if durable_dir:
            fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
