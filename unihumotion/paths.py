"""Path containment: every path that comes from data or arguments stays inside its root.

Names that become path parts (dataset, split, frame setting, window names) follow one pattern,
``NAME_PATTERN``: a letter or digit, then letters, digits, ``_``, ``-`` or ``.``, at most 128 characters.
Relative paths read from a manifest must be relative, free of ``..`` parts, and resolve inside OUT
(symlinks included) before anything is read, written or deleted.
"""

from __future__ import annotations

import os
import re
from pathlib import Path, PurePosixPath

from .errors import UnihumotionError

NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}"
_NAME = re.compile(NAME_PATTERN)


def check_name(name: object, what: str = "name", where: str | Path | None = None) -> str:
    """Return ``name`` when it is a safe path part; otherwise raise the one-line error."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise UnihumotionError(f"invalid {what} {name!r}: use letters, digits, '_', '-' or '.' "
                               f"(starting with a letter or digit, no '..')", where)
    return name


def inside(root: str | Path, rel: str | os.PathLike, what: str = "path", where: str | Path | None = None) -> Path:
    """``root / rel``, refused unless ``rel`` is relative, has no ``..`` part and resolves inside ``root``."""
    text = os.fspath(rel)
    parts = PurePosixPath(text.replace("\\", "/")).parts
    if not text or os.path.isabs(text) or text.startswith(("/", "\\")) or ".." in parts or "\x00" in text:
        raise UnihumotionError(f"{what} {text!r} escapes its root {str(root)!r}", where)
    root = Path(root)
    path = root / text
    base = root.resolve()
    resolved = path.resolve()
    if resolved != base and base not in resolved.parents:
        raise UnihumotionError(f"{what} {text!r} resolves outside {str(root)!r}", where)
    return path
