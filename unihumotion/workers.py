"""The per-sequence work of a conversion, in this process or in a pool of worker processes.

The sequence list is cut into chunks (:func:`chunks`: consecutive sequences of one split, about a sixteenth of
the raw bytes each), and each chunk is converted where it runs (:func:`convert_chunk`): its sequences are read by
the converter, resampled into track tables and indexed into windows (and the source's own scenes) for every frame
setting, and its track rows are written into the chunk's own shard parts, their normalisation statistics
computed on the way. Consecutive sequences of one raw file
are handled as one batch inside a chunk (:func:`batches`: one table and one window index for many short
sequences, as NBA's 30-frame samples are). :func:`converted` yields the chunks in the order of the sequence list
whatever the number of workers, and the chunks depend only on the sequences and the raw files' sizes, so the
output bytes do not depend on the number of workers.
"""

from __future__ import annotations

import importlib.abc
import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from .converters.base import Converter, SequenceRef
from .converters.registry import get_converter
from .errors import UnihumotionError
from .normstats import Accumulator
from .schema import FrameSetting
from .sequence import Sequence
from .shards import TrackShardWriter
from .staging import warn
from .tables import check_dense_cells, compact, expand, sequences_table
from .windows import WINDOW_INPUT, scene_table, window_table


@dataclass(frozen=True)
class Job:
    """What every sequence of one conversion goes through (sent once to each worker)."""

    target_fps: Fraction
    max_gap: int
    settings: tuple[FrameSetting, ...]
    stride: int
    stage: str  # where the track parts are written
    dataset: str
    fmt: str
    max_rows: int  # per track part


BATCH_LIMIT = 64
"""At most this many sequences in one batch (they are in memory together)."""

CHUNKS = 16
"""A conversion is cut into about this many chunks (the units of work a worker takes) ..."""
CHUNK_BYTES = (4 << 20, 64 << 20)
"""... each of at least and at most this many bytes of raw files: a small dataset is one chunk per split."""


class Processed(NamedTuple):
    """A batch of sequences, converted: their track rows one sequence after another, each sequence's number of
    rows (one entry per sequence), one window table per frame setting, the source's scenes as (table, number left
    out) per setting (empty when it defines none), and the source rates."""

    table: pa.Table
    lengths: tuple[int, ...]
    windows: list[pa.Table]
    scenes: list[tuple[pa.Table, int]]
    source_fps: tuple[float, ...]
    sources: tuple[tuple[str, dict[str, Any]], ...] = ()  # (sequence, its manifest ``sources`` entry)


def batches(refs: list[SequenceRef]) -> list[list[SequenceRef]]:
    """The refs in order, consecutive ones of the same raw file and split grouped (at most :data:`BATCH_LIMIT`)."""
    out: list[list[SequenceRef]] = []
    for ref in refs:
        last = out[-1][-1] if out else None
        if last is not None and len(out[-1]) < BATCH_LIMIT and (last.path, last.split) == (ref.path, ref.split):
            out[-1].append(ref)
        else:
            out.append([ref])
    return out


def chunks(refs: list[SequenceRef]) -> list[list[SequenceRef]]:
    """The refs in order, cut into runs of consecutive refs of one split of about ``1 / CHUNKS`` of the raw bytes
    each (within :data:`CHUNK_BYTES`; a file holding several sequences counts its size evenly among them)."""
    per_file: dict[str, int] = {}
    for ref in refs:
        per_file[ref.path] = per_file.get(ref.path, 0) + 1
    size = {path: _file_size(path) / n for path, n in per_file.items()}
    lo, hi = CHUNK_BYTES
    target = min(max(sum(size[r.path] for r in refs) / CHUNKS, lo), hi)
    out: list[list[SequenceRef]] = []
    filled = 0.0
    for ref in refs:
        if out and out[-1][-1].split == ref.split and filled < target:
            out[-1].append(ref)
            filled += size[ref.path]
        else:
            out.append([ref])
            filled = size[ref.path]
    return out


def _file_size(path: str) -> int:
    try:
        return os.stat(path).st_size
    except OSError:  # the converter names the file when it reads it
        return 0


