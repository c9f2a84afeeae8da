"""Exact fps resampling of one agent's track.

The ratio between source and target rates is an exact fraction (see :func:`unihumotion.schema.exact_fps`), so a
target frame either falls exactly on a source sample (which is then copied bit for bit) or between two samples
(linear interpolation in time; angles through their unwrapped series). No value is interpolated across a gap of
more than ``max_gap`` missing source samples: those target frames are absent. Up- and down-sampling both work.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from .schema import get_schema
from .sequence import AgentTrack


def _wrap(angles: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (angles + np.pi) % (2 * np.pi) - np.pi


def resample_agent(
    track: AgentTrack, source_fps: Fraction, target_fps: Fraction, max_gap: int = 2, annotation_step: int = 1
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Resample ``track`` from ``source_fps`` to ``target_fps``.

    Returns ``(frames, data, present)``: target frame indices (int64, 0 = source sample 0), per modality the
    (n, size) float32 rows at those frames (NaN where absent) and the (n,) presence masks. A frame is kept when
    at least one modality is present on it. ``max_gap`` counts missing annotated samples, each
    ``annotation_step`` source frames apart (1 unless the source indexes video frames it annotates sparsely).
    """
    schema = get_schema()
    ratio = Fraction(source_fps) / Fraction(target_fps)  # source samples per target frame = a / b
    a, b = ratio.numerator, ratio.denominator
    f = track.frames
    if a == b == 1 and len(f) and f[-1] - f[0] == len(f) - 1 and all(m.all() for m in track.present.values()):
        # same rate, no gaps, every modality on every frame: the general path below would copy every row
        return f.copy(), {n: v.astype(np.float32, copy=True) for n, v in track.data.items()}, \
            {n: np.ones(len(f), dtype=bool) for n in track.data}
    per_mod: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, values in track.data.items():
        mask = track.present[name]
        src = track.frames[mask]
        if len(src) == 0:
            continue
        vals = values[mask].astype(np.float64)
        angle_idx = schema.modality(name).angle_indices
        if angle_idx and len(src) > 1:
            for i in angle_idx:
                col = vals[:, i]
                ok = np.isfinite(col)
                col[ok] = np.unwrap(col[ok])
        # target frames n with n * a / b inside [src[0], src[-1]]
        n0 = -((-int(src[0]) * b) // a)  # ceil(src0 * b / a)
        n1 = (int(src[-1]) * b) // a  # floor(srcN * b / a)
        n = np.arange(n0, n1 + 1, dtype=np.int64)
        num = n * a  # target position in source samples, times b
        pos = np.searchsorted(src * b, num, side="right") - 1  # last source sample at or before
        pos = np.clip(pos, 0, len(src) - 1)
        i0 = src[pos]
        exact = i0 * b == num
        nxt = np.minimum(pos + 1, len(src) - 1)
        i1 = src[nxt]
        between = ~exact & (nxt > pos) & (i1 - i0 <= (max_gap + 1) * annotation_step)
        keep = exact | between
        out = np.full((len(n), vals.shape[1]), np.nan, dtype=np.float64)
        out[exact] = vals[pos[exact]]
        if between.any():
            w = ((num[between] - i0[between] * b) / (b * (i1[between] - i0[between])))[:, None]
            v0, v1 = vals[pos[between]], vals[nxt[between]]
            out[between] = v0 + w * (v1 - v0)
        for i in angle_idx:
            out[:, i] = _wrap(out[:, i])
        # exact copies keep the source float32 bits; only interpolated rows are rounded
        out32 = out.astype(np.float32)
        out32[exact] = values[mask][pos[exact]]
        if keep.any():
            per_mod[name] = (n[keep], out32[keep])
    if not per_mod:
        return np.zeros(0, np.int64), {}, {}
    frames = np.unique(np.concatenate([f for f, _ in per_mod.values()]))
    data, present = {}, {}
    for name, (f, v) in per_mod.items():
        idx = np.searchsorted(frames, f)
        full = np.full((len(frames), v.shape[1]), np.nan, dtype=np.float32)
        full[idx] = v
        mask = np.zeros(len(frames), dtype=bool)
        mask[idx] = True
        data[name], present[name] = full, mask
    return frames, data, present
