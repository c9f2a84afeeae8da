"""A corpus of hand-made malformed raw inputs, across all eight converters, each refused cleanly at conversion.

Every case starts from the converter's own synthetic fixture (``Converter.synthesize``), breaks one thing, and runs
the real command line (``unihumotion convert DATASET RAW OUT --overwrite``, in-process for speed; two cases also in a
subprocess) into an OUT that already holds another dataset. Each must give: exit code 2, exactly one line on stderr
that starts with ``error:`` and names the file, then the line (text formats) or the record, no traceback, no
warning, and OUT byte for byte as it was, with nothing left next to it.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from unihumotion.convert import convert_dataset
from unihumotion.converters.base import Converter, SequenceRef
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.schema import get_schema
from unihumotion.sequence import AgentTrack, Sequence
from unihumotion.tables import sequence_table

from .conftest import run_inprocess, synthesize_each, tree_bytes

Where = int | str | None  # a line number, a record label, or nothing (a whole-file error)
Mutation = Callable[[Path], tuple[Path, Where]]

SYNTH = {  # small fixtures: each case converts up to the broken sequence, so they must be quick to read
    "trajnetpp": {"size": 1, "frames": 60, "agents": 4},
    "eth_ucy": {"size": 1, "frames": 60, "agents": 4},
    "jta": {"size": 1, "frames": 40, "people": 2},
    "jrdb_pose": {"size": 1, "frames": 30},
    "nba": {"size": 1},
    "h36m": {"size": 3, "frames": 60},
    "amass": {"size": 3, "frames": 60},
    "3dpw": {"size": 3, "frames": 40},
}


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    """The untouched synthetic raw tree of every converter."""
    return synthesize_each(tmp_path_factory.mktemp("pristine"), SYNTH, seed=1)


@pytest.fixture(scope="module")
def base_out(tmp_path_factory) -> Path:
    """An OUT that already holds a small Trajnet++ dataset (each case works on a copy, with --overwrite)."""
    root = tmp_path_factory.mktemp("base")
    get_converter("trajnetpp").synthesize(root / "raw", seed=7, size=1, frames=40, agents=3)
    convert_dataset("trajnetpp", root / "raw", root / "out")
    return root / "out"


# ---------------------------------------------------------------- mutation helpers


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().split(b"\n")


def _write_lines(path: Path, lines: list[bytes]) -> None:
    path.write_bytes(b"\n".join(lines))


def line_edit(rel: str, pick: Callable[[list[str]], int], edit: Callable[[str], str | bytes]) -> Mutation:
    """Replace line ``pick(lines)`` (0-based) of text file ``rel`` by ``edit(line)``; the case expects that line."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        lines = _lines(path)
        i = pick([b.decode() for b in lines])
        new = edit(lines[i].decode())
        lines[i] = new if isinstance(new, bytes) else new.encode()
        _write_lines(path, lines)
        return path, i + 1

    return mutate


def line_append(rel: str, text: str) -> Mutation:
    """Add one line at the end of text file ``rel``; the case expects that line."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        lines = [b for b in _lines(path) if b.strip()]
        lines.append(text.encode())
        _write_lines(path, lines + [b""])
        return path, len(lines)

    return mutate


def line_duplicate(rel: str, pick: Callable[[list[str]], int], edit: Callable[[str], str]) -> Mutation:
    """Insert ``edit(line)`` after line ``pick(lines)`` of ``rel``; the case expects the inserted line."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        lines = _lines(path)
        i = pick([b.decode() for b in lines])
        lines.insert(i + 1, edit(lines[i].decode()).encode())
        _write_lines(path, lines)
        return path, i + 2

    return mutate


def whole_file(mutate: Mutation) -> Mutation:
    """The same break, for a check made on the whole sequence (its span), which names the file but no line."""
    return lambda raw: (mutate(raw)[0], None)


def replace_file(rel: str, content: bytes, where: Where = None) -> Mutation:
    def mutate(raw: Path) -> tuple[Path, Where]:
        (raw / rel).write_bytes(content)
        return raw / rel, where

    return mutate


def nth(marker: str, n: int = 0) -> Callable[[list[str]], int]:
    """The index of the n-th line holding ``marker``."""
    return lambda lines: [i for i, line in enumerate(lines) if marker in line][n]


def at(i: int) -> Callable[[list[str]], int]:
    return lambda lines: i


def json_edit(rel: str, edit: Callable[[object], Where], pretty: bool = False) -> Mutation:
    """Load json file ``rel``, let ``edit`` change the document in place (it returns the record label the error
    must name), write it back (one row per line when ``pretty``)."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        doc = json.loads(path.read_text())
        where = edit(doc)
        path.write_text(json.dumps(doc, allow_nan=True, indent=1 if pretty else None))
        return path, where

    return mutate


def jta_one_row_per_line(rel: str, row: int, edit: Callable[[str], str | bytes]) -> Mutation:
    """Write JTA file ``rel`` as ``[`` + one row per line + ``]`` and edit the text of ``row`` (on line row + 2)."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        rows = json.loads(path.read_text())
        lines = [b"["] + [json.dumps(r).encode() + b"," for r in rows[:-1]] + [json.dumps(rows[-1]).encode(), b"]"]
        new = edit(lines[row + 1].decode())
        lines[row + 1] = new if isinstance(new, bytes) else new.encode()
        _write_lines(path, lines)
        return path, row + 2

    return mutate


