"""AMASS converter: synthetic fixtures, options, splits, bad input, and the real sample with the real skeleton."""

from __future__ import annotations

import os
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from unihumotion import kinematics as K
from unihumotion.converters.amass import AmassConverter, split_of
from unihumotion.converters.registry import get_converter
from unihumotion.errors import FormatError, UnihumotionError
from unihumotion.joints import mapped_joints
from unihumotion.schema import get_schema

from .conftest import sample_data_root

SAMPLES = sample_data_root()
REAL_MOTION = SAMPLES / "amass" / "amass_sample.npz"
REAL_SKELETON = SAMPLES / "amass" / "smpl_skeleton.npz"
needs_real = pytest.mark.skipif(not (REAL_MOTION.exists() and REAL_SKELETON.exists()),
                                reason=f"real AMASS sample not found under {SAMPLES} (set UNIHUMOTION_SAMPLE_DATA)")
J = {n: i for i, n in enumerate(get_schema().joints)}


def rigid_bones(convention: str) -> list[tuple[int, int]]:
    m = mapped_joints(convention)
    return [(a, b) for a, b, rigid in get_schema().bones if rigid and m[a] and m[b]]


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("amass_raw")
    AmassConverter.synthesize(raw, seed=7, size=6)
    return raw


def test_registered():
    assert get_converter("amass") is AmassConverter


def test_synthetic_listing_splits_and_shape_files_skipped(synth):
    conv = AmassConverter(synth, skeleton=synth / "smpl_skeleton.npz")
    refs = conv.sequences()
    assert len(refs) == 6
    assert all(not r.path.endswith("shape.npz") for r in refs)
    assert refs == sorted(refs, key=lambda r: r.path) or refs == conv.sequences()
    by_subset = {r.name.split("/")[0]: r.split for r in refs}
    assert by_subset == {"CMU": "train", "ACCAD": "train", "HumanEva": "val", "SFU": "val",
                         "BioMotionLab_NTroje": "test", "BMLrub": "test"}


def test_split_names():
    assert split_of("MPI_HDM05") == "val" and split_of("MPI_mosh") == "val" and split_of("KIT") == "train"
    assert split_of("BMLrub") == "test" and split_of("SomethingNew") == "train"


def test_synthetic_read_is_a_walking_z_up_body(synth):
    conv = AmassConverter(synth, skeleton=synth / "smpl_skeleton.npz")
    seq = conv.read(conv.sequences()[0])
    assert seq.source_fps == 120 and seq.dataset == "amass"
    (agent,) = seq.agents
    assert agent.agent_type == "person" and agent.frames[0] == 0 and np.all(np.diff(agent.frames) == 1)
    p = agent.data["pose3d"].reshape(-1, 39, 3)
    feet = p[:, [J["left_ankle"], J["right_ankle"], J["left_foot_arch"], J["right_foot_arch"]], 2]
    assert -0.06 < np.nanmin(feet) < 0.05  # on the ground, z up
    assert np.all(p[:, J["head_center"], 2] > p[:, J["pelvis"], 2] + 0.4)
    v = np.diff(agent.data["traj"], axis=0) * 120
    assert 0.9 < np.linalg.norm(v, axis=1).mean() < 1.5
    yaw = agent.data["bbox3d"][1:, 6]
    assert np.abs(np.angle(np.exp(1j * (yaw - np.arctan2(v[:, 1], v[:, 0]))))).max() < 0.05  # faces its motion
    for a, b in rigid_bones("smplh"):
        assert np.ptp(np.linalg.norm(p[:, a] - p[:, b], axis=1)) < 1e-4


