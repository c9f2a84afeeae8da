"""The conversion pipeline shared by every converter: list, slice, read, resample, write, index, commit.

A conversion stages its output in a temporary directory next to OUT (holding hard links to what OUT already
has) and swaps it into place only at the end, so a conversion that fails or is killed leaves OUT as it was.
Every command that rewrites OUT holds its lock (``unihumotion.locking``) from reading the manifest to the
swap, and first repairs what a killed swap left (see ``_recover_output``).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import functools
import glob
import inspect
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import sys
from collections.abc import Callable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.compute as pc

from converters.base import SYNTH_MARKER, Converter, SequenceRef
from converters.registry import get_converter

from .cliutil import progress_bar
from .errors import UnihumotionError
from .locking import lock_output, lock_outputs
from .manifest import DatasetEntry, Manifest, ShardEntry
from .paths import check_name, inside
from .schema import FrameSetting, exact_fps, fps_label, get_schema
from .shards import (
    MANIFEST,
    TrackShardWriter,
    read_track_shard,
    read_window_table,
    sha256_file,
    track_shard_path,
    window_path,
    write_parquet_atomic,
)
from .tables import dense_to_table, sequence_table, table_to_dense
from .windows import scene_table, window_table

F = TypeVar("F", bound=Callable[..., Any])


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


# ---------------------------------------------------------------- staging (atomic output)


@contextlib.contextmanager
def locked_output(out: str | Path, timeout: float | None = None) -> Iterator[Path]:
    """Hold the lock on ``out`` and repair what a killed swap left next to it; yield ``out``.

    Everything that reads OUT's manifest in order to rewrite it must do so inside this block.
    """
    out = Path(out)
    with lock_output(out, timeout=timeout):
        _recover_output(out)
        yield out


def holds_lock(exclusive: str, shared: str | None = None) -> Callable[[F], F]:
    """Decorate a function that rewrites the directory named by its argument ``exclusive``: it runs under
    that directory's lock (after recovery, see :func:`locked_output`), and under shared locks on the
    directories it reads, named by argument ``shared`` (one path or a list)."""
    def deco(fn: F) -> F:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            bound = sig.bind(*args, **kwargs)
            target = Path(bound.arguments[exclusive])
            readers = bound.arguments.get(shared) if shared else None
            readers = [] if readers is None else [readers] if isinstance(readers, (str, os.PathLike)) else readers
            with lock_outputs([target], [Path(r) for r in readers]):
                _recover_output(target)
                return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return deco


@contextlib.contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """Yield a staging directory that starts as a hard-linked copy of ``out``; swap it in on success.

    Holds the lock on ``out`` throughout (re-entrant, so callers that loaded the manifest under
    :func:`locked_output` keep it). The swap is one atomic exchange where the OS offers it; otherwise two
    renames behind a journal, so that recovery either restores the old OUT or finds the new one in place.
    """
    out = Path(out)
    with locked_output(out):
        stage = out.parent / f".{out.name}.staging-{os.getpid()}"
        if stage.exists():
            shutil.rmtree(stage)
        if out.exists() and any(out.iterdir()) and not (out / MANIFEST).exists():
            raise UnihumotionError("exists and is not a unihumotion dataset (no manifest.json); choose another OUT", out)
        try:
            if out.exists():
                shutil.copytree(out, stage, copy_function=_link_or_copy)
            else:
                stage.mkdir()
            yield stage
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        try:
            _swap_in(stage, out)
        except BaseException:
            if out.exists():  # the swap did not happen (or was undone): the stage is not needed
                shutil.rmtree(stage, ignore_errors=True)
            raise


def _link_or_copy(src: str | Path, dst: str | Path) -> None:
    """A hard link to ``src`` at ``dst``, or a copy where the filesystem cannot link."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100
_NO_EXCHANGE = {errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EPERM}