def bad_byte_in_pretty_json(rel: str, line: int) -> Mutation:
    """Re-indent json file ``rel`` (one value per line) and put an invalid UTF-8 byte at the end of ``line``."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        lines = json.dumps(json.loads(path.read_text()), indent=1).encode().split(b"\n")
        lines[line - 1] += b" \xff"
        _write_lines(path, lines)
        return path, line

    return mutate


def npz_edit(rel: str, edit: Callable[[dict], Where]) -> Mutation:
    """Rewrite AMASS npz ``rel`` after ``edit`` changed its entries (it returns the record label)."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
        where = edit(data)
        with open(path, "wb") as fh:
            np.savez(fh, **data)
        return path, where

    return mutate


def npy_edit(rel: str, edit: Callable[[np.ndarray], tuple[np.ndarray, Where]]) -> Mutation:
    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        arr, where = edit(np.load(path).astype(np.float64))
        np.save(path, arr)
        return path, where

    return mutate


def pkl_edit(rel: str, edit: Callable[[dict], Where]) -> Mutation:
    """Rewrite a 3DPW pickle after ``edit`` changed its dict (plain containers and numpy only)."""

    def mutate(raw: Path) -> tuple[Path, Where]:
        path = raw / rel
        with open(path, "rb") as fh:
            d = pickle.load(fh, encoding="latin1")  # our own fixture, just written by synthesize
        where = edit(d)
        with open(path, "wb") as fh:
            pickle.dump(d, fh, protocol=2)
        return path, where

    return mutate


def setitem(key: str, value: object, where: Where = None) -> Callable[[dict], Where]:
    def edit(d: dict) -> Where:
        d[key] = value
        return where

    return edit


def _frame_value(arr: np.ndarray, frame: int, value: float) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.reshape(len(arr), -1)[frame, 0] = value
    return arr


