"""Source-defined benchmark scenes (Trajnet++ scene records): conversion, validation, merge, reader and eval."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

import unihumotion
from mtm.evaluation.metrics import MetricAccumulator
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.errors import FormatError, UnihumotionError
from unihumotion.merge import merge_outputs
from unihumotion.reformat import reformat_output
from unihumotion.validate import validate

from .conftest import real_sample


def _scene_records(path: Path) -> list[dict]:
    return [json.loads(line)["scene"] for line in path.read_text().splitlines() if '"scene"' in line]


def _first_frame(path: Path) -> int:
    return min(json.loads(line)["track"]["f"] for line in path.read_text().splitlines() if '"track"' in line)


def test_synthetic_scenes_become_scene_windows(tmp_path):
    raw = tmp_path / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=1, size=2, frames=120, agents=6)
    out = tmp_path / "out"
    convert_dataset("trajnetpp", raw, out, settings=["trajnetpp", "eth_ucy"])
    ds = unihumotion.open(out)
    # only the setting whose window length (9 + 12 = 21) and fps (2.5) match the records gets scenes
    assert ds.scene_settings("trajnetpp", "train") == ["trajnetpp"]
    ws = ds.windows("trajnetpp", "train", "trajnetpp", scenes=True)
    recs = [(f.stem, _first_frame(f), r) for f in sorted(raw.glob("*.ndjson")) for r in _scene_records(f)]
    assert len(ws) == len(recs)
    got = {(s, e, st): (sid, tag) for s, e, st, sid, tag in zip(
        ws.index["sequence"].to_pylist(), ws.index["ego"].to_pylist(), ws.index["start_frame"].to_pylist(),
        ws.index["scene_id"].to_pylist(), ws.index["tag"].to_pylist())}
    for seq, f0, r in recs:  # sample index = (frame number - first frame number) / frame step 10
        assert got[(seq, r["p"], (r["s"] - f0) // 10)] == (r["id"], r["tag"][0])
    # every scene is also an ordinary window with the same data
    all_ws = ds.windows("trajnetpp", "train", "trajnetpp")
    a = ws.batch([0, 5], modalities=("traj",))
    keys = list(zip(all_ws.index["sequence"].to_pylist(), all_ws.index["ego"].to_pylist(),
                    all_ws.index["start_frame"].to_pylist()))
    rows = [keys.index((a.sequence[i], a.ego[i], a.start_frame[i])) for i in range(2)]
    b = all_ws.batch(rows, modalities=("traj",))
    assert np.array_equal(a.data["traj"][:, 0], b.data["traj"][:, 0])
    assert ws.index["sub_tags"].to_pylist()[2] == [1]  # tag [3, [1]]
    rep = validate(out)
    assert rep.ok and rep.checked.get("scenes") == 1, rep.errors


def test_scenes_missing_ego_frames_are_dropped_and_merge_reformat_keep_scenes(tmp_path):
    raw = tmp_path / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=2, size=2, frames=100, agents=5)
    f = sorted(raw.glob("*.ndjson"))[0]
    lines = f.read_text().splitlines()
    first = json.loads(lines[0])["scene"]
    # remove one observed point of the first scene's primary: that scene (and the windows over it) go
    gone = json.dumps({"track": {"f": first["s"] + 30, "p": first["p"]}})[:-2] + ","
    lines = [ln for ln in lines if not ln.startswith(gone)]
    f.write_text("\n".join(lines) + "\n")
    whole = tmp_path / "whole"
    convert_dataset("trajnetpp", raw, whole, max_gap=0)
    ws = unihumotion.open(whole).windows("trajnetpp", "train", "trajnetpp", scenes=True)
    n_recs = sum(len(_scene_records(p)) for p in raw.glob("*.ndjson"))
    ids = set(zip(ws.index["sequence"].to_pylist(), ws.index["scene_id"].to_pylist()))
    assert (f.stem, first["id"]) not in ids and len(ws) < n_recs
    assert unihumotion.open(whole).manifest.datasets["trajnetpp"].info["source_scenes_left_out"] == n_recs - len(ws)
    assert validate(whole).ok
    for i in range(2):
        convert_dataset("trajnetpp", raw, tmp_path / f"part{i}", num_shards=2, shard_index=i, max_gap=0)
    merge_outputs([tmp_path / "part0", tmp_path / "part1"], tmp_path / "merged")
    merged = unihumotion.open(tmp_path / "merged").windows("trajnetpp", "train", "trajnetpp", scenes=True)
    assert merged.index.equals(ws.index)
    info = unihumotion.open(tmp_path / "merged").manifest.datasets["trajnetpp"].info
    assert info["source_scenes_left_out"] == n_recs - len(ws)
    assert validate(tmp_path / "merged").ok
    reformat_output(tmp_path / "merged", tmp_path / "h5", "hdf5")
    h5 = unihumotion.open(tmp_path / "h5").windows("trajnetpp", "train", "trajnetpp", scenes=True)
    assert h5.index.equals(ws.index) and validate(tmp_path / "h5").ok


def test_bad_scene_records_name_the_line(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    track = '{"track": {"f": 0, "p": 1, "x": 0.0, "y": 0.0}}\n'
    (raw / "a.ndjson").write_text('{"scene": {"id": 0, "p": 1, "s": 0, "e": 200, "fps": 2.5, "tag": "x"}}\n' + track)
    with pytest.raises(FormatError, match=r"a\.ndjson:1.*tag"):
        get_converter("trajnetpp")(raw).read(get_converter("trajnetpp")(raw).sequences()[0])
    (raw / "a.ndjson").write_text('{"scene": {"id": 0, "p": 1, "s": 5, "e": 205, "fps": 2.5, "tag": 2}}\n'
                                  '{"scene": {"id": 1, "p": 1, "s": 0, "e": 200, "fps": 2.5, "tag": 2}}\n' + track
                                  + '{"track": {"f": 10, "p": 1, "x": 0.0, "y": 0.0}}\n')
    with pytest.raises(FormatError, match=r"a\.ndjson:1.*grid"):
        get_converter("trajnetpp")(raw).read(get_converter("trajnetpp")(raw).sequences()[0])


def test_reader_names_settings_with_scenes(tmp_path):
    raw = tmp_path / "raw"
    get_converter("eth_ucy").synthesize(raw, seed=1, size=1, frames=80, agents=4)
    convert_dataset("eth_ucy", raw, tmp_path / "out")
    with pytest.raises(UnihumotionError, match="no source-defined"):
        unihumotion.open(tmp_path / "out").windows("eth_ucy", "train", "eth_ucy", scenes=True)


def test_metrics_by_group_hand_computed():
    acc = MetricAccumulator(fps=1.0, pred_frames=2)
    y = torch.zeros(3, 2, 2)
    traj = torch.tensor([[[1.0, 0]] * 2, [[0, 2.0]] * 2, [[3.0, 0], [0, 4.0]]])[:, :, None]  # (3, 2, 1, 2)
    acc.update(traj, torch.zeros(3, 1), y, torch.ones(3, 2, dtype=torch.bool), groups=np.array([3, 3, 2]))
    r = acc.result()
    assert r["ade"] == pytest.approx((1 + 2 + 3.5) / 3)
    assert r["by_group"]["3"] == {"samples": 2, "ade": 1.5, "fde": 1.5, "min_ade": 1.5, "min_fde": 1.5,
                                  "fde_of_min_ade": 1.5, "mean_ade": 1.5, "mean_fde": 1.5}
    assert r["by_group"]["2"]["ade"] == 3.5 and r["by_group"]["2"]["fde"] == 4.0


def test_real_trajnetpp_scene_records_all_kept(tmp_path):
    path = real_sample("trajnetpp", "crowds_zara01.ndjson")
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / path.name).symlink_to(path)
    out = tmp_path / "out"
    convert_dataset("trajnetpp", raw, out, follow_symlinks=True)  # raw links the shared sample
    ws = unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp", scenes=True)
    recs = _scene_records(path)
    assert len(ws) == len(recs) == 1017
    assert Counter(ws.index["tag"].to_pylist()) == Counter(r["tag"][0] for r in recs)
    assert validate(out).ok
    res = tmp_path / "cv.json"
    proc = subprocess.run(
        [sys.executable, "-m", "mtm.cli", "eval", "--model", "cv", "--data", str(out), "--split", "train",
         "--scenes", "-o", str(res)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(res.read_text())
    assert r["windows"] == "scenes" and r["samples"] == 1017
    assert sum(t["samples"] for t in r["by_tag"].values()) == 1017 and set(r["by_tag"]) == {"1", "2", "3", "4"}
    assert r["by_tag"]["2"]["ade"] < r["by_tag"]["3"]["ade"]  # constant velocity suits linear (Type II) scenes best
