"""JTA converter on its synthetic fixture (no real JTA annotations are public in a usable size)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from unihumotion.converters.jta import CAM_TO_WORLD, FX, JtaConverter, camera_to_world
from unihumotion.errors import FormatError
from unihumotion.joints import bone_lengths, from_unified, to_unified
from unihumotion.schema import get_schema


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jta_raw")
    JtaConverter.synthesize(root, seed=3, size=2, frames=120)
    return root


@pytest.fixture(scope="module")
def first(raw: Path):
    conv = JtaConverter(raw)
    return conv, conv.sequences()[0]


def test_layout_and_splits(raw: Path) -> None:
    refs = JtaConverter(raw).sequences()
    assert [(r.split, r.name) for r in refs] == [("train", "seq_0"), ("train", "seq_1"), ("val", "seq_2"),
                                                  ("test", "seq_3")]
    assert all(Path(r.path).parent.name == r.split for r in refs)
    rows = json.loads(Path(refs[0].path).read_text())
    assert all(len(r) == 10 for r in rows)
    assert min(r[0] for r in rows) == 1 and {r[2] for r in rows} == set(range(22))


def test_natural_order(tmp_path: Path) -> None:
    (tmp_path / "annotations" / "test").mkdir(parents=True)
    row = [[1, 0, 0, 1.0, 2.0, 0.1, 0.2, 5.0, 0, 0]]
    for n in (10, 2, 1):
        (tmp_path / "annotations" / "test" / f"seq_{n}.json").write_text(json.dumps(row))
    assert [r.name for r in JtaConverter(tmp_path).sequences()] == ["seq_1", "seq_2", "seq_10"]


def test_empty_raw_names_folder(tmp_path: Path) -> None:
    with pytest.raises(FormatError) as err:
        JtaConverter(tmp_path).sequences()
    assert str(tmp_path) in str(err.value)


def test_shapes_units_and_modalities(first) -> None:
    conv, ref = first
    seq = conv.read(ref)
    assert float(seq.source_fps) == 30 and seq.split == "train" and seq.name == "seq_0"
    assert 3 <= len(seq.agents) <= 5
    a = seq.agents[0]
    assert a.frames[0] == 0 and np.all(np.diff(a.frames) == 1) and len(a.frames) == 120
    assert a.data["pose3d"].shape == (120, 39 * 3)
    assert a.data["pose2d"].shape == (120, 39 * 2)
    assert a.data["visibility"].shape == (120, 39)
    pose = a.data["pose3d"].reshape(-1, 39, 3)
    mapped = [u for u, s in enumerate(get_schema().conventions["jta"].to_unified) if s is not None]
    assert not np.isnan(pose[:, mapped]).any()
    assert np.isnan(np.delete(pose, mapped, axis=1)).all()
    # traj is the pelvis on the ground plane; walking speed ~1.3 m/s
    assert np.allclose(a.data["traj"], pose[:, 0, :2])
    speed = np.linalg.norm(np.diff(a.data["traj"], axis=0), axis=1) * 30
    assert 0.3 < np.median(speed) < 2.5
    # z is up: head above pelvis above ankles (world = (x, z_cam, -y_cam))
    j = {n: i for i, n in enumerate(get_schema().joints)}
    assert np.all(pose[:, j["head_top"], 2] > pose[:, j["pelvis"], 2])
    assert np.all(pose[:, j["pelvis"], 2] > pose[:, j["left_ankle"], 2])
    box = a.data["bbox3d"]
    assert np.all(box[:, 5] > 1.2) and np.all(box[:, 5] < 2.2)  # person height
    assert np.all(box[:, 3:6] >= 0)
    b2 = a.data["bbox2d"]
    uv = a.data["pose2d"].reshape(-1, 39, 2)
    assert np.allclose(b2[:, 0], np.nanmin(uv[..., 0], axis=1)) and np.all(b2[:, 2:] > 0)
    vis = a.data["visibility"]
    assert set(np.unique(vis[:, mapped])) <= {0.0, 1.0}


def test_raw_values_reappear_through_to_unified(first) -> None:
    conv, ref = first
    rows = np.array(json.loads(Path(ref.path).read_text()))
    seq = conv.read(ref)
    a = seq.agents[0]
    mine = rows[rows[:, 1] == a.agent]
    t = 7
    at = mine[mine[:, 0] == t + 1]
    cam = np.zeros((22, 3))
    cam[at[:, 2].astype(int)] = at[:, 5:8]
    pix = np.zeros((22, 2))
    pix[at[:, 2].astype(int)] = at[:, 3:5]
    want3 = to_unified(camera_to_world(cam), "jta")
    got3 = a.data["pose3d"][t].reshape(39, 3)
    np.testing.assert_array_equal(np.isnan(got3), np.isnan(want3))
    np.testing.assert_allclose(got3[~np.isnan(got3)], want3[~np.isnan(want3)], rtol=0, atol=1e-6)
    np.testing.assert_allclose(from_unified(a.data["pose2d"][t].reshape(39, 2), "jta"), pix, atol=1e-3)
    vis = ((at[:, 8] == 0) & (at[:, 9] == 0)).astype(float)
    np.testing.assert_array_equal(from_unified(a.data["visibility"][t].reshape(39, 1), "jta")[at[:, 2].astype(int), 0],
                                  vis)
    # the transform is a proper rotation: x_w = x_c, y_w = z_c, z_w = -y_c
    assert np.isclose(np.linalg.det(CAM_TO_WORLD), 1.0)
    np.testing.assert_array_equal(camera_to_world(np.array([1.0, 2.0, 3.0])), [1.0, 3.0, -2.0])


def test_2d_is_projection_of_3d(first) -> None:
    conv, ref = first
    rows = np.array(json.loads(Path(ref.path).read_text()))
    u = FX * rows[:, 5] / rows[:, 7] + 960
    assert np.max(np.abs(u - rows[:, 3])) < 0.01


def test_bone_lengths_constant(first) -> None:
    conv, ref = first
    for a in conv.read(ref).agents:
        lengths = bone_lengths(a.data["pose3d"].reshape(-1, 39, 3).astype(np.float64))
        present = ~np.isnan(lengths).all(axis=0)
        assert present.sum() >= 6  # hips, thighs, shins, arms
        spread = np.nanmax(lengths[:, present], axis=0) - np.nanmin(lengths[:, present], axis=0)
        assert spread.max() < 1e-3


def test_determinism(tmp_path: Path) -> None:
    JtaConverter.synthesize(tmp_path / "a", seed=5, size=1, frames=30)
    JtaConverter.synthesize(tmp_path / "b", seed=5, size=1, frames=30)
    JtaConverter.synthesize(tmp_path / "c", seed=6, size=1, frames=30)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.json"))
    assert files and files == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*.json"))
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a" / files[0]).read_bytes() != (tmp_path / "c" / files[0]).read_bytes()


@pytest.mark.parametrize("content,where", [
    ("[[1, 0, 0, 1, 2, 3, 4, 5, 0, 0], [1, 0, 1, 1, 2]]", "row 1"),
    ("[[1, 0, 0, 1, 2, 3, 4, NaN, 0, 0]]", "row 0"),
    ("[[0, 0, 0, 1, 2, 3, 4, 5, 0, 0]]", "row 0"),
    ("[[1, 0, 22, 1, 2, 3, 4, 5, 0, 0]]", "row 0"),
    ("[[1, 0, 0, 1, 2, 3, 4, 5, 0, 0], [1, 0, 0, 1, 2, 3, 4, 5, 0, 0]]", "row 1"),
    ("[[1, 0, 0, \"a\", 2, 3, 4, 5, 0, 0]]", "row 0"),
    ("[[1, 0, 0, 1, 2, 3", None),
    ("{\"a\": 1}", None),
])
def test_bad_input(tmp_path: Path, content: str, where: str | None) -> None:
    folder = tmp_path / "annotations" / "train"
    folder.mkdir(parents=True)
    (folder / "seq_0.json").write_text(content)
    conv = JtaConverter(tmp_path)
    with pytest.raises(FormatError) as err:
        conv.read(conv.sequences()[0])
    assert "seq_0.json" in str(err.value)
    if where:
        assert err.value.line == where


def test_end_to_end(tmp_path: Path) -> None:
    import unihumotion
    from unihumotion.convert import convert_dataset

    JtaConverter.synthesize(tmp_path / "raw", seed=1, size=1, frames=270)
    convert_dataset("jta", tmp_path / "raw", tmp_path / "out")
    tracks = unihumotion.open(tmp_path / "out").tracks(dataset="jta")
    assert set(tracks.column("split").to_pylist()) == {"train", "val", "test"}
    assert set(tracks.column("sequence").to_pylist()) == {"seq_0", "seq_1", "seq_2"}
    pose = tracks.column("pose3d").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, 39, 3)
    assert len(pose) > 0
    lengths = bone_lengths(pose.astype(np.float64))
    agent = np.array(tracks.column("agent").to_pylist())
    seq = np.array(tracks.column("sequence").to_pylist())
    for key in set(zip(seq, agent, strict=True)):
        mine = lengths[(seq == key[0]) & (agent == key[1])]
        mine = mine[:, ~np.isnan(mine).all(axis=0)]
        assert mine.shape[1] >= 6
        assert np.nanmax(np.nanmax(mine, axis=0) - np.nanmin(mine, axis=0)) < 1e-3
