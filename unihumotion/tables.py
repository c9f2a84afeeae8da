"""Track tables: build the Arrow rows of one sequence, and convert between rows and dense per-sequence arrays.

The row form (one row per sequence, agent and frame) is what Parquet shards hold; the dense form (agents x
frames arrays, NaN padded, with presence masks) is what HDF5 shards hold and what the reader slices windows from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .errors import FormatError
from .resample import resample_agent
from .schema import fps_label, get_schema
from .sequence import AgentTrack, Sequence


def frame_times(frames: np.ndarray, fps: Fraction) -> np.ndarray:
    """Seconds since the first source frame, computed exactly from integer frames (correctly rounded)."""
    fps = Fraction(fps)
    return (np.asarray(frames, dtype=np.int64) * fps.denominator) / fps.numerator


def fixed_list(values: np.ndarray, present: np.ndarray, copy: bool = True) -> pa.FixedSizeListArray:
    """(N, size) float32 values and (N,) presence -> a fixed_size_list column with nulls for absent rows.

    ``copy=False`` uses ``values`` as they are: the caller guarantees zeros in the absent rows."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    n, size = values.shape
    if copy:
        values = values.copy()
        values[~present] = 0.0  # null slots hold zeros, so identical input gives identical bytes
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), size, mask=pa.array(~present))


_ARROW_SCHEMAS: dict[str, tuple[object, pa.Schema]] = {}


def arrow_schema(kind: str) -> pa.Schema:
    """``get_schema().<kind>_arrow_schema()`` (kind: track, window, scene), built once per schema rather than for
    every sequence."""
    schema = get_schema()
    hit = _ARROW_SCHEMAS.get(kind)
    if hit is None or hit[0] is not schema:
        hit = _ARROW_SCHEMAS[kind] = (schema, getattr(schema, f"{kind}_arrow_schema")())
    return hit[1]


_ZEROS = np.zeros(0, dtype=np.float32)


def _zeros(n: int, size: int) -> np.ndarray:
    """A read-only (n, size) float32 array of zeros, a view of one buffer shared by every call and never written:
    the slots of the modalities a sequence lacks cost neither time nor memory (untouched pages stay unmapped)."""
    global _ZEROS
    if len(_ZEROS) < n * size:
        _ZEROS = np.zeros(max(n * size, 2 * len(_ZEROS)), dtype=np.float32)
        _ZEROS.flags.writeable = False
    return _ZEROS[: n * size].reshape(n, size)


_CONSTANT_COLUMNS: dict[tuple, pa.Array] = {}
_REUSED_ROWS = 4096  # columns of short sequences only: those are many, and each costs little memory


def _reused(key: tuple, n: int, make: Callable[[], pa.Array]) -> pa.Array:
    """An immutable column of ``n`` rows made once for ``key`` and shared by the short sequences that need the
    same one (NBA's 30-frame samples need the same all-null modality columns, dataset and agent type columns)."""
    if n > _REUSED_ROWS:
        return make()
    column = _CONSTANT_COLUMNS.get(key)
    if column is None:
        if len(_CONSTANT_COLUMNS) >= 256:
            _CONSTANT_COLUMNS.clear()
        column = _CONSTANT_COLUMNS[key] = make()
    return column


_LONG_COLUMNS: dict[tuple, pa.Array] = {}


def _prefix(key: tuple, n: int, make: Callable[[int], pa.Array]) -> pa.Array:
    """The first ``n`` rows of a column that holds one value on every row, as a slice of one long column kept for
    ``key`` (made by ``make(rows)``, longer when needed): every table that holds this value shares its buffers, so
    the window indexes a conversion keeps until its end do not repeat them."""
    column = _LONG_COLUMNS.get(key)
    if column is None or len(column) < n:
        if len(_LONG_COLUMNS) >= 64:
            _LONG_COLUMNS.clear()
        column = _LONG_COLUMNS[key] = make(max(n, 2 * len(column) if column is not None else n, 1024))
    return column.slice(0, n)


