"""Trajnet++ interoperability: export to ndjson, convert again, predictions in the submission layout.

The files are read here with a small reader written from the published format (trajnetplusplustools README and
``reader.py``: one JSON object a line, ``{"scene": {"id", "p", "s", "e", "fps", "tag"}}`` or ``{"track": {"f",
"p", "x", "y"}}``, prediction files adding ``prediction_number`` and ``scene_id``), not with converters/trajnetpp.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.errors import UnihumotionError
from unihumotion.export import TrajnetScene, export_trajnetpp, write_trajnetpp

from .conftest import real_sample, run_cli

torch.set_num_threads(1)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def read_ndjson(path: Path) -> tuple[list[dict], list[dict]]:
    """(scene records, track records) of one Trajnet++ file, checked against the published description."""
    scenes, tracks = [], []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        rec = json.loads(line)
        assert isinstance(rec, dict) and len(rec) == 1, f"{path}:{n}: one scene or track object per line"
        kind, body = next(iter(rec.items()))
        if kind == "scene":
            assert set(body) == {"id", "p", "s", "e", "fps", "tag"}, f"{path}:{n}: scene fields {sorted(body)}"
            assert all(_is_int(body[k]) for k in ("id", "p", "s", "e")), f"{path}:{n}: integer id, p, s, e"
            assert 0 <= body["s"] <= body["e"] and _is_num(body["fps"]) and body["fps"] > 0, f"{path}:{n}"
            tag = body["tag"]
            assert isinstance(tag, list) and len(tag) == 2 and _is_int(tag[0]) and isinstance(tag[1], list) \
                and all(map(_is_int, tag[1])), f"{path}:{n}: tag must be [type, [sub types]]"
            scenes.append(body)
        elif kind == "track":
            extra = set(body) - {"f", "p", "x", "y"}
            assert extra in (set(), {"prediction_number", "scene_id"}), f"{path}:{n}: track fields {sorted(body)}"
            assert _is_int(body["f"]) and body["f"] >= 0 and _is_int(body["p"]), f"{path}:{n}"
            assert _is_num(body["x"]) and _is_num(body["y"]), f"{path}:{n}"
            assert all(_is_int(body[k]) for k in extra), f"{path}:{n}"
            tracks.append(body)
        else:
            raise AssertionError(f"{path}:{n}: unknown record {kind!r}")
    return scenes, tracks


def _frame_grid(scenes: list[dict], tracks: list[dict]) -> tuple[int, int]:
    """(first frame, frame step) of a file: the step is (e - s) / 20 for 21-sample scenes."""
    steps = {(s["e"] - s["s"]) // 20 for s in scenes}
    assert len(steps) == 1
    return min(t["f"] for t in tracks), steps.pop()


def _records(tracks: list[dict], f0: int = 0, step: int = 1) -> set[tuple]:
    return {((t["f"] - f0) // step, t["p"], t["x"], t["y"]) for t in tracks}


def _same_output(a: Path, b: Path) -> None:
    da, db = unihumotion.open(a), unihumotion.open(b)
    assert da.splits("trajnetpp") == db.splits("trajnetpp")
    for sp in da.splits("trajnetpp"):
        assert da.tracks("trajnetpp", sp).equals(db.tracks("trajnetpp", sp)), sp
        assert da.windows("trajnetpp", sp, "trajnetpp").index.equals(db.windows("trajnetpp", sp, "trajnetpp").index)
        assert da.scene_settings("trajnetpp", sp) == db.scene_settings("trajnetpp", sp)
        for st in da.scene_settings("trajnetpp", sp):
            assert da.windows("trajnetpp", sp, st, scenes=True).index.equals(
                db.windows("trajnetpp", sp, st, scenes=True).index), (sp, st)


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(raw tree, OUT): the synthetic Trajnet++ fixture with train, val and test files."""
    from mtm.synthetic import make_synthetic_out

    out = make_synthetic_out(tmp_path_factory.mktemp("tp") / "out", size=3, frames=80, agents=5)
    return out.parent / f"{out.name}_raw_trajnetpp", out


