"""Reads that verify: every corruption of a converted OUT is found by ``validate`` and refused by the reader.

Each corruption is applied to a fresh copy of a small converted OUT. For every one: ``validate`` fails with one
line per problem naming the file (or raises the project's one-line error, which the CLI prints with exit 2);
``unihumotion.open(OUT, verify=True)`` then reading raises ``UnihumotionError`` (never ``OSError``, ``ArrowInvalid``,
``UnicodeDecodeError``, ``KeyError`` or anything else); where the corruption changes a size, a row count, the
columns or the manifest, the cheap checks of ``unihumotion.open(OUT)`` catch it too; and reading never changes OUT.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.schema import get_schema
from unihumotion.shards import sha256_file
from unihumotion.validate import validate

from .conftest import run_cli, tree_bytes

TRACK = "tracks/trajnetpp/train/part-00000.parquet"
TRACK_H5 = "tracks/trajnetpp/train/part-00000.h5"
WINDOW = "windows/trajnetpp/train/trajnetpp.parquet"
SCENES = "windows/trajnetpp/train/trajnetpp.scenes.parquet"
MANIFEST = "manifest.json"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    """Two converted OUTs of the same synthetic Trajnet++ (a train and a test split): Parquet and HDF5."""
    root = tmp_path_factory.mktemp("verified")
    raw = root / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=5, size=2, frames=120, agents=8)
    outs = {}
    for fmt in ("parquet", "hdf5"):
        outs[fmt] = root / fmt
        convert_dataset("trajnetpp", raw, outs[fmt], fmt=fmt, split=("synth_crowd_0001=test",))
    return outs


def read_all(ds: unihumotion.UnifiedDataset) -> None:
    """Touch every shard the way a user or ``mtm`` does: tracks, then windows and scenes as dense batches."""
    for d in ds.datasets:
        for sp in ds.splits(d):
            ds.tracks(d, sp)
            for scenes, settings in ((False, ds.settings(d, sp)), (True, ds.scene_settings(d, sp))):
                for st in settings:
                    ws = ds.windows(d, sp, st, scenes=scenes)
                    ws.batch(range(min(len(ws), 4)), modalities=("traj",))


# ---------------------------------------------------------------- corruptions


def _manifest(out: Path) -> dict:
    return json.loads((out / MANIFEST).read_text())


def _save_manifest(out: Path, m: dict) -> None:
    (out / MANIFEST).write_text(json.dumps(m, indent=2))


def _shard(m: dict, rel: str) -> dict:
    return next(s for s in m["shards"] if s["path"] == rel)


def _edit_shard(out: Path, rel: str, **changes) -> None:
    m = _manifest(out)
    _shard(m, rel).update(changes)
    _save_manifest(out, m)


def _refresh(out: Path, rel: str) -> None:
    """Make the manifest agree with a rewritten file (a consistent, crafted corruption)."""
    path = out / rel
    rows = pq.read_metadata(path).num_rows
    _edit_shard(out, rel, sha256=sha256_file(path), size=path.stat().st_size, rows=rows)


def _rewrite(out: Path, rel: str, fn: Callable[[pa.Table], pa.Table]) -> None:
    path = out / rel
    table = pq.read_table(path)
    pq.write_table(fn(table), path, compression="zstd")


def _flip_footer_version(out: Path) -> None:
    """Flip bytes of the footer's schema-version text: same size, still a readable Parquet file."""
    path = out / TRACK
    data = bytearray(path.read_bytes())
    version = get_schema().version.encode()
    k = data.rfind(version)
    assert k > 0
    data[k:k + len(version)] = version[:-1] + (b"9" if version[-1:] != b"9" else b"8")
    path.write_bytes(bytes(data))
    assert pq.read_table(path).num_rows > 0  # still readable: only the checksum can tell