def repeated_string(value: str, n: int) -> pa.StringArray:
    """A new string column holding ``value`` ``n`` times, built from its buffers (``pa.repeat`` copies the
    string row by row, a tenth of a second per million rows)."""
    data = value.encode()
    offsets = np.arange(n + 1, dtype=np.int64) * len(data)
    if offsets[-1] > np.iinfo(np.int32).max:
        return pa.repeat(pa.scalar(value, pa.string()), n)
    return pa.StringArray.from_buffers(n, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(data * n))


def constant_strings(value: str, n: int) -> pa.Array:
    """A string column holding ``value`` ``n`` times (a slice of one column shared by every table that holds it)."""
    return _prefix(("str", value), n, lambda rows: repeated_string(value, rows))


def constant_numbers(value: int | float, n: int) -> pa.Array:
    """An int64 (int ``value``) or float64 column holding ``value`` ``n`` times."""
    dtype = np.int64 if isinstance(value, int) else np.float64
    key = ("num", dtype, np.array(value, dtype).tobytes())  # bit for bit: 0.0 and -0.0 are two columns
    return _prefix(key, n, lambda rows: pa.array(np.full(rows, value, dtype=dtype)))


def _null_list(n: int, size: int) -> pa.FixedSizeListArray:
    """``n`` null rows of a fixed_size_list<float32>[size], exactly as :func:`fixed_list` makes them."""
    return _prefix(("null", size), n, lambda rows: fixed_list(_zeros(rows, size), np.zeros(rows, dtype=bool),
                                                               copy=False))


class CompactTable(NamedTuple):
    """A table without its columns that hold one value on every row: what a worker process sends back (a
    trajectory sequence carries megabytes of null pose rows, and every window the same dataset, split, sequence
    and frame setting), made whole again by :func:`expand`."""

    table: pa.Table
    rows: int
    removed: tuple[tuple[int, pa.Field, Any], ...]  # (position, field, the value; None: an all-null list column)


def compact(table: pa.Table) -> CompactTable:
    """``table`` without its all-null fixed-size-list columns and its string, int64 and float64 columns that hold
    one value on every row (compared bit for bit, so NaN and -0.0 stay), and what :func:`expand` needs."""
    n, removed = table.num_rows, []
    for i, (field, col) in enumerate(zip(table.schema, table.columns)):
        if n == 0 or col.null_count:
            if n and pa.types.is_fixed_size_list(field.type) and col.null_count == n:
                removed.append((i, field, None))
            continue
        if pa.types.is_string(field.type):
            lo, hi = (x.as_py() for x in pc.min_max(col).values())
            if lo == hi:
                removed.append((i, field, lo))
        elif field.type in (pa.int64(), pa.float64()):
            bits = col.to_numpy().view(np.int64)
            if (bits == bits[0]).all():
                removed.append((i, field, col[0].as_py()))
    return CompactTable(table.drop_columns([f.name for _, f, _ in removed]), n, tuple(removed))


def expand(packed: CompactTable) -> pa.Table:
    """Undo :func:`compact`: the removed columns put back (as columns shared with every table of the same value)."""
    table, n = packed.table, packed.rows
    for i, field, value in packed.removed:
        if value is None:
            col = _null_list(n, field.type.list_size)
        elif pa.types.is_string(field.type):
            col = constant_strings(value, n)
        else:
            col = constant_numbers(int(value) if pa.types.is_int64(field.type) else float(value), n)
        table = table.add_column(i, field, col) if table.num_columns else pa.table([col], schema=pa.schema([field]))
    return table


def _agent_types(runs: tuple[tuple[str, int], ...]) -> pa.Array:
    """The agent_type column of (type, rows) runs."""
    names = sorted({t for t, _ in runs})
    codes = np.repeat(np.array([names.index(t) for t, _ in runs]), [k for _, k in runs])
    return pa.array(names, pa.string()).take(pa.array(codes))


def sequence_table(seq: Sequence, target_fps: Fraction, max_gap: int = 2) -> pa.Table:
    """All rows of one sequence at ``target_fps``, sorted by (agent, frame).

    A sequence spanning more than the schema's ``max_sequence_frames`` at ``target_fps`` is refused (naming its
    raw file) before anything is resampled, so a stray frame number cannot ask for an absurd allocation.
    """
    return sequences_table([seq], target_fps, max_gap)[0]


