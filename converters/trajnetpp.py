"""Trajnet++ ndjson (vita-epfl/trajnetplusplusdataset, trajnetplusplustools).

Raw layout: a folder of ``.ndjson`` files, or the official tree with ``train/``, ``val/``, ``test/`` folders
(any depth below them, e.g. ``train/real_data/``); the split comes from that folder, else ``--split``
(default train). One file is one sequence, named by its file stem; a gzipped ``<name>.ndjson.gz`` is read
decompressed and named ``<name>`` too.

Each line is a scene record ``{"scene": {"id", "p", "s", "e", "fps", "tag"}}`` or a track record
``{"track": {"f", "p", "x", "y"}}``. The sampling rate is the scenes' ``fps`` (2.5); the frame step is
``(e - s) / 20`` frame numbers (10 for ETH/UCY, 1 for L-CAS), so sample index = (f - first f) / step.

Transform: none. x, y are already metres on the ground plane (z up). Modalities: traj only.
Windows are built for every agent. The scene records themselves (primary pedestrian, 21 samples, Type I-IV tag
and interaction sub-tags) are kept as the dataset's benchmark scenes: ``SETTING.scenes.parquet`` for the
``trajnetpp`` setting, which ``mtm eval --scenes`` scores as Trajnet++ does (primary pedestrian only, per type).
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np

from unihumotion.errors import FormatError, UnihumotionError
from unihumotion.rawio import check_int, check_unique, numbered_lines, parse_json, raw_files, raw_stem
from unihumotion.schema import exact_fps, limits
from unihumotion.sequence import Sequence, SourceScene, tracks_from_points
from unihumotion.synthetic import walking_crowd

from .base import Converter, SequenceRef

SPLIT_FOLDERS = ("train", "val", "test")


def _split_of(path: Path, root: Path, default: str = "train") -> str:
    parts = path.relative_to(root).parts[:-1]
    for p in parts:
        if p in SPLIT_FOLDERS:
            return p
    return default


def _scene_ids(s: dict, path: Path, lineno: int) -> tuple[int, int]:
    sid, p = s.get("id"), s.get("p")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (sid, p)):
        raise FormatError("scene record needs integer id and p", path, lineno)
    big = limits().max_id
    return check_int(sid, path, lineno, "scene id", -big, big), check_int(p, path, lineno, "scene p", -big, big)


def _scene_tag(s: dict, path: Path, lineno: int) -> tuple[int, tuple[int, ...]]:
    """``tag`` is [main type, [sub types]] (trajnetplusplustools), a bare main type, or absent (0)."""
    tag, big = s.get("tag", 0), limits().max_id
    if isinstance(tag, int) and not isinstance(tag, bool):
        return check_int(tag, path, lineno, "scene tag", -big, big), ()
    if (isinstance(tag, list) and len(tag) == 2 and isinstance(tag[0], int) and isinstance(tag[1], list)
            and all(isinstance(v, int) and not isinstance(v, bool) for v in tag[1])):
        return (check_int(tag[0], path, lineno, "scene tag", -big, big),
                tuple(check_int(v, path, lineno, "scene sub tag", -big, big) for v in tag[1]))
    raise FormatError(f"scene tag must be [type, [sub types]] or an integer, got {tag!r}", path, lineno)


def _float(v: int | float) -> float:
    """A JSON number as a float (an integer too large for a float becomes inf, refused by the limit check)."""
    try:
        return float(v)
    except OverflowError:
        return float("inf")


class TrajnetppConverter(Converter):
    name = "trajnetpp"
    title = "Trajnet++"
    source_fps = "2.5 (the scene records' fps)"
    source_unit = "m"
    raw_layout = """\
