"""Normalisation statistics (issue 26): per dataset, split and modality, the count, mean, standard deviation, min and
max of every component over the valid values (rows that have the modality; a NaN joint inside a present pose is
left out), as LeRobot keeps them in ``stats.json``.

They are computed at conversion from the rows written, chunk by chunk where each chunk is converted (in a worker
with ``--workers``; :class:`Accumulator`), and stored in the manifest
(``datasets.NAME.stats.SPLIT.MODALITY``: lists of one value per component, the modality's shape flattened
row-major as the shards store it, null where a component has no valid value). The slices of a sharded conversion
are combined (:func:`combine`), and :meth:`unihumotion.reader.UnifiedDataset.normalisation` reads them back.
``std`` is the population standard deviation. The sums are float64 over fixed blocks of rows, combined with
Chan's update: the same rows in the same chunks give the same bytes whatever the shards (1 or 3 workers);
:func:`split_stats` computes them from shards already written, and the slices combined by merge agree with one
conversion to float64 rounding.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .schema import get_schema
from .shards import read_track_shard

KEYS = ("count", "mean", "std", "min", "max")
_BATCH = 65_536


class _Acc:
    """Running count, mean, M2 (sum of squared deviations), min and max per component."""

    def __init__(self, size: int):
        self.n = np.zeros(size, np.int64)
        self.mean = np.zeros(size, np.float64)
        self.m2 = np.zeros(size, np.float64)
        self.lo = np.full(size, np.inf)
        self.hi = np.full(size, -np.inf)

    def add_parts(self, n: np.ndarray, mean: np.ndarray, m2: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        total = self.n + n
        safe = np.maximum(total, 1)
        delta = mean - self.mean
        self.mean = np.where(total > 0, self.mean + delta * n / safe, 0.0)
        self.m2 = self.m2 + m2 + delta ** 2 * self.n * n / safe
        self.n = total
        self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)

    def add(self, values: np.ndarray) -> None:
        """``values`` (rows, size) float32, NaN where a component is missing."""
        ok = ~np.isnan(values)
        n = ok.sum(axis=0).astype(np.int64)
        if not n.any():
            return
        x = np.where(ok, values, 0.0).astype(np.float64)
        mean = x.sum(axis=0) / np.maximum(n, 1)
        m2 = np.where(ok, (x - mean) ** 2, 0.0).sum(axis=0)
        lo = np.where(ok, x, np.inf).min(axis=0)
        hi = np.where(ok, x, -np.inf).max(axis=0)
        self.add_parts(n, mean, m2, lo, hi)

    def result(self) -> dict[str, list]:
        some = self.n > 0
        std = np.sqrt(self.m2 / np.maximum(self.n, 1))
        pick = lambda v: [float(a) if s else None for a, s in zip(v, some)]  # noqa: E731
        return {"count": [int(v) for v in self.n], "mean": pick(self.mean), "std": pick(std), "min": pick(self.lo),
                "max": pick(self.hi)}


def _batches(path: Path, modalities: list[str]) -> Iterable[pa.Table]:
    if path.suffix == ".parquet":
        for b in pq.ParquetFile(path).iter_batches(batch_size=_BATCH, columns=modalities):
            yield pa.Table.from_batches([b])
    else:
        yield read_track_shard(path, modalities)


class Accumulator:
    """The statistics of one split's rows, fed in order: tables (:meth:`add_table`), cut into blocks of exactly
    :data:`_BATCH` rows (the last one shorter, at :meth:`finish`), or the finished accumulators of the split's
    following rows (:meth:`merge`). A conversion feeds each chunk's rows to its own accumulator, where the chunk is
    converted, and merges the chunks' accumulators in the order of the chunks: the chunks do not depend on the
    number of workers, so neither do the blocks nor the float sums. One chunk gives the same bytes as one
    accumulator fed every row, and :func:`split_stats` feeds the rows of the shards it is given."""

    def __init__(self, modalities: Iterable[str] | None = None):
        self.schema = get_schema()
        self.names = list(modalities) if modalities is not None else list(self.schema.modalities)
        self.accs: dict[str, _Acc] = {}
        self._pending: list[pa.Table] = []
        self._held = 0

    def __getstate__(self) -> dict[str, Any]:  # sent back from a worker: the schema is the worker's too
        return {"names": self.names, "accs": self.accs, "pending": self._pending, "held": self._held}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.schema, self.names, self.accs = get_schema(), state["names"], state["accs"]
        self._pending, self._held = state["pending"], state["held"]

    def add_table(self, table: pa.Table) -> None:
        """The next rows of the split (a table holding at least the modalities' columns)."""
        if not table.num_rows:
            return
        self._pending.append(table.select(self.names))
        self._held += table.num_rows
        while self._held >= _BATCH:
            whole = pa.concat_tables(self._pending)
            self._add_block(whole.slice(0, _BATCH))
            rest = whole.slice(_BATCH)
            self._pending, self._held = [rest], rest.num_rows

    def finish(self) -> Accumulator:
        """The last, shorter block added; returns self."""
        if self._held:
            self._add_block(pa.concat_tables(self._pending))
        self._pending, self._held = [], 0
        return self

    def merge(self, other: Accumulator) -> None:
        """Add the finished statistics of the rows that follow those added so far."""
        for m in self.names:
            if m not in other.accs:
                continue
            o = other.accs[m]
            if m in self.accs:
                self.accs[m].add_parts(o.n, o.mean, o.m2, o.lo, o.hi)
            else:
                self.accs[m] = copy.copy(o)  # (add_parts replaces the arrays, never writes into them)

    def _add_block(self, block: pa.Table) -> None:
        for m in self.names:
            col = block.column(m)
            if col.null_count == len(col):
                continue
            col = col.combine_chunks()
            if col.null_count:
                col = col.drop_null()
            size = int(np.prod(self.schema.modalities[m].shape))
            values = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, size)
            self.accs.setdefault(m, _Acc(size)).add(values)

    def result(self) -> dict[str, dict[str, list]]:
        """The stored statistics (:func:`split_stats`'s layout); a modality no row has is left out."""
        return {m: self.accs[m].result() for m in self.names if m in self.accs}


