"""The per-sequence work of a conversion, in this process or in a pool of worker processes.

Each sequence is read by its converter, resampled into a track table and indexed into windows (and the
source's own scenes) for every frame setting. :func:`processed` yields the results in the order of the sequence
list whatever the number of workers, so the output bytes do not depend on it.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

import pyarrow as pa

from .converters.base import Converter, SequenceRef
from .converters.registry import get_converter
from .errors import UnihumotionError
from .schema import FrameSetting
from .tables import compact, expand, sequence_table
from .windows import WINDOW_INPUT, scene_table, window_table


@dataclass(frozen=True)
class Job:
    """What every sequence of one conversion goes through (sent once to each worker)."""

    target_fps: Fraction
    max_gap: int
    settings: tuple[FrameSetting, ...]
    stride: int


class Processed(NamedTuple):
    """One sequence, converted: its track rows, one window table per frame setting, the source's scenes as
    (table, number left out) per setting (empty when it defines none), and its source rate."""

    table: pa.Table
    windows: list[pa.Table]
    scenes: list[tuple[pa.Table, int]]
    source_fps: float


def process(conv: Converter, ref: SequenceRef, job: Job) -> Processed:
    """Read one sequence, resample it, and index its windows (and scenes) for every frame setting."""
    seq = conv.read(ref)
    table = sequence_table(seq, job.target_fps, job.max_gap)
    light = table.select(WINDOW_INPUT)
    windows = [window_table(light, fs, job.target_fps, job.stride) for fs in job.settings]
    scenes = [scene_table(seq.scenes, seq.name, light, fs, job.target_fps, seq.source_fps)
              for fs in job.settings] if seq.scenes else []
    return Processed(table, windows, scenes, float(seq.source_fps))


def processed(conv: Converter, dataset: str, raw: Path, options: dict[str, Any], refs: list[SequenceRef],
              job: Job, workers: int) -> Iterator[Processed]:
    """Processed sequences in the order of ``refs``: here with one worker, else in a pool of ``workers``
    processes (each builds its own converter from ``dataset``, ``raw`` and ``options``)."""
    if workers <= 1:
        for ref in refs:
            yield process(conv, ref, job)
        return
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(workers, _init_worker, (dataset, str(raw), options, job)) as pool:
        for result, error in pool.imap(_process_in_worker, refs, chunksize=1):
            if error is not None:
                raise UnihumotionError(error)
            yield _expanded(result)


_WORKER: dict[str, Any] = {}  # this worker process's converter and job


def _init_worker(dataset: str, raw: str, options: dict[str, Any], job: Job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and ends the pool
    _WORKER.update(conv=get_converter(dataset)(raw, **options), job=job)


def _process_in_worker(ref: SequenceRef) -> tuple[Processed | None, str | None]:
    try:
        return _compacted(process(_WORKER["conv"], ref, _WORKER["job"])), None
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
