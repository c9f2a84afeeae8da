"""Reading raw files with one clear error: helpers every converter shares (they never import each other).

Errors name the file and, in a text format, the line (1-based): a byte that does not decode,
a JSON syntax error, a value beyond the schema's plausibility limits (:func:`unihumotion.schema.limits`).

Every text file may be gzip-compressed (``walking_1.txt.gz``): :func:`read_bytes`, :func:`read_text`,
:func:`numbered_lines` and :func:`load_json` decompress it, and line numbers are those of the decompressed text.
Converters list raw files with :func:`raw_files` and name sequences with :func:`raw_stem` / :func:`raw_name`, so
``S1/walking_1.txt.gz`` is the sequence ``S1/walking_1``, exactly as ``S1/walking_1.txt``.
"""

from __future__ import annotations

import gzip
import io
import json
import re
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError


def line_of_offset(data: bytes, offset: int) -> int:
    """The 1-based line holding byte ``offset`` of ``data``."""
    return data.count(b"\n", 0, max(0, offset)) + 1


GZIP_SUFFIX = ".gz"


def is_gzip(path: str | Path) -> bool:
    """True for a file named ``*.gz`` (read decompressed by this module's readers)."""
    name = Path(path).name
    return name.endswith(GZIP_SUFFIX) and len(name) > len(GZIP_SUFFIX)


def raw_name(path: str | Path) -> str:
    """A raw file's name without its ``.gz``: ``walking_1.txt.gz`` and ``walking_1.txt`` give ``walking_1.txt``."""
    name = Path(path).name
    return name[: -len(GZIP_SUFFIX)] if is_gzip(path) else name


def raw_stem(path: str | Path) -> str:
    """The stem of :func:`raw_name` (``walking_1``): what names a sequence, compressed or not."""
    return Path(raw_name(path)).stem


def raw_suffix(path: str | Path) -> str:
    """The suffix of :func:`raw_name` (``.txt`` for ``walking_1.txt.gz``), for format checks."""
    return Path(raw_name(path)).suffix


def plain_path(path: str | Path) -> Path:
    """``path`` with its ``.gz`` removed (the file it would be uncompressed)."""
    return Path(path).with_name(raw_name(path))


def raw_files(folder: Path, pattern: str, recursive: bool = False) -> list[Path]:
    """The paths under ``folder`` matching ``pattern`` (``*.txt``) plain or gzipped (``*.txt.gz``), in the order of
    their names without ``.gz`` (so a gzipped tree lists as its plain twin). A file present both plain and
    gzipped is refused with one line naming both (the same sequence twice)."""
    find = folder.rglob if recursive else folder.glob
    found = sorted(set(find(pattern)) | set(find(pattern + GZIP_SUFFIX)), key=lambda p: (plain_path(p), p))
    check_gzip_twins(found)
    return found


def check_gzip_twins(paths: Iterable[Path]) -> None:
    """Refuse ``x.txt`` and ``x.txt.gz`` side by side: they would give the same sequence twice."""
    seen: dict[Path, Path] = {}
    for p in paths:
        key = plain_path(p)
        if key in seen:
            a, b = sorted((seen[key], Path(p)), key=lambda q: (is_gzip(q), str(q)))
            raise FormatError(f"duplicate sequence: {b} is its gzipped twin (keep one of the two)", a)
        seen[key] = Path(p)


def read_bytes(path: Path) -> bytes:
    """The file's bytes, decompressed when it is named ``*.gz``; an unreadable file or a corrupt or truncated
    gzip stream raises FormatError naming the file."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise FormatError(f"cannot read: {err.strerror or err}", path) from None
    if not is_gzip(path):
        return data
    try:
        return gzip.decompress(data)
    except (gzip.BadGzipFile, EOFError, zlib.error) as err:
        detail = " ".join(str(err).split()) or type(err).__name__
        raise FormatError(f"corrupt or truncated gzip file ({detail})", path) from None


def read_text(path: Path, encoding: str = "utf-8") -> str:
    """The whole file as text (decompressed if ``*.gz``); unreadable or undecodable files raise FormatError naming
    the file (and line)."""
    data = read_bytes(path)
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
    the line that holds it (a strict decoder would fail on the whole buffered block, at an earlier line).

    A ``*.gz`` file is decompressed whole first, so a corrupt stream is reported as such before any line is
    parsed (its CRC is only checked at the end), and the line numbers are those of the decompressed text."""
    try:
        opened = (io.TextIOWrapper(io.BytesIO(read_bytes(path)), encoding=encoding, errors="surrogateescape")
                  if is_gzip(path) else open(path, encoding=encoding, errors="surrogateescape"))
        with opened as fh:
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


def check_unique(names: Iterable[str], root: Path, what: str = "sequence name",
                 sources: Iterable[str | Path] | None = None) -> None:
    """Refuse two raw sources that would give the same sequence name; with ``sources`` (the file of each name,
    in the same order) the line names both files."""
    seen: dict[str, str | Path | None] = {}
    for n, src in zip(names, sources) if sources is not None else ((n, None) for n in names):
        if n in seen:
            both = f": {seen[n]} and {src}" if src is not None else ""
            raise FormatError(f"two raw sources give the same {what} {n!r}{both}", root)
        seen[n] = src
