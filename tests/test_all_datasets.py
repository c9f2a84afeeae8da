"""All datasets in one OUT: synthetic fixtures of every converter, and every real sample of ../shared/data."""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

import pytest

import unihumotion
from unihumotion.convert import convert_dataset, write_synth_marker
from unihumotion.converters.registry import BUILTIN, get_converter
from unihumotion.schema import get_schema
from unihumotion.stats import compute_stats, render_stats, table1
from unihumotion.validate import validate


def test_every_synthetic_dataset_converts_into_one_out(tmp_path):
    out = tmp_path / "out"
    for name in BUILTIN:
        raw = tmp_path / "raw" / name
        get_converter(name).synthesize(raw, seed=1, size=1)
        write_synth_marker(raw, name, 1, 1)
        convert_dataset(name, raw, out)
    ds = unihumotion.open(out)
    assert ds.datasets == sorted(BUILTIN)
    rep = validate(out)
    assert rep.ok, rep.errors
    assert rep.checked.get("bone_samples", 0) > 0 and rep.checked.get("speed_steps", 0) > 0
    stats = compute_stats(ds)
    rows = table1(stats)
    titles = [r[0] for r in rows]
    assert titles[-1] == "SUM" and len(rows) == len(BUILTIN) + 1
    assert all(r[1] == "synthetic" for r in rows[:-1])
    by_title = {r[0]: r for r in rows}
    jta = by_title[get_schema().datasets["jta"].title]
    assert all(c != "/" for c in jta[2:])  # JTA has all five modalities
    nba = by_title[get_schema().datasets["nba"].title]
    assert nba[2] != "/" and nba[5] == "/" and nba[6] == "/"  # NBA: trajectories, no poses
    assert "Table 1" in render_stats(stats)


def _real_raw_trees(root: Path, tmp: Path) -> dict[str, tuple[Path, dict]]:
    trees: dict[str, tuple[Path, dict]] = {}

    def folder(name: str) -> Path:
        p = tmp / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    trees["trajnetpp"] = (root / "trajnetpp", {})
    eth = folder("eth_ucy")
    for f in (root / "eth_ucy").glob("*.txt"):
        shutil.copy(f, eth / f.name)
    with tarfile.open(root / "eth_ucy" / "ewap_dataset_light.tgz") as tar:
        tar.extractall(eth, filter="data")
    trees["eth_ucy"] = (eth, {})
    trees["jrdb_pose"] = (root / "jrdb_pose", {})
    trees["nba"] = (root / "nba", {})
    trees["h36m"] = (root / "h36m" / "expmap", {})
    amass = folder("amass") / "CMU"
    amass.mkdir(exist_ok=True)
    shutil.copy(root / "amass" / "amass_sample.npz", amass / "amass_sample.npz")
    trees["amass"] = (amass.parent, {"skeleton": root / "amass" / "smpl_skeleton.npz"})
    return trees


def test_every_real_sample_converts_and_validates(sample_data, tmp_path):
    out = tmp_path / "out"
    trees = _real_raw_trees(sample_data, tmp_path / "raw")
    for name, (raw, options) in trees.items():
        entry = convert_dataset(name, raw, out, options=options)
        assert sum(entry.frames.values()) > 0
        assert entry.synthetic is False
    rep = validate(out)
    assert rep.ok, rep.errors
    assert rep.checked["bone_samples"] > 1000  # AMASS and Human3.6M bodies were checked
    ds = unihumotion.open(out)
    assert set(ds.datasets) == set(trees)
    for name in ds.datasets:
        for split in ds.splits(name):
            for setting in ds.settings(name, split):
                ws = ds.windows(name, split, setting)
                if len(ws):
                    b = ws.batch([0, len(ws) - 1])
                    assert (b.agent_ids[:, 0] == b.ego).all()
                    assert b.present["traj"][:, 0].all()


@pytest.mark.parametrize("name", ["amass", "h36m"])
def test_real_bodies_pass_the_bone_check_at_tight_tolerance(sample_data, tmp_path, name):
    trees = _real_raw_trees(sample_data, tmp_path / "raw")
    raw, options = trees[name]
    convert_dataset(name, raw, tmp_path / "out", options=options)
    rep = validate(tmp_path / "out")
    assert rep.ok and not any("bone" in w for w in rep.warnings), rep.warnings
