"""NBA converter: LED arrays, SportVU game json and raw plays, on synthetic fixtures and the real samples."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from unihumotion.converters.nba import FT, NbaConverter
from unihumotion.errors import FormatError

from .conftest import real_sample


def _real(name: str) -> Path:
    return real_sample("nba", name)


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("nba_raw")
    NbaConverter.synthesize(root, seed=2, size=1)
    return root


def test_synthetic_layout(raw: Path) -> None:
    train = np.load(raw / "nba_train.npy")
    test = np.load(raw / "nba_test.npy")
    assert train.shape == (40, 30, 11, 2) and test.shape == (12, 30, 11, 2)
    assert 0 <= train.min() and train[..., 0].max() <= 94 and train[..., 1].max() <= 50  # court feet
    game = json.loads((raw / "0021500001.json").read_text())
    assert {"gameid", "gamedate", "events"} <= set(game)
    m = game["events"][0]["moments"][0]
    assert len(m) == 6 and m[4] is None and len(m[5]) == 11 and m[5][0][:2] == [-1, -1]


def test_led_protocol_splits(raw: Path) -> None:
    refs = NbaConverter(raw, **{"train-count": 30, "val-count": 5, "test-count": 10}).sequences()
    led = [r for r in refs if r.name.startswith("nba_")]
    counts = Counter(r.split for r in led)
    assert counts == {"train": 30, "val": 5, "test": 10}
    assert [r.name for r in led if r.split == "val"][0] == "nba_train_000030"
    assert sorted(r.name for r in led) == [r.name for r in led]  # zero padded names sort
    every = NbaConverter(raw, train_count=30, val_count=5, test_count=10, all_samples=True).sequences()
    assert Counter(r.split for r in every if r.name.startswith("nba_"))["train_extra"] == 5
    assert Counter(r.split for r in every)["test_extra"] == 2
    # the default (LED) protocol: the whole synthetic train file is train
    default = NbaConverter(raw).sequences()
    assert Counter(r.split for r in default if r.name.startswith("nba_train")) == {"train": 40}


def test_led_sample_units_and_agents(raw: Path) -> None:
    conv = NbaConverter(raw)
    ref = next(r for r in conv.sequences() if r.name == "nba_train_000007")
    seq = conv.read(ref)
    arr = np.load(raw / "nba_train.npy")
    assert float(seq.source_fps) == 5 and len(seq.agents) == 11
    assert [a.agent_type for a in seq.agents] == ["player"] * 10 + ["ball"]
    for a in seq.agents:
        assert list(a.frames) == list(range(30))
        np.testing.assert_array_equal(a.data["traj"], (arr[7, :, a.agent].astype(np.float64) * FT).astype(np.float32))
    speed = np.linalg.norm(np.diff(seq.agents[3].data["traj"], axis=0), axis=1) * 5
    assert speed.max() < 10.0  # m/s, a sprinting player
    assert conv.manifest_info()["source_unit"] == "ft"


def test_court_origin_center(raw: Path) -> None:
    ref = next(r for r in NbaConverter(raw).sequences() if r.name == "nba_test_000000")
    corner = NbaConverter(raw).read(ref).agents[0].data["traj"]
    center = NbaConverter(raw, court_origin="center").read(ref).agents[0].data["traj"]
    np.testing.assert_allclose(corner - center, np.broadcast_to([47 * FT, 25 * FT], corner.shape), atol=1e-5)


def test_sportvu_game_dedup_and_ball(raw: Path) -> None:
    conv = NbaConverter(raw)
    refs = [r for r in conv.sequences() if r.path.endswith(".json")]
    assert [r.name for r in refs] == ["0021500001_q1", "0021500001_q2"]
    seq = conv.read(refs[0])
    assert float(seq.source_fps) == 25
    game = json.loads((raw / "0021500001.json").read_text())
    epochs = {m[1] for e in game["events"] for m in e["moments"] if m[0] == 1}
    total = sum(len(e["moments"]) for e in game["events"] if e["moments"][0][0] == 1)
    assert total > len(epochs)  # events overlap
    ball = next(a for a in seq.agents if a.agent == 0)
    assert ball.agent_type == "ball" and len(ball.frames) == len(epochs) == 500
    assert np.all(np.diff(ball.frames) == 1)
    assert {a.agent for a in seq.agents} == {0} | set(range(1000, 1005)) | set(range(2000, 2005))
    m = game["events"][0]["moments"][10]
    np.testing.assert_allclose(ball.data["traj"][10], np.array(m[5][0][2:4]) * FT, atol=1e-5)
    np.testing.assert_allclose(ball.data["bbox3d"][10, 2], m[5][0][4] * FT, atol=1e-5)
    player = next(a for a in seq.agents if a.agent == m[5][3][1])
    np.testing.assert_allclose(player.data["traj"][10], np.array(m[5][3][2:4]) * FT, atol=1e-5)
    passes = np.linalg.norm(np.diff(ball.data["traj"], axis=0), axis=1) * 25
    assert passes.max() < 20.0


def test_determinism(tmp_path: Path) -> None:
    NbaConverter.synthesize(tmp_path / "a", seed=9)
    NbaConverter.synthesize(tmp_path / "b", seed=9)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir()) and len(names) == 4
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes()


def test_empty_and_bad_files(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="no NBA data"):
        NbaConverter(tmp_path).sequences()
    np.save(tmp_path / "nba_train.npy", np.zeros((3, 20, 11, 2)))
    with pytest.raises(FormatError, match=r"nba_train\.npy"):
        NbaConverter(tmp_path).sequences()
    a = np.zeros((3, 30, 11, 2))
    a[1, 4, 2, 0] = np.nan
    np.save(tmp_path / "nba_train.npy", a)
    conv = NbaConverter(tmp_path)
    conv.read(conv.sequences()[0])
    with pytest.raises(FormatError) as err:
        conv.read(conv.sequences()[1])
    assert err.value.line == "sample 1" and "nba_train.npy" in str(err.value)
    data = (tmp_path / "nba_train.npy").read_bytes()
    (tmp_path / "nba_train.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=r"nba_train\.npy"):
        NbaConverter(tmp_path).sequences()


def test_real_led_sample_every_point() -> None:
    path = _real("nba_test_led_sample.npy")
    arr = np.load(path)
    assert arr.dtype == np.float64 and arr.shape == (10, 30, 11, 2)
    conv = NbaConverter(path.parent)
    refs = [r for r in conv.sequences() if r.name.startswith("nba_test_led_sample")]
    assert len(refs) == 10 and {r.split for r in refs} == {"test"}
    for i, ref in enumerate(refs):
        seq = conv.read(ref)
        assert len(seq.agents) == 11 and seq.agents[10].agent_type == "ball"
        got = np.stack([a.data["traj"] for a in seq.agents], axis=1)
        np.testing.assert_array_equal(got, (arr[i] * 0.3048).astype(np.float32))


def test_real_play() -> None:
    path = _real("basketball_play.npy")
    arr = np.load(path)
    conv = NbaConverter(path.parent)
    ref = next(r for r in conv.sequences() if r.name == "basketball_play")
    seq = conv.read(ref)
    assert float(seq.source_fps) == 25 and len(seq.agents) == 10
    got = np.stack([a.data["traj"] for a in seq.agents], axis=1)
    np.testing.assert_array_equal(got, (arr * 0.3048).astype(np.float32))


def _column(table, name: str, width: int) -> np.ndarray:
    return table.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, width)


def test_end_to_end_synthetic_and_real(tmp_path: Path, raw: Path) -> None:
    import unihumotion
    from unihumotion.convert import convert_dataset

    convert_dataset("nba", raw, tmp_path / "out", options={"train-count": 30, "val-count": 5})
    tracks = unihumotion.open(tmp_path / "out").tracks(dataset="nba")
    assert set(tracks.column("split").to_pylist()) == {"train", "val", "test"}
    assert set(tracks.column("agent_type").to_pylist()) == {"player", "ball"}
    path = _real("nba_test_led_sample.npy")
    convert_dataset("nba", path.parent, tmp_path / "real")
    real = unihumotion.open(tmp_path / "real").tracks(dataset="nba", split="test")
    arr = np.load(path)
    seq = np.array(real.column("sequence").to_pylist())
    agent = real.column("agent").to_numpy()
    frame = real.column("frame").to_numpy()
    traj = _column(real, "traj", 2)
    led = np.char.startswith(seq.astype(str), "nba_test_led_sample_")
    assert led.sum() == 10 * 11 * 30
    idx = np.array([int(s.rsplit("_", 1)[1]) for s in seq[led]])
    np.testing.assert_array_equal(traj[led], (arr[idx, frame[led], agent[led]] * 0.3048).astype(np.float32))


@pytest.mark.parametrize("fmt", ["parquet", "hdf5"])
def test_batched_sequences_give_the_bytes_of_one_at_a_time(tmp_path: Path, raw: Path, monkeypatch: pytest.MonkeyPatch,
                                                         fmt: str) -> None:
    """The many LED samples of one file are converted in batches (one table and one window index per batch):
    the shards, indexes and manifest counts are those of converting them one at a time, with any worker count,
    also when a shard rolls over inside a batch."""
    from unihumotion import workers
    from unihumotion.convert import convert_dataset

    from .conftest import tree_bytes

    refs = NbaConverter(raw).sequences()
    groups = workers.batches(refs)
    assert len(groups) < len(refs) and [r for g in groups for r in g] == refs
    assert all(len({(r.path, r.split) for r in g}) == 1 and len(g) <= workers.BATCH_LIMIT for g in groups)
    convert_dataset("nba", raw, tmp_path / "batched", fmt=fmt, max_rows_per_shard=2_000)
    convert_dataset("nba", raw, tmp_path / "workers", fmt=fmt, max_rows_per_shard=2_000, workers=2)
    monkeypatch.setattr(workers, "BATCH_LIMIT", 1)
    assert len(workers.batches(refs)) == len(refs)
    convert_dataset("nba", raw, tmp_path / "single", fmt=fmt, max_rows_per_shard=2_000)
    single = tree_bytes(tmp_path / "single")
    assert sum(1 for name in single if "/tracks/" in f"/{name}") > 2  # it did roll over
    for other in ("batched", "workers"):
        a = json.loads((tmp_path / other / "manifest.json").read_text())
        b = json.loads((tmp_path / "single" / "manifest.json").read_text())
        assert a["datasets"] == b["datasets"] and a["shards"] == b["shards"]
        assert {k: v for k, v in tree_bytes(tmp_path / other).items() if k != "manifest.json"} == \
            {k: v for k, v in single.items() if k != "manifest.json"}