def test_synthesis_is_deterministic(tmp_path):
    AmassConverter.synthesize(tmp_path / "a", seed=3)
    AmassConverter.synthesize(tmp_path / "b", seed=3)
    for f in sorted((tmp_path / "a").rglob("*.npz")):
        g = tmp_path / "b" / f.relative_to(tmp_path / "a")
        with np.load(f) as x, np.load(g) as y:
            assert x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)
    rest, _ = AmassConverter.synthetic_skeleton()
    if REAL_SKELETON.exists():
        real, _ = K.load_mean_skeleton(REAL_SKELETON)
        assert not np.allclose(rest, real, atol=1e-3)  # our own numbers, not a copy


def test_skeleton_option_is_required_unless_raw_ships_one(synth, tmp_path):
    assert AmassConverter(synth).opts["skeleton"] == synth / "smpl_skeleton.npz"  # the fixture writes one
    bare = tmp_path / "bare" / "CMU"
    bare.mkdir(parents=True)
    shutil.copy(next(synth.rglob("*_poses.npz")), bare / "m_poses.npz")
    with pytest.raises(UnihumotionError, match="--skeleton"):
        AmassConverter(bare.parent)


def test_local_variant_is_root_relative(synth):
    conv = AmassConverter(synth, skeleton=synth / "smpl_skeleton.npz", local=True)
    p = conv.read(conv.sequences()[0]).agents[0].data["pose3d"].reshape(-1, 39, 3)
    assert np.allclose(p[:, J["pelvis"]], 0.0, atol=1e-6)
    assert np.all(p[:, J["head_center"], 2] > 0.4)


def test_frame_rate_key_variants_stay_exact(tmp_path):
    raw = tmp_path / "raw"
    AmassConverter.synthesize(raw, seed=1, size=3)
    f = sorted(raw.glob("CMU/*/*_poses.npz"))[0]
    with np.load(f) as d:
        data = {k: d[k] for k in d.files if k != "mocap_framerate"}
    np.savez(f, mocap_frame_rate=np.array(59.94), **data)
    conv = AmassConverter(raw, skeleton=raw / "smpl_skeleton.npz")
    ref = next(r for r in conv.sequences() if r.path == str(f))
    assert conv.read(ref).source_fps == Fraction(2997, 50)


def test_body_model_option(tmp_path):
    raw = tmp_path / "raw"
    AmassConverter.synthesize(raw, seed=2, size=3)
    rest, parents = AmassConverter.synthetic_skeleton()
    rng = np.random.default_rng(0)
    v = 80
    jreg = np.zeros((52, v))
    jreg[np.arange(52), np.arange(52)] = 1.0
    vt = np.vstack([rest, rng.normal(size=(v - 52, 3))])
    sd = np.zeros((v, 3, 16))
    sd[:52, 1, 0] = 0.01 * rest[:, 1]  # beta 0 scales height by 1 %
    kin = np.vstack([np.where(parents < 0, 2**32 - 1, parents), np.arange(52)]).astype(np.int64)
    np.savez(tmp_path / "smplh.npz", J_regressor=jreg, v_template=vt, shapedirs=sd, kintree_table=kin)
    conv = AmassConverter(raw, body_model=tmp_path / "smplh.npz")
    seq = conv.read(conv.sequences()[0])
    p = seq.agents[0].data["pose3d"].reshape(-1, 39, 3)
    assert np.all(np.isfinite(p[:, J["left_knee"]]))


