"""Property-based bad input: the H36M, AMASS and 3DPW readers raise only UnihumotionError (or succeed)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unihumotion.converters.amass import AmassConverter
from unihumotion.converters.base import SequenceRef
from unihumotion.converters.h36m import H36mConverter
from unihumotion.converters.threedpw import ThreeDpwConverter
from unihumotion.errors import UnihumotionError

FAST = settings(max_examples=70, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

numbers = st.sampled_from(["0", "1.5", "-2e-3", "nan", "inf", "-inf", "1e400", "x", "", " ", "0x1", "1,", "--1"])


def _try(fn, where: Path) -> None:
    """Success, or a UnihumotionError naming a file under ``where``; any other exception fails the test."""
    try:
        fn()
    except UnihumotionError as err:
        assert str(where) in str(err), str(err)


@pytest.fixture(scope="module")
def amass_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("fuzz_amass")
    AmassConverter.synthesize(raw, seed=0, size=3)
    return raw


@FAST
@given(rows=st.lists(st.lists(numbers, min_size=0, max_size=101), min_size=0, max_size=4),
       valid_rows=st.integers(0, 3), tail=st.binary(max_size=8))
def test_fuzz_h36m_expmap(tmp_path, rows, valid_rows, tail):
    (tmp_path / "S1").mkdir(exist_ok=True)
    f = tmp_path / "S1" / "walking_1.txt"
    good = [",".join(["0.1"] * 99)] * valid_rows
    text = "\n".join(good + [",".join(r) for r in rows]).encode() + tail
    f.write_bytes(text)
    conv = H36mConverter(tmp_path)
    _try(lambda: conv.read(SequenceRef("train", "S1/walking_1", str(f), "expmap")), f)


def _value(draw_kind: str, n: int, rng: np.random.Generator):
    return {
        "ok": rng.normal(size=(n, 32, 3)).astype(np.float32),
        "flat": rng.normal(size=(n, 96)),
        "nan": np.full((n, 32, 3), np.nan),
        "wrong": rng.normal(size=(n, 17, 3)),
        "empty": np.zeros((0, 32, 3)),
        "text": np.array(["a"] * n),
        "list": [1, 2, 3],
        "none": None,
    }[draw_kind]


@FAST
@given(kind=st.sampled_from(["ok", "flat", "nan", "wrong", "empty", "text", "list", "none"]),
       n=st.integers(0, 5), outer=st.sampled_from(["dict", "list", "nested_bad", "array"]),
       truncate=st.one_of(st.none(), st.integers(0, 400)))
def test_fuzz_h36m_videopose_npz(tmp_path, kind, n, outer, truncate):
    rng = np.random.default_rng(n)
    value = _value(kind, n, rng)
    obj = {"dict": {"S1": {"Walking": value}}, "list": [value], "nested_bad": {"S1": [value]},
           "array": np.zeros(3)}[outer]
    f = tmp_path / "data_3d_h36m.npz"
    if outer == "array":
        np.savez(f, positions_3d=obj)
    else:
        np.savez(f, positions_3d=np.array(obj, dtype=object))
    if truncate is not None:
        f.write_bytes(f.read_bytes()[:truncate])

    def run():
        conv = H36mConverter(tmp_path)
        for ref in conv.sequences():
            conv.read(ref)

    _try(run, tmp_path)


@FAST
@given(drop=st.sets(st.sampled_from(["poses", "trans", "mocap_framerate", "betas", "gender"])),
       poses_cols=st.sampled_from([156, 155, 72, 0]), frames=st.integers(0, 4),
       trans_shape=st.sampled_from(["ok", "short", "cols2", "text"]),
       fps=st.sampled_from([120.0, 0.0, -5.0, float("nan"), 59.94, 1e-9, "str"]),
       poison=st.sampled_from([None, np.nan, np.inf, 1e300]), truncate=st.one_of(st.none(), st.integers(0, 600)),
       rename_fps=st.booleans(), obj_gender=st.booleans())
def test_fuzz_amass(tmp_path, amass_raw, drop, poses_cols, frames, trans_shape, fps, poison, truncate, rename_fps,
                    obj_gender):
    rng = np.random.default_rng(frames)
    poses = rng.normal(0, 0.3, size=(frames, poses_cols))
    if poison is not None and poses.size:
        poses.flat[rng.integers(poses.size)] = poison
    trans = {"ok": np.zeros((frames, 3)), "short": np.zeros((max(frames - 1, 0), 3)), "cols2": np.zeros((frames, 2)),
             "text": np.array(["x"] * 3)}[trans_shape]
    data = {"poses": poses, "trans": trans, "betas": np.zeros(16),
            "gender": np.array({"a": 1}, dtype=object) if obj_gender else np.array("male"),
            ("mocap_frame_rate" if rename_fps else "mocap_framerate"): np.array(fps)}
    for k in drop:
        data.pop(k if k != "mocap_framerate" else ("mocap_frame_rate" if rename_fps else "mocap_framerate"), None)
    (tmp_path / "CMU" / "01").mkdir(parents=True, exist_ok=True)
    f = tmp_path / "CMU" / "01" / "m_poses.npz"
    np.savez(f, **data)
    if truncate is not None:
        f.write_bytes(f.read_bytes()[:truncate])
    conv = AmassConverter(tmp_path, skeleton=amass_raw / "smpl_skeleton.npz")
    _try(lambda: conv.read(SequenceRef("train", "CMU/01/m_poses", str(f))), f)


leaf = st.one_of(st.none(), st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=3),
                 st.sampled_from(["arr72", "arr71", "nan72", "eye4", "eye3", "bool", "empty"]))


def _materialise(x, n: int):
    if isinstance(x, str) and x in {"arr72", "arr71", "nan72", "eye4", "eye3", "bool", "empty"}:
        return {"arr72": np.zeros((n, 72)), "arr71": np.zeros((n, 71)), "nan72": np.full((n, 72), np.nan),
                "eye4": np.repeat(np.eye(4)[None], n, 0), "eye3": np.eye(3), "bool": np.ones(n, dtype=bool),
                "empty": np.zeros((0, 72))}[x]
    if isinstance(x, list):
        return [_materialise(v, n) for v in x]
    return x


@FAST
@given(fields=st.dictionaries(st.sampled_from(["jointPositions", "cam_poses", "cam_intrinsics", "campose_valid",
                                               "poses2d", "img_frame_ids", "sequence"]),
                              st.one_of(leaf, st.lists(leaf, max_size=3)), max_size=7),
       n=st.integers(1, 4), top=st.sampled_from(["dict", "list", "bytes"]),
       truncate=st.one_of(st.none(), st.integers(0, 200)))
def test_fuzz_3dpw(tmp_path, fields, n, top, truncate):
    obj = {k: _materialise(v, n) for k, v in fields.items()}
    if top == "list":
        obj = list(obj.values())
    d = tmp_path / "sequenceFiles" / "test"
    d.mkdir(parents=True, exist_ok=True)
    f = d / "s.pkl"
    data = pickle.dumps(obj, protocol=2) if top != "bytes" else b"\x80\x02garbage"
    f.write_bytes(data if truncate is None else data[:truncate])
    conv = ThreeDpwConverter(tmp_path)
    _try(lambda: conv.read(SequenceRef("test", "s", str(f))), f)


@FAST
@given(rest=st.sampled_from(["ok", "nan", "2d", "short", "text"]), parents=st.sampled_from(["ok", "cycle", "float",
                                                                                          "short"]))
def test_fuzz_amass_skeleton(tmp_path, amass_raw, rest, parents):
    good_rest, good_par = AmassConverter.synthetic_skeleton()
    r = {"ok": good_rest[None], "nan": np.full((1, 52, 3), np.nan), "2d": good_rest[:, :2],
         "short": good_rest[None, :10], "text": np.array(["a"])}[rest]
    p = {"ok": good_par, "cycle": np.roll(good_par, 1), "float": good_par.astype(float),
         "short": good_par[:10]}[parents]
    np.savez(tmp_path / "sk.npz", p3d0=r, parents=p)
    _try(lambda: AmassConverter(amass_raw, skeleton=tmp_path / "sk.npz"), tmp_path / "sk.npz")