def _change_value(out: Path) -> None:
    def fn(t: pa.Table) -> pa.Table:
        xy = t["traj"].combine_chunks().flatten().to_numpy(zero_copy_only=False).copy()
        xy[len(xy) // 2] += 0.75  # a plausible, wrong value
        col = pa.FixedSizeListArray.from_arrays(pa.array(xy, pa.float32()), 2)
        return t.set_column(t.schema.get_field_index("traj"), t.schema.field("traj"), col)

    _rewrite(out, TRACK, fn)


def _shift_starts(out: Path) -> None:
    def fn(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index("start_frame")
        return t.set_column(i, t.schema.field("start_frame"), pc.add(t["start_frame"], 1))

    _rewrite(out, WINDOW, fn)


def _truncate(rel: str) -> Callable[[Path], None]:
    def fn(out: Path) -> None:
        path = out / rel
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return fn


def _delete(rel: str) -> Callable[[Path], None]:
    return lambda out: (out / rel).unlink()


def _extra_rows(rel: str) -> Callable[[Path], None]:
    return lambda out: _rewrite(out, rel, lambda t: pa.concat_tables([t, t.slice(t.num_rows - 1)]))


def _same_size_garbage(rel: str) -> Callable[[Path], None]:
    def fn(out: Path) -> None:
        path = out / rel
        path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))
    return fn


def _not_parquet(out: Path) -> None:
    (out / WINDOW).write_text("sequence,ego,start_frame\nsynth_crowd_0000,1,0\n")


