"""The per-sequence work of a conversion, in this process or in a pool of worker processes.

Each sequence is read by its converter, resampled into a track table and indexed into windows (and the
source's own scenes) for every frame setting. Consecutive sequences of one raw file and split are handled as
one batch (:func:`batches`: one table and one window index for many short sequences, as NBA's 30-frame samples
are). :func:`processed` yields the batches in the order of the sequence list whatever the number of workers, so
the output bytes do not depend on it.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from .converters.base import Converter, SequenceRef
from .converters.registry import get_converter
from .errors import UnihumotionError
from .schema import FrameSetting
from .tables import compact, expand, sequences_table
from .windows import WINDOW_INPUT, scene_table, window_table


@dataclass(frozen=True)
class Job:
    """What every sequence of one conversion goes through (sent once to each worker)."""

    target_fps: Fraction
    max_gap: int
    settings: tuple[FrameSetting, ...]
    stride: int


BATCH_LIMIT = 64
"""At most this many sequences in one batch (they are in memory together)."""


class Processed(NamedTuple):
    """A batch of sequences, converted: their track rows one sequence after another, each sequence's number of
    rows (one entry per sequence), one window table per frame setting, the source's scenes as (table, number left
    out) per setting (empty when it defines none), and the source rates."""

    table: pa.Table
    lengths: tuple[int, ...]
    windows: list[pa.Table]
    scenes: list[tuple[pa.Table, int]]
    source_fps: tuple[float, ...]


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


def process(conv: Converter, refs: list[SequenceRef], job: Job) -> Processed:
    """Read a batch of sequences (one split), resample them, and index their windows (and scenes) for every
    frame setting."""
    seqs = [conv.read(ref) for ref in refs]
    table, lengths = sequences_table(seqs, job.target_fps, job.max_gap)
    light = table.select(WINDOW_INPUT)
    windows = [window_table(light, fs, job.target_fps, job.stride) for fs in job.settings]
    per_sequence = [[scene_table(seq.scenes, seq.name, light.slice(int(lo), n), fs, job.target_fps, seq.source_fps)
                     for fs in job.settings]
                    for seq, lo, n in zip(seqs, np.cumsum([0, *lengths]), lengths) if seq.scenes]
    scenes = [(pa.concat_tables([t for t, _ in got]), sum(k for _, k in got)) for got in zip(*per_sequence)]
    return Processed(table, tuple(lengths), windows, scenes, tuple(float(q.source_fps) for q in seqs))


def processed(conv: Converter, dataset: str, raw: Path, options: dict[str, Any], refs: list[SequenceRef],
              job: Job, workers: int) -> Iterator[Processed]:
    """Processed batches (:func:`batches`) in the order of ``refs``: here with one worker, else in a pool of
    ``workers`` processes (each builds its own converter from ``dataset``, ``raw`` and ``options``)."""
    if workers <= 1:
        for batch in batches(refs):
            yield process(conv, batch, job)
        return
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(workers, _init_worker, (dataset, str(raw), options, job)) as pool:
        for result, error in pool.imap(_process_in_worker, batches(refs), chunksize=1):
            if error is not None:
                raise UnihumotionError(error)
            yield _expanded(result)


_WORKER: dict[str, Any] = {}  # this worker process's converter and job


def _init_worker(dataset: str, raw: str, options: dict[str, Any], job: Job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and ends the pool
    _WORKER.update(conv=get_converter(dataset)(raw, **options), job=job)


def _process_in_worker(refs: list[SequenceRef]) -> tuple[Processed | None, str | None]:
    try:
        return _compacted(process(_WORKER["conv"], refs, _WORKER["job"])), None
    except UnihumotionError as err:  # sent back as text: the main process raises it
        return None, str(err)


def _compacted(p: Processed) -> Processed:
    """What a worker sends back: every table without its constant columns (see :func:`unihumotion.tables.compact`)."""
    return p._replace(table=compact(p.table), windows=[compact(w) for w in p.windows],
                      scenes=[(compact(t), left_out) for t, left_out in p.scenes])


def _expanded(p: Processed) -> Processed:
    """Undo :func:`_compacted` in the main process."""
    return p._replace(table=expand(p.table), windows=[expand(w) for w in p.windows],
                      scenes=[(expand(t), left_out) for t, left_out in p.scenes])