def test_synthetic_export_reads_back_and_converts_to_the_same_output(synth, tmp_path: Path) -> None:
    raw, out = synth
    dest = tmp_path / "tree"
    rep = export_trajnetpp(out, dest)
    assert set(rep.scene_source.values()) == {"source"} and rep.scenes > 0
    assert sorted(p.relative_to(dest).as_posix() for p in rep.files) == [
        "test/synth_crowd_0002.ndjson", "train/synth_crowd_0000.ndjson", "val/synth_crowd_0001.ndjson"]
    ds = unihumotion.open(out)
    by_step = export_trajnetpp(out, tmp_path / "by_step", frame_step=1)  # OUT's own frame numbers
    for path, path1 in zip(rep.files, by_step.files):
        scenes, tracks = read_ndjson(path1)
        split, seq = path.parent.name, path.stem
        # with --frame-step 1: OUT's rows at OUT's frame numbers, x and y the same float32 values
        t = ds.tracks_df("trajnetpp", split)
        t = t[t["sequence"] == seq]
        want = {(int(f), int(a), float(np.float32(xy[0])), float(np.float32(xy[1])))
                for f, a, xy in zip(t["frame"], t["agent"], t["traj"])}
        assert {(r["f"], r["p"], float(np.float32(r["x"])), float(np.float32(r["y"]))) for r in tracks} == want
        # the scene records are OUT's scene table; each covers 21 frames, where its primary has a row
        sc = ds.windows("trajnetpp", split, "trajnetpp", scenes=True).index.to_pandas()
        sc = sc[sc["sequence"] == seq]
        assert [(s["id"], s["p"], s["s"], s["e"], s["tag"][0]) for s in scenes] == [
            (int(i), int(e), int(st), int(st) + 20, int(tg))
            for i, e, st, tg in zip(sc["scene_id"], sc["ego"], sc["start_frame"], sc["tag"])]
        at = {(r["f"], r["p"]) for r in tracks}
        assert all((f, s["p"]) in at for s in scenes for f in range(s["s"], s["e"] + 1))
        # by default: the records of the raw file, at its own frame numbers (first frame and step)
        scenes, tracks = read_ndjson(path)
        r_scenes, r_tracks = read_ndjson(raw / f"{seq}.ndjson")
        assert _records(tracks) == _records(r_tracks)
        assert scenes == r_scenes
    again = tmp_path / "again"
    convert_dataset("trajnetpp", dest, again)
    _same_output(out, again)


def test_real_sample_export_then_convert_is_identical(tmp_path: Path) -> None:
    raw = real_sample("trajnetpp")
    out, dest, again = tmp_path / "out", tmp_path / "tree", tmp_path / "again"
    convert_dataset("trajnetpp", raw, out)
    rep = export_trajnetpp(out, dest, "trajnetpp", ["train"])
    assert len(rep.files) == len(list(raw.glob("*.ndjson"))) and rep.scene_source == {"train": "source"}
    for path in rep.files:
        scenes, tracks = read_ndjson(path)
        r_scenes, r_tracks = read_ndjson(raw / path.name)
        # the source's own frame numbers (biwi_hotel from 500 in steps of 10, L-CAS in steps of 1)
        assert _records(tracks) == _records(r_tracks), path.name
        assert [(s["id"], s["p"], s["s"], s["e"], s["tag"]) for s in scenes] == \
            [(s["id"], s["p"], s["s"], s["e"], s["tag"]) for s in r_scenes]
    step10 = export_trajnetpp(out, tmp_path / "step10", "trajnetpp", ["train"], frame_step=10)
    for path in step10.files:  # --frame-step: OUT's frame numbers times the step, as before schema 1.4.0
        scenes, tracks = read_ndjson(path)
        r_scenes, r_tracks = read_ndjson(raw / path.name)
        f0, step = _frame_grid(r_scenes, r_tracks)  # 10 for ETH/UCY, 1 for L-CAS
        assert _records(tracks, 0, 10) == _records(r_tracks, f0, step), path.name
    convert_dataset("trajnetpp", dest, again)
    _same_output(out, again)