@functools.lru_cache(maxsize=1)
def _renameat2() -> Any:
    """libc's ``renameat2`` (glibc >= 2.28), or None where there is none."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (``renameat2(RENAME_EXCHANGE)``); False where the OS,
    the C library or the filesystem does not offer it."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in _NO_EXCHANGE:
        return False
    raise OSError(err, os.strerror(err), str(b))


def _journal_path(out: Path) -> Path:
    return out.parent / f".{out.name}.swap.json"


def _swap_in(stage: Path, out: Path) -> None:
    """Put the complete ``stage`` in the place of ``out`` (called under the lock)."""
    if not out.exists():
        os.replace(stage, out)  # one atomic rename: OUT is either absent or complete
        return
    if _exchange(stage, out):  # OUT is the new tree; the stage name now holds the old one
        _remove(stage)
        return
    # Two renames, with a window between them where OUT is absent: the journal (written first) tells
    # recovery that the stage is complete and where the old OUT went, so a kill there loses nothing.
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    journal = _journal_path(out)
    _write_journal(journal, {"stage": stage.name, "old": old.name})
    try:
        os.replace(out, old)
        os.replace(stage, out)
    except BaseException:
        _recover_output(out)  # restores the old OUT
        raise
    shutil.rmtree(old, ignore_errors=True)
    if not old.exists():  # else the next run's recovery removes it, journal in hand
        journal.unlink()


def _write_journal(path: Path, data: dict[str, str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _recover_output(out: Path) -> None:
    """Finish or undo what a killed conversion left next to OUT (called under the lock, so nothing here is
    in use). Never deletes the only copy of OUT:

    - a swap journal names the stage and the old OUT of an interrupted two-rename swap. With OUT in place the
      stage (never swapped) or the old OUT (swapped out) is removed; with OUT absent the old OUT is restored.
    - a ``.OUT.staging-PID`` folder without a journal was never swapped (or, after an exchange, holds the old
      tree while OUT holds the new one): it is incomplete or superseded, and is removed.
    - an ``.OUT.old-PID`` folder without a journal is restored when OUT is absent, otherwise kept (with a
      warning): nothing says OUT is complete.
    """
    parent = out.parent
    if not parent.is_dir():
        return
    journal = _journal_path(out)
    journal.with_name(journal.name + ".tmp").unlink(missing_ok=True)  # the journal is written atomically
    if journal.exists():
        stage, old = _read_journal(journal, out)
        if out.exists():
            if stage.exists():
                _remove(stage)
            elif old.exists():
                _remove(old)
        else:
            if old.exists():
                os.replace(old, out)
                _say(f"restored {out} from {old.name}, left by an interrupted conversion")
            if stage.exists():
                _remove(stage)
        journal.unlink()
    prefix = glob.escape(f".{out.name}.")
    for stale in sorted(parent.glob(prefix + "staging-*")):
        if re.fullmatch(r"staging-\d+", stale.name[len(out.name) + 2:]):
            _remove(stale)
    olds = [p for p in parent.glob(prefix + "old-*")
            if re.fullmatch(r"old-\d+", p.name[len(out.name) + 2:]) and p.is_dir()]
    if olds and not out.exists():
        newest = max(olds, key=lambda p: p.stat().st_mtime)
        os.replace(newest, out)
        olds.remove(newest)
        _say(f"restored {out} from {newest.name}, left by an interrupted conversion")
    for o in sorted(olds):
        _say(f"{o} holds an older copy of {out.name} left by an interrupted conversion; remove it once "
             f"{out} is checked (unihumotion validate)")


def _read_journal(journal: Path, out: Path) -> tuple[Path, Path]:
    try:
        data = json.loads(journal.read_text(encoding="utf-8"))
        stage, old = data["stage"], data["old"]
        ok = (isinstance(stage, str) and isinstance(old, str)
              and re.fullmatch(re.escape(f".{out.name}.") + r"staging-\d+", stage)
              and re.fullmatch(re.escape(f".{out.name}.") + r"old-\d+", old))
    except (OSError, ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        raise UnihumotionError(f"unreadable swap journal of an interrupted conversion: check {out} and the "
                               f".{out.name}.old-*/.staging-* folders next to it, then delete this file", journal)
    return out.parent / stage, out.parent / old


def _remove(path: Path) -> None:
    """Delete a left-over staging or old folder (a link is unlinked, never followed)."""
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path)


def _say(line: str) -> None:
    print(f"warning: {line}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- workers

@dataclasses.dataclass(frozen=True)
class _Job:
    """What every sequence of one conversion goes through (sent once to each worker)."""

    target_fps: Fraction
    max_gap: int
    settings: tuple[FrameSetting, ...]
    stride: int


_WINDOW_INPUT = ["dataset", "split", "sequence", "agent", "frame", "traj"]  # the track columns window_table reads


def _process(conv: Converter, ref: SequenceRef, job: _Job) -> tuple[pa.Table, list[pa.Table], list, float]:
    """Read one sequence, resample it, and index its windows for every frame setting, plus the source's own
    scenes as (table, number left out) per setting when it defines any."""
    seq = conv.read(ref)
    table = sequence_table(seq, job.target_fps, job.max_gap)
    light = table.select(_WINDOW_INPUT)
    windows = [window_table(light, fs, job.target_fps, job.stride) for fs in job.settings]
    scenes = [scene_table(seq.scenes, seq.name, light, fs, job.target_fps, seq.source_fps)
              for fs in job.settings] if seq.scenes else []
    return table, windows, scenes, float(seq.source_fps)


_WORKER: dict[str, Any] = {}


def _init_worker(dataset: str, raw: str, options: dict[str, Any], job: _Job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER.update(conv=get_converter(dataset)(raw, **options), job=job)


def _process_in_worker(ref: SequenceRef) -> tuple[tuple | None, str | None]:
    try:
        return _process(_WORKER["conv"], ref, _WORKER["job"]), None
    except UnihumotionError as err:  # sent back as text: the main process raises it
        return None, str(err)


def _results(conv: Converter, dataset: str, raw: Path, options: dict[str, Any], refs: list[SequenceRef],
             job: _Job, workers: int) -> Iterator[tuple[pa.Table, list[pa.Table], list, float]]:
    """Processed sequences in the order of ``refs`` (so the output does not depend on ``workers``)."""
    if workers <= 1:
        for ref in refs:
            yield _process(conv, ref, job)
        return
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(workers, _init_worker, (dataset, str(raw), options, job)) as pool:
        for result, error in pool.imap(_process_in_worker, refs, chunksize=1):
            if error is not None:
                raise UnihumotionError(error)
            yield result


# ---------------------------------------------------------------- the pipeline


def convert_dataset(
    dataset: str,
    raw: str | Path,
    out: str | Path,
    *,
    fps: float | None = None,
    settings: list[str] | tuple[str, ...] | None = None,
    fmt: str = "parquet",
    split: str | tuple[str, ...] | None = None,
    workers: int = 1,
    overwrite: bool = False,
    stride: int = 1,
    max_gap: int = 2,
    num_shards: int = 1,
    shard_index: int = 0,
    options: dict[str, Any] | None = None,
    max_rows_per_shard: int = 2_000_000,
    progress: bool | None = False,
    follow_symlinks: bool = False,
    lock_timeout: float | None = None,
) -> DatasetEntry:
    """Convert the raw dataset at ``raw`` into ``out`` (merging with datasets already there).

    A symlink under ``raw`` that leads outside it is refused unless ``follow_symlinks`` (then one warning).
    ``lock_timeout``: seconds to wait for another process writing ``out`` (default: as long as it takes).
    ``progress``: a bar on stderr (None: when stderr is a terminal; True forces it; False, the default: none).
    """
    schema = get_schema()
    raw, out = Path(raw), Path(out)
    options = {k: v for k, v in (options or {}).items() if v is not None}
    cls = get_converter(dataset)
    if not raw.exists():
        raise UnihumotionError("raw data not found", raw)
    if raw.is_dir() and not any(raw.iterdir()):
        raise UnihumotionError("raw data directory is empty", raw)
    check_raw_symlinks(raw, follow_symlinks)
    conv = cls(raw, **options)
    spec = schema.dataset(dataset)
    if fps is not None:
        target_fps = exact_fps(fps, "--fps")
    elif spec is not None:
        target_fps = spec.default_fps
    else:
        raise UnihumotionError(f"dataset {dataset!r} has no default fps in the schema: pass --fps")
    if target_fps > schema.max_fps:
        raise UnihumotionError(f"--fps {fps_label(target_fps)} exceeds the schema's maximum of {schema.max_fps} fps")
    setting_names = list(settings) if settings else list(spec.settings if spec else [])
    frame_settings = [schema.frame_setting(s) for s in setting_names]
    for fs in frame_settings:
        fs.step_at(target_fps)  # refuse early, with the --fps to use
    if fmt not in ("parquet", "hdf5"):
        raise UnihumotionError(f"unknown --format {fmt!r}; choose parquet or hdf5")
    if stride < 1 or max_gap < 0 or workers < 1:
        raise UnihumotionError("--stride and --workers must be >= 1 and --max-gap >= 0")

    refs = shard_slice(apply_splits(conv.sequences(), split), num_shards, shard_index)
    if not refs:
        raise UnihumotionError(f"no {dataset} sequences found (after --split / --shard-index)", raw)

    # the manifest is read under the lock, so a concurrent conversion into OUT cannot be lost
    with locked_output(out, lock_timeout), staged_output(out) as stage:
        manifest = Manifest.load(out) if (out / MANIFEST).exists() else Manifest.new()
        if dataset in manifest.datasets and not overwrite:
            raise UnihumotionError(f"already holds dataset {dataset!r}: pass --overwrite to replace it", out)
        for entry in [s for s in manifest.shards if s.dataset == dataset]:
            inside(stage, entry.path, "shard path", out / MANIFEST).unlink(missing_ok=True)
        for sub in ("tracks", "windows"):
            shutil.rmtree(stage / sub / dataset, ignore_errors=True)
        manifest.drop_dataset(dataset)

        writers: dict[str, TrackShardWriter] = {}
        windows: dict[tuple[str, str], list[pa.Table]] = {}
        scenes: dict[tuple[str, str], list[pa.Table]] = {}
        scenes_left_out = 0  # source scenes whose ego lacks a trajectory on some frame (e.g. cut by --max-gap)
        counts = {"sequences": {}, "agents": {}, "frames": {}}
        source_rates: set[float] = set()
        bar = progress_bar(len(refs), f"converting {dataset}", progress, unit="seq")
        try:
            job = _Job(target_fps, max_gap, tuple(frame_settings), stride)
            for table, seq_windows, seq_scenes, src_fps in _results(conv, dataset, raw, options, refs, job, workers):
                source_rates.add(src_fps)
                bar.update(1)
                if table.num_rows == 0:
                    continue
                sp = table.column("split")[0].as_py()
                if sp not in writers:
                    writers[sp] = TrackShardWriter(stage, dataset, sp, fmt, max_rows=max_rows_per_shard)
                writers[sp].write(table)
                counts["sequences"][sp] = counts["sequences"].get(sp, 0) + 1
                counts["agents"][sp] = counts["agents"].get(sp, 0) + pc.count_distinct(table.column("agent")).as_py()
                counts["frames"][sp] = counts["frames"].get(sp, 0) + table.num_rows
                for fs, w in zip(frame_settings, seq_windows):
                    windows.setdefault((sp, fs.name), []).append(w)
                for fs, (sc, left_out) in zip(frame_settings, seq_scenes):
                    if sc.num_rows:
                        scenes.setdefault((sp, fs.name), []).append(sc)
                    scenes_left_out += left_out
        finally:
            bar.close()
            for w in writers.values():
                w.close()
        if not writers:
            raise UnihumotionError(f"no track rows were produced from {len(refs)} sequence(s)", raw)
        for sp, w in sorted(writers.items()):
            for rel, rows in w.shards:
                manifest.shards.append(_written_entry(stage, rel, rows, fmt, "tracks", dataset, sp))
            for fs in frame_settings:
                _write_windows(stage, manifest, dataset, sp, fs.name, windows.get((sp, fs.name), []))
                if (sp, fs.name) in scenes:
                    _write_windows(stage, manifest, dataset, sp, fs.name, scenes[(sp, fs.name)], kind="scenes")
        for fs in frame_settings:
            manifest.frame_settings[fs.name] = fs.to_dict()
        entry = DatasetEntry(
            converter=f"{type(conv).__module__}.{type(conv).__name__}",
            source_fps=sorted(source_rates),
            target_fps=float(target_fps),
            splits=sorted(writers),
            sequences=counts["sequences"],
            agents=counts["agents"],
            frames=counts["frames"],
            settings=setting_names,
            stride=stride,
            max_gap=max_gap,
            options={k: str(v) if isinstance(v, Path) else v for k, v in sorted(options.items())},
            info=conv.manifest_info() | _shard_info(num_shards, shard_index)
            | ({"source_scenes_left_out": scenes_left_out} if scenes_left_out else {}),
            synthetic=_is_synthetic(raw),
            format=fmt,
        )
        manifest.datasets[dataset] = entry
        manifest.save(stage)
    return entry


def check_raw_symlinks(raw: Path, follow: bool = False) -> int:
    """Refuse a symlink under ``raw`` (file or folder) that resolves outside ``raw``, naming it, unless
    ``follow``: then print one warning line and go on. Symlinks that stay inside ``raw`` are fine.
    Returns how many symlinks lead outside."""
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
            elif e.is_dir(follow_symlinks=False):
                stack.append(e.path)
    if outside:
        first, target = outside[0]
        more = f" and {len(outside) - 1} more" if len(outside) > 1 else ""
        _say(f"following {len(outside)} symlink(s) that lead outside {raw} ({first} -> {target}{more})")
    return len(outside)


def _shard_info(num_shards: int, shard_index: int) -> dict[str, Any]:
    return {"num_shards": num_shards, "shard_index": shard_index} if num_shards > 1 else {}


def _is_synthetic(raw: Path) -> bool:
    return (raw if raw.is_dir() else raw.parent).joinpath(SYNTH_MARKER).exists()


def _write_windows(root: Path, manifest: Manifest, dataset: str, split: str, setting: str,
                   tables: list[pa.Table], kind: str = "windows") -> None:
    """Write one window index (kind "windows") or one table of the source's scenes (kind "scenes")."""
    schema = get_schema().scene_arrow_schema() if kind == "scenes" else get_schema().window_arrow_schema()
    table = pa.concat_tables(tables) if tables else schema.empty_table()
    rel = window_path(dataset, split, setting, kind)
    write_parquet_atomic(table, inside(root, rel, "window path"))
    manifest.shards = [s for s in manifest.shards if s.path != rel]
    manifest.shards.append(_written_entry(root, rel, table.num_rows, "parquet", kind, dataset, split, setting))