def process(conv: Converter, refs: list[SequenceRef], job: Job) -> Processed:
    """Read a batch of sequences (one split), resample them, and index their windows (and scenes) for every
    frame setting."""
    seqs = [conv.read(ref) for ref in refs]
    table, lengths = sequences_table(seqs, job.target_fps, job.max_gap)
    if job.fmt == "hdf5":  # dense per-sequence arrays: bounded before the writer allocates them
        agent, frame = table.column("agent").to_numpy(), table.column("frame").to_numpy()
        for seq, lo, n in zip(seqs, np.cumsum([0, *lengths]), lengths):
            check_dense_cells(agent[lo:lo + n], frame[lo:lo + n], seq.name, seq.source or None)
    light = table.select(WINDOW_INPUT)
    windows = [window_table(light, fs, job.target_fps, job.stride) for fs in job.settings]
    per_sequence = []
    for seq, lo, n in zip(seqs, np.cumsum([0, *lengths]), lengths):
        if seq.scenes:
            dropped: list[int] = []
            per_sequence.append([scene_table(seq.scenes, seq.name, light.slice(int(lo), n), fs, job.target_fps,
                                             seq.source_fps, dropped) for fs in job.settings])
            if dropped:
                warn_dropped_scenes(seq, dropped)
    scenes = [(pa.concat_tables([t for t, _ in got]), sum(k for _, k in got)) for got in zip(*per_sequence)]
    return Processed(table, tuple(lengths), windows, scenes, tuple(float(q.source_fps) for q in seqs),
                     tuple(sequence_source(conv.raw, q) for q in seqs))


def warn_dropped_scenes(seq: Sequence, dropped: list[int]) -> None:
    """One warning line for a raw file whose scene records were left out (counted in the manifest's
    ``source_scenes_left_out``), naming the first one."""
    ids = list(dict.fromkeys(dropped))
    warn(f"{seq.source or seq.name}: {len(ids)} of {len(seq.scenes)} scene records left out, their primary "
         f"pedestrian lacking a trajectory on some frame from s to e (first: scene {ids[0]})")


def sequence_source(raw: Path, seq: Sequence) -> tuple[str, dict[str, Any]]:
    """A sequence's manifest ``sources`` entry: its raw file (relative to ``raw``), first and last source frame
    number (the source's own numbering), the frame number of source sample 0 (``frame_offset``), frame step and
    source fps."""
    file = Path(seq.source or "")
    try:
        rel = file.relative_to(raw if raw.is_dir() else raw.parent).as_posix()
    except ValueError:
        rel = file.as_posix()
    frames = [a.frames for a in seq.agents if len(a.frames)]
    first = min(int(f[0]) for f in frames) if frames else 0
    last = max(int(f[-1]) for f in frames) if frames else 0
    step, off = seq.frame_step, seq.frame_offset
    return seq.name, {"file": rel, "first_frame": off + first * step, "last_frame": off + last * step,
                      "frame_offset": off, "frame_step": step, "source_fps": float(seq.source_fps)}


class Converted(NamedTuple):
    """One chunk, converted: its track parts (paths relative to the stage, rows), the manifest counts, the window
    tables per frame setting and the source's scenes per setting (one table per batch), the source scenes left out,
    the source rates, how many sequences it had, their manifest ``sources`` entries, and the normalisation
    statistics of its track rows (finished: the main process merges them in the order of the chunks)."""

    split: str
    parts: list[tuple[str, int]]
    sequences: int
    agents: int
    frames: int
    windows: list[list[pa.Table]]
    scenes: list[list[pa.Table]]
    scenes_left_out: int
    source_fps: tuple[float, ...]
    refs: int
    sources: tuple[tuple[str, dict[str, Any]], ...] = ()
    stats: Accumulator | None = None