def split_stats(paths: Iterable[Path], modalities: Iterable[str] | None = None) -> dict[str, dict[str, list]]:
    """Statistics of each modality over the track shards ``paths`` of one split, their rows in blocks of
    :data:`_BATCH` (:class:`Accumulator`); a modality no row has is left out."""
    acc = Accumulator(modalities)
    for path in paths:
        for t in _batches(Path(path), acc.names):
            acc.add_table(t)
    return acc.finish().result()


def combine(a: dict[str, dict[str, list]], b: dict[str, dict[str, list]]) -> dict[str, dict[str, list]]:
    """The statistics of the union of two disjoint sets of rows (two slices of one split)."""
    out = {}
    for m in sorted(set(a) | set(b), key=list(get_schema().modalities).index):
        if m not in a or m not in b:
            out[m] = a.get(m) or b[m]
            continue
        acc = _Acc(len(a[m]["count"]))
        for s in (a[m], b[m]):
            n = np.asarray(s["count"], np.int64)
            mean = np.nan_to_num(_floats(s["mean"]))
            m2 = np.nan_to_num(_floats(s["std"])) ** 2 * n
            lo = np.where(n > 0, _floats(s["min"]), np.inf)
            hi = np.where(n > 0, _floats(s["max"]), -np.inf)
            acc.add_parts(n, mean, m2, lo, hi)
        out[m] = acc.result()
    return out


def as_arrays(stats: dict[str, dict[str, list]]) -> dict[str, dict[str, np.ndarray]]:
    """Stored statistics as arrays of each modality's shape (``pose3d``: (39, 3)); ``count`` int64, the rest
    float64 (NaN for a component that has no valid value)."""
    schema = get_schema()
    out: dict[str, dict[str, np.ndarray]] = {}
    for m, s in stats.items():
        shape = schema.modalities[m].shape if m in schema.modalities else (len(s["count"]),)
        out[m] = {k: (np.asarray(s[k], np.int64) if k == "count" else _floats(s[k])).reshape(shape) for k in KEYS}
    return out


def _floats(values: list) -> np.ndarray:
    """A stored list as float64, None (no valid value) as NaN."""
    return np.array([np.nan if v is None else v for v in values], np.float64)


def check_stats(value: Any) -> bool:
    """Whether a manifest ``stats`` value has the stored layout: split -> modality -> the five equal-length lists."""
    if not isinstance(value, dict):
        return False
    for per_split in value.values():
        if not isinstance(per_split, dict):
            return False
        for s in per_split.values():
            if not isinstance(s, dict) or set(s) != set(KEYS) or not all(isinstance(s[k], list) for k in KEYS):
                return False
            if len({len(s[k]) for k in KEYS}) != 1:
                return False
    return True


__all__ = ["KEYS", "Accumulator", "as_arrays", "check_stats", "combine", "split_stats"]
