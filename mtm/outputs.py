"""Writing outputs (run folders, JSON, Parquet, figures): checks that an output can be written before any work; the
atomic writers themselves are :mod:`unihumotion.atomic`."""

from __future__ import annotations

import os
from pathlib import Path

from unihumotion.atomic import write_atomic, write_bytes_atomic, write_text_atomic, writing  # noqa: F401 (mtm's outputs)
from unihumotion.errors import UnihumotionError


def check_writable(path: str | Path) -> None:
    """Refuse, before any work, an output whose folder cannot be made or written: the nearest existing ancestor
    must be a folder we may write to (and ``path`` itself, if it exists, no folder)."""
    path = Path(path)
    if path.is_dir():
        raise UnihumotionError("cannot write: it is a folder", path)
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UnihumotionError(f"cannot write: {parent} is not a folder", path)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UnihumotionError(f"cannot write: permission denied in {parent}", path)


def check_writable_folder(path: str | Path) -> None:
    """Like :func:`check_writable`, for an output folder (it may exist, as a folder)."""
    path = Path(path)
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise UnihumotionError("cannot write: permission denied", path)
        return
    if path.exists():
        raise UnihumotionError("cannot write: not a folder", path)
    check_writable(path)