def convert_chunk(conv: Converter, refs: list[SequenceRef], job: Job, chunk: int,
                  progress: Callable[[int], None] | None = None) -> Converted:
    """Convert the refs of chunk number ``chunk`` (one split) batch by batch, writing their track rows sequence by
    sequence into the chunk's parts (a part never splits a sequence); ``progress`` is told each batch's size."""
    split = refs[0].split
    writer = TrackShardWriter(Path(job.stage), job.dataset, split, job.fmt, max_rows=job.max_rows, chunk=chunk)
    windows: list[list[pa.Table]] = [[] for _ in job.settings]
    scenes: list[list[pa.Table]] = [[] for _ in job.settings]
    sequences = agents = frames = left_out = 0
    rates: list[float] = []
    sources: list[tuple[str, dict[str, Any]]] = []
    stats = Accumulator()
    try:
        for batch in batches(refs):
            p = process(conv, batch, job)
            rates += p.source_fps
            sources += [src for src, n in zip(p.sources, p.lengths) if n]
            if progress is not None:
                progress(len(batch))
            if p.table.num_rows == 0:
                continue
            starts = np.cumsum([0, *p.lengths[:-1]])
            for lo, n in zip(starts, p.lengths):
                if n:
                    writer.write(p.table.slice(int(lo), n))
            stats.add_table(p.table)  # the rows just written, in order
            agent = p.table.column("agent").to_numpy()
            new_agent = np.concatenate([[True], agent[1:] != agent[:-1]])
            new_agent[starts[np.asarray(p.lengths) > 0]] = True  # (sorted by agent within each sequence)
            sequences += sum(1 for n in p.lengths if n)
            agents += int(new_agent.sum())
            frames += p.table.num_rows
            for got, w in zip(windows, p.windows):
                got.append(w)
            for got, (sc, k) in zip(scenes, p.scenes):
                if sc.num_rows:
                    got.append(sc)
                left_out += k
    finally:
        parts = writer.close()
    return Converted(split, parts, sequences, agents, frames, windows, scenes, left_out, tuple(rates), len(refs),
                     tuple(sources), stats.finish())


def converted(conv: Converter, raw: Path, options: dict[str, Any], refs: list[SequenceRef], job: Job,
              workers: int, progress: Callable[[int], None] | None = None) -> Iterator[Converted]:
    """The chunks of ``refs`` (:func:`chunks`), converted, in order: here with one worker, else in a pool of
    ``workers`` processes (each builds its own converter from ``job.dataset``, ``raw`` and ``options``, and writes
    its chunks' track parts itself). ``progress`` is told how many sequences are done, batch by batch here and chunk
    by chunk from a pool."""
    work = list(enumerate(chunks(refs)))
    if workers <= 1 or len(work) == 1:
        for i, chunk in work:
            yield convert_chunk(conv, chunk, job, i, progress)
        return
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    if ctx.get_start_method() == "fork":  # pyarrow imports pandas on its first numpy conversion (0.25 s): here,
        pa.array(np.zeros(1))  # not per worker, unless pandas is hidden (pandas_hidden)
    with ctx.Pool(min(workers, len(work)), _init_worker, (str(raw), options, job)) as pool:
        for result, error in pool.imap(_convert_in_worker, work, chunksize=1):
            if error is not None:
                raise UnihumotionError(error)
            if progress is not None:
                progress(result.refs)
            yield _expanded(result)


class _NoPandas(importlib.abc.MetaPathFinder):
    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"pandas is hidden while converting: {name}", name=name)
        return None


@contextmanager
def pandas_hidden() -> Iterator[None]:
    """pandas cannot be imported inside (unless it already is), in this process and the workers forked inside.

    pyarrow imports pandas (0.25 s) on its first conversion of a numpy array, only to ask whether the array is a
    pandas object, and a conversion needs no pandas (:class:`unihumotion.tables.RowLookup` looks up one
    sequence's rows with numpy). pyarrow then takes pandas for missing until it is asked for a pandas object, so
    the ``convert`` command, which ends after its conversion, converts inside; :func:`convert_dataset` called from
    Python does not."""
    if "pandas" in sys.modules:
        yield
        return
    finder = _NoPandas()
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)


_WORKER: dict[str, Any] = {}  # this worker process's converter and job


def _init_worker(raw: str, options: dict[str, Any], job: Job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and ends the pool
    _WORKER.update(conv=get_converter(job.dataset)(raw, **options), job=job)


def _convert_in_worker(work: tuple[int, list[SequenceRef]]) -> tuple[Converted | None, str | None]:
    chunk, refs = work
    try:
        return _compacted(convert_chunk(_WORKER["conv"], refs, _WORKER["job"], chunk)), None
    except UnihumotionError as err:  # sent back as text: the main process raises it
        return None, str(err)


def _compacted(c: Converted) -> Converted:
    """What a worker sends back: every table without its constant columns (see :func:`unihumotion.tables.compact`)."""
    return c._replace(windows=[[compact(w) for w in ws] for ws in c.windows],
                      scenes=[[compact(t) for t in ts] for ts in c.scenes])


def _expanded(c: Converted) -> Converted:
    """Undo :func:`_compacted` in the main process."""
    return c._replace(windows=[[expand(w) for w in ws] for ws in c.windows],
                      scenes=[[expand(t) for t in ts] for ts in c.scenes])