class Payload:
    """A pickle whose loading would create a marker file (the restricted unpickler must refuse it)."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


# ---------------------------------------------------------------- the corpus


@dataclass(frozen=True)
class Case:
    id: str
    dataset: str
    mutate: Mutation
    match: str  # a fragment the one error line must hold (the right check fired)


TP = "synth_crowd_0000.ndjson"
TRACK, SCENE = '"track"', '"scene"'
ETH, OBS = "synth_scene_0000.txt", "ewap_dataset/seq_synth/obsmat.txt"
JTA = "annotations/train/seq_0.json"
JRDB = "synth-scene-2019-01-01_0"
POSE, B3, B2 = (f"labels/{d}/{JRDB}.json" for d in ("labels_2d_pose_stitched_coco", "labels_3d", "labels_2d_stitched"))
CSV = f"{JRDB}_traj.csv"
GAME = "0021500001.json"
H36M = "S1/walking_1.txt"
AMASS = "CMU/01/01_00_poses.npz"
PW = "sequenceFiles/train/downtown_walkSynth_00.pkl"


def _track(field: str, value: str) -> Callable[[str], str]:
    """Set ``field`` of a Trajnet++ track line to the raw JSON text ``value``."""
    def edit(line: str) -> str:
        rec = json.loads(line)
        rec["track"][field] = "@@"
        return json.dumps(rec).replace('"@@"', value)
    return edit


def _scene(field: str, value: str) -> Callable[[str], str]:
    def edit(line: str) -> str:
        rec = json.loads(line)
        rec["scene"][field] = "@@"
        return json.dumps(rec).replace('"@@"', value)
    return edit


def _drop(field: str) -> Callable[[str], str]:
    def edit(line: str) -> str:
        rec = json.loads(line)
        del rec["track"][field]
        return json.dumps(rec)
    return edit


def _cols(edit: Callable[[list[str]], list[str]], sep: str | None = None) -> Callable[[str], str]:
    """Edit the columns of a whitespace (or ``sep``) separated line."""
    return lambda line: (sep or "\t").join(edit(line.split(sep)))


def _set(i: int, value: str) -> Callable[[list[str]], list[str]]:
    def edit(cols: list[str]) -> list[str]:
        cols = list(cols)
        cols[i] = value
        return cols
    return edit


def _bad_byte(line: str) -> bytes:
    return line.encode()[:4] + b"\xff" + line.encode()[4:]


def _jta_row(i: int, col: int, value: object) -> Callable[[object], Where]:
    def edit(rows: list) -> Where:
        rows[i][col] = value
        return f"row {i}"
    return edit


def _jta_dup(rows: list) -> Where:
    rows.append(list(rows[0]))
    return f"row {len(rows) - 1}"


def _ann(i: int, key: str, value: object = ..., k: int | None = None) -> Callable[[dict], Where]:
    """Change (or with ``...`` delete) key ``key`` of annotation ``i`` of a JRDB pose json (element ``k`` of it)."""
    def edit(doc: dict) -> Where:
        ann = doc["annotations"][i]
        if k is not None:
            ann[key][k] = value
        elif value is ...:
            del ann[key]
        else:
            ann[key] = value
        return f"annotations[{i}]"
    return edit


def _ann_dup(doc: dict) -> Where:
    doc["annotations"].append(dict(doc["annotations"][2]))
    return f"annotations[{len(doc['annotations']) - 1}]"


def _labelled(doc: dict, skip: int) -> str:
    """The frame key of a JRDB box label json whose first label is a pedestrian (after ``skip`` such frames)."""
    keys = [k for k, items in doc["labels"].items() if items and str(items[0]["label_id"]).startswith("pedestrian")]
    return keys[skip]


def _box(key: object, value: object = ..., skip: int = 2) -> Callable[[dict], Where]:
    """Change (``...``: delete) ``box[key]`` of the first label of a labelled frame in a JRDB box label json."""
    def edit(doc: dict) -> Where:
        frame = _labelled(doc, skip)
        box = doc["labels"][frame][0]["box"]
        if value is ...:
            box.pop(key)  # a dict key, or a list index
        else:
            box[key] = value
        return f"{frame}[0]"
    return edit


def _label_id(doc: dict) -> Where:
    frame = _labelled(doc, 2)
    doc["labels"][frame][0]["label_id"] = 7
    return f"{frame}[0]"


def _long_label_id(doc: dict) -> Where:
    frame = _labelled(doc, 2)
    doc["labels"][frame][0]["label_id"] = "pedestrian:" + "7" * 5000
    return f"{frame}[0]"


def _rename_label_key(new: str) -> Callable[[dict], Where]:
    def edit(doc: dict) -> Where:
        doc["labels"][new] = doc["labels"].pop(_labelled(doc, 2))
        return new
    return edit


def _moment(ei: int, mi: int, edit: Callable[[list], None], where: str) -> Callable[[dict], Where]:
    def run(game: dict) -> Where:
        edit(game["events"][ei]["moments"][mi])
        return where
    return run


def _entry(k: int, col: int, value: object) -> Callable[[list], None]:
    def edit(moment: list) -> None:
        moment[5][k][col] = value
    return edit


def _later_epoch(moment: list) -> None:
    moment[1] = moment[1] + 10**15  # 2.5e13 frames at 25 Hz after the quarter's first moment


def _led(sample: int, value: float) -> Callable[[np.ndarray], tuple[np.ndarray, Where]]:
    def edit(arr: np.ndarray) -> tuple[np.ndarray, Where]:
        arr[sample, 4, 2, 1] = value
        return arr, f"sample {sample}"
    return edit


def _pw_joints(frame: int, value: float) -> Callable[[dict], Where]:
    def edit(d: dict) -> Where:
        d["jointPositions"][0] = _frame_value(d["jointPositions"][0], frame, value)
        return f"frame {frame}"
    return edit


def _amass(key: str, frame: int, value: float) -> Callable[[dict], Where]:
    def edit(data: dict) -> Where:
        data[key] = _frame_value(data[key], frame, value)
        return f"frame {frame}"
    return edit


def _pop(key: str) -> Callable[[dict], Where]:
    def edit(d: dict) -> Where:
        del d[key]
        return None
    return edit


def _form_feed_then_short_line(raw: Path) -> tuple[Path, Where]:
    """A form feed ending line 3 (harmless to the numbers) must not shift the line reported for line 10."""
    path = raw / H36M
    lines = _lines(path)
    lines[2] += b"\x0c"
    lines[9] = b",".join(lines[9].split(b",")[:98])
    _write_lines(path, lines)
    return path, 10


CASES: list[Case] = [
    # ---- Trajnet++ ndjson: one JSON record per line
    Case("tp-x-1e300", "trajnetpp", line_edit(TP, nth(TRACK, 3), _track("x", "1e300")), "beyond +-100000 m"),
    Case("tp-y-infinity", "trajnetpp", line_edit(TP, nth(TRACK, 4), _track("y", "Infinity")), "not finite"),
    Case("tp-x-nan", "trajnetpp", line_edit(TP, nth(TRACK, 5), _track("x", "NaN")), "not finite"),
    Case("tp-x-huge-int", "trajnetpp", line_edit(TP, nth(TRACK, 6), _track("x", "1" + "0" * 400)), "not finite"),
    Case("tp-x-5000-digits", "trajnetpp", line_edit(TP, nth(TRACK, 6), _track("x", "1" + "0" * 5000)),
         "too many digits"),
    Case("tp-f-1e20", "trajnetpp", line_edit(TP, nth(TRACK, 7), _track("f", str(10**20))), "track f must be"),
    Case("tp-lone-point-f-1e13", "trajnetpp", line_append(TP, '{"track": {"f": 10000000000000, "p": 99, "x": 1.0, '
                                                              '"y": 2.0}}'), "0..1000000000"),
    Case("tp-f-negative", "trajnetpp", line_edit(TP, nth(TRACK, 8), _track("f", "-10")), "track f must be"),
    Case("tp-f-float", "trajnetpp", line_edit(TP, nth(TRACK, 9), _track("f", "10.5")), "must be integers"),
    Case("tp-p-huge", "trajnetpp", line_edit(TP, nth(TRACK, 9), _track("p", str(2**60))), "track p must be"),
    Case("tp-x-string", "trajnetpp", line_edit(TP, nth(TRACK, 10), _track("x", '"12.5"')), "must be numbers"),
    Case("tp-p-string", "trajnetpp", line_edit(TP, nth(TRACK, 11), _track("p", '"3"')), "must be integers"),
    Case("tp-y-bool", "trajnetpp", line_edit(TP, nth(TRACK, 11), _track("y", "true")), "must be numbers"),
    Case("tp-missing-y", "trajnetpp", line_edit(TP, nth(TRACK, 12), _drop("y")), "needs f, p, x, y"),
    Case("tp-track-not-object", "trajnetpp", line_edit(TP, nth(TRACK, 12), lambda s: '{"track": [1, 2]}'),
         "needs f, p, x, y"),
    Case("tp-truncated-line", "trajnetpp", line_edit(TP, nth(TRACK, 13), lambda s: s[: len(s) // 2]),
         "malformed JSON"),
    Case("tp-not-a-record", "trajnetpp", line_edit(TP, nth(TRACK, 14), lambda s: "[1, 2]"), "scene or track"),
    Case("tp-bad-utf8-line-41", "trajnetpp", line_edit(TP, at(40), _bad_byte), "not UTF-8"),
    Case("tp-two-positions", "trajnetpp", line_duplicate(TP, nth(TRACK, 16), _track("x", "55.5")), "two positions"),
    Case("tp-off-grid", "trajnetpp", line_edit(TP, nth(TRACK, 15), _track("f", "93")), "not on the 10-frame grid"),
    Case("tp-scene-fps-zero", "trajnetpp", line_edit(TP, nth(SCENE, 2), _scene("fps", "0")), "scene fps"),
    Case("tp-scene-fps-string", "trajnetpp", line_edit(TP, nth(SCENE, 2), _scene("fps", '"2.5"')),
         "numeric s, e, fps"),
    Case("tp-scene-s-1e13", "trajnetpp", line_edit(TP, nth(SCENE, 3), _scene("s", "10000000000000")),
         "scene s must be"),
    Case("tp-scene-id-string", "trajnetpp", line_edit(TP, nth(SCENE, 4), _scene("id", '"a"')), "integer id and p"),
    Case("tp-scene-tag-string", "trajnetpp", line_edit(TP, nth(SCENE, 5), _scene("tag", '"linear"')), "scene tag"),
    Case("tp-scene-tag-huge", "trajnetpp", line_edit(TP, nth(SCENE, 5), _scene("tag", str(10**20))), "scene tag"),
    Case("tp-empty-file", "trajnetpp", replace_file(TP, b""), "no track records"),
    Case("tp-span-too-long", "trajnetpp", whole_file(line_append(TP, '{"track": {"f": 999999990, "p": 98, "x": 1.0, '
                                                                     '"y": 2.0}}')), "more than the schema's limit"),
    # ---- ETH/UCY: SGAN txt (frame ped x y) and obsmat (8 columns)
    Case("eth-x-1e300", "eth_ucy", line_edit(ETH, at(4), _cols(_set(2, "1e300"))), "beyond +-100000 m"),
    Case("eth-frame-1e15", "eth_ucy", line_edit(ETH, at(5), _cols(_set(0, "1000000000000000"))),
         "outside 0..1000000000"),
    Case("eth-frame-negative", "eth_ucy", line_edit(ETH, at(6), _cols(_set(0, "-10"))), "outside 0..1000000000"),
    Case("eth-frame-fraction", "eth_ucy", line_edit(ETH, at(7), _cols(_set(0, "10.5"))), "not an integer"),
    Case("eth-ped-fraction", "eth_ucy", line_edit(ETH, at(8), _cols(_set(1, "2.5"))), "not an integer"),
    Case("eth-ped-1e20", "eth_ucy", line_edit(ETH, at(8), _cols(_set(1, "1e20"))), "pedestrian id"),
    Case("eth-three-columns", "eth_ucy", line_edit(ETH, at(9), _cols(lambda c: c[:3])), "expected 4 columns"),
    Case("eth-five-columns", "eth_ucy", line_edit(ETH, at(10), _cols(lambda c: c + ["1"])), "expected 4 columns"),
    Case("eth-not-a-number", "eth_ucy", line_edit(ETH, at(11), _cols(_set(3, "abc"))), "non-numeric"),
    Case("eth-nan", "eth_ucy", line_edit(ETH, at(12), _cols(_set(3, "nan"))), "NaN or infinite"),
    Case("eth-inf", "eth_ucy", line_edit(ETH, at(13), _cols(_set(2, "-inf"))), "NaN or infinite"),
    Case("eth-bad-utf8-line-15", "eth_ucy", line_edit(ETH, at(14), _bad_byte), "not UTF-8"),
    Case("eth-two-positions", "eth_ucy", line_duplicate(ETH, at(16), _cols(_set(2, "55.5"))), "two positions"),
    Case("eth-off-grid", "eth_ucy", line_edit(ETH, at(17), _cols(lambda c: [str(int(c[0]) + 5)] + c[1:])),
         "not on the 10-frame grid"),
    Case("eth-empty-file", "eth_ucy", replace_file(ETH, b"\n\n"), "no data rows"),
    Case("eth-span-too-long", "eth_ucy", whole_file(line_append(ETH, "900000000\t77.0\t1.0\t1.0")),
         "more than the schema's limit"),
    Case("eth-obsmat-seven-columns", "eth_ucy", line_edit(OBS, at(3), _cols(lambda c: c[:7], None)),
         "expected 8 columns"),
    Case("eth-obsmat-pos-y-1e300", "eth_ucy", line_edit(OBS, at(4), _cols(_set(4, "1e300"), None)),
         "beyond +-100000 m"),
    Case("eth-obsmat-velocity-inf", "eth_ucy", line_edit(OBS, at(5), _cols(_set(7, "inf"), None)),
         "NaN or infinite"),
    Case("eth-obsmat-frame-1e15", "eth_ucy", line_edit(OBS, at(6), _cols(_set(0, "1.0e+15"), None)),
         "outside 0..1000000000"),
    # ---- JTA: one N x 10 json matrix per sequence
    Case("jta-number-as-string", "jta", json_edit(JTA, _jta_row(3, 5, "12.5")), "expected a number, got '12.5'"),
    Case("jta-x3d-1e300", "jta", json_edit(JTA, _jta_row(5, 6, 1e300)), "absurdly large"),
    Case("jta-x2d-infinity", "jta", json_edit(JTA, _jta_row(6, 3, float("inf"))), "absurdly large"),
    Case("jta-nan", "jta", json_edit(JTA, _jta_row(7, 7, float("nan"))), "absurdly large"),
    Case("jta-huge-int", "jta", json_edit(JTA, _jta_row(8, 1, 10**400)), "absurdly large"),
    Case("jta-frame-0", "jta", json_edit(JTA, _jta_row(2, 0, 0)), "frame must be an integer >= 1"),
    Case("jta-frame-1e13", "jta", json_edit(JTA, _jta_row(9, 0, 10**13)), "absurdly large"),
    Case("jta-joint-22", "jta", json_edit(JTA, _jta_row(10, 2, 22)), "joint_type 0-21"),
    Case("jta-person-fraction", "jta", json_edit(JTA, _jta_row(11, 1, 1.5)), "person_id an integer"),
    Case("jta-occluded-2", "jta", json_edit(JTA, _jta_row(12, 8, 2)), "occluded and self_occluded 0/1"),
    Case("jta-true", "jta", json_edit(JTA, _jta_row(13, 9, True)), "expected a number, got True"),
    Case("jta-null", "jta", json_edit(JTA, _jta_row(14, 4, None)), "expected a number, got None"),
    Case("jta-nine-values", "jta", json_edit(JTA, lambda rows: (rows[15].pop(), "row 15")[1]), "row of 10 numbers"),
    Case("jta-duplicate-row", "jta", json_edit(JTA, _jta_dup), "duplicate (frame, person_id, joint_type)"),
    Case("jta-object", "jta", replace_file(JTA, b'{"rows": []}'), "expected a list of rows"),
    Case("jta-empty-list", "jta", replace_file(JTA, b"[]"), "no rows"),
    Case("jta-bad-token-line-8", "jta", jta_one_row_per_line(JTA, 6, lambda s: "[1, 0, oops],"), "malformed JSON"),
    Case("jta-bad-utf8-line-6", "jta", jta_one_row_per_line(JTA, 4, _bad_byte), "not UTF-8"),
    Case("jta-truncated", "jta", lambda raw: (replace_file(JTA, (raw / JTA).read_bytes()[:500])(raw)[0], 1),
         "malformed JSON"),
    # ---- JRDB-Pose: COCO pose json, 3D / 2D box labels, JRDB-Traj csv
    Case("jrdb-keypoint-string", "jrdb_pose", json_edit(POSE, _ann(3, "keypoints", "12.5", k=0)), "keypoints must"),
    Case("jrdb-keypoint-1e300", "jrdb_pose", json_edit(POSE, _ann(4, "keypoints", 1e300, k=3)), "keypoints must"),
    Case("jrdb-keypoint-huge-int", "jrdb_pose", json_edit(POSE, _ann(4, "keypoints", 10**400, k=3)),
         "keypoints must"),
    Case("jrdb-keypoints-50", "jrdb_pose", json_edit(POSE, lambda d: (d["annotations"][5]["keypoints"].pop(),
                                                                      "annotations[5]")[1]), "keypoints must be 51"),
    Case("jrdb-visibility-3", "jrdb_pose", json_edit(POSE, _ann(6, "keypoints", 3, k=2)), "visibility v"),
    Case("jrdb-missing-track-id", "jrdb_pose", json_edit(POSE, _ann(7, "track_id")), "missing key 'track_id'"),
    Case("jrdb-image-id-0", "jrdb_pose", json_edit(POSE, _ann(8, "image_id", 0)), "image_id an integer"),
    Case("jrdb-image-id-string", "jrdb_pose", json_edit(POSE, _ann(8, "image_id", "5")), "image_id an integer"),
    Case("jrdb-image-id-1e13", "jrdb_pose", json_edit(POSE, _ann(8, "image_id", 10**13)), "image_id an integer"),
    Case("jrdb-two-poses", "jrdb_pose", json_edit(POSE, _ann_dup), "has two poses"),
    Case("jrdb-annotations-object", "jrdb_pose", json_edit(POSE, lambda d: d.update(annotations={})),
         "'annotations' list"),
    Case("jrdb-bad-utf8-line-20", "jrdb_pose", bad_byte_in_pretty_json(POSE, 20), "not UTF-8"),
    Case("jrdb-3d-cx-1e300", "jrdb_pose", json_edit(B3, _box("cx", 1e300)), "a 3D box needs"),
    Case("jrdb-3d-missing-rot-z", "jrdb_pose", json_edit(B3, _box("rot_z")), "a 3D box needs"),
    Case("jrdb-3d-h-string", "jrdb_pose", json_edit(B3, _box("h", "1.7", skip=3)), "a 3D box needs"),
    Case("jrdb-3d-label-id-number", "jrdb_pose", json_edit(B3, _label_id), "label_id must be a string"),
    Case("jrdb-3d-bad-frame-key", "jrdb_pose", json_edit(B3, _rename_label_key("frame2.pcd")),
         "is not a frame file name"),
    Case("jrdb-3d-frame-key-1e13", "jrdb_pose", json_edit(B3, _rename_label_key("99999999999999.pcd")),
         "the schema's limit"),
    Case("jrdb-3d-id-5000-digits", "jrdb_pose", json_edit(B3, _long_label_id), "pedestrian id beyond"),
    Case("jrdb-3d-frame-key-5000-digits", "jrdb_pose", json_edit(B3, _rename_label_key("1" * 5000 + ".pcd")),
         "the schema's limit"),
    Case("jrdb-2d-three-values", "jrdb_pose", json_edit(B2, _box(3)), "a 2D box must be"),
    Case("jrdb-2d-left-inf", "jrdb_pose", json_edit(B2, _box(0, float("inf"))), "a 2D box must be"),
    Case("jrdb-csv-x-1e300", "jrdb_pose", line_edit(CSV, at(3), _cols(_set(2, "1e300"), ",")), "non-finite value"),
    Case("jrdb-csv-eleven-columns", "jrdb_pose", line_edit(CSV, at(2), _cols(lambda c: c[:11], ",")),
         "expected 12 columns"),
    Case("jrdb-csv-frame-not-div-6", "jrdb_pose", line_edit(CSV, at(4), _cols(_set(0, "7"), ",")),
         "not divisible by 6"),
    Case("jrdb-csv-frame-1e15", "jrdb_pose", line_edit(CSV, at(4), _cols(_set(0, "1000000000000002"), ",")),
         "non-finite value"),
    Case("jrdb-csv-string", "jrdb_pose", line_edit(CSV, at(5), _cols(_set(3, "left"), ",")), "expected numbers"),
    Case("jrdb-csv-bad-utf8-line-6", "jrdb_pose", line_edit(CSV, at(5), _bad_byte), "not UTF-8"),
    Case("jrdb-csv-twice", "jrdb_pose", line_duplicate(CSV, at(6), lambda s: s), "appears twice"),
    # ---- NBA: LED arrays, SportVU game json, raw play arrays
    Case("nba-led-1e300", "nba", npy_edit("nba_train.npy", _led(3, 1e300)), "non-finite or absurd"),
    Case("nba-led-nan", "nba", npy_edit("nba_train.npy", _led(5, float("nan"))), "non-finite or absurd"),
    Case("nba-led-wrong-shape", "nba", npy_edit("nba_test.npy", lambda a: (a[:, :29], None)),
         "must have shape (N, 30, 11, 2)"),
    Case("nba-led-truncated", "nba", lambda raw: replace_file("nba_test.npy", (raw / "nba_test.npy").read_bytes()
                                                              [:300])(raw), "not a readable .npy"),
    Case("nba-game-x-string", "nba", json_edit(GAME, _moment(0, 3, _entry(2, 2, "12.5"), "events[0].moments[3][5][2]")),
         "x, y, z finite numbers"),
    Case("nba-game-y-1e300", "nba", json_edit(GAME, _moment(1, 4, _entry(1, 3, 1e300), "events[1].moments[4][5][1]")),
         "x, y, z finite numbers"),
    Case("nba-game-x-huge-int", "nba", json_edit(GAME, _moment(1, 2, _entry(4, 2, 10**400),
                                                               "events[1].moments[2][5][4]")), "x, y, z finite numbers"),
    Case("nba-game-player-0", "nba", json_edit(GAME, _moment(0, 6, _entry(3, 1, 0), "events[0].moments[6][5][3]")),
         "invalid player_id"),
    Case("nba-game-quarter-string", "nba", json_edit(GAME, _moment(0, 7, lambda m: m.__setitem__(0, "1"),
                                                                   "events[0].moments[7]")), "quarter and epoch_ms"),
    Case("nba-game-short-moment", "nba", json_edit(GAME, _moment(0, 8, lambda m: m.pop(), "events[0].moments[8]")),
         "a moment must be"),
    Case("nba-game-epoch-far", "nba", json_edit(GAME, _moment(0, 9, _later_epoch, "events[0].moments[9]")),
         "the schema's limit"),
    Case("nba-game-missing-events", "nba", json_edit(GAME, lambda g: g.pop("events") and None), "missing key 'events'"),
    Case("nba-game-events-object", "nba", json_edit(GAME, lambda g: g.update(events={}) or None), "must be a list"),
    Case("nba-game-truncated", "nba", lambda raw: (replace_file(GAME, (raw / GAME).read_bytes()[:1000])(raw)[0], 1),
         "malformed JSON"),
    Case("nba-play-inf", "nba", npy_edit("basketball_play.npy", lambda a: (_frame_value(a, 9, np.inf), "array")),
         "non-finite or absurd"),
    Case("nba-play-wrong-shape", "nba", npy_edit("basketball_play.npy", lambda a: (a[:, :9], None)),
         "raw play array must have shape"),
    # ---- Human3.6M expmap txt: 99 comma-separated floats per line
    Case("h36m-1e300", "h36m", line_edit(H36M, at(6), _cols(_set(40, "1e300"), ",")), "out of range"),
    Case("h36m-98-values", "h36m", line_edit(H36M, at(3), _cols(lambda c: c[:98], ",")), "expected 99"),
    Case("h36m-string", "h36m", line_edit(H36M, at(8), _cols(_set(10, "abc"), ",")), "not a number"),
    Case("h36m-nan", "h36m", line_edit(H36M, at(2), _cols(_set(7, "nan"), ",")), "NaN or infinite"),
    Case("h36m-non-ascii-line-12", "h36m", line_edit(H36M, at(11), _bad_byte), "not ASCII"),
    Case("h36m-line-10-after-a-form-feed", "h36m", _form_feed_then_short_line, "expected 99"),
    Case("h36m-empty", "h36m", replace_file(H36M, b"\n"), "empty expmap file"),
    # ---- AMASS npz
    Case("amass-poses-1e300", "amass", npz_edit(AMASS, _amass("poses", 5, 1e300)), "poses value out of range"),
    Case("amass-trans-nan", "amass", npz_edit(AMASS, _amass("trans", 7, np.nan)), "trans holds NaN"),
    Case("amass-trans-1e300", "amass", npz_edit(AMASS, _amass("trans", 8, 1e300)), "trans value out of range"),
    Case("amass-missing-trans", "amass", npz_edit(AMASS, _pop("trans")), "missing key 'trans'"),
    Case("amass-poses-155", "amass", npz_edit(AMASS, lambda d: d.update(poses=d["poses"][:, :155])),
         "poses must be (T, 156)"),
    Case("amass-trans-short", "amass", npz_edit(AMASS, lambda d: d.update(trans=d["trans"][:-1])), "trans must be"),
    Case("amass-fps-1e300", "amass", npz_edit(AMASS, setitem("mocap_framerate", np.array(1e300))), "mocap_framerate"),
    Case("amass-fps-string", "amass", npz_edit(AMASS, setitem("mocap_framerate", np.array("120"))),
         "must be one number"),
    Case("amass-betas-1e300", "amass", npz_edit(AMASS, lambda d: (d["betas"].__setitem__(3, 1e300), "betas[3]")[1]),
         "betas must be finite"),
    Case("amass-not-a-zip", "amass", replace_file(AMASS, b"PK\x03\x04 not really a zip"), "cannot read AMASS npz"),
    # ---- 3DPW pickles
    Case("3dpw-joints-1e300", "3dpw", pkl_edit(PW, _pw_joints(6, 1e300)), "beyond +-100000"),
    Case("3dpw-joints-nan", "3dpw", pkl_edit(PW, _pw_joints(4, np.nan)), "NaN or infinite"),
    Case("3dpw-joints-71", "3dpw", pkl_edit(PW, lambda d: d["jointPositions"].__setitem__(
        0, d["jointPositions"][0][:, :71])), "must have shape"),
    Case("3dpw-joints-strings", "3dpw", pkl_edit(PW, lambda d: d["jointPositions"].__setitem__(
        0, d["jointPositions"][0].astype(str))), "must be numeric"),
    Case("3dpw-missing-joints", "3dpw", pkl_edit(PW, _pop("jointPositions")), "missing key 'jointPositions'"),
    Case("3dpw-intrinsics-1e300", "3dpw", pkl_edit(PW, lambda d: d["cam_intrinsics"].__setitem__((0, 0), 1e300)),
         "cam_intrinsics holds a value beyond"),
    Case("3dpw-valid-short", "3dpw", pkl_edit(PW, lambda d: d["campose_valid"].__setitem__(
        0, d["campose_valid"][0][:-1])), "campose_valid[0] must have shape"),
    Case("3dpw-not-a-dict", "3dpw", replace_file(PW, pickle.dumps([1, 2, 3], protocol=2)), "holds a dict"),
    Case("3dpw-truncated", "3dpw", lambda raw: replace_file(PW, (raw / PW).read_bytes()[:200])(raw), "pickle"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_with_one_line(case: Case, pristine, base_out, tmp_path, monkeypatch, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    shutil.copytree(pristine[case.dataset], raw)
    shutil.copytree(base_out, out)
    before = tree_bytes(out)
    path, where = case.mutate(raw)
    code, stdout, stderr, caught = run_inprocess(monkeypatch, capsys, "convert", case.dataset, raw, out,
                                                 "--overwrite", "--quiet")
    assert code == 2, (stdout, stderr)
    assert "Traceback" not in stderr + stdout
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    prefix = f"error: {path}:" + ("" if where is None else f"{where}:") + " "
    assert lines[0].startswith(prefix), (prefix, lines[0])
    assert case.match in lines[0], lines[0]
    assert not caught, caught  # e.g. no numpy overflow warning on the way
    assert tree_bytes(out) == before  # nothing already written is lost or changed
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("raw", "out") and not p.name.endswith(".lock")]
    assert not leftovers  # no staging folder or stray file next to OUT


def test_the_corpus_covers_every_converter_with_63_cases():
    assert len(CASES) >= 63 and len({c.id for c in CASES}) == len(CASES)
    assert {c.dataset for c in CASES} == set(SYNTH)


def test_every_fixture_converts_unbroken(pristine, base_out, tmp_path, monkeypatch, capsys):
    """The control for the corpus: without the break, each fixture converts into the same OUT (exit 0)."""
    for name, raw in pristine.items():
        out = tmp_path / name
        shutil.copytree(base_out, out)
        code, _, stderr, caught = run_inprocess(monkeypatch, capsys, "convert", name, raw, out, "--overwrite",
                                                "--quiet")
        assert code == 0 and not stderr.strip() and not caught, (name, stderr, caught)


def test_payload_pickle_is_refused_and_runs_nothing(pristine, base_out, tmp_path, monkeypatch, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    shutil.copytree(pristine["3dpw"], raw)
    shutil.copytree(base_out, out)
    before = tree_bytes(out)
    marker = tmp_path / "payload-ran"
    (raw / PW).write_bytes(pickle.dumps({"jointPositions": [Payload(str(marker))]}, protocol=2))
    code, _, stderr, _ = run_inprocess(monkeypatch, capsys, "convert", "3dpw", raw, out, "--overwrite", "--quiet")
    assert code == 2 and stderr.startswith(f"error: {raw / PW}: ") and len(stderr.splitlines()) == 1
    assert "not allowed" in stderr and not marker.exists()
    assert tree_bytes(out) == before


@pytest.mark.parametrize("case_id", ["tp-x-1e300", "eth-frame-1e15"])
def test_real_subprocess_cli(case_id, pristine, base_out, tmp_path, cli):
    """The same checks through a real process: its stderr would also show any warning or traceback."""
    case = next(c for c in CASES if c.id == case_id)
    raw, out = tmp_path / "raw", tmp_path / "out"
    shutil.copytree(pristine[case.dataset], raw)
    shutil.copytree(base_out, out)
    before = tree_bytes(out)
    path, where = case.mutate(raw)
    proc = cli("convert", case.dataset, raw, out, "--overwrite", "--quiet", check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith(f"error: {path}:{where}: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert tree_bytes(out) == before


# ---------------------------------------------------------------- the central check, for any converter


class _OneSequence(Converter):
    """A converter whose reader checks nothing: the core's own checks must refuse what it returns."""

    name, title, source_fps, raw_layout = "central_check", "central check", "1", "RAW/data.txt"
    returns: Callable[[], Sequence]

    def sequences(self) -> list[SequenceRef]:
        return [SequenceRef("train", "s", str(self.raw / "data.txt"))]

    def read(self, ref: SequenceRef) -> Sequence:
        return type(self).returns()

    @classmethod
    def synthesize(cls, raw: Path, *, seed: int = 0, size: int = 1) -> None:
        raise NotImplementedError