def _written_entry(root: Path, rel: str, rows: int, fmt: str, kind: str, dataset: str, split: str,
                   setting: str | None = None) -> ShardEntry:
    """The manifest entry of the file just written at ``root/rel``, with its sha256 and size."""
    path = root / rel
    return ShardEntry(rel, rows, sha256_file(path), fmt, kind, dataset, split, setting, size=path.stat().st_size)


@holds_lock("out")
def rebuild_windows(out: str | Path, setting_names: list[str], *, stride: int | None = None,
                    datasets: list[str] | None = None, custom: dict[str, Any] | None = None,
                    progress: bool = False) -> dict[str, int]:
    """Build window files for new frame settings from the stored tracks, without converting again."""
    schema = get_schema()
    out = Path(out)
    manifest = Manifest.load(out)
    settings = [schema.frame_setting(s) for s in setting_names]
    if custom:
        check_name(custom["name"], "setting name (--name)")
        settings.append(FrameSetting(custom["name"], float(custom["obs"]), float(custom["pred"]),
                                     exact_fps(custom["fps"], "--fps")))
    names = datasets or sorted(manifest.datasets)
    for d in names:
        if d not in manifest.datasets:
            raise UnihumotionError(f"dataset {d!r} is not in this directory", out)
        for fs in settings:
            fs.step_at(exact_fps(manifest.datasets[d].target_fps))
    counts: dict[str, int] = {}
    with staged_output(out) as stage:
        for d in names:
            entry = manifest.datasets[d]
            track_fps = exact_fps(entry.target_fps)
            for sp in entry.splits:
                tables = [read_track_shard(inside(stage, s.path, "shard path", out / MANIFEST), _WINDOW_INPUT)
                          for s in manifest.shards_of("tracks", d, sp)]
                table = pa.concat_tables(tables)
                for fs in settings:
                    w = window_table(table, fs, track_fps, stride or entry.stride)
                    _write_windows(stage, manifest, d, sp, fs.name, [w])
                    counts[f"{d}/{sp}/{fs.name}"] = w.num_rows
            for fs in settings:
                if fs.name not in entry.settings:
                    entry.settings.append(fs.name)
        for fs in settings:
            manifest.frame_settings[fs.name] = fs.to_dict()
        manifest.save(stage)
    return counts


