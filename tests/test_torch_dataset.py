"""The PyTorch dataset over the windows, absent modalities left out of reader batches, the shared ego frame, and
the README's own-model example (run exactly as written there)."""

from __future__ import annotations

import contextlib
import io
import pickle
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch.utils.data import DataLoader

import unihumotion
import unihumotion.reader as reader
from mtm.synthetic import make_synthetic_out
from unihumotion.errors import UnihumotionError
from unihumotion.reader import ego_transform, from_frame, to_frame
from unihumotion.torch import WindowDataset, collate

REPO = Path(__file__).resolve().parents[1]
POSE_FREE = ("bbox3d", "bbox2d", "pose3d", "pose2d")


# trajnet_out, jta_out: the synthetic OUTs of tests/conftest.py (read-only)


def test_trajnetpp_batch_holds_only_present_modalities(trajnet_out: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    asked: list[list[str] | None] = []
    real = reader.read_track_shard
    monkeypatch.setattr(reader, "read_track_shard", lambda path, columns=None: asked.append(columns) or
                        real(path, columns))
    ws = unihumotion.open(trajnet_out).windows("trajnetpp", "train", "trajnetpp")
    assert ws.modalities == ["traj"]
    b = ws.batch(range(min(64, len(ws))))  # every model modality asked for, by default
    assert set(b.data) == set(b.present) == {"traj"}
    assert b.absent == POSE_FREE
    assert sum(v.nbytes for v in b.data.values()) == b.data["traj"].nbytes < 200_000
    # the absent columns were never read: the footers' null counts told
    assert asked and all(not set(POSE_FREE) & set(cols or POSE_FREE) for cols in asked), asked


def test_a_split_with_every_modality_returns_them_all(jta_out: Path) -> None:
    ws = unihumotion.open(jta_out).windows("jta", "train", "default")
    assert {"traj", "bbox3d", "bbox2d", "pose3d", "pose2d"} <= set(ws.modalities)
    b = ws.batch([0, 3])
    assert set(b.data) == set(reader.MODEL_MODALITIES) and b.absent == ()
    assert b.data["pose3d"].shape[-2:] == (39, 3) and np.isfinite(b.data["pose3d"][b.present["pose3d"]]).any()


def test_ego_frame_centres_turns_and_round_trips(jta_out: Path) -> None:
    b = unihumotion.open(jta_out).windows("jta", "train", "default").batch(range(8))
    e = b.to_ego()
    obs = b.obs_frames
    last = e.data["traj"][:, 0, obs - 1]
    assert np.allclose(last, 0.0, atol=1e-5)  # the ego's last observed position is the origin
    step = last - e.data["traj"][:, 0, obs - 2]
    assert np.allclose(step[:, 1], 0.0, atol=1e-5) and (step[:, 0] > 0).all()  # its last step along +x
    assert np.allclose(e.data["pose3d"][..., 2], b.data["pose3d"][..., 2], equal_nan=True)  # heights stay
    assert np.array_equal(e.data["bbox2d"], b.data["bbox2d"], equal_nan=True)  # pixels do not move
    # distances within a window are kept, and from_frame gives the world back (box yaw included)
    d = lambda t: np.linalg.norm(t[:, 0, :obs] - t[:, 1, :obs], axis=-1)  # noqa: E731
    assert np.allclose(d(e.data["traj"]), d(b.data["traj"]), atol=1e-4, equal_nan=True)
    for m in ("traj", "bbox3d", "pose3d"):
        back = from_frame(m, e.data[m], e.origin, e.angle)
        np.testing.assert_allclose(back, b.data[m], atol=1e-4, err_msg=m)
    c = b.to_ego(heading=False)
    assert not np.any(c.angle) and np.allclose(c.data["traj"], b.data["traj"] - c.origin[:, None, None], atol=1e-6,
                                               equal_nan=True)
    origin, angle = ego_transform(b.data["traj"], b.present["traj"], obs)
    assert np.array_equal(to_frame("traj", b.data["traj"], origin, angle), e.data["traj"], equal_nan=True)
    with pytest.raises(UnihumotionError, match="already in an ego frame"):
        e.to_ego()


def test_dataloader_with_two_workers_and_shuffle(trajnet_out: Path) -> None:
    data = WindowDataset(trajnet_out, "trajnetpp", "train", "trajnetpp", neighbours=3, frame="ego")
    assert data.modalities == ["traj"] and len(data) > 40
    torch.manual_seed(0)
    loader = DataLoader(data, batch_size=16, shuffle=True, num_workers=2, collate_fn=collate)
    seen: list[int] = []
    for b in loader:
        B, A = b["agent_mask"].shape
        assert b["traj"].shape == (B, A, data.obs_frames + data.pred_frames, 2) and A <= 4
        assert b["origin"].shape == (B, 2) and b["angle"].shape == (B,)
        pad = ~b["agent_mask"]
        assert torch.isnan(b["traj"][pad]).all() and not b["present"]["traj"][pad].any()
        assert (b["agent_ids"][pad] == -1).all() and b["agent_mask"][:, 0].all()
        for j in (0, B - 1):  # each window as read alone, by index
            one = data[int(b["index"][j])]
            a = len(one["agent_ids"])
            assert torch.equal(b["agent_ids"][j, :a], one["agent_ids"]) and int(b["agent_mask"][j].sum()) == a
            assert torch.allclose(b["traj"][j, :a], one["traj"], equal_nan=True)
            assert b["sequence"][j] == one["sequence"] and int(b["ego"][j]) == one["ego"]
        seen += b["index"].tolist()
    assert sorted(seen) == list(range(len(data)))  # every window exactly once
    assert seen != sorted(seen)  # shuffled


def test_items_agree_with_the_reader_and_pickle_without_cache(jta_out: Path) -> None:
    data = WindowDataset(jta_out, "jta", "train", "default", modalities=["pose3d", "traj", "visibility"])
    ws = unihumotion.open(jta_out).windows("jta", "train", "default")
    b = ws.batch([5], modalities=("pose3d", "traj", "visibility"))
    item = data[5]
    assert set(item["present"]) == {"pose3d", "traj", "visibility"} and data.absent == []
    a = int(b.agent_mask[0].sum())
    np.testing.assert_array_equal(item["pose3d"].numpy(), b.data["pose3d"][0, :a])
    assert item["ego"] == int(b.ego[0]) and data[-1]["index"] == len(data) - 1
    with pytest.raises(IndexError):
        data[len(data)]
    assert data.windows._packed is not None
    again = pickle.loads(pickle.dumps(data))  # what a spawned worker gets: no dense cache, rebuilt on use
    assert again.windows._packed is None
    np.testing.assert_array_equal(again[5]["pose3d"].numpy(), item["pose3d"].numpy())


def test_absent_asked_modalities_are_listed(trajnet_out: Path) -> None:
    data = WindowDataset(trajnet_out, "trajnetpp", "test", "trajnetpp", modalities=["traj", "pose3d"])
    assert data.modalities == ["traj"] and data.absent == ["pose3d"]
    b = collate([data[0], data[1]])
    assert "pose3d" not in b and set(b["present"]) == {"traj"}


def test_verify_is_passed_to_open(tmp_path: Path) -> None:
    out = make_synthetic_out(tmp_path / "out", size=2, frames=80, agents=4)
    shard = next((out / "tracks" / "trajnetpp" / "train").glob("*.parquet"))
    raw = bytearray(shard.read_bytes())
    group = pq.ParquetFile(shard).metadata.row_group(0)
    chunk = max((group.column(i) for i in range(group.num_columns)), key=lambda c: c.total_compressed_size)
    raw[chunk.data_page_offset + chunk.total_compressed_size // 2] ^= 0xFF  # in a data page: size, footer unchanged
    shard.write_bytes(bytes(raw))
    WindowDataset(out, "trajnetpp", "train", "trajnetpp")  # the cheap checks pass
    with pytest.raises(UnihumotionError, match="sha256 mismatch") as err:
        WindowDataset(out, "trajnetpp", "train", "trajnetpp", verify=True)
    assert shard.name in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("kwargs, words", [({"frame": "camera"}, "world, ego"), ({"neighbours": -1}, "neighbours"),
                                           ({"modalities": ["depth"]}, "known: traj"),
                                           ({"setting": "nope"}, "have: trajnetpp")])
def test_bad_arguments_are_one_line(trajnet_out: Path, kwargs: dict, words: str) -> None:
    args = {"out": trajnet_out, "dataset": "trajnetpp", "split": "train", "setting": "trajnetpp", **kwargs}
    with pytest.raises(UnihumotionError, match=words) as err:
        WindowDataset(**args)
    assert "\n" not in str(err.value)


def readme_block(heading: str) -> str:
    """The first ```python block after ``heading`` in README.md."""
    text = (REPO / "README.md").read_text()
    m = re.search(re.escape(heading) + r".*?```python\n(.*?)```", text, re.S)
    assert m, f"no python block under {heading!r} in README.md"
    return m.group(1)


def test_readme_own_model_example_runs_and_learns(trajnet_out: Path, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    code = readme_block("## Training your own model on the windows (PyTorch)")
    assert "WindowDataset" in code and len(code.splitlines()) <= 25
    (tmp_path / "out").symlink_to(trajnet_out, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    printed = io.StringIO()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with contextlib.redirect_stdout(printed):
            exec(compile(code, "README.md", "exec"), {"__name__": "readme_example"})
    finally:
        torch.set_num_threads(threads)
    ade = [float(x) for x in re.findall(r"ADE ([0-9.]+) m", printed.getvalue())]
    assert len(ade) == 10 and all(np.isfinite(ade))
    assert ade[-1] < ade[0]  # it learned something
