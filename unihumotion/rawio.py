"""Reading raw files with one clear error: helpers every converter shares (they never import each other).

Errors name the file and, in a text format, the line (1-based): a byte that does not decode,
a JSON syntax error, a value beyond the schema's plausibility limits (:func:`unihumotion.schema.limits`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError


def line_of_offset(data: bytes, offset: int) -> int:
    """The 1-based line holding byte ``offset`` of ``data``."""
    return data.count(b"\n", 0, max(0, offset)) + 1


def read_text(path: Path, encoding: str = "utf-8") -> str:
    """The whole file as text; unreadable or undecodable files raise FormatError naming the file (and line)."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise FormatError(f"cannot read: {err.strerror or err}", path) from None
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as err:
        raise FormatError(f"not {encoding.upper()} text", path, line_of_offset(data, err.start)) from None


def parse_json(text: str, path: Path, line: int | None = None) -> Any:
    """Parse JSON ``text``: a whole file (``line`` None), or the one line ``line`` of a line-based file.

    Errors name the file and the line: syntax errors, nesting too deep, numbers too long to convert.
    """
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise FormatError(f"malformed JSON ({err.msg})", path, err.lineno if line is None else line) from None
    except RecursionError:
        raise FormatError("JSON nested too deeply", path, line) from None
    except ValueError:  # an integer literal of thousands of digits
        raise FormatError("malformed JSON (a number with too many digits)", path, line) from None


def load_json(path: Path) -> Any:
    """Parse a JSON file; errors name the file and the line."""
    return parse_json(read_text(path), path)


_UNDECODED = re.compile("[\udc80-\udcff]")  # what ``errors="surrogateescape"`` makes of a byte that does not decode


def numbered_lines(path: Path, encoding: str = "utf-8") -> Iterator[tuple[int, str]]:
    """(line number, line) pairs, streamed (universal newlines); an undecodable byte raises FormatError naming
    the line that holds it (a strict decoder would fail on the whole buffered block, at an earlier line)."""
    try:
        with open(path, encoding=encoding, errors="surrogateescape") as fh:
            for lineno, line in enumerate(fh, 1):
                if _UNDECODED.search(line):
                    raise FormatError(f"not {encoding.upper()} text", path, lineno)
                yield lineno, line
    except OSError as err:
        raise FormatError(f"cannot read: {err.strerror or err}", path) from None


def check_int(value: Any, path: Path, line: int | str | None, what: str, lo: int, hi: int) -> int:
    """``value`` as an int when it is an integer (not a bool, not a float) within ``lo..hi``; else FormatError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise FormatError(f"{what} must be an integer in {lo}..{hi}, got {_short(value)}", path, line)
    return int(value)


def check_number(value: Any, path: Path, line: int | str | None, what: str, limit: float) -> float:
    """``value`` as a float when it is a number (not a bool, not a string) that is finite and within ``+-limit``."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    try:
        number = float(value) if ok else float("nan")
    except OverflowError:  # an integer too large for a float
        number = float("inf")
    if not abs(number) <= limit:
        kind = "a number" if ok else f"a number, not {type(value).__name__}"
        raise FormatError(f"{what} must be {kind} within +-{limit:g}, got {_short(value)}", path, line)
    return number


def beyond(values: Any, limit: float, allow_nan: bool = False) -> np.ndarray:
    """Per row (first axis) of numeric ``values``: True where a value is not finite or beyond ``+-limit``.

    With ``allow_nan`` a NaN passes (a format's "missing"); infinities never do.
    """
    v = np.asarray(values, dtype=np.float64)
    bad = (np.isinf(v) | (np.abs(v) > limit)) if allow_nan else ~(np.abs(v) <= limit)
    return bad.reshape(len(v), -1).any(axis=1) if v.ndim else bad.reshape(1)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def check_unique(names: Iterable[str], root: Path, what: str = "sequence name") -> None:
    """Refuse two raw sources that would give the same sequence name."""
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise FormatError(f"two raw sources give the same {what} {n!r}", root)
        seen.add(n)
