"""Track tables: build the Arrow rows of one sequence, and convert between rows and dense per-sequence arrays.

The row form (one row per sequence, agent and frame) is what Parquet shards hold; the dense form (agents x
frames arrays, NaN padded, with presence masks) is what HDF5 shards hold and what the reader slices windows from.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import pyarrow as pa

from .errors import FormatError
from .resample import resample_agent
from .schema import fps_label, get_schema
from .sequence import Sequence


def frame_times(frames: np.ndarray, fps: Fraction) -> np.ndarray:
    """Seconds since the first source frame, computed exactly from integer frames (correctly rounded)."""
    fps = Fraction(fps)
    return (np.asarray(frames, dtype=np.int64) * fps.denominator) / fps.numerator


def fixed_list(values: np.ndarray, present: np.ndarray) -> pa.FixedSizeListArray:
    """(N, size) float32 values and (N,) presence -> a fixed_size_list column with nulls for absent rows."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    n, size = values.shape
    values = values.copy()
    values[~present] = 0.0  # null slots hold zeros, so identical input gives identical bytes
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), size, mask=pa.array(~present))


def sequence_table(seq: Sequence, target_fps: Fraction, max_gap: int = 2) -> pa.Table:
    """All rows of one sequence at ``target_fps``, sorted by (agent, frame).

    A sequence spanning more than the schema's ``max_sequence_frames`` at ``target_fps`` is refused (naming its
    raw file) before anything is resampled, so a stray frame number cannot ask for an absurd allocation.
    """
    schema = get_schema()
    check_span(seq, target_fps)
    arrow_schema = schema.track_arrow_schema()
    cols: dict[str, list] = {m: [] for m in schema.modalities}
    pres: dict[str, list] = {m: [] for m in schema.modalities}
    agents, types, frames = [], [], []
    for track in sorted(seq.agents, key=lambda a: a.agent):
        f, data, present = resample_agent(track, seq.source_fps, target_fps, max_gap, seq.annotation_step)
        if len(f) == 0:
            continue
        agents.append(np.full(len(f), track.agent, dtype=np.int64))
        types.extend([track.agent_type] * len(f))
        frames.append(f)
        for name, mod in schema.modalities.items():
            if name in data:
                cols[name].append(data[name])
                pres[name].append(present[name])
            else:
                cols[name].append(np.zeros((len(f), mod.size), dtype=np.float32))
                pres[name].append(np.zeros(len(f), dtype=bool))
    n = int(sum(len(f) for f in frames))
    if n == 0:
        return arrow_schema.empty_table()
    frame = np.concatenate(frames)
    arrays = [
        pa.array([seq.dataset] * n, pa.string()),
        pa.array([seq.split] * n, pa.string()),
        pa.array([seq.name] * n, pa.string()),
        pa.array(np.concatenate(agents)),
        pa.array(types, pa.string()),
        pa.array(frame),
        pa.array(frame_times(frame, target_fps)),
    ]
    for name in schema.modalities:
        arrays.append(fixed_list(np.concatenate(cols[name]), np.concatenate(pres[name])))
    return pa.Table.from_arrays(arrays, schema=arrow_schema)


def check_span(seq: Sequence, target_fps: Fraction) -> None:
    """Refuse a sequence whose first to last source frame covers more than ``max_sequence_frames`` track frames."""
    limit = get_schema().limits.max_sequence_frames
    tracks = [a.frames for a in seq.agents if len(a.frames)]
    if not tracks:
        return
    first, last = min(int(f[0]) for f in tracks), max(int(f[-1]) for f in tracks)
    span = Fraction(last - first) * Fraction(target_fps) / Fraction(seq.source_fps)
    if span > limit:
        raise FormatError(f"sequence {seq.name!r} spans source frames {first}..{last}, {float(span):.4g} frames at "
                          f"{fps_label(target_fps)} fps: more than the schema's limit of {limit:,}",
                          seq.source or None)


@dataclass
class DenseSequence:
    """One sequence as dense arrays: A agents x F frames (frames[0] .. frames[-1], contiguous)."""

    dataset: str
    split: str
    sequence: str
    agents: np.ndarray  # (A,) int64
    agent_types: np.ndarray  # (A,) str
    frames: np.ndarray  # (F,) int64, contiguous
    time: np.ndarray  # (F,) float64
    row: np.ndarray  # (A, F) bool: a track row exists
    data: dict[str, np.ndarray]  # name -> (A, F, size) float32, NaN where absent
    present: dict[str, np.ndarray]  # name -> (A, F) bool