def sequences_table(seqs: list[Sequence], target_fps: Fraction, max_gap: int = 2) -> tuple[pa.Table, list[int]]:
    """The rows of several sequences of one dataset and split, one sequence after another (each as
    :func:`sequence_table` gives it), and each sequence's number of rows. One table for many short sequences
    (NBA's 30-frame samples) costs what one table costs, not one per sequence."""
    if len({(s.dataset, s.split) for s in seqs}) > 1:
        raise ValueError("sequences_table: the sequences must share their dataset and split")
    schema = get_schema()
    out_schema = arrow_schema("track")
    resampled = []  # (sequence number, track, frames, data, present)
    for i, seq in enumerate(seqs):
        check_span(seq, target_fps)
        same_rate = Fraction(seq.source_fps) == Fraction(target_fps)
        for track in sorted(seq.agents, key=lambda a: a.agent):
            f = track.frames
            if same_rate and len(f) and f[-1] - f[0] == len(f) - 1 and all(m.all() for m in track.present.values()):
                resampled.append((i, track, f, track.data, track.present))  # what resample_agent gives, no copies
                continue
            f, data, present = resample_agent(track, seq.source_fps, target_fps, max_gap, seq.annotation_step)
            if len(f):
                resampled.append((i, track, f, data, present))
    if not resampled:
        return out_schema.empty_table(), [0] * len(seqs)
    lengths = np.array([len(f) for _, _, f, _, _ in resampled], dtype=np.int64)
    per_sequence = np.bincount([i for i, *_ in resampled], weights=lengths, minlength=len(seqs)).astype(np.int64)
    n = int(lengths.sum())
    frame = np.concatenate([f for _, _, f, _, _ in resampled])
    runs = tuple((t.agent_type, len(f)) for _, t, f, _, _ in resampled)  # the agent type column, run by run
    if len(seqs) == 1:
        names = repeated_string(seqs[0].name, n)
    else:
        names = pa.array([s.name for s in seqs], pa.string()).take(
            pa.array(np.repeat(np.arange(len(seqs)), per_sequence)))
    arrays = [
        constant_strings(seqs[0].dataset, n),
        constant_strings(seqs[0].split, n),
        names,
        pa.array(np.repeat(np.array([t.agent for _, t, _, _, _ in resampled], dtype=np.int64), lengths)),
        _reused(("types", runs), n, lambda: _agent_types(runs)),
        pa.array(frame),
        pa.array(frame_times(frame, target_fps)),
    ]
    for name, mod in schema.modalities.items():
        if not any(name in data for _, _, _, data, _ in resampled):  # no agent has it: all null, nothing to copy
            arrays.append(_null_list(n, mod.size))
            continue
        values = np.concatenate([data[name] if name in data else np.zeros((len(f), mod.size), dtype=np.float32)
                                 for _, _, f, data, _ in resampled])
        present = np.concatenate([p[name] if name in p else np.zeros(len(f), dtype=bool)
                                  for _, _, f, _, p in resampled])
        arrays.append(fixed_list(values, present))
    prov = [source_provenance(seqs[i], track, f, p, target_fps) for i, track, f, _, p in resampled]
    arrays += [pa.array(np.concatenate([c[k] for c in prov])) for k in range(4)]
    return pa.Table.from_arrays(arrays, schema=out_schema), per_sequence.tolist()