def test_scene_sources_windows_and_none(synth, tmp_path: Path) -> None:
    _, out = synth
    ws = unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp").index
    rep = export_trajnetpp(out, tmp_path / "w", splits=["train"], scenes="windows", frame_step=10)
    scenes, tracks = read_ndjson(rep.files[0])
    assert [s["id"] for s in scenes] == list(range(ws.num_rows)) and rep.scene_source == {"train": "windows"}
    assert [(s["p"], s["s"], s["e"], s["tag"]) for s in scenes] == [
        (e, 10 * st, 10 * (st + 20), [0, []]) for e, st in zip(ws["ego"].to_pylist(), ws["start_frame"].to_pylist())]
    again = tmp_path / "again"
    convert_dataset("trajnetpp", tmp_path / "w", again)  # every window comes back as a scene
    sc = unihumotion.open(again).windows("trajnetpp", "train", "trajnetpp", scenes=True).index
    assert sc.select(["sequence", "ego", "start_frame"]).equals(ws.select(["sequence", "ego", "start_frame"]))
    rep = export_trajnetpp(out, tmp_path / "n", splits=["train"], scenes="none")
    scenes, tracks = read_ndjson(rep.files[0])
    assert scenes == [] and len(tracks) == rep.tracks > 0 and rep.scenes == 0
    with pytest.raises(UnihumotionError, match="no source-defined 'eth_ucy' scenes"):
        export_trajnetpp(out, tmp_path / "x", scenes="source", setting="eth_ucy")


def _main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, *args: object) -> tuple[int, str, str]:
    """``unihumotion ARGS`` in this process, through the console script's ``main``: (exit code, stdout, stderr)."""
    from unihumotion.cli import main

    monkeypatch.setattr("sys.argv", ["unihumotion", *map(str, args)])
    code = 0
    try:
        main()
    except SystemExit as e:
        code = int(e.code or 0)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_cli_export_and_its_errors(synth, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture) -> None:
    _, out = synth
    dest = tmp_path / "tree"
    ok = run_cli("export", "trajnetpp", out, dest, "--dataset", "trajnetpp", "--split", "test")
    assert "wrote 1 file," in ok.stdout and (dest / "test" / "synth_crowd_0002.ndjson").is_file()
    before = (dest / "test" / "synth_crowd_0002.ndjson").read_bytes()
    for args, words in [(["--dataset", "eth_ucy"], ["unknown dataset 'eth_ucy'", "valid: trajnetpp"]),
                        (["--split", "holdout"], ["unknown split 'holdout'", "valid: test, train, val"]),
                        (["--setting", "../up"], ["invalid frame setting name '../up'"]),
                        (["--setting", "nope"], ["unknown frame setting 'nope'", "trajnetpp"]),
                        (["--split", "test"], ["synth_crowd_0002.ndjson: exists", "--overwrite"])]:
        code, stdout, stderr = _main(monkeypatch, capsys, "export", "trajnetpp", out, dest, *args)
        assert code == 2 and stdout == "", (args, stdout, stderr)
        assert len(stderr.strip().splitlines()) == 1 and stderr.startswith("error: "), stderr
        assert all(w in stderr for w in words), (args, stderr)
    assert (dest / "test" / "synth_crowd_0002.ndjson").read_bytes() == before


def test_write_trajnetpp_from_plain_arrays(tmp_path: Path) -> None:
    frames = np.array([2, 0, 1, 0, 1, 2, 3])
    agents = np.array([7, 7, 7, 9, 9, 9, 9])
    x = np.array([0.2, 0.0, 0.1, 5.0, 5.0, np.nan, 5.0])  # float64, one row without a position
    y = np.array([1.0, 1.0, 1.0, -2.0, -2.1, -2.2, -2.3])
    path = write_trajnetpp(tmp_path, "train", "episode_0", frames, agents, x, y,
                           [TrajnetScene(id=0, p=7, s=0, e=2, fps=2.5, tag=3, sub_tags=(1, 2))])
    assert path == tmp_path / "train" / "episode_0.ndjson"
    scenes, tracks = read_ndjson(path)
    assert scenes == [{"id": 0, "p": 7, "s": 0, "e": 2, "fps": 2.5, "tag": [3, [1, 2]]}]
    assert [(t["f"], t["p"], t["x"], t["y"]) for t in tracks] == [
        (0, 7, 0.0, 1.0), (0, 9, 5.0, -2.0), (1, 7, 0.1, 1.0), (1, 9, 5.0, -2.1), (2, 7, 0.2, 1.0), (3, 9, 5.0, -2.3)]
    with pytest.raises(UnihumotionError, match="exists"):
        write_trajnetpp(tmp_path, "train", "episode_0", [0], [1], [0.0], [0.0])
    assert read_ndjson(path)[1] == tracks  # the refused write left the file as it was
    write_trajnetpp(tmp_path, "train", "episode_0", [0], [1], [0.5], [0.5], overwrite=True)
    assert [t["x"] for t in read_ndjson(path)[1]] == [0.5]
    for split, name in [("../train", "a"), ("train", "../a"), ("train", "a/../../b"), ("train", "")]:
        with pytest.raises(UnihumotionError, match="invalid"):
            write_trajnetpp(tmp_path, split, name, [0], [1], [0.0], [0.0])
    # a sequence name's '/' makes a sub-folder (the sequence-name rule, unihumotion.paths)
    assert write_trajnetpp(tmp_path, "train", "a/b", [0], [1], [0.0], [0.0]) == tmp_path / "train" / "a" / "b.ndjson"
    with pytest.raises(UnihumotionError, match="go together"):
        write_trajnetpp(tmp_path, "test", "p", [0], [1], [0.0], [0.0], prediction_number=0)
    with pytest.raises(UnihumotionError, match="integers"):
        write_trajnetpp(tmp_path, "test", "p", [0.5], [1], [0.0], [0.0])
    assert not (tmp_path / "test").exists()


