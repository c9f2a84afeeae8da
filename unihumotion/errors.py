"""The project's own error type: one line that names the file (and line or record) at fault."""

from __future__ import annotations

from pathlib import Path


class UnihumotionError(Exception):
    """A user-facing error. ``str(err)`` is the one line the CLI prints."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | str | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path
            if self.line is not None:
                where += f":{self.line}"
            where += ": "
        return f"{where}{self.message}"


class FormatError(UnihumotionError):
    """A raw file that does not follow its documented layout."""


class SchemaVersionError(UnihumotionError):
    """A dataset written with an incompatible schema version."""
