"""What results record of their inputs: a checksum of the shards they were made from, and recipe files without
this machine's paths."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def data_fingerprint(ds: Any, datasets: Sequence[str]) -> str:
    """A checksum of every shard (tracks, windows, scenes; all splits) of ``datasets`` in an opened OUT."""
    h = hashlib.sha256()
    for s in sorted(ds.manifest.shards, key=lambda s: s.path):
        if s.dataset in datasets:
            h.update(f"{s.path} {s.sha256}\n".encode())
    return h.hexdigest()[:16]


def portable(where: str) -> str:
    """A recipe's file as results record it: shipped or relative as it is, an absolute path by its name only (no
    machine's paths in committed results)."""
    return Path(where).name if Path(where).is_absolute() else where
