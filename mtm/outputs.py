"""Writing outputs (run folders, JSON, Parquet, figures): an OSError such as a full disk, a read-only target or a
denied permission becomes the project's one-line error naming the path; text files are written atomically."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from unihumotion.errors import UnihumotionError


@contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Turn an OSError raised while writing ``path`` into ``UnihumotionError`` naming it."""
    try:
        yield
    except OSError as e:
        raise UnihumotionError(f"cannot write: {e.strerror or e}", path) from None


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


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, fsync, then os.replace: a failure
    leaves what was at ``path`` untouched, and an OSError becomes the one-line error naming the path."""
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, as for a plain write
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """:func:`write_bytes_atomic` for UTF-8 text."""
    write_bytes_atomic(path, text.encode("utf-8"))
