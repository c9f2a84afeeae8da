"""Self-describing shards (schema 1.3): Parquet field metadata and HDF5 attributes say each column's unit, shape
and joint names; the manifest lists the columns; scene ``sub_tags`` are lists, and a 1.2 OUT with comma-joined
strings still reads. The files read with pyarrow alone (and pandas), and agree with unihumotion's reader."""

from __future__ import annotations

import json
import re
import shutil
from fractions import Fraction
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.export import export_trajnetpp
from unihumotion.manifest import Manifest
from unihumotion.merge import merge_outputs
from unihumotion.schema import get_schema
from unihumotion.shards import sha256_file
from unihumotion.validate import validate


@pytest.fixture(scope="module")
def jta(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """JTA (pose, boxes) converted at 10 fps, so that the 5 fps windows step by 2 track frames: Parquet and HDF5."""
    root = tmp_path_factory.mktemp("selfdesc")
    get_converter("jta").synthesize(root / "raw", seed=3, size=1, frames=270, people=2)
    convert_dataset("jta", root / "raw", root / "pq", fps=10)
    convert_dataset("jta", root / "raw", root / "h5", fps=10, fmt="hdf5")
    return root / "pq", root / "h5"


@pytest.fixture(scope="module")
def trajnet(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Synthetic Trajnet++ (scene records with sub-tags): the raw tree and its conversion."""
    root = tmp_path_factory.mktemp("scenes")
    get_converter("trajnetpp").synthesize(root / "raw", seed=1, size=2, frames=120, agents=6)
    convert_dataset("trajnetpp", root / "raw", root / "out")
    return root / "raw", root / "out"


def test_pyarrow_alone_reads_tracks_and_windows(jta: tuple[Path, Path]) -> None:
    out = jta[0]
    # --- what a user without unihumotion writes: json, pyarrow and numpy only
    manifest = json.loads((out / "manifest.json").read_text())
    track_fps = Fraction(manifest["datasets"]["jta"]["target_fps"])
    tracks = pq.read_table(out / "tracks/jta/train/part-00000.parquet")
    windows = pq.read_table(out / "windows/jta/train/default.parquet")
    field = tracks.schema.field("pose3d")
    meta = field.metadata
    shape = json.loads(meta[b"shape"])
    joints = json.loads(meta[b"joints"])
    assert meta[b"unit"] == b"m" and shape == [39, 3] and json.loads(meta[b"components"]) == ["x", "y", "z"]
    col = tracks.column("pose3d").combine_chunks()
    has_pose = col.is_valid().to_numpy(zero_copy_only=False)
    pose = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, *shape)  # the rows that have a pose
    head = pose[:, joints.index("head_top")]
    assert pose.shape == (int(has_pose.sum()), 39, 3) and has_pose.any()
    assert tracks.schema.field("time").metadata[b"unit"] == b"s"
    assert windows.schema.field("fps").metadata[b"unit"] == b"1/s"
    rows = {(s, a, f): k for k, (s, a, f) in enumerate(zip(
        tracks["sequence"].to_pylist(), tracks["agent"].to_pylist(), tracks["frame"].to_pylist()))}
    pose_row = np.cumsum(has_pose) - 1  # track row -> row of `pose`
    # --- the same through unihumotion's reader
    ws = unihumotion.open(out).windows("jta", "train", "default")
    assert ws.index.equals(windows)
    batch = ws.batch(range(len(ws)), modalities=("pose3d",))
    ego_pose = batch.data["pose3d"][:, 0]  # (W, T, 39, 3)
    step = track_fps / Fraction(windows["fps"][0].as_py())
    assert step == 2
    checked = 0
    for w, (seq, ego, start, n_obs, n_pred) in enumerate(zip(*(windows[c].to_pylist() for c in (
            "sequence", "ego", "start_frame", "obs_frames", "pred_frames")))):
        for i in range(n_obs + n_pred):
            k = rows[(seq, ego, start + i * int(step))]  # frame = start_frame + i * (track_fps / window_fps)
            if has_pose[k]:
                np.testing.assert_array_equal(pose[pose_row[k]], ego_pose[w, i])
                np.testing.assert_array_equal(head[pose_row[k]], ego_pose[w, i, get_schema().joints.index("head_top")])
                checked += 1
            else:
                assert np.isnan(ego_pose[w, i]).all()
    assert checked > 0
    # pandas too, with no help from us
    df = pd.read_parquet(out / "tracks/jta/train/part-00000.parquet", columns=["sequence", "agent", "frame", "traj"])
    assert len(df) == tracks.num_rows and df["frame"].tolist() == tracks["frame"].to_pylist()


def test_field_metadata_comes_from_the_schema(jta: tuple[Path, Path]) -> None:
    schema = get_schema()
    found = pq.read_schema(jta[0] / "tracks/jta/train/part-00000.parquet")
    for name, m in schema.modalities.items():
        meta = found.field(name).metadata
        assert meta[b"unit"].decode() == m.unit and json.loads(meta[b"shape"]) == list(m.shape)
        assert meta[b"description"].decode() == m.description
        assert (b"joints" in meta) == (name in ("pose3d", "pose2d", "visibility"))
        if b"joints" in meta:
            assert json.loads(meta[b"joints"]) == list(schema.joints)
    for n, _ in schema.key_columns:
        assert found.field(n).metadata[b"description"].decode() == schema.columns[f"key.{n}"].doc


def test_hdf5_datasets_carry_the_same_attributes(jta: tuple[Path, Path]) -> None:
    pq_out, h5_out = jta
    fields = pq.read_schema(pq_out / "tracks/jta/train/part-00000.parquet")
    with h5py.File(h5_out / "tracks/jta/train/part-00000.h5", "r") as h5:
        groups = [g for split in h5["jta"].values() for g in split.values()]
        assert groups
        for g in groups:
            for name in ("frame", "time", "pose3d", "bbox3d", "pose2d"):
                attrs = g[name].attrs
                meta = fields.field(name).metadata
                assert set(attrs) == {k.decode() for k in meta}, name
                for key in attrs:
                    value = attrs[key]
                    if isinstance(value, np.ndarray):
                        value = value.tolist()  # h5py gives text arrays as str, integer arrays as int64
                    want = meta[key.encode()].decode()
                    assert value == (want if key in ("unit", "description") else json.loads(want)), (name, key)
            assert list(g["pose3d"].attrs["shape"]) == list(g["pose3d"].shape[2:]) == [39, 3]
    # windows stay Parquet in an HDF5 output (docs/schema.md says why)
    m = Manifest.load(h5_out)
    assert {s.format for s in m.shards_of("tracks")} == {"hdf5"}
    assert {s.format for s in m.shards_of("windows")} == {"parquet"}


def test_manifest_lists_the_columns(jta: tuple[Path, Path], tmp_path: Path) -> None:
    out = jta[0]
    raw = json.loads((out / "manifest.json").read_text())
    cols = raw["columns"]
    for kind, rel in (("tracks", "tracks/jta/train/part-00000.parquet"), ("windows", "windows/jta/train/jta.parquet")):
        assert [c["name"] for c in cols[kind]] == pq.read_schema(out / rel).names
    pose = next(c for c in cols["tracks"] if c["name"] == "pose3d")
    assert pose["unit"] == "m" and pose["shape"] == [39, 3] and pose["type"] == "fixed_size_list<float32>[117]"
    scenes = {c["name"]: c["type"] for c in cols["scenes"]}
    assert scenes["sub_tags"] == "list<int64>" and list(scenes)[:8] == [c["name"] for c in cols["windows"]]
    # a manifest of 1.2 (no columns) loads; malformed columns are one line naming the manifest
    old = tmp_path / "old"
    shutil.copytree(out, old)
    del raw["columns"]
    (old / "manifest.json").write_text(json.dumps(raw))
    assert Manifest.load(old).columns == {} and "columns" not in Manifest.load(old).to_dict()
    assert unihumotion.open(old).tracks("jta", "train").num_rows > 0
    raw["columns"] = {"tracks": [{"name": "traj"}]}
    (old / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(UnihumotionError, match=r"manifest\.json.*columns\.tracks\[0\]") as err:
        Manifest.load(old)
    assert "\n" not in str(err.value)


def _scene_tags(raw: Path) -> dict[tuple[str, int], list[int]]:
    out = {}
    for f in sorted(raw.glob("*.ndjson")):
        for line in f.read_text().splitlines():
            if '"scene"' in line:
                s = json.loads(line)["scene"]
                out[(f.stem, s["id"])] = s["tag"][1]
    return out


def test_scene_sub_tags_are_lists(trajnet: tuple[Path, Path]) -> None:
    raw, out = trajnet
    table = pq.read_table(out / "windows/trajnetpp/train/trajnetpp.scenes.parquet")
    assert table.schema.field("sub_tags").type == pa.list_(pa.int64())
    got = {(s, i): t for s, i, t in zip(table["sequence"].to_pylist(), table["scene_id"].to_pylist(),
                                        table["sub_tags"].to_pylist())}
    want = _scene_tags(raw)
    assert got and all(got[k] == want[k] for k in got) and any(got.values())


def _make_1_2(out: Path, dest: Path, sub_tags=None) -> Path:
    """``out`` as schema 1.2 wrote it: scene ``sub_tags`` comma-joined strings, a 1.2.0 manifest without columns."""
    shutil.copytree(out, dest)
    rel = "windows/trajnetpp/train/trajnetpp.scenes.parquet"
    table = pq.read_table(dest / rel)
    strings = [",".join(map(str, v)) for v in table["sub_tags"].to_pylist()] if sub_tags is None else sub_tags
    i = table.schema.get_field_index("sub_tags")
    old = table.set_column(i, pa.field("sub_tags", pa.string(), nullable=False), pa.array(strings, pa.string()))
    old = old.replace_schema_metadata({b"unihumotion.schema_version": b"1.2.0"})
    pq.write_table(old, dest / rel, compression="zstd")
    m = json.loads((dest / "manifest.json").read_text())
    m["schema_version"] = "1.2.0"
    del m["columns"]
    for s in m["shards"]:
        if s["path"] == rel:
            s["sha256"], s["size"] = sha256_file(dest / rel), (dest / rel).stat().st_size
    (dest / "manifest.json").write_text(json.dumps(m, indent=2))
    return dest


def test_schema_1_2_scene_strings_read_as_lists(trajnet: tuple[Path, Path], tmp_path: Path) -> None:
    _, out = trajnet
    old = _make_1_2(out, tmp_path / "old")
    assert pq.read_schema(old / "windows/trajnetpp/train/trajnetpp.scenes.parquet").field("sub_tags").type == pa.string()
    new_index = unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp", scenes=True).index
    old_index = unihumotion.open(old, verify=True).windows("trajnetpp", "train", "trajnetpp", scenes=True).index
    assert old_index.equals(new_index)
    rep = validate(old)
    assert rep.ok and rep.checked.get("scenes") == 1, rep.errors
    # export writes the same Trajnet++ files from either
    export_trajnetpp(out, tmp_path / "tp_new")
    export_trajnetpp(old, tmp_path / "tp_old")
    files = sorted(p.relative_to(tmp_path / "tp_new") for p in (tmp_path / "tp_new").rglob("*.ndjson"))
    assert files and all((tmp_path / "tp_new" / f).read_bytes() == (tmp_path / "tp_old" / f).read_bytes()
                         for f in files)
    # merge writes a 1.3 OUT: lists, and a manifest with columns
    merge_outputs([old], tmp_path / "merged")
    merged = tmp_path / "merged"
    table = pq.read_table(merged / "windows/trajnetpp/train/trajnetpp.scenes.parquet")
    assert table.schema.field("sub_tags").type == pa.list_(pa.int64()) and table.equals(new_index)
    assert Manifest.load(merged).schema_version == get_schema().version and Manifest.load(merged).columns


def test_schema_1_2_bad_scene_string_is_one_line(trajnet: tuple[Path, Path], tmp_path: Path) -> None:
    _, out = trajnet
    n = pq.read_metadata(out / "windows/trajnetpp/train/trajnetpp.scenes.parquet").num_rows
    old = _make_1_2(out, tmp_path / "old", sub_tags=["1"] + ["2,x"] + [""] * (n - 2))
    with pytest.raises(UnihumotionError, match=r"trajnetpp\.scenes\.parquet: row 1: sub_tags '2,x'") as err:
        unihumotion.open(old).windows("trajnetpp", "train", "trajnetpp", scenes=True)
    assert "\n" not in str(err.value)
    rep = validate(old)
    assert not rep.ok and any("row 1: sub_tags" in e for e in rep.errors)


def test_readme_pyarrow_and_pandas_lines_run(jta: tuple[Path, Path], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The README's reading example, up to polars (not a dependency here), as written there."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"## The format \(schema [0-9.]+\).*?```python\n(.*?)```", text, re.S)
    assert block and "import polars" in block.group(1)
    code = block.group(1).split("import polars")[0]
    (tmp_path / "out").symlink_to(jta[0], target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["pose"].shape[1:] == (39, 3) and len(scope["pose"]) > 0
    assert scope["head"].shape == (len(scope["pose"]), 3) and len(scope["windows"]) > 0
