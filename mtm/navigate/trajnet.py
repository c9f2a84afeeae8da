"""Simulated episodes as a Trajnet++ tree (``mtm navigate simulate``), written with ``unihumotion.export``.

Each episode is one file, ``RAW/<split>/crowdnav_<kind><humans>_s<seed>_e<index>.ndjson``: the humans' tracks
over the time limit, resampled from the 0.25 s step to Trajnet++'s 2.5 fps (linear interpolation, frame step 1,
positions rounded to 0.01 m as the official files are), then one scene record per moving primary pedestrian
every ``SCENE_STRIDE`` frames (21 frames: 9 observed, 12 predicted). Each track begins with ``LEAD_FRAMES`` (8,
3.2 s) frames of the human standing at its start, so frame 8 is the episode's t = 0: that is the history the
navigator's predictors see early in an episode (``mtm.navigate.predictors.resample_history``), and a model
trained on these files has seen it. Every fifth episode (index 4, 9, ...) goes to
``test/``, the others to ``train/``, so the split is 80/20 whatever the count. ``unihumotion convert trajnetpp
RAW OUT`` reads the tree as it is.

Scene tags follow Trajnet++'s categories in a simplified form: 1 static (the primary moves less than 1 m),
2 linear (constant velocity from the last observed step ends within 0.5 m of the truth), 3 interacting
(another human comes within 1 m of the primary while it is predicted), else 4. Static scenes are not written.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from unihumotion.cliutil import dumps
from unihumotion.errors import UnihumotionError
from unihumotion.export import TrajnetScene, write_trajnetpp

from ..outputs import check_writable_folder, writing
from .predictors import positions_at
from .scenario import Episode, Scenario, make_episode

FPS = 2.5
OBS, PRED = 9, 12
SCENE_STRIDE = 4  # frames between two scenes of the same primary pedestrian (1.6 s)
LEAD_FRAMES = OBS - 1  # frames of standing at the start before the episode's t = 0


def split_of(index: int) -> str:
    """``test`` for every fifth episode, else ``train``."""
    return "test" if index % 5 == 4 else "train"


def file_name(scenario: Scenario, seed: int, index: int) -> str:
    return f"crowdnav_{scenario.kind}{scenario.humans}_s{seed}_e{index:05d}"


def scene_tag(track: np.ndarray, others: np.ndarray) -> int:
    """Trajnet++-like type of a 21-frame scene: ``track`` (21, 2) of the primary, ``others`` (21, M, 2)."""
    if float(np.hypot(*(track[-1] - track[0]))) < 1.0:
        return 1
    cv_end = track[OBS - 1] + PRED * (track[OBS - 1] - track[OBS - 2])
    if float(np.hypot(*(cv_end - track[-1]))) < 0.5:
        return 2
    if others.size and float(np.linalg.norm(others[OBS:] - track[OBS:, None], axis=-1).min()) < 1.0:
        return 3
    return 4


def episode_records(episode: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[TrajnetScene]]:
    """(frames, agents, xy (rows, 2), scene records) of one episode at 2.5 fps: the lead-in, then its time
    limit."""
    n_frames = int(np.floor(episode.scenario.time_limit * FPS + 1e-9)) + 1
    xy = np.round(positions_at(episode.humans, episode.dt, np.arange(n_frames) / FPS), 2)  # (F, N, 2)
    xy = np.concatenate([np.repeat(xy[:1], LEAD_FRAMES, axis=0), xy])  # standing at the start before t = 0
    n_frames = len(xy)
    n = xy.shape[1]
    frames = np.repeat(np.arange(n_frames), n)
    agents = np.tile(np.arange(n), n_frames)
    scenes: list[TrajnetScene] = []
    for p in range(n):
        for s in range(0, n_frames - (OBS + PRED) + 1, SCENE_STRIDE):
            win = xy[s:s + OBS + PRED]
            tag = scene_tag(win[:, p], np.delete(win, p, axis=1))
            if tag != 1:
                scenes.append(TrajnetScene(len(scenes), p, s, s + OBS + PRED - 1, FPS, tag))
    return frames, agents, xy.reshape(-1, 2), scenes


def simulate_tree(out: str | Path, count: int, seed: int, scenario: Scenario,
                  progress: Callable[[int], None] | None = None) -> dict[str, int]:
    """Write ``count`` episodes as a Trajnet++ tree at ``out`` (which must not exist, or be an empty folder), staged
    in a temporary folder beside it and moved in place at the end: a failed run leaves nothing at ``out``.
    Returns the number of files per split and of scene records."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UnihumotionError("exists and is not an empty folder; choose a new one", out)
    check_writable_folder(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    counts = {"train": 0, "test": 0, "scenes": 0}
    try:
        for i in range(count):
            ep = make_episode(seed, i, scenario, extra_seconds=0.0)
            frames, agents, xy, scenes = episode_records(ep)
            write_trajnetpp(tmp, split_of(i), file_name(scenario, seed, i), frames, agents, xy[:, 0], xy[:, 1],
                            scenes)
            counts[split_of(i)] += 1
            counts["scenes"] += len(scenes)
            if progress is not None:
                progress(i + 1)
        meta = {"generator": "mtm navigate simulate", "episodes": count, "seed": seed, "scenario": scenario.kind,
                "humans": scenario.humans, "human_model": scenario.human_model, "time_limit": scenario.time_limit,
                "dt": scenario.dt, "fps": FPS, "lead_frames": LEAD_FRAMES,
                "split": "episode index % 5 == 4 -> test", **counts}
        with writing(tmp):
            tmp.mkdir(parents=True, exist_ok=True)
            (tmp / "simulation.json").write_text(dumps(meta) + "\n")
            if out.is_dir():
                out.rmdir()  # empty, checked above
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return counts
