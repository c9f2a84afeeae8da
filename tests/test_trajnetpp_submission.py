"""A Trajnet++ submission for the real sample files, read and scored the way the benchmark's evaluator does.

The reader below is written from the published ndjson format (trajnetplusplustools' README and its evaluator's
rules), not from our writer: one JSON object a line, a scene record ``{"scene": {"id", "p", "s", "e", "fps",
"tag"}}`` or a track record ``{"track": {"f", "p", "x", "y"}}`` (prediction files add ``prediction_number`` and
``scene_id``). A scene is read as the evaluator reads it: the records of frames ``s`` to ``e`` inclusive, the
primary pedestrian ``p``'s first; the i-th scene of the ground truth is paired with the i-th of the submission,
their ids must agree, and the primary's prediction 0 (filtered by ``scene_id``) must sit on exactly the last 12
frames of its ground-truth track, else the evaluator stops ("frame numbers are not consistent"). ADE is the mean
L2 over those 12 frames, FDE the L2 at the last; Top-k (k = 3) takes the prediction numbers below k with the
smallest ADE, and the FDE of that one.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests.conftest import real_sample

PRED = 12
HELD_OUT = ("crowds_zara01", "lcas")  # converted into the test split; the other files train the tiny model


def read_trajnet(path: Path) -> tuple[list[dict], dict[int, list[dict]]]:
    """(scene records in file order, track rows by frame number) of one ndjson file."""
    scenes, by_frame = [], {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if "scene" in rec:
            scenes.append(rec["scene"])
        else:
            t = rec["track"]
            by_frame.setdefault(t["f"], []).append(t)
    return scenes, by_frame


def scene_paths(scene: dict, by_frame: dict[int, list[dict]]) -> tuple[list[dict], dict[int, list[dict]]]:
    """The rows of frames s..e: the primary's (in frame order) and each other pedestrian's."""
    rows = [r for f in range(scene["s"], scene["e"] + 1) for r in by_frame.get(f, [])]
    primary = [r for r in rows if r["p"] == scene["p"]]
    others: dict[int, list[dict]] = {}
    for r in rows:
        if r["p"] != scene["p"]:
            others.setdefault(r["p"], []).append(r)
    return primary, others


def collide(path1: list[dict], path2: list[dict], radius: float = 0.1, parts: int = 2) -> bool:
    """The benchmark's collision test: on the frames both paths have, every segment between two consecutive ones
    sampled at ``parts + 1`` equally spaced points of each path; within 2 x ``radius`` at one of them collides."""
    frames = {r["f"] for r in path1} & {r["f"] for r in path2}
    a = [r for r in path1 if r["f"] in frames]
    b = [r for r in path2 if r["f"] in frames]
    for i in range(len(a) - 1):
        for j in range(parts + 1):
            t = j / parts
            ax, ay = a[i]["x"] + t * (a[i + 1]["x"] - a[i]["x"]), a[i]["y"] + t * (a[i + 1]["y"] - a[i]["y"])
            bx, by = b[i]["x"] + t * (b[i + 1]["x"] - b[i]["x"]), b[i]["y"] + t * (b[i + 1]["y"] - b[i]["y"])
            if math.hypot(ax - bx, ay - by) <= 2 * radius:
                return True
    return False


def score(gt_file: Path, sub_file: Path, k: int = 3) -> dict[str, float]:
    """The benchmark's ADE / FDE (prediction 0), Top-k ADE / FDE and Col-I (percent of scenes whose prediction 0
    collides with a neighbour's ground truth) over every scene of one file."""
    gt_scenes, gt_rows = read_trajnet(gt_file)
    sub_scenes, sub_rows = read_trajnet(sub_file)
    assert len(gt_scenes) == len(sub_scenes), gt_file.name
    ade = fde = top_ade = top_fde = col1 = 0.0
    for g, s in zip(gt_scenes, sub_scenes):
        assert (s["id"], s["p"], s["s"], s["e"], s["fps"]) == (g["id"], g["p"], g["s"], g["e"], g["fps"])
        truth = scene_paths(g, gt_rows)[0][-PRED:]
        predicted = [r for r in scene_paths(s, sub_rows)[0] if r["scene_id"] == g["id"]]
        modes: dict[int, list[dict]] = {}
        for r in predicted:
            modes.setdefault(r["prediction_number"], []).append(r)
        if [r["f"] for r in modes[0]] != [r["f"] for r in truth]:
            raise AssertionError(f"{sub_file.name} scene {g['id']}: frame numbers are not consistent")
        errors = {}
        for n, rows in modes.items():
            assert [r["f"] for r in rows] == [r["f"] for r in truth]  # every mode on the same frames
            d = [math.hypot(r["x"] - t["x"], r["y"] - t["y"]) for r, t in zip(rows, truth)]
            errors[n] = (sum(d) / len(d), d[-1])
        ade, fde = ade + errors[0][0], fde + errors[0][1]
        col1 += any(collide(modes[0], path) for path in scene_paths(g, gt_rows)[1].values())
        best = min((n for n in errors if n < k), key=lambda n: errors[n][0])
        top_ade, top_fde = top_ade + errors[best][0], top_fde + errors[best][1]
    n = len(gt_scenes)
    return {"scenes": n, "ade": ade / n, "fde": fde / n, "top_ade": top_ade / n, "top_fde": top_fde / n,
            "col1": 100 * col1 / n}


