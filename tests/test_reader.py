"""Reader API: windows as dense arrays agree with the track rows."""

from __future__ import annotations

import numpy as np
import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.errors import UnihumotionError


def write_ndjson(path, tracks):
    lines = [f'{{"track": {{"f": {f * 10}, "p": {p}, "x": {x}, "y": {y}}}}}' for p, f, x, y in tracks]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def out(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    rows = [(1, f, 0.5 * f, 1.0) for f in range(30)]  # the ego candidate: present throughout
    rows += [(2, f, 10.0, 0.1 * f) for f in range(5, 12)]  # a neighbour present on part of the span
    rows += [(3, f, -5.0, -5.0) for f in range(25, 30)]  # present only late
    write_ndjson(raw / "scene.ndjson", rows)
    out = tmp_path / "out"
    convert_dataset("trajnetpp", raw, out)
    return out


def test_window_batch_matches_tracks(out):
    ds = unihumotion.open(out)
    ws = ds.windows("trajnetpp", "train", "trajnetpp")
    idx = ws.index.to_pandas()
    assert set(idx["ego"]) == {1}  # only agent 1 spans 21 frames
    assert list(idx["start_frame"]) == list(range(0, 10))
    b = ws.batch([0, 9], modalities=("traj",))
    assert b.data["traj"].shape[0] == 2 and b.data["traj"].shape[2] == 21
    # window 0 (frames 0..20): agents 1 (ego), 2; window 9 (frames 9..29): agents 1, 2, 3
    assert b.agent_ids.tolist() == [[1, 2, -1], [1, 2, 3]]
    assert b.agent_mask.tolist() == [[True, True, False], [True, True, True]]
    np.testing.assert_allclose(b.data["traj"][0, 0, :, 0], 0.5 * np.arange(21))
    np.testing.assert_allclose(b.data["traj"][1, 0, :, 0], 0.5 * np.arange(9, 30))
    assert b.present["traj"][0, 1].tolist() == [5 <= f < 12 for f in range(21)]
    assert np.isnan(b.data["traj"][0, 1, 0]).all() and np.allclose(b.data["traj"][0, 1, 5], [10.0, 0.5])
    assert np.isnan(b.data["traj"][0, 2]).all() and not b.present["traj"][0, 2].any()
    assert b.present["traj"][1, 2].tolist() == [f >= 25 for f in range(9, 30)]
    assert (b.agent_types[b.agent_mask] == "pedestrian").all()


def test_batch_in_any_order_equals_one_by_one(out):
    ws = unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp")
    together = ws.batch([7, 2, 5], modalities=("traj",))
    for k, i in enumerate([7, 2, 5]):
        single = ws.batch([i], modalities=("traj",))
        a = single.agent_mask[0].sum()
        np.testing.assert_array_equal(together.data["traj"][k, :a], single.data["traj"][0, :a])
        assert together.start_frame[k] == single.start_frame[0]


def test_reader_listing_and_errors(out):
    ds = unihumotion.open(out)
    assert ds.datasets == ["trajnetpp"] and ds.splits("trajnetpp") == ["train"]
    assert ds.frame_setting("trajnetpp").obs_frames == 9
    df = ds.tracks_df("trajnetpp")
    assert len(df) == 30 + 7 + 5 and set(df["agent"]) == {1, 2, 3}
    with pytest.raises(UnihumotionError, match="unihumotion windows"):
        ds.windows("trajnetpp", "train", "default")
    with pytest.raises(UnihumotionError, match="not here"):
        ds.splits("nba")
    with pytest.raises(UnihumotionError, match="no manifest"):
        unihumotion.open(out / "tracks")


def test_neighbours_are_the_nearest_over_observed_frames_only(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    rows = [(1, f, 0.0, 0.0) for f in range(21)]  # ego standing at the origin
    rows += [(2, f, 5.0, 0.0) for f in range(21)]  # 5 m away throughout
    rows += [(3, f, 9.0 if f < 9 else 0.1, 0.0) for f in range(21)]  # far while observed, close in the future
    rows += [(4, f, 2.0, 0.0) for f in range(15, 21)]  # near, but only in the future
    write_ndjson(raw / "scene.ndjson", rows)
    convert_dataset("trajnetpp", raw, tmp_path / "out")
    ws = unihumotion.open(tmp_path / "out").windows("trajnetpp", "train", "trajnetpp")
    ego1 = int(np.flatnonzero(ws.index["ego"].to_numpy() == 1)[0])
    full = ws.batch([ego1], modalities=("traj",))
    assert full.agent_ids[0].tolist() == [1, 2, 3, 4]
    one = ws.batch([ego1], modalities=("traj",), neighbours=1)
    assert one.agent_ids[0].tolist() == [1, 2]  # agent 3 is nearer only in the future
    two = ws.batch([ego1], modalities=("traj",), neighbours=2)
    assert two.agent_ids[0].tolist() == [1, 2, 3]  # agent 4 was never observed: not a neighbour
    np.testing.assert_array_equal(two.data["traj"][0, 2], full.data["traj"][0, 2])
