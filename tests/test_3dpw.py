"""3DPW converter: synthetic protocol-2 pickles, z-up, projections, splits, bad input, end to end."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from unihumotion import kinematics as K
from unihumotion.converters.registry import get_converter
from unihumotion.converters.threedpw import ThreeDpwConverter
from unihumotion.errors import FormatError
from unihumotion.safe_pickle import safe_load
from unihumotion.schema import get_schema

J = {n: i for i, n in enumerate(get_schema().joints)}


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("3dpw_raw")
    ThreeDpwConverter.synthesize(raw, seed=4, size=4)
    return raw


def test_registered():
    assert get_converter("3dpw") is ThreeDpwConverter


def test_layout_and_splits(synth):
    refs = ThreeDpwConverter(synth).sequences()
    assert [r.split for r in refs] == ["train", "train", "val", "test"]
    assert all("/sequenceFiles/" in r.path for r in refs)


def test_fixture_is_a_plain_protocol_2_pickle(synth):
    f = sorted((synth / "sequenceFiles" / "train").glob("*.pkl"))[0]
    assert f.read_bytes()[:2] == b"\x80\x02"
    d = safe_load(f)
    assert {"jointPositions", "poses", "trans", "cam_poses", "campose_valid", "cam_intrinsics", "poses2d"} <= set(d)
    assert d["jointPositions"][0].shape[1] == 72 and d["poses2d"][0].shape[1:] == (3, 18)


def test_read_z_up_and_projection(synth):
    conv = ThreeDpwConverter(synth)
    ref = conv.sequences()[0]
    seq = conv.read(ref)
    assert seq.source_fps == 30
    raw = safe_load(ref.path)
    for agent in seq.agents:
        p = agent.data["pose3d"].reshape(-1, 39, 3)
        jp = raw["jointPositions"][agent.agent].reshape(-1, 24, 3)
        assert np.allclose(p[:, J["pelvis"]], K.y_up_to_z_up(jp[:, 0]), atol=1e-5)  # y up -> z up
        assert np.all(p[:, J["head_center"], 2] > p[:, J["pelvis"], 2] + 0.4)
        assert -0.06 < np.nanmin(p[:, J["left_ankle"], 2]) < 0.15
        uv = agent.data["pose2d"].reshape(-1, 39, 2)
        valid = np.asarray(raw["campose_valid"][agent.agent], dtype=bool)
        assert np.all(np.isnan(uv[~valid])) and not agent.present["pose2d"][~valid].any()
        t = int(np.argmax(valid))
        cam = raw["cam_poses"][t] @ np.append(jp[t, 0], 1.0)
        expect = (raw["cam_intrinsics"] @ cam[:3])[:2] / cam[2]
        assert np.allclose(uv[t, J["pelvis"]], expect, atol=1e-3)
        assert uv[t, J["head_center"], 1] < uv[t, J["pelvis"], 1]  # image y down: head above pelvis
        box = agent.data["bbox2d"][t]
        assert box[2] > 0 and box[3] > box[2]  # a standing person is taller than wide


def test_deterministic(tmp_path):
    ThreeDpwConverter.synthesize(tmp_path / "a", seed=9)
    ThreeDpwConverter.synthesize(tmp_path / "b", seed=9)
    for f in sorted((tmp_path / "a").rglob("*.pkl")):
        assert f.read_bytes() == (tmp_path / "b" / f.relative_to(tmp_path / "a")).read_bytes()


def _write(tmp_path: Path, obj) -> tuple[ThreeDpwConverter, Path]:
    d = tmp_path / "sequenceFiles" / "validation"
    d.mkdir(parents=True, exist_ok=True)
    f = d / "bad.pkl"
    f.write_bytes(pickle.dumps(obj, protocol=2))
    return ThreeDpwConverter(tmp_path), f


@pytest.mark.parametrize("mutate", [
    lambda d: d.pop("jointPositions"),
    lambda d: d.__setitem__("jointPositions", [np.zeros((5, 71))]),
    lambda d: d.__setitem__("jointPositions", [np.full((5, 72), np.nan)]),
    lambda d: d.__setitem__("jointPositions", "nope"),
    lambda d: d.__setitem__("cam_poses", np.zeros((3, 4, 4))),
    lambda d: d.__setitem__("cam_intrinsics", np.array(["a"])),
    lambda d: d.__setitem__("campose_valid", [np.ones(4, dtype=bool)]),
])
def test_bad_input_names_the_file(tmp_path, mutate):
    d = {"jointPositions": [np.zeros((5, 72))], "cam_poses": np.repeat(np.eye(4)[None], 5, 0),
         "cam_intrinsics": np.eye(3), "campose_valid": [np.ones(5, dtype=bool)]}
    mutate(d)
    conv, f = _write(tmp_path, d)
    with pytest.raises(FormatError, match="bad.pkl"):
        conv.read(conv.sequences()[0])


def test_code_pickle_is_refused(tmp_path):
    marker = tmp_path / "marker"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    conv, f = _write(tmp_path, {"jointPositions": [Evil()]})
    with pytest.raises(FormatError, match="bad.pkl"):
        conv.read(conv.sequences()[0])
    assert not marker.exists()


def test_empty_raw(tmp_path):
    with pytest.raises(FormatError, match=str(tmp_path)):
        ThreeDpwConverter(tmp_path).sequences()


def test_end_to_end_synthetic(synth, tmp_path):
    convert = pytest.importorskip("unihumotion.convert")
    import unihumotion

    convert.convert_dataset("3dpw", synth, tmp_path / "out")
    table = unihumotion.open(tmp_path / "out").tracks(dataset="3dpw", split="val")
    assert table.num_rows > 0 and set(table.column("agent").to_pylist()) == {0, 1}
    assert any(v is not None for v in table.column("pose2d").to_pylist())
