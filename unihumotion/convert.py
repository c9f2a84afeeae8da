"""Convert one raw dataset into OUT: the pipeline every converter goes through, in four steps.

1. :func:`plan_conversion` checks the raw folder and the options, and lists the sequences to convert (after
   ``--split`` and the ``--num-shards`` slice);
2. under OUT's lock, in a staged copy of it (:mod:`unihumotion.staging`), the manifest loses what it held of the
   dataset;
3. every sequence is read, resampled, indexed and its track rows written (:mod:`unihumotion.workers`, chunk by
   chunk, in this process or in workers), and :class:`_Collected` numbers the chunks' track parts in the order
   of the list and keeps their windows and scenes;
4. the window and scene indexes are written, the dataset's manifest entry made, and the staged OUT swapped in.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import stat
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import pyarrow as pa

from .cliutil import progress_bar
from .converters.base import SYNTH_MARKER, Converter, SequenceRef
from .converters.registry import get_converter
from .errors import UnihumotionError
from .manifest import DatasetEntry, Manifest
from .normstats import Accumulator
from .outfiles import write_windows, written_entry
from .paths import check_sequence_name, inside
from .rawio import file_kind
from .schema import FrameSetting, exact_fps, fps_label, get_schema
from .shards import MANIFEST, track_shard_path
from .staging import locked_output, staged_output, warn
from .workers import Converted, Job, converted


@dataclass(frozen=True)
class ConvertOptions:
    """The options of one conversion (those of ``unihumotion convert``), with the command's defaults.

    ``options`` are the converter's own (``--local``, ...). A symlink under RAW that leads outside it is refused
    unless ``follow_symlinks`` (then one warning). ``lock_timeout``: seconds to wait for another process writing
    OUT (None: as long as it takes). ``progress``: a bar on stderr (None: when stderr is a terminal; True forces
    it; False: none).
    """

    fps: float | None = None
    settings: list[str] | tuple[str, ...] | None = None
    fmt: str = "parquet"
    split: str | tuple[str, ...] | None = None
    workers: int = 1
    overwrite: bool = False
    stride: int = 1
    max_gap: int = 2
    num_shards: int = 1
    shard_index: int = 0
    options: dict[str, Any] | None = None
    max_rows_per_shard: int = 2_000_000
    progress: bool | None = False
    follow_symlinks: bool = False
    lock_timeout: float | None = None


@dataclass(frozen=True)
class ConversionPlan:
    """What :func:`plan_conversion` checked and decided: the converter, the rates and the sequences."""

    dataset: str
    raw: Path
    conv: Converter
    options: dict[str, Any]  # the converter's options that were given
    target_fps: Fraction
    settings: tuple[FrameSetting, ...]
    refs: list[SequenceRef]


def convert_dataset(dataset: str, raw: str | Path, out: str | Path, opts: ConvertOptions | None = None,
                    **overrides: Any) -> DatasetEntry:
    """Convert the raw dataset at ``raw`` into ``out`` (merging with the datasets already there).

    ``opts``, or the same as keywords (``fmt="hdf5", workers=2``; keywords override ``opts``): see
    :class:`ConvertOptions`. Returns the dataset's new manifest entry.
    """
    opts = dataclasses.replace(opts or ConvertOptions(), **overrides)
    plan = plan_conversion(dataset, Path(raw), opts)
    out = Path(out)
    # the manifest is read under the lock, so a concurrent conversion into OUT cannot be lost
    with locked_output(out, opts.lock_timeout), staged_output(out) as stage:
        manifest = _manifest_without(out, stage, dataset, opts.overwrite)
        collected = _convert_sequences(plan, stage, opts)
        _write_indexes(stage, manifest, plan, collected, opts.fmt)
        entry = _dataset_entry(plan, collected, opts)
        manifest.datasets[dataset] = entry
        manifest.save(stage)
    return entry


# ---------------------------------------------------------------- 1. plan


def plan_conversion(dataset: str, raw: Path, opts: ConvertOptions) -> ConversionPlan:
    """Check everything that can be checked before OUT is touched, and list the sequences to convert."""
    schema = get_schema()
    options = {k: v for k, v in (opts.options or {}).items() if v is not None}
    cls = get_converter(dataset)
    if not raw.exists():
        raise UnihumotionError("raw data not found", raw)
    if raw.is_dir() and not any(raw.iterdir()):
        raise UnihumotionError("raw data directory is empty", raw)
    check_raw_symlinks(raw, opts.follow_symlinks)
    conv = cls(raw, **options)
    spec = schema.dataset(dataset)
    if opts.fps is not None:
        target_fps = exact_fps(opts.fps, "--fps")
    elif spec is not None:
        target_fps = spec.default_fps
    else:
        raise UnihumotionError(f"dataset {dataset!r} has no default fps in the schema: pass --fps")
    if target_fps > schema.max_fps:
        raise UnihumotionError(f"--fps {fps_label(target_fps)} exceeds the schema's maximum of {schema.max_fps} fps")
    names = list(opts.settings) if opts.settings else list(spec.settings if spec else [])
    settings = tuple(schema.frame_setting(s) for s in names)
    for fs in settings:
        fs.step_at(target_fps)  # refuse early, with the --fps to use
    if opts.fmt not in ("parquet", "hdf5"):
        raise UnihumotionError(f"unknown --format {opts.fmt!r}; choose parquet or hdf5")
    if opts.stride < 1 or opts.max_gap < 0 or opts.workers < 1:
        raise UnihumotionError("--stride and --workers must be >= 1 and --max-gap >= 0")
    listed = conv.sequences()
    for r in listed:  # the one rule for sequence names (unihumotion.paths), before anything is converted
        check_sequence_name(r.name, where=r.path)
    refs = shard_slice(apply_splits(listed, opts.split), opts.num_shards, opts.shard_index)
    if not refs:
        raise UnihumotionError(f"no {dataset} sequences found (after --split / --shard-index)", raw)
    return ConversionPlan(dataset, raw, conv, options, target_fps, settings, refs)


def parse_split_overrides(split: str | tuple[str, ...] | list[str] | None) -> tuple[str | None, dict[str, str]]:
    """``--split test`` applies to every sequence; ``--split NAME=test`` to the sequences named NAME."""
    if split is None:
        return None, {}
    items = [split] if isinstance(split, str) else list(split)
    every, named = None, {}
    for item in items:
        for part in item.split(","):
            part = part.strip()
            if not part:
                continue
            if "=" in part:
                name, _, value = part.partition("=")
                named[name.strip()] = value.strip()
            else:
                every = part
    return every, named


def apply_splits(refs: list[SequenceRef], split: str | tuple[str, ...] | None) -> list[SequenceRef]:
    """The sequences with ``--split`` applied, sorted by (split, name)."""
    every, named = parse_split_overrides(split)
    out = []
    for r in refs:
        new = named.get(r.name, every)
        out.append(dataclasses.replace(r, split=new) if new else r)
    unknown = set(named) - {r.name for r in refs}
    if unknown:
        raise UnihumotionError(f"--split names unknown sequence(s): {', '.join(sorted(unknown))}")
    return sorted(out, key=lambda r: (r.split, r.name))


def shard_slice(refs: list[SequenceRef], num_shards: int, shard_index: int) -> list[SequenceRef]:
    """A deterministic contiguous 1/K slice of the sorted sequence list (merge keeps the global order)."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise UnihumotionError(f"--shard-index must be in 0..{num_shards - 1}, got {shard_index}")
    n = len(refs)
    return refs[shard_index * n // num_shards:(shard_index + 1) * n // num_shards]


def _check_file_kind(path: str | Path, follow: bool) -> None:
    """Refuse, naming it, an entry of RAW that is neither a regular file nor a folder (a FIFO would hang the
    conversion, a device never end); a dangling symlink is left to the converter."""
    try:
        mode = os.stat(path, follow_symlinks=follow).st_mode
    except OSError:
        return
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise UnihumotionError(f"not a regular file or a folder ({file_kind(mode)}): refused", path)


def check_raw_symlinks(raw: Path, follow: bool = False) -> int:
    """Refuse a symlink under ``raw`` (file or folder) that resolves outside ``raw``, naming it, unless
    ``follow``: then print one warning line and go on. Symlinks that stay inside ``raw`` are fine. Anything
    under ``raw`` (or ``raw`` itself) that is not a regular file or a folder (a FIFO, a device, a socket) is
    refused, naming it. Returns how many symlinks lead outside."""
    _check_file_kind(raw, follow=True)
    if not raw.is_dir():
        return 0
    base = raw.resolve()
    outside: list[tuple[str, Path]] = []
    stack = [str(raw)]
    while stack:
        try:
            with os.scandir(stack.pop()) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError:
            continue  # an unreadable folder: the converter reports it when it gets there
        for e in entries:
            if e.is_symlink():
                target = Path(e.path).resolve()
                if target != base and base not in target.parents:
                    if not follow:
                        raise UnihumotionError(f"symlink leads outside the raw folder (to {target}); "
                                               f"pass --follow-symlinks to read it anyway", e.path)
                    outside.append((e.path, target))
                _check_file_kind(e.path, follow=True)
            elif e.is_dir(follow_symlinks=False):
                stack.append(e.path)
            else:
                _check_file_kind(e.path, follow=False)
    if outside:
        first, target = outside[0]
        more = f" and {len(outside) - 1} more" if len(outside) > 1 else ""
        warn(f"following {len(outside)} symlink(s) that lead outside {raw} ({first} -> {target}{more})")
    return len(outside)


# ---------------------------------------------------------------- 2. the manifest without the dataset


def _manifest_without(out: Path, stage: Path, dataset: str, overwrite: bool) -> Manifest:
    """OUT's manifest (a new one if OUT has none) with ``dataset`` and its files removed from the stage."""
    manifest = Manifest.load(out) if (out / MANIFEST).exists() else Manifest.new()
    if dataset in manifest.datasets and not overwrite:
        raise UnihumotionError(f"already holds dataset {dataset!r}: pass --overwrite to replace it", out)
    for entry in [s for s in manifest.shards if s.dataset == dataset]:
        inside(stage, entry.path, "shard path", out / MANIFEST).unlink(missing_ok=True)
    for sub in ("tracks", "windows"):
        shutil.rmtree(stage / sub / dataset, ignore_errors=True)
    manifest.drop_dataset(dataset)
    return manifest


# ---------------------------------------------------------------- 3. the sequences


@dataclass
class _Collected:
    """What the converted chunks add up to: the track parts per split (renamed ``part-NNNNN`` in the order of the
    chunks), the window and scene tables per (split, setting), the counts of the manifest entry, and the
    normalisation statistics per split (the chunks' merged in their order)."""

    stage: Path
    dataset: str
    fmt: str
    settings: tuple[FrameSetting, ...]
    shards: dict[str, list[tuple[str, int]]] = field(default_factory=dict)
    windows: dict[tuple[str, str], list[pa.Table]] = field(default_factory=dict)
    scenes: dict[tuple[str, str], list[pa.Table]] = field(default_factory=dict)
    scenes_left_out: int = 0  # source scenes whose ego lacks a trajectory on some frame (e.g. cut by --max-gap)
    counts: dict[str, dict[str, int]] = field(default_factory=lambda: {"sequences": {}, "agents": {}, "frames": {}})
    source_rates: set[float] = field(default_factory=set)
    sources: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    stats: dict[str, Accumulator] = field(default_factory=dict)

    def add(self, c: Converted) -> None:
        self.source_rates.update(c.source_fps)
        if c.sources:
            self.sources.setdefault(c.split, {}).update(c.sources)
        self.scenes_left_out += c.scenes_left_out
        if not c.frames:
            return
        sp = c.split
        parts = self.shards.setdefault(sp, [])
        for rel, rows in c.parts:
            final = track_shard_path(self.dataset, sp, len(parts), self.fmt)
            os.replace(self.stage / rel, self.stage / final)
            parts.append((final, rows))
        for what in ("sequences", "agents", "frames"):
            self.counts[what][sp] = self.counts[what].get(sp, 0) + getattr(c, what)
        if c.stats is not None:
            self.stats.setdefault(sp, Accumulator()).merge(c.stats)
        for fs, ws, ss in zip(self.settings, c.windows, c.scenes):
            self.windows.setdefault((sp, fs.name), []).extend(ws)
            if ss:
                self.scenes.setdefault((sp, fs.name), []).extend(ss)


def _convert_sequences(plan: ConversionPlan, stage: Path, opts: ConvertOptions) -> _Collected:
    """Convert every planned sequence (with ``opts.workers`` processes), writing the track shards into the stage."""
    collected = _Collected(stage, plan.dataset, opts.fmt, plan.settings)
    job = Job(plan.target_fps, opts.max_gap, plan.settings, opts.stride, str(stage), plan.dataset, opts.fmt,
              opts.max_rows_per_shard)
    with progress_bar(len(plan.refs), f"converting {plan.dataset}", opts.progress, unit="seq") as bar:
        for chunk in converted(plan.conv, plan.raw, plan.options, plan.refs, job, opts.workers,
                               bar.update):
            collected.add(chunk)
    if not collected.shards:
        raise UnihumotionError(f"no track rows were produced from {len(plan.refs)} sequence(s)", plan.raw)
    return collected


# ---------------------------------------------------------------- 4. indexes and the manifest entry


def _write_indexes(stage: Path, manifest: Manifest, plan: ConversionPlan, collected: _Collected, fmt: str) -> None:
    """Record the track shards, write the window and scene indexes of every split, record the settings."""
    for sp, parts in sorted(collected.shards.items()):
        for rel, rows in parts:
            manifest.shards.append(written_entry(stage, rel, rows, fmt, "tracks", plan.dataset, sp))
        for fs in plan.settings:
            write_windows(stage, manifest, plan.dataset, sp, fs.name, collected.windows.get((sp, fs.name), []))
            if (sp, fs.name) in collected.scenes:
                write_windows(stage, manifest, plan.dataset, sp, fs.name, collected.scenes[(sp, fs.name)],
                              kind="scenes")
    for fs in plan.settings:
        manifest.frame_settings[fs.name] = fs.to_dict()


def _dataset_entry(plan: ConversionPlan, collected: _Collected, opts: ConvertOptions) -> DatasetEntry:
    """The manifest entry of the converted dataset; the converter is recorded by its registry name, its dataset card
    copied, and the normalisation statistics of each split (computed where its chunks were converted)."""
    slice_info = {"num_shards": opts.num_shards, "shard_index": opts.shard_index} if opts.num_shards > 1 else {}
    left_out = {"source_scenes_left_out": collected.scenes_left_out} if collected.scenes_left_out else {}
    return DatasetEntry(
        converter=plan.dataset,
        source_fps=sorted(collected.source_rates),
        target_fps=float(plan.target_fps),
        splits=sorted(collected.shards),
        sequences=collected.counts["sequences"],
        agents=collected.counts["agents"],
        frames=collected.counts["frames"],
        settings=[fs.name for fs in plan.settings],
        stride=opts.stride,
        max_gap=opts.max_gap,
        options={k: str(v) if isinstance(v, Path) else v for k, v in sorted(plan.options.items())},
        info=plan.conv.manifest_info() | slice_info | left_out,
        synthetic=_is_synthetic(plan.raw),
        format=opts.fmt,
        sources={sp: dict(sorted(seqs.items())) for sp, seqs in sorted(collected.sources.items())},
        card=plan.conv.card.to_dict() if plan.conv.card is not None else {},
        stats={sp: collected.stats[sp].result() for sp in sorted(collected.shards)},
    )


def _is_synthetic(raw: Path) -> bool:
    return (raw if raw.is_dir() else raw.parent).joinpath(SYNTH_MARKER).exists()


def write_synth_marker(raw: Path, dataset: str, seed: int, size: int) -> None:
    """Mark a raw tree as synthetic so conversions record it (the stats table shows it)."""
    raw.mkdir(parents=True, exist_ok=True)
    (raw / SYNTH_MARKER).write_text(json.dumps({"dataset": dataset, "seed": seed, "size": size,
                                                "generator": "unihumotion synth"}, indent=2) + "\n")
