"""Index files written into a staged OUT, and the manifest entries that record what was written.

Shared by conversion, window rebuilds, merge and reformat: every file lands at the path the project writes
for it (``unihumotion.shards``), and its entry carries the sha256 and size of the bytes on disk.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from .manifest import Manifest, ShardEntry
from .paths import inside
from .schema import get_schema
from .shards import sha256_file, window_path, write_parquet_atomic


def write_windows(root: Path, manifest: Manifest, dataset: str, split: str, setting: str,
                  tables: list[pa.Table], kind: str = "windows") -> None:
    """Write one window index (kind "windows") or one table of the source's scenes (kind "scenes") under
    ``root``, replacing its entry in ``manifest``."""
    schema = get_schema().scene_arrow_schema() if kind == "scenes" else get_schema().window_arrow_schema()
    table = pa.concat_tables(tables) if tables else schema.empty_table()
    rel = window_path(dataset, split, setting, kind)
    write_parquet_atomic(table, inside(root, rel, "window path"))
    manifest.shards = [s for s in manifest.shards if s.path != rel]
    manifest.shards.append(written_entry(root, rel, table.num_rows, "parquet", kind, dataset, split, setting))


def written_entry(root: Path, rel: str, rows: int, fmt: str, kind: str, dataset: str, split: str,
                  setting: str | None = None) -> ShardEntry:
    """The manifest entry of the file just written at ``root/rel``, with its sha256 and size."""
    path = root / rel
    return ShardEntry(rel, rows, sha256_file(path), fmt, kind, dataset, split, setting, size=path.stat().st_size)
