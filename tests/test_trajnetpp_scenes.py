"""scripts/trajnetpp_scenes.py: an ETH obsmat file made into Trajnet++ scenes that the trajnetpp converter reads."""

from __future__ import annotations

import importlib.util
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

import unihumotion
from unihumotion.convert import convert_dataset

from .conftest import real_sample

SCRIPT = Path(__file__).parents[1] / "scripts" / "trajnetpp_scenes.py"


def _script():
    spec = importlib.util.spec_from_file_location("trajnetpp_scenes", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _obsmat(path: Path) -> None:
    """Ped 1 walks 30 samples at 1 m a sample; ped 2 stands 25 samples; after a gap, ped 3 walks 23 samples on a
    grid shifted by 3 frames; ped 4 walks 21 samples with one sample missing (two runs too short for a scene)."""
    rows = []
    for k in range(30):
        rows.append([780 + 6 * k, 1, float(k), 0.0])
    for k in range(25):
        rows.append([780 + 6 * k, 2, 5.0 + 0.01 * k, 3.0])
    for k in range(23):
        rows.append([3000 + 3 + 6 * k, 3, 0.0, 0.5 * k])
    for k in [*range(10), *range(11, 22)]:
        rows.append([780 + 6 * k, 4, -3.0, 0.8 * k])
    with path.open("w") as f:
        for fr, p, x, y in rows:  # frame ped pos_x pos_z pos_y v_x v_z v_y
            f.write(f"{fr:.1f} {p:.1f} {x:.4f} 0.0 {y:.4f} 0.0 0.0 0.0\n")


def test_scenes_follow_trajnetpp_rules_and_convert(tmp_path: Path) -> None:
    mod = _script()
    raw = tmp_path / "raw"
    raw.mkdir()
    _obsmat(tmp_path / "obsmat.txt")
    assert mod.main([str(tmp_path / "obsmat.txt"), str(raw / "eth.ndjson")]) == 0
    recs = [json.loads(line) for line in (raw / "eth.ndjson").read_text().splitlines()]
    scenes = [r["scene"] for r in recs if "scene" in r]
    by_ped = {p: [(s["s"], s["e"], s["tag"][0]) for s in scenes if s["p"] == p] for p in (1, 2, 3, 4)}
    # 30 samples, 21 a scene, every 2 samples: starts 0, 2, 4, 6, 8; moving, so not categorised (0)
    assert by_ped[1] == [(780 + 12 * j, 780 + 12 * j + 120, 0) for j in range(5)]
    # standing: static (type 1); the seed-0 draw keeps one of its 3 scenes, and over seeds about 1 in 10
    assert by_ped[2] == [(804, 924, 1)]
    rows = mod.on_one_grid(mod.read_obsmat(tmp_path / "obsmat.txt"), 6)
    kept = [sum(p == 2 for p, *_ in mod.scenes(rows, 6, seed=s)) for s in range(60)]
    assert max(kept) <= 3 and 0 < np.mean(kept) / 3 < 0.3
    # the shifted part is moved back by its 3 frames onto the first part's grid
    assert by_ped[3] == [(3000 + 12 * j, 3000 + 12 * j + 120, 0) for j in range(2)]
    assert by_ped[4] == []
    tracks = [r["track"] for r in recs if "track" in r]
    assert len(tracks) == 30 + 25 + 23 + 21 and all((t["f"] - 780) % 6 == 0 for t in tracks)
    out = tmp_path / "out"
    convert_dataset("trajnetpp", raw, out, settings=["trajnetpp"])
    ws = unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp", scenes=True)
    assert len(ws) == len(scenes)


def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    mod = _script()
    path = tmp_path / "obsmat.txt"
    path.write_text("".join(f"{f}.0 1.0 {k}.0 0.0 0.0 0.0 0.0 0.0\n" for k, f in enumerate([0, 6, 12, 21, 27])))
    assert mod.main([str(path), str(tmp_path / "x.ndjson")]) == 2
    assert "pedestrian 1's track changes its annotation phase" in capsys.readouterr().err
    assert not (tmp_path / "x.ndjson").exists()
    path.write_text("0.0 1.0 0.0 0.0 0.0 0.0 0.0 0.0\n6.0 1.0 0.5\n")
    assert mod.main([str(path), str(tmp_path / "x.ndjson")]) == 2
    assert capsys.readouterr().err == f"error: {path}:2: expected 8 columns, found 3\n"
    assert not (tmp_path / "x.ndjson").exists()


def test_real_seq_eth_converts(tmp_path: Path) -> None:
    """The real ETH release: seq_eth's phase shifts fall in gaps, and every scene converts."""
    tgz = real_sample("eth_ucy", "ewap_dataset_light.tgz")
    with tarfile.open(tgz) as tar:
        member = tar.getmember("ewap_dataset/seq_eth/obsmat.txt")
        (tmp_path / "obsmat.txt").write_bytes(tar.extractfile(member).read())
    mod = _script()
    raw = tmp_path / "raw"
    raw.mkdir()
    assert mod.main([str(tmp_path / "obsmat.txt"), str(raw / "biwi_eth.ndjson")]) == 0
    n = sum('"scene"' in line for line in (raw / "biwi_eth.ndjson").read_text().splitlines())
    assert n > 1000
    convert_dataset("trajnetpp", raw, tmp_path / "out", settings=["trajnetpp"])
    assert len(unihumotion.open(tmp_path / "out").windows("trajnetpp", "train", "trajnetpp", scenes=True)) == n