def source_provenance(seq: Sequence, track: AgentTrack, frames: np.ndarray, present: dict[str, np.ndarray],
                      target_fps: Fraction) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The provenance columns of one agent's resampled rows (``frames`` at ``target_fps``, ``present`` per
    modality): the source frame number at or before each row, its exact position in source frame numbers, its
    time on the source's clock (seconds, correctly rounded) and whether resampling made a value of it (no source
    sample of some present modality at exactly that position)."""
    src = Fraction(seq.source_fps)
    ratio = src / Fraction(target_fps)  # source samples per track frame = a / b
    a, b = ratio.numerator, ratio.denominator
    off, step = seq.frame_offset, seq.frame_step
    num = np.asarray(frames, dtype=np.int64) * a  # source sample index times b
    index = num // b
    source_frame = off + index * step
    position = (off * b + num * step).astype(np.float64) / b if b > 1 else source_frame.astype(np.float64)
    # seconds = (off + num * step / b) / (src * step), one division of two integers
    time = ((off * b + num * step) * src.denominator).astype(np.float64) / (b * step * src.numerator)
    interpolated = np.zeros(len(num), dtype=bool)
    on_sample = num % b == 0
    for name, mask in present.items():
        have = track.present.get(name)
        if have is None:
            continue
        samples = track.frames[have]
        if len(samples) == len(num) and on_sample.all() and np.array_equal(samples, index):
            continue  # every row is a source sample of this modality
        pos = np.clip(np.searchsorted(samples, index), 0, max(len(samples) - 1, 0))
        exact = on_sample & (samples[pos] == index) if len(samples) else np.zeros(len(num), dtype=bool)
        interpolated |= mask & ~exact
    return source_frame, position, time, interpolated


def check_span(seq: Sequence, target_fps: Fraction) -> None:
    """Refuse a sequence whose first to last source frame covers more than ``max_sequence_frames`` track frames."""
    limit = get_schema().limits.max_sequence_frames
    tracks = [a.frames for a in seq.agents if len(a.frames)]
    if not tracks:
        return
    first, last = min(int(f[0]) for f in tracks), max(int(f[-1]) for f in tracks)
    if last - first <= limit and target_fps <= seq.source_fps:  # no more track frames than source frames
        return
    span = Fraction(last - first) * Fraction(target_fps) / Fraction(seq.source_fps)
    if span > limit:
        raise FormatError(f"sequence {seq.name!r} spans source frames {first}..{last}, {float(span):.4g} frames at "
                          f"{fps_label(target_fps)} fps: more than the schema's limit of {limit:,}",
                          seq.source or None)


def check_dense_cells(agent: np.ndarray, frame: np.ndarray, sequence: str, where: str | None = None) -> None:
    """Refuse a sequence whose dense layout (its agents x its first to last frame) would exceed the schema's
    ``max_dense_cells``, before anything that size is allocated: ``agent`` and ``frame`` are its rows' columns."""
    if len(frame) == 0:
        return
    limit = get_schema().limits.max_dense_cells
    span = int(frame.max()) - int(frame.min()) + 1
    agents = len(np.unique(agent))
    if agents * span > limit:
        raise FormatError(f"sequence {sequence!r} has {agents:,} agents over {span:,} frames: {agents * span:,} "
                          f"cells of dense arrays, more than the schema's limit of {limit:,} (HDF5 shards and reformat "
                          f"hold a sequence densely: keep it in Parquet, or split it)", where)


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
    source: dict[str, np.ndarray] | None = None
    """The provenance columns (schema 1.4.0; None for older shards): ``source_frame`` (F,) int64,
    ``source_position`` and ``source_time`` (F,) float64 (a function of the frame within a sequence; frames
    without any row hold 0), ``interpolated`` (A, F) bool."""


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


def table_to_dense(table: pa.Table, modalities: list[str] | None = None,
                   where: str | None = None) -> list[DenseSequence]:
    """Rows of one or more sequences (sorted by sequence, agent, frame) -> one DenseSequence per sequence; one
    whose dense arrays would exceed the schema's ``max_dense_cells`` is refused (naming ``where``, its file)."""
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
    prov_names = [n for n, _ in schema.provenance_columns]
    prov_all = ({n: table.column(n).to_numpy() for n in prov_names}
                if prov_names and all(n in table.column_names for n in prov_names) else None)
    out = []
    for s, e in zip(starts, ends):
        agent, frame = agent_all[s:e], frame_all[s:e]
        check_dense_cells(agent, frame, str(seq_col[s]), where)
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
        source = None
        if prov_all is not None:
            source = {}
            for n, col in prov_all.items():
                shape = (len(ids), len(frames)) if col.dtype == np.bool_ else (len(frames),)
                arr = np.zeros(shape, dtype=col.dtype)
                arr[(a_idx, f_idx) if arr.ndim == 2 else f_idx] = col[s:e]
                source[n] = arr
        out.append(DenseSequence(str(ds_all[s]), str(split_all[s]), str(seq_col[s]), ids.astype(np.int64),
                                 type_all[s:e][first].astype(str), frames, time, row, data, present, source))
    return out


