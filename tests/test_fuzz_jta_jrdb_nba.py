"""Property-based bad-input tests: the JTA, JRDB-Pose and NBA readers raise only UnihumotionError (or succeed).

Each test starts from a small valid raw file and breaks it (a value replaced by an arbitrary json value, a key
removed, the text truncated, random bytes, arrays of the wrong shape or dtype), then lists and reads it.
"""

from __future__ import annotations

import copy
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unihumotion.converters.jrdb_pose import BOX2D_DIR, BOX3D_DIR, POSE_DIR, JrdbPoseConverter
from unihumotion.converters.jta import JtaConverter
from unihumotion.converters.nba import NbaConverter
from unihumotion.errors import UnihumotionError

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                derandomize=True)

json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
)
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c,
                                                                                         max_size=3), max_leaves=8)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every location (key path) inside a json document."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


def _mutate(doc: Any, data: st.DataObject) -> Any:
    """Replace one location by an arbitrary json value, or delete it."""
    doc = copy.deepcopy(doc)
    locations = _paths(doc)
    loc = data.draw(st.sampled_from(locations))
    if not loc:
        return data.draw(json_value)
    parent = doc
    for k in loc[:-1]:
        parent = parent[k]
    if data.draw(st.booleans()):
        del parent[loc[-1]]
    else:
        parent[loc[-1]] = data.draw(json_value)
    return doc


def _write_text(path: Path, doc: Any, data: st.DataObject) -> None:
    text = json.dumps(doc)
    if data.draw(st.integers(0, 4)) == 0:  # sometimes truncate
        text = text[: data.draw(st.integers(0, max(0, len(text) - 1)))]
    path.write_text(text)


def _read_all(conv_cls: type, root: Path, **options: Any) -> None:
    try:
        conv = conv_cls(root, **options)
        for ref in conv.sequences():
            conv.read(ref)
    except UnihumotionError:
        pass


# ------------------------------------------------------------------ JTA
JTA_ROWS = [[f, p, j, 100.0 + j, 200.0 + f, 0.1 * j, -0.5, 8.0 + p, j % 2, 0]
            for f in (1, 2) for p in (0, 3) for j in range(22)]


@FUZZ
@given(data=st.data())
def test_jta_mutated_rows(data: st.DataObject) -> None:
    rows = copy.deepcopy(JTA_ROWS[:: data.draw(st.integers(1, 3))])
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(rows) - 1))
        if data.draw(st.booleans()) or not isinstance(rows[i], list) or len(rows[i]) != 10:
            rows[i] = data.draw(json_value)
        else:
            rows[i][data.draw(st.integers(0, 9))] = data.draw(json_value)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "annotations" / "val"
        folder.mkdir(parents=True)
        _write_text(folder / "seq_1.json", rows, data)
        _read_all(JtaConverter, Path(tmp))