@holds_lock("out", shared="inputs")
def merge_outputs(inputs: list[str | Path], out: str | Path, progress: bool = False) -> Manifest:
    """Join several OUT directories (e.g. the ``--num-shards`` slices of one conversion) into one, linking
    the track shards as they are (renumbered parts, no re-encoding) and concatenating the window indexes."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise UnihumotionError("merge output must be a new or empty directory", out)
    manifests = [(Path(p), Manifest.load(p)) for p in inputs]
    merged = Manifest.new()
    windows: dict[tuple[str, str, str, str], list[pa.Table]] = {}
    with staged_output(out) as stage:
        part_no: dict[tuple[str, str], int] = {}
        for root, m in manifests:
            for name, entry in m.datasets.items():
                if name in merged.datasets:
                    _merge_entry(merged.datasets[name], entry, root)
                else:
                    merged.datasets[name] = dataclasses.replace(entry, info={k: v for k, v in entry.info.items()
                                                                           if k not in ("num_shards", "shard_index")})
            for s in sorted(m.shards, key=lambda s: s.path):
                src = inside(root, s.path, "shard path", root / MANIFEST)
                if not src.is_file() or sha256_file(src) != s.sha256:
                    raise UnihumotionError("missing or checksum mismatch: run `unihumotion validate` on it", src)
                if s.kind in ("windows", "scenes"):
                    windows.setdefault((s.kind, s.dataset, s.split, s.setting), []).append(read_window_table(src))
                    continue
                key = (s.dataset, s.split)
                n = part_no.get(key, 0)
                part_no[key] = n + 1
                rel = track_shard_path(s.dataset, s.split, n, s.format)
                dst = inside(stage, rel, "shard path")
                dst.parent.mkdir(parents=True, exist_ok=True)
                _link_or_copy(src, dst)
                merged.shards.append(dataclasses.replace(s, path=rel))
            merged.frame_settings.update(m.frame_settings)
        for (kind, d, sp, setting), tables in sorted(windows.items()):
            _write_windows(stage, merged, d, sp, setting, tables, kind)
        merged.save(stage)
    return merged


def _merge_entry(into: DatasetEntry, other: DatasetEntry, where: Path) -> None:
    for attr in ("target_fps", "settings", "stride", "max_gap", "options", "format"):
        if getattr(into, attr) != getattr(other, attr):
            raise UnihumotionError(f"cannot merge: dataset converted with a different {attr} "
                                   f"({getattr(other, attr)!r} vs {getattr(into, attr)!r})", where)
    into.source_fps = sorted(set(into.source_fps) | set(other.source_fps))
    into.splits = sorted(set(into.splits) | set(other.splits))
    for attr in ("sequences", "agents", "frames"):
        total = dict(getattr(into, attr))
        for k, v in getattr(other, attr).items():
            total[k] = total.get(k, 0) + v
        setattr(into, attr, total)
    into.synthetic = into.synthetic or other.synthetic
    left_out = into.info.get("source_scenes_left_out", 0) + other.info.get("source_scenes_left_out", 0)
    if left_out:
        into.info["source_scenes_left_out"] = left_out


def write_synth_marker(raw: Path, dataset: str, seed: int, size: int) -> None:
    """Mark a raw tree as synthetic so conversions record it (the stats table shows it)."""
    raw.mkdir(parents=True, exist_ok=True)
    (raw / SYNTH_MARKER).write_text(json.dumps({"dataset": dataset, "seed": seed, "size": size,
                                                "generator": "unihumotion synth"}, indent=2) + "\n")


@holds_lock("dest", shared="out")
def reformat_output(out: str | Path, dest: str | Path, fmt: str) -> Manifest:
    """Copy a converted directory with its track shards rewritten in ``fmt`` (exact round trip)."""
    out, dest = Path(out), Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise UnihumotionError("reformat output must be a new or empty directory", dest)
    manifest = Manifest.load(out)
    new = Manifest(manifest.schema_version, manifest.created_by, dict(manifest.datasets), [],
                   dict(manifest.frame_settings), manifest.columns)
    with staged_output(dest) as stage:
        for name, entry in manifest.datasets.items():
            new.datasets[name] = dataclasses.replace(entry, format=fmt)
            for sp in entry.splits:
                writer = TrackShardWriter(stage, name, sp, fmt)
                for s in manifest.shards_of("tracks", name, sp):
                    table = read_track_shard(inside(out, s.path, "shard path", out / MANIFEST))
                    for d in table_to_dense(table):  # one sequence at a time keeps parts on sequence bounds
                        writer.write(dense_to_table([d]))
                for rel, rows in writer.close():
                    new.shards.append(_written_entry(stage, rel, rows, fmt, "tracks", name, sp))
            for s in manifest.shards_of("windows", name) + manifest.shards_of("scenes", name):
                dst = inside(stage, s.path, "shard path")
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(inside(out, s.path, "shard path", out / MANIFEST), dst)
                new.shards.append(s)
        new.save(stage)
    return new
