"""The restricted unpickler refuses code-carrying pickles and still reads data pickles."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from unihumotion.errors import FormatError
from unihumotion.safe_pickle import load_npz_member, safe_load, safe_loads

from .conftest import sample_data_root

SAMPLES = sample_data_root()
CAMERAS = SAMPLES / "h36m" / "mmpose" / "cameras.pkl"


class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Writer:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


@pytest.mark.parametrize("payload", [_Payload, _Writer])
@pytest.mark.parametrize("protocol", [2, 4])
def test_payload_is_refused_and_never_runs(tmp_path, payload, protocol):
    marker = tmp_path / "marker"
    f = tmp_path / "evil.pkl"
    f.write_bytes(pickle.dumps({"jointPositions": [np.zeros(3)], "x": payload(marker)}, protocol=protocol))
    with pytest.raises(FormatError, match="evil.pkl"):
        safe_load(f)
    assert not marker.exists()


def test_payload_inside_npz_is_refused(tmp_path):
    marker = tmp_path / "marker"
    np.savez(tmp_path / "evil.npz", positions_3d=np.array({"S1": _Payload(marker)}, dtype=object))
    with pytest.raises(FormatError, match="evil.npz"):
        load_npz_member(tmp_path / "evil.npz", "positions_3d")
    assert not marker.exists()


def test_plain_data_round_trips():
    data = {"a": [np.arange(6.0).reshape(2, 3), np.float32(1.5), "s", b"b", (1, 2), {3}, None, True],
            "b": {"nested": np.array(["x", "y"])}, "c": np.zeros((2, 2), dtype=np.int16, order="F")}
    for protocol in (2, 4, 5):
        out = safe_loads(pickle.dumps(data, protocol=protocol))
        assert np.array_equal(out["a"][0], data["a"][0]) and out["a"][1:] == data["a"][1:]
        assert out["c"].dtype == np.int16 and np.array_equal(out["b"]["nested"], data["b"]["nested"])


def test_npz_object_entry_and_plain_entry(tmp_path):
    np.savez(tmp_path / "d.npz", positions_3d=np.array({"S1": {"Walk": np.ones((2, 32, 3))}}, dtype=object),
             plain=np.arange(4))
    assert load_npz_member(tmp_path / "d.npz", "positions_3d")["S1"]["Walk"].shape == (2, 32, 3)
    assert list(load_npz_member(tmp_path / "d.npz", "plain")) == [0, 1, 2, 3]
    with pytest.raises(FormatError, match="no entry"):
        load_npz_member(tmp_path / "d.npz", "missing")


def test_truncated_and_garbage(tmp_path):
    good = pickle.dumps({"a": np.arange(100.0)}, protocol=2)
    for i, data in enumerate([good[: len(good) // 2], b"", b"\x00garbage"]):
        f = tmp_path / f"t{i}.pkl"
        f.write_bytes(data)
        with pytest.raises(FormatError, match=f"t{i}.pkl"):
            safe_load(f)
    with pytest.raises(FormatError):
        safe_load(tmp_path / "absent.pkl")


@pytest.mark.skipif(not CAMERAS.exists(), reason=f"real H36M cameras.pkl not found at {CAMERAS}")
def test_real_h36m_cameras_load():
    cams = safe_load(CAMERAS)
    assert isinstance(cams, dict) and len(cams) > 0
    cam = cams[("S1", "54138969")]
    assert cam["R"].shape == (3, 3) and np.allclose(cam["R"] @ cam["R"].T, np.eye(3), atol=1e-5)
    assert cam["T"].shape == (3, 1)