def test_bad_files_raise_format_error_naming_the_file(synth, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(synth, raw)
    conv = AmassConverter(raw, skeleton=raw / "smpl_skeleton.npz")
    ref = conv.sequences()[0]
    f = Path(ref.path)
    with np.load(f) as d:
        good = {k: d[k] for k in d.files}
    cases = {
        "truncated": None,
        "no_trans": {k: v for k, v in good.items() if k != "trans"},
        "wrong_shape": {**good, "poses": good["poses"][:, :100]},
        "nan": {**good, "poses": np.where(np.arange(156) == 5, np.nan, good["poses"])},
        "text": {**good, "trans": np.array(["a", "b", "c"])},
        "no_fps": {k: v for k, v in good.items() if k != "mocap_framerate"},
    }
    for label, data in cases.items():
        if data is None:
            f.write_bytes((synth / Path(ref.path).relative_to(raw)).read_bytes()[:300])
        else:
            np.savez(f, **data)
        with pytest.raises(FormatError) as err:
            conv.read(ref)
        assert str(f) in str(err.value), label
    (raw / "CMU" / "01" / "01_00_poses.npz").unlink(missing_ok=True)


def test_empty_raw_names_the_folder(tmp_path):
    (tmp_path / "CMU").mkdir()
    np.savez(tmp_path / "sk.npz", p3d0=AmassConverter.synthetic_skeleton()[0][None],
             parents=AmassConverter.synthetic_skeleton()[1])
    with pytest.raises(FormatError, match=str(tmp_path)):
        AmassConverter(tmp_path, skeleton=tmp_path / "sk.npz").sequences()


@needs_real
def test_real_sample_with_real_skeleton(tmp_path):
    raw = tmp_path / "raw" / "CMU" / "sample"
    raw.mkdir(parents=True)
    os.symlink(REAL_MOTION, raw / "amass_sample_poses.npz")
    conv = AmassConverter(tmp_path / "raw", skeleton=REAL_SKELETON)
    (ref,) = conv.sequences()
    seq = conv.read(ref)
    assert seq.source_fps == 120 and ref.split == "train"
    p = seq.agents[0].data["pose3d"].reshape(-1, 39, 3).astype(np.float64)
    assert len(p) == 601
    feet = p[:, [J["left_ankle"], J["right_ankle"], J["left_foot_arch"], J["right_foot_arch"]], 2]
    assert -0.05 < np.nanmin(feet) < 0.1, "feet must end up near z = 0"
    assert np.all(p[:, J["head_center"], 2] > p[:, J["pelvis"], 2] + 0.3), "head above the pelvis"
    rest, _ = K.load_mean_skeleton(REAL_SKELETON)
    smplh = {n: i for i, n in enumerate(get_schema().conventions["smplh"].joints)}
    expect = np.linalg.norm(rest[smplh["left_knee"]] - rest[smplh["left_hip"]])
    got = np.linalg.norm(p[:, J["left_knee"]] - p[:, J["left_hip"]], axis=1)
    assert np.abs(got - expect).max() < 1e-4
    tol = get_schema().dataset("amass").bone_tolerance
    conv_map = get_schema().conventions["smplh"].to_unified
    for a, b in rigid_bones("smplh"):
        lengths = np.linalg.norm(p[:, a] - p[:, b], axis=1)
        ref_len = np.linalg.norm(rest[conv_map[a]] - rest[conv_map[b]])
        assert np.abs(lengths - ref_len).max() < 1e-4 and np.ptp(lengths) < tol


def _e2e(raw: Path, out: Path, options: dict) -> None:
    convert = pytest.importorskip("unihumotion.convert")
    import unihumotion

    convert.convert_dataset("amass", raw, out, options=options, follow_symlinks=True)  # real test: a link
    table = unihumotion.open(out).tracks(dataset="amass")
    assert table.num_rows > 0
    assert set(table.column("split").to_pylist()) <= {"train", "val", "test"}
    pose = np.asarray(table.column("pose3d").to_pylist()[0], dtype=float).reshape(39, 3)
    assert np.isfinite(pose[0]).all()


def test_end_to_end_synthetic(synth, tmp_path):
    _e2e(synth, tmp_path / "out", {"skeleton": str(synth / "smpl_skeleton.npz")})


@needs_real
def test_end_to_end_real(tmp_path):
    raw = tmp_path / "raw" / "BMLrub" / "s"
    raw.mkdir(parents=True)
    os.symlink(REAL_MOTION, raw / "m_poses.npz")
    _e2e(tmp_path / "raw", tmp_path / "out", {"skeleton": str(REAL_SKELETON)})
