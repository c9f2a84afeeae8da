"""A Trajnet++ ndjson file made from an ETH (BIWI EWAP) ``obsmat.txt``, the way Trajnet++ makes its scenes.

    python scripts/trajnetpp_scenes.py RAW/ewap_dataset/seq_eth/obsmat.txt OUT/biwi_eth.ndjson

Issue 25 asks for few-shot on a Trajnet++ file the project has never had. ``../shared/data`` holds four Trajnet++
files and every one of them has chosen something, so this makes a fifth: ETH's ``seq_eth``, the recording behind
Trajnet++'s own ``biwi_eth`` test file, whose official ndjson is not public. It is *not* the official file:

- tracks: every annotated row, ``x`` = obsmat column 2 and ``y`` = column 4 (metres), frame numbers as they are
  (one annotation every 6 video frames at 15 fps, 2.5 rows a second), as Trajnet++'s reader keeps them, but on one
  grid: seq_eth shifts its annotation phase twice (at frames 4163 and 8091), each time across a gap in which no one
  is annotated, so each later part is moved back onto the first part's grid (by under one step; no track spans a
  shift, and a track that did would be an error);
- scenes: one per primary pedestrian and start, 21 consecutive samples (9 observed + 12 predicted) of the primary,
  starts every 2 samples along each unbroken run of its track (Trajnet++'s chunk stride 2);
- categories: a scene whose primary ends less than 1 m from where it started is static (type I), and 1 static scene
  in 10 is kept (Trajnet++'s acceptance 0.1, drawn here with a fixed seed); the others are not categorised
  (tag 0), since Trajnet++'s linear and interaction tests are not rebuilt here.

Scenes, frame steps and metrics then go through ``unihumotion convert trajnetpp`` like any Trajnet++ file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from unihumotion.converters.eth_ucy import annotation_step
from unihumotion.errors import UnihumotionError
from unihumotion.export import TrajnetScene, write_ndjson
from unihumotion.rawio import read_numeric_table

OBS, PRED, CHUNK_STRIDE = 9, 12, 2
STATIC_M, STATIC_ACCEPT = 1.0, 0.1
FPS = 2.5


def read_obsmat(path: Path) -> np.ndarray:
    """(R, 4) float64 rows of frame, ped, x, y from an obsmat file (``frame ped pos_x pos_z pos_y v_x v_z v_y``);
    a bad line is one :class:`~unihumotion.errors.FormatError` naming the file and the line."""
    rows, _ = read_numeric_table(path, 8)
    return rows[:, [0, 1, 2, 4]]


def on_one_grid(rows: np.ndarray, step: int) -> np.ndarray:
    """Frames moved back onto the grid of the first frame, where each pedestrian's rows share one phase."""
    phase = (rows[:, 0] - rows[:, 0].min()) % step
    for ped in np.unique(rows[:, 1]):
        if len(np.unique(phase[rows[:, 1] == ped])) > 1:
            raise ValueError(f"pedestrian {int(ped)}'s track changes its annotation phase")
    out = rows.copy()
    out[:, 0] -= phase
    return out


def scenes(rows: np.ndarray, step: int, seed: int = 0) -> list[tuple[int, int, int, int]]:
    """(primary, start frame, end frame, tag) of every scene, ordered by primary then start."""
    rng, length, out = np.random.default_rng(seed), OBS + PRED, []
    for ped in np.unique(rows[:, 1]).astype(np.int64):
        track = rows[rows[:, 1] == ped]
        track = track[np.argsort(track[:, 0])]
        breaks = np.flatnonzero(np.diff(track[:, 0]) != step) + 1
        for run in np.split(track, breaks):
            for i in range(0, len(run) - length + 1, CHUNK_STRIDE):
                first, last = run[i], run[i + length - 1]
                static = float(np.hypot(*(last[2:] - first[2:]))) < STATIC_M
                if static and rng.random() >= STATIC_ACCEPT:
                    continue
                out.append((int(ped), int(first[0]), int(last[0]), 1 if static else 0))
    return out


def write(rows: np.ndarray, scene_list: list[tuple[int, int, int, int]], path: Path) -> None:
    """Scene records first, then every track row by frame (x, y to the centimetre), as Trajnet++'s files are."""
    records = [TrajnetScene(i, p, s, e, FPS, tag) for i, (p, s, e, tag) in enumerate(scene_list)]
    x, y = (np.array([round(float(v), 2) for v in rows[:, c]]) for c in (2, 3))
    write_ndjson(path, rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64), x, y, records)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("obsmat", type=Path)
    ap.add_argument("out", type=Path, help="the .ndjson file to write")
    ap.add_argument("--seed", type=int, default=0, help="the draw of the static scenes kept")
    args = ap.parse_args(argv)
    try:
        rows = read_obsmat(args.obsmat)
    except (OSError, UnihumotionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    step = annotation_step(rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64))
    try:
        rows = on_one_grid(rows, step)
    except ValueError as exc:
        print(f"error: {args.obsmat}: {exc}", file=sys.stderr)
        return 2
    found = scenes(rows, step, args.seed)
    try:
        write(rows, found, args.out)
    except (OSError, UnihumotionError) as exc:
        print(f"error: {args.out}: {exc}", file=sys.stderr)
        return 2
    static = sum(tag == 1 for *_, tag in found)
    print(f"{args.out}: {len(found)} scenes ({static} static kept), {len(rows)} rows, frame step {step}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