def column_values(col: pa.ChunkedArray | pa.Array, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed_size_list column -> ((N, size) float32 with NaN rows where null, (N,) presence)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    present = col.is_valid().to_numpy(zero_copy_only=False)
    values = col.flatten() if col.null_count == 0 else col.fill_null([0.0] * size).flatten()
    # slicing offsets: flatten honours the array offset
    vals = values.to_numpy(zero_copy_only=False).astype(np.float32, copy=False).reshape(len(col), size)
    if not present.all():
        vals = vals.copy()
        vals[~present] = np.nan
    return vals, present


def table_to_dense(table: pa.Table, modalities: list[str] | None = None) -> list[DenseSequence]:
    """Rows of one or more sequences (sorted by sequence, agent, frame) -> one DenseSequence per sequence."""
    schema = get_schema()
    names = [m for m in (modalities or list(schema.modalities)) if m in table.column_names]
    if table.num_rows == 0:
        return []
    seq_col = table.column("sequence").to_numpy(zero_copy_only=False)
    bounds = np.flatnonzero(seq_col[1:] != seq_col[:-1]) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(seq_col)]])
    agent_all = table.column("agent").to_numpy()
    frame_all = table.column("frame").to_numpy()
    time_all = table.column("time").to_numpy()
    type_all = table.column("agent_type").to_numpy(zero_copy_only=False)
    ds_all = table.column("dataset").to_numpy(zero_copy_only=False)
    split_all = table.column("split").to_numpy(zero_copy_only=False)
    mod_values = {m: column_values(table.column(m), schema.modalities[m].size) for m in names}
    out = []
    for s, e in zip(starts, ends):
        agent, frame = agent_all[s:e], frame_all[s:e]
        ids, a_idx = np.unique(agent, return_inverse=True)
        f0, f1 = int(frame.min()), int(frame.max())
        frames = np.arange(f0, f1 + 1, dtype=np.int64)
        f_idx = frame - f0
        row = np.zeros((len(ids), len(frames)), dtype=bool)
        row[a_idx, f_idx] = True
        time = np.full(len(frames), np.nan)
        time[f_idx] = time_all[s:e]
        first = np.searchsorted(agent, ids)  # agent is sorted within the sequence
        data, present = {}, {}
        for m in names:
            vals, pres = mod_values[m]
            d = np.full((len(ids), len(frames), vals.shape[1]), np.nan, dtype=np.float32)
            d[a_idx, f_idx] = vals[s:e]
            p = np.zeros((len(ids), len(frames)), dtype=bool)
            p[a_idx, f_idx] = pres[s:e]
            data[m], present[m] = d, p
        out.append(DenseSequence(str(ds_all[s]), str(split_all[s]), str(seq_col[s]), ids.astype(np.int64),
                                 type_all[s:e][first].astype(str), frames, time, row, data, present))
    return out


def dense_to_table(seqs: list[DenseSequence]) -> pa.Table:
    """The inverse of :func:`table_to_dense` (exact: same rows, same values, same nulls)."""
    schema = get_schema()
    arrow_schema = schema.track_arrow_schema()
    parts = []
    for d in seqs:
        a_idx, f_idx = np.nonzero(d.row)  # row-major: sorted by agent, then frame
        n = len(a_idx)
        if n == 0:
            continue
        arrays = [
            pa.array([d.dataset] * n, pa.string()),
            pa.array([d.split] * n, pa.string()),
            pa.array([d.sequence] * n, pa.string()),
            pa.array(d.agents[a_idx]),
            pa.array(d.agent_types[a_idx].tolist(), pa.string()),
            pa.array(d.frames[f_idx]),
            pa.array(d.time[f_idx]),
        ]
        for name, mod in schema.modalities.items():
            if name in d.data:
                arrays.append(fixed_list(d.data[name][a_idx, f_idx], d.present[name][a_idx, f_idx]))
            else:
                arrays.append(fixed_list(np.zeros((n, mod.size), np.float32), np.zeros(n, bool)))
        parts.append(pa.Table.from_arrays(arrays, schema=arrow_schema))
    return pa.concat_tables(parts) if parts else arrow_schema.empty_table()


class RowLookup:
    """Fast membership test for (sequence, agent, frame) keys among track rows (e.g. where traj is present)."""

    def __init__(self, sequence: np.ndarray, agent: np.ndarray, frame: np.ndarray, keep: np.ndarray | None = None):
        import pandas as pd

        if keep is not None:
            sequence, agent, frame = sequence[keep], agent[keep], frame[keep]
        codes, self._pairs = pd.factorize(pd.MultiIndex.from_arrays([sequence, agent]))
        self._span = int(frame.max()) + 1 if len(frame) else 1
        self._keys = np.sort(codes.astype(np.int64) * self._span + frame)

    def contains(self, sequence: np.ndarray, agent: np.ndarray, frame: np.ndarray) -> np.ndarray:
        import pandas as pd

        codes = self._pairs.get_indexer(pd.MultiIndex.from_arrays([sequence, agent]))
        frame = np.asarray(frame, dtype=np.int64)
        ok = (codes >= 0) & (frame >= 0) & (frame < self._span)
        q = codes.astype(np.int64) * self._span + frame
        if len(self._keys) == 0:
            return np.zeros(len(q), dtype=bool)
        pos = np.clip(np.searchsorted(self._keys, q), 0, len(self._keys) - 1)
        return ok & (self._keys[pos] == q)
