"""Windows: every (ego, start frame) where the ego's trajectory is present on all observed and predicted frames."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pyarrow as pa

from .schema import FrameSetting, get_schema
from .sequence import SourceScene
from .tables import RowLookup


def window_table(tracks: pa.Table, setting: FrameSetting, track_fps: Fraction, stride: int = 1) -> pa.Table:
    """Windows of ``setting`` over track rows (needs columns dataset, split, sequence, agent, frame, traj).

    Window frames are ``start_frame + i * step`` (track frames) for i < obs_frames + pred_frames, with
    ``step = track_fps / setting.fps`` (refused unless whole). ``stride`` keeps start frames divisible by it.
    """
    schema = get_schema()
    out_schema = schema.window_arrow_schema()
    step = setting.step_at(track_fps)
    length = setting.obs_frames + setting.pred_frames
    span = (length - 1) * step
    if tracks.num_rows == 0:
        return out_schema.empty_table()
    seq = tracks.column("sequence").to_numpy(zero_copy_only=False)
    agent = tracks.column("agent").to_numpy()
    frame = tracks.column("frame").to_numpy()
    traj = tracks.column("traj")
    has = (traj.is_valid() if isinstance(traj, pa.Array) else pa.chunked_array(traj).is_valid())
    has = np.asarray(has.to_numpy(zero_copy_only=False), dtype=bool)
    dataset = tracks.column("dataset")[0].as_py()
    split = tracks.column("split")[0].as_py()
    # group rows by (sequence, agent): rows are sorted, so boundaries are where either changes
    change = np.flatnonzero((seq[1:] != seq[:-1]) | (agent[1:] != agent[:-1])) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(seq)]])
    out_seq, out_ego, out_start = [], [], []
    for s, e in zip(starts, ends):
        f, ok = frame[s:e][has[s:e]], None
        if len(f) == 0 or f[-1] - f[0] < span:
            continue
        f0 = int(f[0])
        dense = np.zeros(int(f[-1]) - f0 + 1, dtype=bool)
        dense[f - f0] = True
        # count present frames at stride `step` in every window via a cumulative sum per residue class
        for r in range(step):
            lane = dense[r::step]
            if len(lane) < length:
                continue
            c = np.concatenate([[0], np.cumsum(lane, dtype=np.int64)])
            full = np.flatnonzero(c[length:] - c[:-length] == length)
            if len(full) == 0:
                continue
            start = f0 + r + full * step
            ok = start[start % stride == 0]
            if len(ok):
                out_start.append(ok)
                out_ego.append(np.full(len(ok), agent[s], dtype=np.int64))
                out_seq.append(np.full(len(ok), s, dtype=np.int64))
    if not out_start:
        return out_schema.empty_table()
    start = np.concatenate(out_start)
    ego = np.concatenate(out_ego)
    seq_idx = np.concatenate(out_seq)
    order = np.lexsort((start, ego, seq_idx))
    return pa.Table.from_arrays(
        _window_columns(dataset, split, seq[seq_idx[order]].tolist(), ego[order], start[order], setting),
        schema=out_schema)


def _window_columns(dataset: str, split: str, sequences: list[str], ego: np.ndarray, start: np.ndarray,
                    setting: FrameSetting) -> list[pa.Array]:
    """The schema's window columns, in order, for windows (sequences[i], ego[i], start[i]) of one setting."""
    n = len(ego)
    return [
        pa.array([dataset] * n, pa.string()),
        pa.array([split] * n, pa.string()),
        pa.array(sequences, pa.string()),
        pa.array(ego, pa.int64()),
        pa.array(start, pa.int64()),
        pa.array(np.full(n, setting.obs_frames, dtype=np.int64)),
        pa.array(np.full(n, setting.pred_frames, dtype=np.int64)),
        pa.array(np.full(n, float(setting.fps))),
    ]


def ego_on_every_frame(lookup: RowLookup, sequence: np.ndarray, ego: np.ndarray, start: np.ndarray, length: int,
                       step: int) -> np.ndarray:
    """Whether each window's ego has a trajectory row (in ``lookup``) on all ``length`` frames ``start + i * step``."""
    ok = np.ones(len(ego), dtype=bool)
    for i in range(length):
        ok &= lookup.contains(sequence, ego, start + i * step)
    return ok


def scene_table(scenes: list[SourceScene], sequence: str, tracks: pa.Table, setting: FrameSetting,
                track_fps: Fraction, source_fps: Fraction) -> tuple[pa.Table, int]:
    """The source's own benchmark scenes as windows of ``setting`` (window columns + scene columns).

    A scene fits the setting when it was sampled at the setting's fps and spans obs + pred samples; other
    settings get no scenes. Returns the table and how many fitting scenes were dropped because the ego's
    trajectory is missing on some frame (e.g. cut by ``--max-gap``).
    """
    schema = get_schema()
    out_schema = schema.scene_arrow_schema()
    length = setting.obs_frames + setting.pred_frames
    fit = [s for s in scenes if s.length == length] if Fraction(setting.fps) == Fraction(source_fps) else []
    if not fit or tracks.num_rows == 0:
        return out_schema.empty_table(), 0
    step = setting.step_at(track_fps)
    ego = np.array([s.ego for s in fit], dtype=np.int64)
    start = np.array([s.start for s in fit], dtype=np.int64) * step
    has = np.asarray(tracks.column("traj").is_valid().to_numpy(zero_copy_only=False), dtype=bool)
    lookup = RowLookup(tracks.column("sequence").to_numpy(zero_copy_only=False), tracks.column("agent").to_numpy(),
                       tracks.column("frame").to_numpy(), has)
    ok = ego_on_every_frame(lookup, np.full(len(fit), sequence, dtype=object), ego, start, length, step)
    kept = [s for s, k in zip(fit, ok) if k]
    dataset, split = tracks.column("dataset")[0].as_py(), tracks.column("split")[0].as_py()
    columns = _window_columns(dataset, split, [sequence] * len(kept), ego[ok], start[ok], setting) + [
        pa.array([s.scene_id for s in kept], pa.int64()),
        pa.array([s.tag for s in kept], pa.int64()),
        pa.array([list(s.sub_tags) for s in kept], out_schema.field("sub_tags").type),
    ]
    return pa.Table.from_arrays(columns, schema=out_schema), int((~ok).sum())
