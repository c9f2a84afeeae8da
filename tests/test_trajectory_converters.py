"""Trajnet++ and ETH/UCY end to end: synthetic and real samples, exact points, round trips, faults, CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import unihumotion
from unihumotion import normstats
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.merge import merge_outputs
from unihumotion.normstats import Accumulator, split_stats
from unihumotion.reformat import reformat_output
from unihumotion.validate import validate

from .conftest import tree_bytes


def synth(tmp_path: Path, name: str, size: int = 2) -> Path:
    raw = tmp_path / f"raw-{name}"
    get_converter(name).synthesize(raw, seed=3, size=size, frames=200, agents=10)
    return raw


def test_synthetic_trajnetpp_converts_and_validates(tmp_path):
    raw = synth(tmp_path, "trajnetpp")
    entry = convert_dataset("trajnetpp", raw, tmp_path / "out")
    assert entry.target_fps == 2.5 and entry.sequences == {"train": 2}
    ds = unihumotion.open(tmp_path / "out")
    assert ds.datasets == ["trajnetpp"] and ds.settings("trajnetpp", "train") == ["trajnetpp"]
    t = ds.tracks("trajnetpp", "train")
    assert t.column("traj").null_count == 0 and t.column("pose3d").null_count == t.num_rows
    rep = validate(tmp_path / "out")
    assert rep.ok, rep.errors


def test_second_dataset_merges_and_reconversion_needs_overwrite(tmp_path):
    out = tmp_path / "out"
    convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)
    convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    with pytest.raises(UnihumotionError, match="--overwrite"):
        convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    convert_dataset("eth_ucy", tmp_path / "raw-eth_ucy", out, overwrite=True, fps=5, settings=["default"])
    ds = unihumotion.open(out)
    assert ds.track_fps("eth_ucy") == 5 and ds.settings("eth_ucy", "train") == ["default"]
    assert validate(out).ok


def test_same_input_gives_byte_identical_shards(tmp_path):
    raw = synth(tmp_path, "trajnetpp")
    convert_dataset("trajnetpp", raw, tmp_path / "a")
    convert_dataset("trajnetpp", raw, tmp_path / "b", workers=2)
    assert tree_bytes(tmp_path / "a") == tree_bytes(tmp_path / "b")
    convert_dataset("trajnetpp", raw, tmp_path / "c", fmt="hdf5")
    convert_dataset("trajnetpp", raw, tmp_path / "d", fmt="hdf5")
    assert tree_bytes(tmp_path / "c") == tree_bytes(tmp_path / "d")


@pytest.mark.parametrize("fmt", ["parquet", "hdf5"])
def test_chunks_written_in_workers_give_the_same_bytes_for_any_worker_count(tmp_path, monkeypatch, fmt):
    """Workers convert chunks of the sequence list and write their track parts themselves: the chunks depend on
    the raw files only, so 1, 2 and 3 workers write the same bytes, and the rows are those of a one-chunk run."""
    from unihumotion import workers
    from unihumotion.convert import apply_splits

    raw = synth(tmp_path, "trajnetpp", size=7)
    convert_dataset("trajnetpp", raw, tmp_path / "whole", fmt=fmt)  # small: one chunk
    monkeypatch.setattr(workers, "CHUNK_BYTES", (1, 1 << 40))
    monkeypatch.setattr(workers, "CHUNKS", 3)
    refs = apply_splits(get_converter("trajnetpp")(raw).sequences(), None)
    chunks = workers.chunks(refs)
    assert [r for c in chunks for r in c] == refs and len(chunks) == 3
    assert all(len({r.split for r in c}) == 1 for c in chunks)
    for n in (1, 2, 3):
        convert_dataset("trajnetpp", raw, tmp_path / f"w{n}", fmt=fmt, workers=n)
    got = {n: tree_bytes(tmp_path / f"w{n}") for n in (1, 2, 3)}
    parts = [name for name in got[1] if name.startswith("tracks/")]
    assert len(parts) == 3 and not any("/." in name for name in got[1])  # one part per chunk, none left hidden
    manifests = {n: json.loads(got[n].pop("manifest.json")) for n in got}
    assert got[1] == got[2] == got[3]
    assert manifests[1]["shards"] == manifests[2]["shards"] == manifests[3]["shards"]
    whole, chunked = unihumotion.open(tmp_path / "whole"), unihumotion.open(tmp_path / "w2")
    assert chunked.tracks().equals(whole.tracks())
    a, b = chunked.manifest.datasets["trajnetpp"], whole.manifest.datasets["trajnetpp"]
    assert dataclasses.replace(a, stats={}) == dataclasses.replace(b, stats={})
    # the statistics are summed where each chunk is converted, in blocks of rows that start again at each chunk,
    # and merged in the order of the chunks: those of each chunk's part, merged, and the one-chunk run's to
    # float64 rounding; a one-chunk run's are those of its shards
    shards = {d: [ds._shard_path(s) for s in ds.manifest.shards_of("tracks", "trajnetpp", "train")]
              for d, ds in (("whole", whole), ("chunked", chunked))}
    assert b.stats["train"] == split_stats(shards["whole"])
    merged = Accumulator()
    for path in shards["chunked"]:
        acc = Accumulator()
        for t in normstats._batches(path, acc.names):
            acc.add_table(t)
        merged.merge(acc.finish())
    assert a.stats["train"] == merged.result()
    for k in ("count", "mean", "std", "min", "max"):
        np.testing.assert_allclose(a.stats["train"]["traj"][k], b.stats["train"]["traj"][k], rtol=1e-12)
    assert tree_bytes(tmp_path / "w2" / "windows") == tree_bytes(tmp_path / "whole" / "windows")
    assert validate(tmp_path / "w2").ok


def test_convert_command_needs_no_pandas_and_writes_the_same_bytes(tmp_path, monkeypatch):
    """The convert command hides pandas (pyarrow would import it, 0.25 s, to ask whether an array is a pandas
    object): the conversion, in this process and in the workers, runs without it and writes the bytes of a
    conversion with pandas at hand."""
    from unihumotion import workers

    raw = synth(tmp_path, "trajnetpp", size=3)
    monkeypatch.setattr(workers, "CHUNK_BYTES", (1, 1 << 40))  # a chunk per file: the workers run
    convert_dataset("trajnetpp", raw, tmp_path / "with")
    script = (
        "import sys\n"
        "from unihumotion import workers\n"
        "from unihumotion.convert import convert_dataset\n"
        "real = workers.convert_chunk\n"
        "def chunk(*a, **k):\n"
        "    got = real(*a, **k)\n"
        "    if 'pandas' in sys.modules:\n"
        "        raise RuntimeError('pandas imported in a worker')\n"
        "    return got\n"
        "workers.convert_chunk = chunk\n"
        "workers.CHUNK_BYTES = (1, 1 << 40)\n"
        "with workers.pandas_hidden():\n"
        f"    convert_dataset('trajnetpp', {str(raw)!r}, {str(tmp_path / 'hidden')!r}, workers=2)\n"
        "assert 'pandas' not in sys.modules, 'pandas imported'\n"
        "import pandas\n"  # and it comes back afterwards
        "print('ok')\n")
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
    assert tree_bytes(tmp_path / "hidden") == tree_bytes(tmp_path / "with")


def test_row_lookup_of_one_sequence_with_numpy_agrees_with_pandas():
    """The rows of one sequence given as an integer are looked up with numpy alone; any others with pandas: the
    same answers."""
    from unihumotion.tables import RowLookup

    rng = np.random.default_rng(0)
    for _ in range(100):
        n = int(rng.integers(0, 40))
        agent, frame = rng.integers(-5, 5, n), rng.integers(0, 20, n)
        fast = RowLookup(np.zeros(n, np.int64), agent, frame)
        slow = RowLookup(np.full(n, "s", dtype=object), agent, frame)
        ask, at = rng.integers(-7, 7, 30), rng.integers(-3, 25, 30)[:, None] + np.arange(4)
        got = fast.contains(None, None, at, codes=fast.pairs(np.zeros(30, np.int64), ask)[:, None])
        want = slow.contains(None, None, at, codes=slow.pairs(np.full(30, "s", dtype=object), ask)[:, None])
        assert (got == want).all()
        assert not fast.contains(np.ones(30, np.int64), ask, at[:, 0]).any()  # another sequence: no rows


def test_parquet_hdf5_round_trip(tmp_path):
    raw = synth(tmp_path, "eth_ucy")
    convert_dataset("eth_ucy", raw, tmp_path / "pq")
    reformat_output(tmp_path / "pq", tmp_path / "h5", "hdf5")
    reformat_output(tmp_path / "h5", tmp_path / "pq2", "parquet")
    a = unihumotion.open(tmp_path / "pq").tracks()
    b = unihumotion.open(tmp_path / "h5").tracks()
    c = unihumotion.open(tmp_path / "pq2").tracks()
    assert a.equals(b) and a.equals(c)
    assert validate(tmp_path / "h5").ok


def test_failed_conversion_leaves_out_untouched(tmp_path):
    out = tmp_path / "out"
    convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)
    before = tree_bytes(out)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "good.ndjson").write_text('{"track": {"f": 0, "p": 1, "x": 0.0, "y": 0.0}}\n')
    (bad / "zz.ndjson").write_text('{"track": {"f": 0, "p": 1, "x": 0.0, "y": 0.0}}\n{"track": {"f": 10, "p": 1,\n')
    with pytest.raises(UnihumotionError, match=r"zz\.ndjson:2: malformed JSON"):
        convert_dataset("eth_ucy" if False else "trajnetpp", bad, out, overwrite=True)
    assert tree_bytes(out) == before
    assert not list(tmp_path.glob(".out.staging-*"))


@pytest.mark.parametrize("content,message", [
    ('{"track": {"f": 0, "p": 1, "x": "a", "y": 0}}\n', "must be numbers"),
    ('{"track": {"f": 0, "p": 1, "x": NaN, "y": 0}}\n', "not finite"),
    ('{"track": {"f": 0, "p": 1, "x": 0}}\n', "needs f, p, x, y"),
    ('{"scene": {"id": 0, "p": 1, "s": 0, "e": 20, "fps": 2.5}}\n{"scene": {"id": 1, "p": 1, "s": 0, "e": 20, "fps": 5}}\n'
     '{"track": {"f": 0, "p": 1, "x": 0, "y": 0}}\n', "inconsistent scene fps"),
    ('[1, 2]\n', "scene or track"),
])
def test_trajnetpp_bad_lines(tmp_path, content, message):
    (tmp_path / "s.ndjson").write_text(content)
    conv = get_converter("trajnetpp")(tmp_path)
    with pytest.raises(UnihumotionError, match=message) as err:
        conv.read(conv.sequences()[0])
    assert "s.ndjson" in str(err.value)


@pytest.mark.parametrize("content,message", [
    ("10\t1\t0.5\n", "expected 4 columns"),
    ("10\t1\t0.5\tx\n", "non-numeric"),
    ("10\t1\t0.5\tnan\n", "NaN or infinite"),
    ("10\t1.5\t0.5\t1\n", "not an integer"),
    ("10\t1\t0.5\t1\n15\t1\t0.5\t1\n", "not on the 10-frame grid"),
])
def test_eth_ucy_bad_lines(tmp_path, content, message):
    (tmp_path / "s.txt").write_text(content)
    conv = get_converter("eth_ucy")(tmp_path)
    with pytest.raises(UnihumotionError, match=message):
        conv.read(conv.sequences()[0])


def test_cli_errors_are_one_line(tmp_path, cli):
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "a.ndjson").write_text("{oops\n")
    proc = cli("convert", "trajnetpp", tmp_path / "raw", tmp_path / "out", check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "a.ndjson:1" in proc.stderr
    assert not (tmp_path / "out").exists()
    proc = cli("convert", "nosuch", tmp_path / "raw", tmp_path / "out", check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    proc = cli("convert", "trajnetpp", tmp_path / "missing", tmp_path / "out", check=False)
    missing = f"error: {tmp_path / 'missing'}: no such file or folder (RAW)"  # the one wording of every path argument
    assert proc.returncode == 2 and proc.stderr.strip() == missing, proc.stderr
    proc = cli("convert", "trajnetpp", tmp_path / "raw", tmp_path / "out", "--setting", "default", check=False)
    assert proc.returncode != 0 and "--fps 5" in proc.stderr


def test_cli_round(tmp_path, cli):
    cli("synth", "trajnetpp", tmp_path / "raw", "--size", "1")
    cli("convert", "trajnetpp", tmp_path / "raw", tmp_path / "out", "--quiet")
    assert "Trajnet++" in cli("stats", tmp_path / "out").stdout
    stats = json.loads(cli("stats", tmp_path / "out", "--json").stdout)
    assert stats["datasets"]["trajnetpp"]["splits"]["train"]["synthetic" if False else "sequences"] == 1
    assert stats["datasets"]["trajnetpp"]["synthetic"] is True
    assert "OK" in cli("validate", tmp_path / "out").stdout
    out = cli("windows", tmp_path / "out", "--obs", "3.2", "--pred", "4.8", "--fps", "2.5", "--name", "e8").stdout
    assert "trajnetpp/train/e8" in out
    assert "e8" in unihumotion.open(tmp_path / "out").settings("trajnetpp", "train")
    assert "frame settings" in cli("list").stdout
    assert cli("--version").stdout.strip().endswith(unihumotion.__version__)


def test_validate_finds_a_flipped_byte_and_a_bad_row(tmp_path):
    out = tmp_path / "out"
    convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)
    shard = next((out / "tracks").rglob("*.parquet"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    rep = validate(out)
    assert not rep.ok and any("sha256" in e for e in rep.errors)
    # a shard whose rows break the schema (unsorted keys), with a matching checksum
    convert_dataset("trajnetpp", tmp_path / "raw-trajnetpp", out, overwrite=True)
    table = pq.read_table(shard)
    pq.write_table(table.take(np.arange(table.num_rows)[::-1].copy()), shard)
    manifest = json.loads((out / "manifest.json").read_text())
    from unihumotion.shards import sha256_file

    for s in manifest["shards"]:
        if s["path"] == str(shard.relative_to(out)):
            s["sha256"] = sha256_file(shard)
    (out / "manifest.json").write_text(json.dumps(manifest))
    rep = validate(out)
    assert any("order" in e for e in rep.errors)


def test_num_shards_and_merge_equal_one_conversion(tmp_path):
    raw = synth(tmp_path, "eth_ucy", size=3)
    convert_dataset("eth_ucy", raw, tmp_path / "whole")
    for i in range(2):
        convert_dataset("eth_ucy", raw, tmp_path / f"part{i}", num_shards=2, shard_index=i)
    merge_outputs([tmp_path / "part0", tmp_path / "part1"], tmp_path / "merged")
    a, b = unihumotion.open(tmp_path / "whole"), unihumotion.open(tmp_path / "merged")
    assert a.tracks().equals(b.tracks())
    assert a.windows("eth_ucy", "train", "eth_ucy").index.equals(b.windows("eth_ucy", "train", "eth_ucy").index)
    assert a.manifest.datasets["eth_ucy"].sequences == b.manifest.datasets["eth_ucy"].sequences
    assert validate(tmp_path / "merged").ok


def test_split_overrides(tmp_path):
    raw = synth(tmp_path, "trajnetpp")
    convert_dataset("trajnetpp", raw, tmp_path / "out", split=("synth_crowd_0001=test",))
    ds = unihumotion.open(tmp_path / "out")
    assert ds.splits("trajnetpp") == ["test", "train"]


# ---------------------------------------------------------------- real samples


def _raw_points_ndjson(path: Path):
    pts = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if "track" in rec:
            t = rec["track"]
            pts.append((t["f"], t["p"], t["x"], t["y"]))
    return pts


def _assert_points_reappear(tracks, seq: str, points, frame_of):
    import pyarrow.compute as pc

    t = tracks.filter(pc.equal(tracks["sequence"], seq))
    key = {(a, f): xy for a, f, xy in zip(t["agent"].to_pylist(), t["frame"].to_pylist(), t["traj"].to_pylist())}
    for raw_frame, ped, x, y in points:
        got = key[(int(ped), frame_of(raw_frame))]
        assert got == [float(np.float32(x)), float(np.float32(y))], (seq, raw_frame, ped)


def test_real_trajnetpp_samples(sample_data, tmp_path):
    src = sample_data / "trajnetpp"
    out = tmp_path / "out"
    convert_dataset("trajnetpp", src, out)
    tracks = unihumotion.open(out).tracks("trajnetpp")
    for f in sorted(src.glob("*.ndjson")):
        pts = _raw_points_ndjson(f)
        f0 = min(p[0] for p in pts)
        step = 1 if f.stem == "lcas" else 10
        _assert_points_reappear(tracks, f.stem, pts, lambda fr, f0=f0, step=step: (fr - f0) // step)
    rep = validate(out)
    assert rep.ok, rep.errors
    reformat_output(out, tmp_path / "h5", "hdf5")
    assert unihumotion.open(tmp_path / "h5").tracks().equals(unihumotion.open(out).tracks())


def test_real_eth_ucy_samples(sample_data, tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for f in (sample_data / "eth_ucy").glob("*.txt"):
        shutil.copy(f, raw / f.name)
    with tarfile.open(sample_data / "eth_ucy" / "ewap_dataset_light.tgz") as tar:
        tar.extractall(raw, filter="data")
    # at 7.5 fps every sample of every file (1.5 fps biwi_eth, 2.5 fps others) lands on a track frame
    out = tmp_path / "out"
    convert_dataset("eth_ucy", raw, out, fps=7.5, settings=["eth_ucy"])
    tracks = unihumotion.open(out).tracks("eth_ucy")
    for f in sorted(raw.glob("*.txt")):
        rows = np.loadtxt(f)
        f0 = rows[:, 0].min()
        per_sample = 5 if f.stem == "biwi_eth" else 3  # track frames per source sample
        _assert_points_reappear(tracks, f.stem, rows, lambda fr, f0=f0, k=per_sample: int((fr - f0) // 10 * k))
    seqs = set(tracks["sequence"].to_pylist())
    assert {"seq_eth", "seq_hotel", "biwi_eth", "students001"} <= seqs
    rep = validate(out)
    assert rep.ok, rep.errors
    # the customary 2.5 fps conversion too, with round trip
    convert_dataset("eth_ucy", raw, tmp_path / "out25")
    reformat_output(tmp_path / "out25", tmp_path / "h5", "hdf5")
    assert unihumotion.open(tmp_path / "h5").tracks().equals(unihumotion.open(tmp_path / "out25").tracks())
    assert validate(tmp_path / "h5").ok


def test_killed_conversion_leaves_out_as_it_was(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)
    before = tree_bytes(out)
    big = tmp_path / "big"
    get_converter("eth_ucy").synthesize(big, seed=1, size=40, frames=1500, agents=120)
    proc = subprocess.Popen([sys.executable, "-m", "unihumotion.cli", "convert", "eth_ucy", str(big), str(out),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(".out.staging-*/tracks/eth_ucy")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert tree_bytes(out) == before
    # the next conversion cleans up what the killed one left behind
    convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    assert not list(tmp_path.glob(".out.staging-*"))
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]


def test_third_party_converter_through_entry_points(tmp_path, monkeypatch):
    from importlib.metadata import EntryPoint

    import unihumotion.converters.registry as registry

    ep = EntryPoint("mycrowd", "unihumotion.converters.trajnetpp:TrajnetppConverter", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "entry_points", lambda group: [ep] if group == registry.ENTRY_POINT_GROUP else [])
    assert "mycrowd" in registry.available()
    assert registry.get_converter("mycrowd").__name__ == "TrajnetppConverter"
    bad = EntryPoint("broken", "unihumotion.converters.nosuchmodule:X", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "entry_points", lambda group: [bad])
    with pytest.raises(UnihumotionError, match="cannot be loaded"):
        registry.get_converter("broken")