@pytest.fixture(scope="module")
def submission(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(raw folder, OUT, submission folder): the real files converted with two held out as test, a tiny model
    trained a few steps on the rest, and ``mtm predict --scenes --format trajnetpp`` of the held-out files."""
    from mtm.cli import main
    from mtm.config import load_config
    from mtm.training import train
    from unihumotion.convert import convert_dataset

    raw = real_sample("trajnetpp")
    tmp = tmp_path_factory.mktemp("submission")
    out = tmp / "out"
    convert_dataset("trajnetpp", raw, out, split=tuple(f"{n}=test" for n in HELD_OUT))
    cfg = load_config("tiny")
    cfg.train.save_every = 0
    train(out, cfg, tmp / "run", max_steps=2, progress=False, log=lambda *_: None)
    sub = tmp / "sub"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(tmp / "run" / "last.pt"), "--data", str(out),
                                  "--scenes", "--format", "trajnetpp", "--out", str(sub), "--no-progress"])
    assert r.exit_code == 0, r.output
    return raw, out, sub


def test_every_scene_predicts_the_ground_truth_frames(submission) -> None:
    raw, _, sub = submission
    assert sorted(p.stem for p in sub.glob("*.ndjson")) == sorted(HELD_OUT)
    for name in HELD_OUT:
        got = score(raw / f"{name}.ndjson", sub / f"{name}.ndjson")  # raises on inconsistent frames
        assert got["scenes"] > 100


def test_official_ade_fde_equal_mtm_eval_scenes(submission) -> None:
    from mtm.cli import main

    raw, out, sub = submission
    r = CliRunner().invoke(main, ["eval", "--checkpoint", str(next(sub.parent.glob("run")) / "last.pt"),
                                  "--data", str(out), "--scenes", "--json", "--no-progress"])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    res = obj["results"][0] if isinstance(obj, dict) and "results" in obj else obj
    files = [score(raw / f"{n}.ndjson", sub / f"{n}.ndjson") for n in HELD_OUT]
    n = sum(f["scenes"] for f in files)
    assert res["samples"] == n
    for ours, theirs in (("ade", "ade"), ("fde", "fde"), ("col1", "col1")):
        official = sum(f[theirs] * f["scenes"] for f in files) / n  # the mean over every scene
        assert abs(res[ours] - official) < 1e-3, (ours, res[ours], official)  # 1 mm (Col-I: 0.001 %)
    assert res["k"] > 1 and res["col2"] is not None and res["col2_scenes"] > 0.9 * n
    assert sum(v["samples"] for v in res["by_interaction"].values()) > 0
    if res.get("k", 1) > 1 and res.get("top3_ade") is not None:
        for ours, theirs in (("top3_ade", "top_ade"), ("top3_fde", "top_fde")):
            official = sum(f[theirs] * f["scenes"] for f in files) / n
            assert abs(res[ours] - official) < 1e-3, (ours, res[ours], official)


def test_the_benchmarks_own_reader_and_metrics(submission) -> None:
    """Where trajnetplusplustools (the benchmark's package) is installed: its Reader reads our submission, every
    scene's prediction 0 sits on the ground truth's last 12 frames, and its average_l2 / final_l2 equal
    ``mtm eval --scenes`` within 1 mm."""
    tools = pytest.importorskip("trajnetplusplustools", reason="trajnetplusplustools is not installed")
    from mtm.cli import main

    raw, out, sub = submission
    r = CliRunner().invoke(main, ["eval", "--checkpoint", str(next(sub.parent.glob("run")) / "last.pt"),
                                  "--data", str(out), "--scenes", "--json", "--no-progress"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)["results"][0]
    ade = fde = n = 0.0
    for name in HELD_OUT:
        gt = tools.Reader(str(raw / f"{name}.ndjson"), scene_type="paths")
        ours = tools.Reader(str(sub / f"{name}.ndjson"), scene_type="paths")
        for sid, paths in gt.scenes():
            pred = [t for t in ours.scene(sid)[1][0] if t.scene_id == sid and t.prediction_number == 0]
            assert [t.frame for t in paths[0][-PRED:]] == [t.frame for t in pred], f"{name} scene {sid}"
            ade += tools.metrics.average_l2(paths[0], pred)
            fde += tools.metrics.final_l2(paths[0], pred)
            n += 1
    assert n == res["samples"]
    assert abs(ade / n - res["ade"]) < 1e-3 and abs(fde / n - res["fde"]) < 1e-3