def _seq(frames=(0, 1, 2), traj=((0.0, 0.0), (1.0, 0.0), (2.0, 0.0)), fps: float = 10, agent: object = 1,
         name: str = "traj") -> Sequence:
    return Sequence("central_check", "train", "s", fps, [AgentTrack(agent, "pedestrian", np.array(frames),
                                                                    {name: np.array(traj, dtype=np.float64)})])


@pytest.mark.parametrize("make,match", [
    (lambda: _seq(traj=((0.0, 0.0), (1e300, 0.0), (2.0, 0.0))), "traj value 1e+300 at source frame 1"),
    (lambda: _seq(traj=((0.0, 0.0), (1.0, -np.inf), (2.0, 0.0))), "traj value -inf at source frame 1"),
    (lambda: _seq(traj=((0.0, 0.0), (1.0, 0.0), (2e5, 0.0))), "within +-100000 m"),
    (lambda: _seq(name="bbox2d", traj=((0, 0, 5, 5), (0, 0, 5, 5), (0, 0, 2e7, 5))), "within +-1e+07 px"),
    (lambda: _seq(frames=(0, 1, 10**10)), "source frame 10000000000 is not an integer within 0..1,000,000,000"),
    (lambda: _seq(frames=(-1, 1, 2)), "source frame -1"),
    (lambda: _seq(frames=np.array([0.0, 1.5, 2.0])), "source frame 1.5"),
    (lambda: _seq(agent=2**60), "agent id"),
    (lambda: _seq(agent=1.0), "agent id"),
    (lambda: _seq(fps=1e5), "source fps 100000 outside"),
    (lambda: _seq(frames=(0, 1, 10**9)), "more than the schema's limit of 1,000,000"),  # span at the track fps
])
def test_central_check_refuses_and_names_the_file(make, match, tmp_path):
    """Whatever a converter's reader lets through, the core refuses beyond the schema's limits, before any
    float32 overflow, naming the raw file (``Converter.read`` adds it) and the agent and frame."""
    _OneSequence.returns = staticmethod(make)
    (tmp_path / "data.txt").write_text("x")
    conv = _OneSequence(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning (overflow in a cast) would fail the test
        with pytest.raises(UnihumotionError) as err:
            ref = conv.sequences()[0]
            sequence_table(conv.read(ref), Fraction(10))
    assert str(err.value).startswith(f"{tmp_path / 'data.txt'}: ") and match in str(err.value), str(err.value)


def test_central_check_keeps_nan_as_missing():
    seq = _seq(traj=((0.0, 0.0), (np.nan, np.nan), (2.0, 0.0)))
    assert seq.agents[0].present["traj"].tolist() == [True, False, True]
    assert sequence_table(seq, Fraction(10), max_gap=0).column("frame").to_pylist() == [0, 2]


def test_limits_come_from_the_schema_by_unit():
    s = get_schema()
    assert {m: s.value_limit(m) for m in s.modalities} == {
        "traj": s.limits.max_abs_metres, "bbox3d": s.limits.max_abs_metres, "pose3d": s.limits.max_abs_metres,
        "bbox2d": s.limits.max_abs_pixels, "pose2d": s.limits.max_abs_pixels, "visibility": 1.0}
    assert s.limits.max_frame == 10**9 and s.limits.max_sequence_frames == 10**6


def test_a_person_without_hips_converts_without_warnings(pristine, tmp_path):
    """Legal but sparse input (a JTA person annotated with one joint only) has no heading and no box: no numpy
    warning on the way (this once printed 'All-NaN slice encountered')."""
    raw = tmp_path / "raw"
    shutil.copytree(pristine["jta"], raw)
    rows = json.loads((raw / JTA).read_text())
    rows[19][1] = 77  # person 77: a single joint on a single frame
    (raw / JTA).write_text(json.dumps(rows))
    conv = get_converter("jta")(raw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        seq = conv.read(conv.sequences()[0])
    lone = next(a for a in seq.agents if a.agent == 77)
    assert not lone.present["bbox3d"].any() and np.isfinite(lone.data["pose3d"]).any()