def dense_to_table(seqs: list[DenseSequence]) -> pa.Table:
    """The inverse of :func:`table_to_dense` (exact: same rows, same values, same nulls)."""
    schema = get_schema()
    with_source = all(d.source is not None for d in seqs)
    arrow_schema = schema.track_arrow_schema(provenance=with_source)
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
        if with_source:
            for name, _ in schema.provenance_columns:
                arr = d.source[name]
                arrays.append(pa.array(arr[a_idx, f_idx] if arr.ndim == 2 else arr[f_idx]))
        parts.append(pa.Table.from_arrays(arrays, schema=arrow_schema))
    return pa.concat_tables(parts) if parts else arrow_schema.empty_table()


class RowLookup:
    """Fast membership test for (sequence, agent, frame) keys among track rows (e.g. where traj is present).

    The rows of one sequence given as one integer (what a conversion asks about, for its source scenes) are looked
    up with numpy alone, so that a conversion needs no pandas (:func:`unihumotion.workers.pandas_hidden`); any
    other rows with pandas' hash tables."""

    def __init__(self, sequence: np.ndarray, agent: np.ndarray, frame: np.ndarray, keep: np.ndarray | None = None):
        if keep is not None:
            sequence, agent, frame = sequence[keep], agent[keep], frame[keep]
        sequence, agent = np.asarray(sequence), np.asarray(agent)
        self._one: int | None = None  # the one sequence, when the agents alone are coded (numpy)
        if sequence.dtype.kind in "iu" and agent.dtype.kind in "iu" and (sequence == sequence[:1]).all():
            self._one = int(sequence[0]) if len(sequence) else 0
            self._agents, codes = np.unique(agent.astype(np.int64), return_inverse=True)
        else:
            import pandas as pd

            codes, self._pairs = pd.factorize(pd.MultiIndex.from_arrays([sequence, agent]))
        self._span = int(frame.max()) + 1 if len(frame) else 1
        self._keys = np.sort(codes.astype(np.int64).reshape(-1) * self._span + frame)

    def pairs(self, sequence: np.ndarray, agent: np.ndarray) -> np.ndarray:
        """The code of each (sequence, agent) pair, -1 where it has no row: what :meth:`contains` takes instead of
        the pairs, when the same pairs are asked about on many frames."""
        if self._one is not None:
            agent = np.asarray(agent)
            if not len(self._agents) or agent.dtype.kind not in "iu":
                return np.full(agent.shape, -1, dtype=np.int64)
            where = np.minimum(np.searchsorted(self._agents, agent), len(self._agents) - 1)
            found = (self._agents[where] == agent) & (np.asarray(sequence) == self._one)
            return np.where(found, where, -1).astype(np.int64)
        import pandas as pd

        return self._pairs.get_indexer(pd.MultiIndex.from_arrays([sequence, agent]))

    def contains(self, sequence: np.ndarray, agent: np.ndarray, frame: np.ndarray,
                 codes: np.ndarray | None = None) -> np.ndarray:
        """Whether each (sequence, agent, frame) has a row; ``codes`` (from :meth:`pairs`, broadcast against
        ``frame``) stands for the pairs."""
        codes = self.pairs(sequence, agent) if codes is None else codes
        frame = np.asarray(frame, dtype=np.int64)
        ok = (codes >= 0) & (frame >= 0) & (frame < self._span)
        q = codes.astype(np.int64) * self._span + frame
        if len(self._keys) == 0:
            return np.zeros(q.shape, dtype=bool)
        pos = np.clip(np.searchsorted(self._keys, q), 0, len(self._keys) - 1)
        return ok & (self._keys[pos] == q)
