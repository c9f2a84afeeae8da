"""Reading raw files with one clear error: helpers every converter shares (they never import each other)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from .errors import FormatError


def read_text(path: Path, encoding: str = "utf-8") -> str:
    """The whole file as text; unreadable or undecodable files raise FormatError naming the file."""
    try:
        return Path(path).read_bytes().decode(encoding)
    except OSError as err:
        raise FormatError(f"cannot read: {err.strerror or err}", path) from None
    except UnicodeDecodeError as err:
        raise FormatError(f"not {encoding.upper()} text (byte {err.start})", path) from None


def load_json(path: Path) -> Any:
    """Parse a JSON file; errors name the file and the line."""
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise FormatError(f"invalid JSON ({err.msg})", path, err.lineno) from None
    except RecursionError:
        raise FormatError("JSON nested too deeply", path) from None


def numbered_lines(path: Path, encoding: str = "utf-8") -> Iterator[tuple[int, str]]:
    """(line number, line) pairs, streamed; an undecodable line raises FormatError naming it."""
    lineno = 0
    try:
        with open(path, encoding=encoding) as fh:
            for lineno, line in enumerate(fh, 1):  # noqa: B007 - read below when decoding fails
                yield lineno, line
    except OSError as err:
        raise FormatError(f"cannot read: {err.strerror or err}", path) from None
    except UnicodeDecodeError:
        raise FormatError(f"not {encoding.upper()} text", path, lineno + 1) from None


def check_unique(names: Iterable[str], root: Path, what: str = "sequence name") -> None:
    """Refuse two raw sources that would give the same sequence name."""
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise FormatError(f"two raw sources give the same {what} {n!r}", root)
        seen.add(n)
