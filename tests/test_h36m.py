"""Human3.6M converter: expmap txt, VideoPose3D npz and cdf layouts, splits, bad input, the real expmap files."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from unihumotion import kinematics as K
from unihumotion.converters.h36m import H36mConverter, expmap_to_world, parse_expmap, split_of
from unihumotion.converters.registry import get_converter
from unihumotion.errors import FormatError, UnihumotionError
from unihumotion.joints import mapped_joints
from unihumotion.schema import get_schema

from .conftest import sample_data_root

SAMPLES = sample_data_root()
REAL = SAMPLES / "h36m" / "expmap"
needs_real = pytest.mark.skipif(not (REAL / "S1").is_dir(),
                                reason=f"real H36M expmap files not found under {REAL} (set UNIHUMOTION_SAMPLE_DATA)")
J = {n: i for i, n in enumerate(get_schema().joints)}
H = {n: i for i, n in enumerate(get_schema().conventions["h36m"].joints)}


def rigid_bones() -> list[tuple[int, int]]:
    m = mapped_joints("h36m")
    return [(a, b) for a, b, rigid in get_schema().bones if rigid and m[a] and m[b]]


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("h36m_raw")
    H36mConverter.synthesize(raw, seed=5, size=7)
    return raw


def test_registered():
    assert get_converter("h36m") is H36mConverter


def test_splits():
    assert [split_of(s) for s in ("S1", "S6", "S7", "S8", "S9", "S11", "S5")] == ["train"] * 5 + ["val", "test"]


def test_synthetic_expmap(synth):
    conv = H36mConverter(synth)
    refs = conv.sequences()
    assert [r.name.split("/")[0] for r in refs] == ["S1", "S5", "S6", "S7", "S8", "S9", "S11"]
    assert {r.name.split("/")[0]: r.split for r in refs}["S11"] == "val"
    seq = conv.read(refs[0])
    assert seq.source_fps == 50
    p = seq.agents[0].data["pose3d"].reshape(-1, 39, 3)
    assert np.all(p[:, J["head_center"], 2] > p[:, J["pelvis"], 2] + 0.5)
    assert np.nanmin(p[0, :, 2]) == pytest.approx(0.0, abs=1e-6)
    v = np.diff(seq.agents[0].data["traj"], axis=0) * 50
    assert 0.9 < np.linalg.norm(v, axis=1).mean() < 1.5
    yaw = seq.agents[0].data["bbox3d"][1:, 6]
    assert np.abs(np.angle(np.exp(1j * (yaw - np.arctan2(v[:, 1], v[:, 0]))))).max() < 0.05
    # arms hang down, hands below shoulders
    assert np.all(p[:, J["left_wrist"], 2] < p[:, J["left_shoulder"], 2] - 0.3)
    for a, b in rigid_bones():
        assert np.ptp(np.linalg.norm(p[:, a] - p[:, b], axis=1)) < 1e-4


def test_synthesis_deterministic(tmp_path):
    H36mConverter.synthesize(tmp_path / "a", seed=1)
    H36mConverter.synthesize(tmp_path / "b", seed=1)
    for f in sorted((tmp_path / "a").rglob("*.txt")):
        assert f.read_bytes() == (tmp_path / "b" / f.relative_to(tmp_path / "a")).read_bytes()


def test_videopose3d_npz_and_s11_directions_discarded(synth, tmp_path):
    joints = expmap_to_world(parse_expmap(sorted(synth.glob("S1/*.txt"))[0]))
    positions = {"S1": {"Walking": joints.astype(np.float32), "Walking 1": joints[:50].astype(np.float32)},
                 "S11": {"Directions": joints.astype(np.float32), "Directions 1": joints.astype(np.float32)},
                 "S5": {"Photo": joints.astype(np.float32)}}
    np.savez_compressed(tmp_path / "data_3d_h36m.npz", positions_3d=np.array(positions, dtype=object))
    conv = H36mConverter(tmp_path)
    refs = conv.sequences()
    names = [r.name for r in refs]
    assert "S11/Directions" not in names and "S11/Directions 1" in names
    assert [r.split for r in refs] == ["train", "train", "test", "val"]
    seq = conv.read(refs[0])
    assert seq.meta["layout"] == "videopose3d"
    assert np.allclose(seq.agents[0].data["pose3d"].reshape(-1, 39, 3)[:, J["pelvis"]], joints[:, 0], atol=1e-6)


def test_cdf_without_cdflib_says_how_to_install(tmp_path, monkeypatch):
    d = tmp_path / "S1" / "MyPoseFeatures" / "D3_Positions"
    d.mkdir(parents=True)
    (d / "Walking 1.cdf").write_bytes(b"not really a cdf")
    monkeypatch.setitem(sys.modules, "cdflib", None)
    conv = H36mConverter(tmp_path)
    (ref,) = conv.sequences()
    assert ref.name == "S1/Walking 1"
    with pytest.raises(UnihumotionError, match=r"pip install unihumotion\[cdf\]"):
        conv.read(ref)


def test_cdf_with_cdflib(tmp_path):
    cdflib = pytest.importorskip("cdflib", reason="cdflib (extra 'cdf') not installed")
    from cdflib.cdfwrite import CDF as CdfWriter

    d = tmp_path / "S5" / "MyPoseFeatures" / "D3_Positions"
    d.mkdir(parents=True)
    pose = np.random.default_rng(0).normal(0, 500, (1, 20, 96))
    w = CdfWriter(str(d / "Walking 1.cdf"))
    w.write_var({"Variable": "Pose", "Data_Type": 45, "Num_Elements": 1, "Rec_Vary": True,
                 "Dim_Sizes": [20, 96], "Var_Type": "zVariable"}, var_data=pose)
    w.close()
    conv = H36mConverter(tmp_path)
    (ref,) = conv.sequences()
    got = conv.read(ref).agents[0].data["pose3d"].reshape(-1, 39, 3)
    assert ref.split == "test" and np.allclose(got[:, 0], pose[0].reshape(20, 32, 3)[:, 0] / 1000, atol=1e-5)
    assert cdflib is not None


@pytest.mark.parametrize("content,line", [
    ("1,2,3\n", 1),
    (",".join(["0"] * 99) + "\n" + ",".join(["0"] * 98 + ["x"]) + "\n", 2),
    (",".join(["0"] * 99) + "\n" + ",".join(["0"] * 98 + ["nan"]) + "\n", 2),
    (",".join(["inf"] * 99) + "\n", 1),
    ("", None),
])
def test_bad_expmap_names_file_and_line(tmp_path, content, line):
    (tmp_path / "S1").mkdir()
    f = tmp_path / "S1" / "walking_1.txt"
    f.write_text(content)
    conv = H36mConverter(tmp_path)
    with pytest.raises(FormatError) as err:
        conv.read(conv.sequences()[0])
    assert err.value.path == str(f) and err.value.line == line


def test_empty_raw(tmp_path):
    with pytest.raises(FormatError, match=str(tmp_path)):
        H36mConverter(tmp_path).sequences()


@needs_real
def test_real_expmap_bone_lengths_match_the_skeleton():
    conv = H36mConverter(REAL)
    refs = conv.sequences()
    assert {r.name for r in refs} >= {"S1/walking_1", "S1/directions_1"} and {r.split for r in refs} == {"train"}
    off = K.H36M_OFFSETS_MM / 1000.0
    conv_map = get_schema().conventions["h36m"].to_unified
    tol = get_schema().dataset("h36m").bone_tolerance
    for ref in refs:
        p = conv.read(ref).agents[0].data["pose3d"].reshape(-1, 39, 3).astype(np.float64)
        got = np.linalg.norm(p[:, J["left_knee"]] - p[:, J["left_hip"]], axis=1)
        assert np.abs(got - np.linalg.norm(off[H["left_knee"]])).max() < 1e-4
        for a, b in rigid_bones():
            sa, sb = conv_map[a], conv_map[b]
            assert K.H36M_PARENTS[sb] == sa
            lengths = np.linalg.norm(p[:, a] - p[:, b], axis=1)
            assert np.abs(lengths - np.linalg.norm(off[sb])).max() < 1e-4 and np.ptp(lengths) < tol
        assert np.all(p[:, J["head_center"], 2] > p[:, J["pelvis"], 2] + 0.3)
        assert np.nanmin(p[0, :, 2]) == pytest.approx(0.0, abs=1e-6)


def _e2e(raw: Path, out: Path) -> None:
    convert = pytest.importorskip("unihumotion.convert")
    import unihumotion

    convert.convert_dataset("h36m", raw, out, follow_symlinks=True)  # the real test links the shared sample
    table = unihumotion.open(out).tracks(dataset="h36m")
    assert table.num_rows > 0 and set(table.column("agent_type").to_pylist()) == {"person"}
    times = np.asarray(table.column("time").to_pylist())
    assert np.allclose(np.diff(np.unique(times))[:3], 0.04)  # resampled to 25 fps


def test_end_to_end_synthetic(synth, tmp_path):
    _e2e(synth, tmp_path / "out")


@needs_real
def test_end_to_end_real(tmp_path):
    raw = tmp_path / "raw" / "S1"
    raw.mkdir(parents=True)
    os.symlink(REAL / "S1" / "directions_1.txt", raw / "directions_1.txt")
    _e2e(tmp_path / "raw", tmp_path / "out")