def _flip_middle(rel: str) -> Callable[[Path], None]:
    def fn(out: Path) -> None:
        path = out / rel
        data = bytearray(path.read_bytes())
        for k in range(len(data) // 2, len(data) // 2 + 16):
            data[k] ^= 0x5A
        path.write_bytes(bytes(data))
    return fn


def _drop_column_consistent(rel: str, column: str) -> Callable[[Path], None]:
    def fn(out: Path) -> None:
        _rewrite(out, rel, lambda t: t.drop_columns([column]))
        _refresh(out, rel)
    return fn


def _unknown_sequence_consistent(out: Path) -> None:
    def fn(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index("sequence")
        return t.set_column(i, t.schema.field("sequence"), pa.array(["no_such_sequence"] * t.num_rows))

    _rewrite(out, WINDOW, fn)
    _refresh(out, WINDOW)


def _start_past_end_consistent(out: Path) -> None:
    def fn(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index("start_frame")
        start = t["start_frame"].to_numpy().copy()
        start[-1] += 10_000  # one window far beyond its sequence
        return t.set_column(i, t.schema.field("start_frame"), pa.array(start, t.schema.field("start_frame").type))

    _rewrite(out, WINDOW, fn)
    _refresh(out, WINDOW)


def _manifest_bytes(data: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def fn(out: Path) -> None:
        path = out / MANIFEST
        path.write_bytes(data(path.read_bytes()))
    return fn


def _not_utf8(data: bytes) -> bytes:
    lines = data.split(b"\n")
    lines[5] = lines[5] + b" \xff\xfe"
    return b"\n".join(lines)


def _manifest_edit(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(out: Path) -> None:
        m = _manifest(out)
        fn(m)
        _save_manifest(out, m)
    return apply


def _replace_by_folder(out: Path) -> None:
    (out / WINDOW).unlink()
    (out / WINDOW).mkdir()


@dataclass
class Corruption:
    name: str
    apply: Callable[[Path], None]
    names: str  # the file every message must name
    cheap: bool  # the cheap checks of open(OUT) (no sha256) must catch it
    fmt: str = "parquet"


def _set(path: tuple, value) -> Callable[[dict], None]:
    def fn(m: dict) -> None:
        node = m
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return fn


CORRUPTIONS = [
    Corruption("track_bytes_flipped_readable", _flip_footer_version, TRACK, cheap=False),
    Corruption("track_value_changed", _change_value, TRACK, cheap=False),
    Corruption("window_starts_shifted", _shift_starts, WINDOW, cheap=False),
    Corruption("track_truncated", _truncate(TRACK), TRACK, cheap=True),
    Corruption("window_truncated", _truncate(WINDOW), WINDOW, cheap=True),
    Corruption("scenes_truncated", _truncate(SCENES), SCENES, cheap=True),
    Corruption("track_deleted", _delete(TRACK), TRACK, cheap=True),
    Corruption("window_deleted", _delete(WINDOW), WINDOW, cheap=True),
    Corruption("window_replaced_by_folder", _replace_by_folder, WINDOW, cheap=True),
    Corruption("track_extra_rows", _extra_rows(TRACK), TRACK, cheap=True),
    Corruption("window_extra_rows", _extra_rows(WINDOW), WINDOW, cheap=True),
    Corruption("window_not_parquet", _not_parquet, WINDOW, cheap=True),
    Corruption("window_same_size_garbage", _same_size_garbage(WINDOW), WINDOW, cheap=True),
    Corruption("track_same_size_garbage", _same_size_garbage(TRACK), TRACK, cheap=True),
    Corruption("track_bytes_flipped", _flip_middle(TRACK), TRACK, cheap=False),
    Corruption("manifest_rows_wrong", lambda out: _edit_shard(out, TRACK, rows=_shard(_manifest(out), TRACK)["rows"]
                                                               + 1), TRACK, cheap=True),
    Corruption("manifest_window_rows_wrong", lambda out: _edit_shard(out, WINDOW, rows=0), WINDOW, cheap=True),
    Corruption("manifest_size_wrong", lambda out: _edit_shard(out, TRACK, size=12), TRACK, cheap=True),
    Corruption("manifest_sha256_wrong", lambda out: _edit_shard(out, WINDOW, sha256="0" * 64), WINDOW, cheap=False),
    Corruption("manifest_not_utf8", _manifest_bytes(_not_utf8), f"{MANIFEST}:6", cheap=True),
    Corruption("manifest_not_json", _manifest_bytes(lambda b: b[: len(b) // 2]), MANIFEST, cheap=True),
    Corruption("manifest_empty", _manifest_bytes(lambda b: b""), MANIFEST, cheap=True),
    Corruption("manifest_a_list", _manifest_bytes(lambda b: b"[1, 2]"), MANIFEST, cheap=True),
    Corruption("manifest_rows_a_string", _manifest_edit(lambda m: m["shards"][0].update(rows="12")), MANIFEST,
               cheap=True),
    Corruption("manifest_fps_a_string", _manifest_edit(_set(("datasets", "trajnetpp", "target_fps"), "2.5")),
               MANIFEST, cheap=True),
    Corruption("manifest_splits_not_names", _manifest_edit(_set(("datasets", "trajnetpp", "splits"), [1])),
               MANIFEST, cheap=True),
    Corruption("manifest_shards_an_object", _manifest_edit(_set(("shards",), {})), MANIFEST, cheap=True),
    Corruption("manifest_shard_a_string", _manifest_edit(lambda m: m["shards"].append("x")), MANIFEST, cheap=True),
    Corruption("manifest_shard_missing_sha256", _manifest_edit(lambda m: m["shards"][0].pop("sha256")), MANIFEST,
               cheap=True),
    Corruption("manifest_bad_sha256", _manifest_edit(lambda m: m["shards"][0].update(sha256="xyz")), MANIFEST,
               cheap=True),
    Corruption("manifest_frame_setting_broken",
               _manifest_edit(_set(("frame_settings", "trajnetpp", "obs_frames"), None)), MANIFEST, cheap=True),
    Corruption("manifest_dataset_a_list", _manifest_edit(_set(("datasets", "trajnetpp"), [])), MANIFEST, cheap=True),
    Corruption("manifest_kind_unknown", _manifest_edit(lambda m: m["shards"][0].update(kind="tables")), MANIFEST,
               cheap=True),
    Corruption("track_columns_differ_consistent", _drop_column_consistent(TRACK, "bbox3d"), TRACK, cheap=True),
    Corruption("window_columns_differ_consistent", _drop_column_consistent(WINDOW, "ego"), WINDOW, cheap=True),
    Corruption("window_unknown_sequence_consistent", _unknown_sequence_consistent, WINDOW, cheap=True),
    Corruption("window_start_past_end_consistent", _start_past_end_consistent, WINDOW, cheap=True),
    Corruption("h5_truncated", _truncate(TRACK_H5), TRACK_H5, cheap=True, fmt="hdf5"),
    Corruption("h5_same_size_garbage", _same_size_garbage(TRACK_H5), TRACK_H5, cheap=True, fmt="hdf5"),
    Corruption("h5_bytes_flipped", _flip_middle(TRACK_H5), TRACK_H5, cheap=False, fmt="hdf5"),
    Corruption("h5_deleted", _delete(TRACK_H5), TRACK_H5, cheap=True, fmt="hdf5"),
    Corruption("h5_rows_wrong", lambda out: _edit_shard(out, TRACK_H5, rows=1), TRACK_H5, cheap=True, fmt="hdf5"),
]


def _corrupted(pristine: dict[str, Path], tmp_path: Path, c: Corruption) -> Path:
    out = tmp_path / "out"
    shutil.copytree(pristine[c.fmt], out)
    c.apply(out)
    return out


def _one_line(message: str) -> None:
    assert "\n" not in message and "Traceback" not in message, message


@pytest.mark.parametrize("c", CORRUPTIONS, ids=lambda c: c.name)
def test_corruption_is_found_and_refused(pristine, tmp_path, c):
    out = _corrupted(pristine, tmp_path, c)
    before = tree_bytes(out)
    try:
        lines = validate(out).errors
    except UnihumotionError as err:  # the manifest itself: the CLI prints this line and exits 2
        lines = [str(err)]
    assert len(lines) == 1, lines  # one problem, one line
    _one_line(lines[0])
    assert c.names in lines[0], lines
    with pytest.raises(UnihumotionError) as err:  # and nothing else: no OSError, ArrowInvalid, KeyError ...
        read_all(unihumotion.open(out, verify=True))
    _one_line(str(err.value))
    assert c.names in str(err.value)
    if c.cheap:
        with pytest.raises(UnihumotionError) as err:
            read_all(unihumotion.open(out))
        _one_line(str(err.value))
        assert c.names in str(err.value)
    assert tree_bytes(out) == before  # reading and validating change nothing


def test_pristine_output_reads_and_validates(pristine):
    """The control for the corruptions above: the same OUTs untouched pass every check."""
    for out in pristine.values():
        assert validate(out).ok
        read_all(unihumotion.open(out, verify=True))
        ds = unihumotion.open(out)
        ds.check()
        assert ds.tracks("trajnetpp", "test").num_rows > 0 and len(ds.windows("trajnetpp", "test", "trajnetpp")) > 0
        assert all(s.size == (out / s.path).stat().st_size for s in ds.manifest.shards)


def test_checks_are_per_split_and_verify_reads_the_checksum(pristine, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(pristine["parquet"], out)
    _flip_footer_version(out)  # same size, still readable: only sha256 tells
    ds = unihumotion.open(out)
    assert ds.tracks("trajnetpp", "train").num_rows > 0  # the cheap checks pass it
    verified = unihumotion.open(out, verify=True)
    assert verified.tracks("trajnetpp", "test").num_rows > 0  # the other split is intact and readable
    with pytest.raises(UnihumotionError, match="sha256 mismatch.*unihumotion validate"):
        verified.tracks("trajnetpp", "train")
    with pytest.raises(UnihumotionError, match="sha256"):
        verified.windows("trajnetpp", "train", "trajnetpp")  # a window set reads the tracks of its split
    with pytest.raises(UnihumotionError, match="sha256"):
        verified.check()


def test_manifest_without_sizes_still_loads(pristine, tmp_path):
    """Manifests written before schema 1.2.0 have no size: they load, read and validate (sizes unchecked)."""
    out = tmp_path / "out"
    shutil.copytree(pristine["parquet"], out)
    m = _manifest(out)
    m["schema_version"] = "1.1.0"
    for s in m["shards"]:
        del s["size"]
    _save_manifest(out, m)
    ds = unihumotion.open(out, verify=True)
    assert all(s.size is None for s in ds.manifest.shards)
    read_all(ds)
    assert validate(out).ok


@pytest.mark.parametrize("name", ["manifest_not_utf8", "manifest_not_json", "track_truncated", "window_not_parquet",
                                  "h5_truncated"])
def test_cli_reports_one_line(pristine, tmp_path, name):
    """``validate`` and ``stats`` (the reader) on a damaged OUT: a non-zero exit, one error line, no traceback."""
    c = next(c for c in CORRUPTIONS if c.name == name)
    out = _corrupted(pristine, tmp_path, c)
    for args in (("validate", out), ("stats", out)):
        proc = run_cli(*args, check=False)
        errors = [line for line in (proc.stdout + proc.stderr).splitlines() if line.startswith("error:")]
        assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
        assert len(errors) == 1 and c.names in errors[0], proc.stdout + proc.stderr
