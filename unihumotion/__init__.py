"""unihumotion: one versioned data framework for human trajectory and pose forecasting datasets.

``unihumotion.open(OUT)`` is the reader API shared by users and the ``mtm`` model.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .errors import UnihumotionError

__version__ = "0.1.0"

if TYPE_CHECKING:
    from .reader import UnifiedDataset


def open(out: str | Path, verify: bool = False) -> UnifiedDataset:  # noqa: A001 - mirrors the builtin, on purpose
    """Open a converted dataset directory (the ``OUT`` of ``unihumotion convert``).

    The manifest is checked now; each shard's presence, size and row count before its split's first data is
    returned, and with ``verify`` its sha256 as well. Any mismatch is a one-line :class:`UnihumotionError`.
    """
    from .reader import UnifiedDataset

    return UnifiedDataset(out, verify=verify)


__all__ = ["UnihumotionError", "open", "__version__"]