@FUZZ
@given(doc=json_value, raw=st.binary(max_size=64))
def test_jta_arbitrary_documents(doc: Any, raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "annotations" / "train"
        folder.mkdir(parents=True)
        (folder / "seq_0.json").write_text(json.dumps(doc))
        (folder / "seq_1.json").write_bytes(raw)
        _read_all(JtaConverter, Path(tmp))


# ------------------------------------------------------------------ JRDB-Pose
def _kp(x: float) -> list[float]:
    return [v for k in range(17) for v in (x + k, 100.0 + k, 2 - (k % 3 == 0))]


JRDB_POSE = {
    "info": {"description": "JRDB-Pose"},
    "categories": [{"id": 1, "name": "person", "keypoints": [str(k) for k in range(17)]}],
    "images": [{"id": 1, "width": 752, "height": 480, "file_name": "image_stitched/s/000000.jpg"},
               {"id": 2, "width": 752, "height": 480, "file_name": "image_stitched/s/000001.jpg"}],
    "annotations": [{"id": 1, "track_id": 3, "image_id": 1, "category_id": 1, "keypoints": _kp(2000.0)},
                    {"id": 2, "track_id": 3, "image_id": 2, "category_id": 1, "keypoints": _kp(2001.5)},
                    {"id": 3, "track_id": 4, "image_id": 2, "category_id": 1, "keypoints": _kp(100.0)}],
}
JRDB_3D = {"labels": {"000000.pcd": [{"label_id": "pedestrian:3",
                                      "box": {"cx": 1.0, "cy": 2.0, "cz": 0.1, "l": 0.5, "w": 0.6, "h": 1.7,
                                              "rot_z": 0.3}}],
                      "000001.pcd": [{"label_id": "pedestrian:4",
                                      "box": {"cx": 1.1, "cy": 2.0, "cz": 0.1, "l": 0.5, "w": 0.6, "h": 1.7,
                                              "rot_z": 0.3}}]}}
JRDB_2D = {"labels": {"000000.jpg": [{"label_id": "pedestrian:3", "box": [10, 20, 30, 90]}]}}


@FUZZ
@given(data=st.data(), which=st.sampled_from(["pose", "3d", "2d"]))
def test_jrdb_mutated_json(data: st.DataObject, which: str) -> None:
    docs = {"pose": JRDB_POSE, "3d": JRDB_3D, "2d": JRDB_2D}
    dirs = {"pose": POSE_DIR, "3d": BOX3D_DIR, "2d": BOX2D_DIR}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for key, doc in docs.items():
            (root / dirs[key]).mkdir(parents=True)
            path = root / dirs[key] / "seq-a_0.json"
            if key == which:
                _write_text(path, _mutate(doc, data), data)
            else:
                path.write_text(json.dumps(doc))
        _read_all(JrdbPoseConverter, root)


csv_cell = st.one_of(st.integers(-10, 40).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.sampled_from(["", "nan", "x", "1e400", " 6", "-0", "\"", "6.0"]))


@FUZZ
@given(rows=st.lists(st.lists(csv_cell, min_size=0, max_size=13), max_size=5), ground=st.sampled_from([None, -0.7]),
       raw=st.binary(max_size=40))
def test_jrdb_csv(rows: list[list[str]], ground: float | None, raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "a.csv").write_text("\n".join(",".join(r) for r in rows))
        (root / "b.csv").write_bytes(raw)
        _read_all(JrdbPoseConverter, root, csv_ground_z=ground)


# ------------------------------------------------------------------ NBA
array_shape = st.sampled_from([(2, 30, 11, 2), (1, 30, 11, 2), (2, 30, 11), (0, 30, 11, 2), (3,), (), (4, 10, 2),
                               (4, 11, 2), (2, 29, 11, 2), (0, 10, 2)])
array_dtype = st.sampled_from(["float64", "float32", "int16", "bool", "complex64", "U2", "float16"])


@FUZZ
@given(shape=array_shape, dtype=array_dtype, name=st.sampled_from(["nba_train.npy", "nba_test_x.npy", "play.npy"]),
       poison=st.sampled_from([None, np.nan, np.inf, 1e30]), cut=st.integers(-1, 300), data=st.data())
def test_nba_arrays(shape: tuple, dtype: str, name: str, poison: float | None, cut: int, data: st.DataObject) -> None:
    arr = np.ones(shape, dtype=dtype)
    if poison is not None and arr.size and np.issubdtype(arr.dtype, np.floating):
        with np.errstate(over="ignore"):
            arr.flat[data.draw(st.integers(0, arr.size - 1))] = poison
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        np.save(root / name, arr)
        if cut >= 0:
            b = (root / name).read_bytes()
            (root / name).write_bytes(b[:cut])
        _read_all(NbaConverter, root, **{"train-count": 1, "val-count": 1})


def _game() -> dict:
    def moment(t: int) -> list:
        return [1, 1000 + 40 * t, 700.0 - t / 25, 20.0, None,
                [[-1, -1, 10.0 + t, 5.0, 3.0]] + [[1, 100 + k, 20.0 + k, 10.0 + t, 0.0] for k in range(3)]]
    return {"gameid": "001", "gamedate": "2016-01-01",
            "events": [{"eventId": "1", "home": {"players": []}, "visitor": {"players": []},
                        "moments": [moment(t) for t in range(3)]},
                       {"eventId": "2", "home": {}, "visitor": {}, "moments": [moment(t) for t in range(2, 4)]}]}


GAME = _game()


@FUZZ
@given(data=st.data())
def test_nba_mutated_game(data: st.DataObject) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _write_text(root / "game.json", _mutate(GAME, data), data)
        _read_all(NbaConverter, root)


def test_fuzz_seeds_are_valid(tmp_path: Path) -> None:
    """The unmutated seeds read cleanly, so the fuzzing starts from valid files."""
    (tmp_path / "annotations" / "train").mkdir(parents=True)
    (tmp_path / "annotations" / "train" / "seq_0.json").write_text(json.dumps(JTA_ROWS))
    conv = JtaConverter(tmp_path)
    assert len(conv.read(conv.sequences()[0]).agents) == 2
    for d, doc in ((POSE_DIR, JRDB_POSE), (BOX3D_DIR, JRDB_3D), (BOX2D_DIR, JRDB_2D)):
        (tmp_path / "j" / d).mkdir(parents=True)
        (tmp_path / "j" / d / "s_0.json").write_text(json.dumps(doc))
    seq = JrdbPoseConverter(tmp_path / "j").read(JrdbPoseConverter(tmp_path / "j").sequences()[0])
    assert {a.agent for a in seq.agents} == {3, 4} and "bbox3d" in seq.agents[0].data
    (tmp_path / "n").mkdir()
    (tmp_path / "n" / "g.json").write_text(json.dumps(GAME))
    conv = NbaConverter(tmp_path / "n")
    seq = conv.read(conv.sequences()[0])
    assert len(seq.agents) == 4 and all(len(a.frames) == 4 for a in seq.agents)
