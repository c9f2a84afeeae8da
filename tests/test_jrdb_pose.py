"""JRDB-Pose converter on its synthetic JRDB tree and on the real pose json and JRDB-Traj csv."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from unihumotion.converters.jrdb_pose import BOX2D_DIR, BOX3D_DIR, POSE_DIR, JrdbPoseConverter
from unihumotion.errors import FormatError
from unihumotion.joints import from_unified
from unihumotion.schema import get_schema

from .conftest import real_sample


def _real(name: str) -> Path:
    return real_sample("jrdb_pose", name)


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jrdb_raw")
    JrdbPoseConverter.synthesize(root, seed=4, size=2, frames=90)
    return root


def test_layout_and_listing(raw: Path) -> None:
    refs = JrdbPoseConverter(raw).sequences()
    pose = [r for r in refs if r.key == "pose"]
    assert len(pose) == 2 and len(refs) == 4 and {r.split for r in refs} == {"train"}
    for r in pose:
        assert (raw / BOX3D_DIR / f"{r.name}.json").is_file() and (raw / BOX2D_DIR / f"{r.name}.json").is_file()
        assert Path(r.path).parent == raw / POSE_DIR
    doc = json.loads(Path(pose[0].path).read_text())
    assert {"licenses", "info", "categories", "images", "annotations"} <= set(doc)
    assert doc["images"][0]["width"] == 752 and len(doc["annotations"][0]["keypoints"]) == 51


def test_pose_boxes_and_join(raw: Path) -> None:
    conv = JrdbPoseConverter(raw)
    ref = conv.sequences()[0]
    seq = conv.read(ref)
    assert float(seq.source_fps) == 15
    doc = json.loads(Path(ref.path).read_text())
    l3 = json.loads((raw / BOX3D_DIR / f"{ref.name}.json").read_text())["labels"]
    l2 = json.loads((raw / BOX2D_DIR / f"{ref.name}.json").read_text())["labels"]
    agents = {a.agent: a for a in seq.agents}
    assert set(agents) == {a["track_id"] for a in doc["annotations"]}  # robot:0 ignored
    for ann in doc["annotations"][::25]:
        a = agents[ann["track_id"]]
        i = int(np.searchsorted(a.frames, ann["image_id"] - 1))
        assert a.frames[i] == ann["image_id"] - 1
        kp = np.array(ann["keypoints"], dtype=np.float64).reshape(17, 3)
        got = from_unified(a.data["pose2d"][i].reshape(39, 2), "jrdb")
        seen = kp[:, 2] > 0
        np.testing.assert_array_equal(got[seen], kp[seen, :2].astype(np.float32))
        assert np.isnan(got[~seen]).all()
        vis = from_unified(a.data["visibility"][i].reshape(39, 1), "jrdb")[:, 0]
        np.testing.assert_array_equal(vis, (kp[:, 2] == 2).astype(np.float32))
        name = f"{ann['image_id'] - 1:06d}"
        box3 = next(b["box"] for b in l3[name + ".pcd"] if b["label_id"] == f"pedestrian:{ann['track_id']}")
        want = [box3[k] for k in ("cx", "cy", "cz", "l", "w", "h", "rot_z")]
        np.testing.assert_array_equal(a.data["bbox3d"][i], np.float32(want))
        np.testing.assert_array_equal(a.data["traj"][i], np.float32(want[:2]))
        box2 = next(b["box"] for b in l2[name + ".jpg"] if b["label_id"] == f"pedestrian:{ann['track_id']}")
        np.testing.assert_array_equal(a.data["bbox2d"][i], np.float32(box2))
    # walking people around the robot: ~1.3 m/s
    a = max(agents.values(), key=lambda a: len(a.frames))
    speed = np.linalg.norm(np.diff(a.data["traj"], axis=0), axis=1) * 15
    assert 0.3 < np.median(speed) < 2.5
    # keypoints reach beyond the bogus width of 752 (stitched panorama is 3760 wide)
    assert np.nanmax(np.concatenate([x.data["pose2d"][:, 0::2].ravel() for x in seq.agents])) < 3760


def test_synthetic_csv(raw: Path) -> None:
    conv = JrdbPoseConverter(raw)
    ref = next(r for r in conv.sequences() if r.key == "csv")
    seq = conv.read(ref)
    assert float(seq.source_fps) == 2.5 and ref.name.endswith("_traj")
    assert all("bbox3d" not in a.data for a in seq.agents)
    with_box = JrdbPoseConverter(raw, csv_ground_z=-0.7).read(ref)
    b = with_box.agents[0].data["bbox3d"]
    assert np.allclose(b[:, 2], -0.7 + b[:, 5] / 2)


def test_determinism(tmp_path: Path) -> None:
    JrdbPoseConverter.synthesize(tmp_path / "a", seed=1, frames=30)
    JrdbPoseConverter.synthesize(tmp_path / "b", seed=1, frames=30)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 4
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()


def test_empty_raw(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="no JRDB-Pose data"):
        JrdbPoseConverter(tmp_path).sequences()


@pytest.mark.parametrize("text,line", [
    ("0,1,2,3,4,5,6,7,8,9,10,11\n6,1,2,3\n", 2),
    ("0,1,2,3,4,5,6,7,8,9,10,11\n7,1,2,3,4,5,6,7,8,9,10,11\n", 2),
    ("0,1,nan,3,4,5,6,7,8,9,10,11\n", 1),
    ("0,1,x,3,4,5,6,7,8,9,10,11\n", 1),
    ("0,1,2,3,4,5,6,7,8,9,10,11\n0,1,2,3,4,5,6,7,8,9,10,11\n", 2),
])
def test_bad_csv(tmp_path: Path, text: str, line: int) -> None:
    (tmp_path / "s.csv").write_text(text)
    conv = JrdbPoseConverter(tmp_path)
    with pytest.raises(FormatError) as err:
        conv.read(conv.sequences()[0])
    assert err.value.line == line and "s.csv" in str(err.value)


def test_real_pose_json_every_point() -> None:
    path = _real("meyer-green-2019-03-16_0.json")
    doc = json.loads(path.read_text())
    conv = JrdbPoseConverter(path.parent)
    ref = next(r for r in conv.sequences() if r.name == path.stem)
    seq = conv.read(ref)
    assert float(seq.source_fps) == 15 and len(seq.agents) == 11
    assert sum(len(a.frames) for a in seq.agents) == 1741
    frames = set().union(*(set(a.frames.tolist()) for a in seq.agents))
    assert min(frames) == 0 and max(frames) == 456 and len(frames) == 457
    assert len(get_schema().conventions["jrdb"].joints) == 17
    agents = {a.agent: a for a in seq.agents}
    counts = {0: 0, 1: 0, 2: 0}
    for ann in doc["annotations"]:
        a = agents[ann["track_id"]]
        i = int(np.searchsorted(a.frames, ann["image_id"] - 1))
        kp = np.array(ann["keypoints"], dtype=np.float64).reshape(17, 3)
        got = from_unified(a.data["pose2d"][i].reshape(39, 2), "jrdb")
        vis = from_unified(a.data["visibility"][i].reshape(39, 1), "jrdb")[:, 0]
        seen = kp[:, 2] > 0
        np.testing.assert_array_equal(got[seen], kp[seen, :2].astype(np.float32))
        assert np.isnan(got[~seen]).all()
        np.testing.assert_array_equal(vis, (kp[:, 2] == 2).astype(np.float32))
        for v in kp[:, 2]:
            counts[int(v)] += 1
    assert counts == {2: 25012, 1: 4505, 0: 80}


def test_real_traj_csv_every_point() -> None:
    path = _real("bytes-cafe-2019-02-07_0.csv")
    with path.open() as f:
        rows = [[float(x) for x in r] for r in csv.reader(f) if r]
    conv = JrdbPoseConverter(path.parent)
    ref = next(r for r in conv.sequences() if r.name == path.stem)
    seq = conv.read(ref)
    assert float(seq.source_fps) == 2.5
    agents = {a.agent: a for a in seq.agents}
    assert len(agents) == 37 and sum(len(a.frames) for a in seq.agents) == len(rows) == 6547
    for r in rows:
        a = agents[int(r[1])]
        i = int(np.searchsorted(a.frames, int(r[0]) // 6))
        assert a.frames[i] * 6 == r[0]
        np.testing.assert_array_equal(a.data["traj"][i], np.float32(r[2:4]))
        np.testing.assert_array_equal(a.data["bbox2d"][i], np.float32(r[8:12]))
    boxed = JrdbPoseConverter(path.parent, csv_ground_z=-0.7).read(ref)
    r = rows[0]
    a = next(x for x in boxed.agents if x.agent == int(r[1]))
    np.testing.assert_allclose(a.data["bbox3d"][0], np.float32([r[2], r[3], -0.7 + r[4] / 2, r[6], r[5], r[4], r[7]]),
                               rtol=1e-6)


def test_end_to_end_synthetic_and_real(tmp_path: Path, raw: Path) -> None:
    import unihumotion
    from unihumotion.convert import convert_dataset

    convert_dataset("jrdb_pose", raw, tmp_path / "out")
    tracks = unihumotion.open(tmp_path / "out").tracks(dataset="jrdb_pose")
    assert tracks.num_rows > 0 and set(tracks.column("split").to_pylist()) == {"train"}
    assert tracks.column("bbox3d").null_count < tracks.num_rows
    path = _real("bytes-cafe-2019-02-07_0.csv")
    pose = _real("meyer-green-2019-03-16_0.json")
    convert_dataset("jrdb_pose", path.parent, tmp_path / "real")
    real = unihumotion.open(tmp_path / "real").tracks(dataset="jrdb_pose")
    seqs = np.array(real.column("sequence").to_pylist())
    assert set(seqs) == {path.stem, pose.stem}
    csvrows = real.filter(pa_equal(real, path.stem))
    traj = csvrows.column("traj").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, 2)
    times = csvrows.column("time").to_numpy()
    agents = csvrows.column("agent").to_numpy()
    with path.open() as f:
        rows = [[float(x) for x in r] for r in csv.reader(f) if r]
    lookup = {(round(t, 6), int(a)): xy for t, a, xy in zip(times, agents, traj, strict=True)}
    for r in rows[::50]:
        np.testing.assert_array_equal(lookup[(round(r[0] / 15, 6), int(r[1]))], np.float32(r[2:4]))


def pa_equal(table, name: str):
    import pyarrow.compute as pc

    return pc.equal(table.column("sequence"), name)