RAW/
├── biwi_hotel.ndjson            # a flat folder of ndjson files: split from --split (default train)
├── crowds_zara01.ndjson.gz      # any file may be gzipped (read decompressed)
└── ...
or the official tree:
RAW/
├── train/real_data/biwi_hotel.ndjson
├── train/synth_data/orca_synth.ndjson
├── val/...
└── test/..."""

    def sequences(self) -> list[SequenceRef]:
        files = [self.raw] if self.raw.is_file() else raw_files(self.raw, "*.ndjson", recursive=True)  # and .gz
        root = self.raw.parent if self.raw.is_file() else self.raw
        refs = [SequenceRef(_split_of(f, root), raw_stem(f), str(f)) for f in files]
        if not refs:
            raise FormatError("no .ndjson files found", self.raw)
        check_unique((f"{r.split}/{r.name}" for r in refs), self.raw, sources=(r.path for r in refs))
        return refs

    def read(self, ref: SequenceRef) -> Sequence:
        path = Path(ref.path)
        rows: list[tuple[int, int, float, float, int]] = []
        scene_recs: list[tuple[int, int, int, int, int, tuple[int, ...], int]] = []  # id, p, s, e, tag, subs, line
        fps_seen: set[float] = set()
        steps: set[int] = set()
        lim = limits()
        for lineno, line in numbered_lines(path):
            if not line.strip():
                continue
            rec = parse_json(line, path, lineno)
            if not isinstance(rec, dict):
                raise FormatError("expected a scene or track record", path, lineno)
            if "track" in rec:
                t = rec["track"]
                try:
                    f, p, x, y = t["f"], t["p"], t["x"], t["y"]
                except (KeyError, TypeError):
                    raise FormatError("track record needs f, p, x, y", path, lineno) from None
                if not all(isinstance(v, int) and not isinstance(v, bool) for v in (f, p)):
                    raise FormatError("track f and p must be integers", path, lineno)
                f = check_int(f, path, lineno, "track f", 0, lim.max_frame)
                p = check_int(p, path, lineno, "track p", -lim.max_id, lim.max_id)
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y)):
                    raise FormatError("track x and y must be numbers", path, lineno)
                x, y = _float(x), _float(y)
                if not (abs(x) <= lim.max_abs_metres and abs(y) <= lim.max_abs_metres):
                    raise FormatError(f"track x or y is not finite or beyond +-{lim.max_abs_metres:g} m (the "
                                      "schema's limit)", path, lineno)
                rows.append((p, f, x, y, lineno))
            elif "scene" in rec:
                s = rec["scene"]
                try:
                    start, end, fps = s["s"], s["e"], s["fps"]
                    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (start, end, fps)):
                        raise TypeError
                except (KeyError, TypeError):
                    raise FormatError("scene record needs numeric s, e, fps", path, lineno) from None
                start = check_int(start, path, lineno, "scene s", 0, lim.max_frame)
                end = check_int(end, path, lineno, "scene e", 0, lim.max_frame)
                fps = _float(fps)
                if not lim.min_source_fps <= fps <= lim.max_source_fps:
                    raise FormatError(f"scene fps must be positive, within {lim.min_source_fps:g}.."
                                      f"{lim.max_source_fps:g} (the schema's limit), got {fps:g}", path, lineno)
                fps_seen.add(fps)
                if (end - start) % 20 == 0 and end > start:
                    steps.add(int((end - start) // 20))
                scene_recs.append((*_scene_ids(s, path, lineno), int(start), int(end), *_scene_tag(s, path, lineno),
                                   lineno))
            else:
                raise FormatError("expected a scene or track record", path, lineno)
        if not rows:
            raise FormatError("no track records", path)
        if len(fps_seen) > 1:
            raise FormatError(f"inconsistent scene fps {sorted(fps_seen)}", path)
        try:
            source_fps = exact_fps(fps_seen.pop(), "scene fps") if fps_seen else Fraction(5, 2)
        except UnihumotionError as err:
            raise FormatError(err.message, path) from None
        arr = np.array([(p, f) for p, f, _, _, _ in rows], dtype=np.int64)
        frames = np.unique(arr[:, 1])
        if len(steps) > 1:
            raise FormatError(f"inconsistent frame steps {sorted(steps)} in scene records", path)
        step = steps.pop() if steps else (int(np.gcd.reduce(np.diff(frames))) if len(frames) > 1 else 1)
        f0 = int(frames.min())
        off = (arr[:, 1] - f0) % step
        if off.any():
            bad = rows[int(np.flatnonzero(off)[0])]
            raise FormatError(f"frame {bad[1]} is not on the {step}-frame grid starting at {f0}", path, bad[4])
        agents = tracks_from_points(arr[:, 0], (arr[:, 1] - f0) // step, [(x, y) for _, _, x, y, _ in rows],
                                    "pedestrian", str(path), np.array([r[4] for r in rows]))
        scenes = []
        for sid, p, start, end, tag, subs, lineno in scene_recs:
            if (start - f0) % step or (end - start) % step or end <= start:
                raise FormatError(f"scene {sid} (s={start}, e={end}) is not on the {step}-frame grid starting at {f0}",
                                  path, lineno)
            scenes.append(SourceScene(sid, p, (start - f0) // step, (end - start) // step + 1, tag, subs))
        return Sequence(self.name, ref.split, ref.name, source_fps, agents, meta={"frame_step": step}, scenes=scenes)

    @classmethod
    def synthesize(cls, raw: Path, *, seed: int = 0, size: int = 1, frames: int = 600, agents: int = 24) -> None:
        """``size`` files of ``frames`` samples at 2.5 fps (frame step 10), official record layout."""
        raw.mkdir(parents=True, exist_ok=True)
        for i in range(size):
            tracks = walking_crowd(seed * 1000 + i, frames, 2.5, num_agents=agents)
            lines, scene_id = [], 0
            for tr in tracks:
                for s in range(0, len(tr.frames) - 20, 2):
                    lines.append({"scene": {"id": scene_id, "p": tr.agent, "s": int(tr.frames[s]) * 10,
                                            "e": int(tr.frames[s + 20]) * 10, "fps": 2.5,
                                            "tag": [1 + scene_id % 4, [] if scene_id % 4 != 2 else [1]]}})
                    scene_id += 1
            recs = sorted((int(f), tr.agent, x, y) for tr in tracks for f, (x, y) in zip(tr.frames, tr.xy))
            lines += [{"track": {"f": f * 10, "p": p, "x": round(float(x), 2), "y": round(float(y), 2)}}
                      for f, p, x, y in recs]
            (raw / f"synth_crowd_{i:04d}.ndjson").write_text("".join(json.dumps(r) + "\n" for r in lines))