def test_predict_format_trajnetpp_is_the_submission_layout(synth, tmp_path: Path) -> None:
    from mtm.cli import main
    from mtm.config import load_config
    from mtm.training import train

    _, out = synth
    cfg = load_config("tiny")
    cfg.train.save_every = 0
    train(out, cfg, tmp_path / "run", max_steps=1, progress=False, log=lambda *_: None)
    ck = str(tmp_path / "run" / "last.pt")
    runner = CliRunner()
    exported = export_trajnetpp(out, tmp_path / "gt", splits=["test"])
    gt_scenes, _ = read_ndjson(exported.files[0])
    for scenes_flag in (["--scenes"], []):
        pq_out, tp_out = tmp_path / f"p{len(scenes_flag)}.parquet", tmp_path / f"tp{len(scenes_flag)}"
        r = runner.invoke(main, ["predict", "--checkpoint", ck, "--data", str(out), *scenes_flag, "--out", str(pq_out)])
        assert r.exit_code == 0, r.output
        r = runner.invoke(main, ["predict", "--checkpoint", ck, "--data", str(out), *scenes_flag, "--format",
                                 "trajnetpp", "--out", str(tp_out)])
        assert r.exit_code == 0, r.output
        table = pq.read_table(pq_out).to_pylist()
        assert [p.name for p in tp_out.iterdir()] == ["synth_crowd_0002.ndjson"]  # one file per input file
        scenes, tracks = read_ndjson(tp_out / "synth_crowd_0002.ndjson")
        if scenes_flag:  # the same scene records (ids, primary, frames) as the exported ground truth
            assert [(s["id"], s["p"], s["s"], s["e"], s["tag"]) for s in scenes] == \
                [(s["id"], s["p"], s["s"], s["e"], s["tag"]) for s in gt_scenes]
        else:  # every window a scene, numbered by its position
            assert [s["id"] for s in scenes] == list(range(len(table)))
        assert len(scenes) == len(table) and all(set(t) >= {"prediction_number", "scene_id"} for t in tracks)
        by_scene: dict[int, list[dict]] = {}
        for t in tracks:
            by_scene.setdefault(t["scene_id"], []).append(t)
        for s, row in zip(scenes, table):
            rows = by_scene[s["id"]]
            k, tp = row["k"], row["pred_frames"]
            assert {t["p"] for t in rows} == {s["p"]} == {row["ego"]}  # the primary pedestrian only
            assert sorted({t["prediction_number"] for t in rows}) == list(range(k)) and len(rows) == k * tp
            mode0 = sorted((t["f"], t["x"], t["y"]) for t in rows if t["prediction_number"] == 0)
            d = (s["e"] - s["s"]) // 20  # the source's frame step (21 frames a scene)
            assert [f for f, _, _ in mode0] == list(range(s["e"] - (tp - 1) * d, s["e"] + 1, d))  # predicted frames
            best = np.asarray(row["traj"], np.float32).reshape(k, tp, 2)[row["best"]]
            assert np.array_equal(np.array([(x, y) for _, x, y in mode0], np.float32), best)  # 0 = best-scored
    r = runner.invoke(main, ["predict", "--checkpoint", ck, "--data", str(out), "--format", "trajnetpp", "--out",
                             str(pq_out)])
    assert r.exit_code == 2 and "not a folder" in r.output
