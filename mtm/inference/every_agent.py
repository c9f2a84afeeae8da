"""Every agent of a scene from one pass: the windows of one scene (same sequence and start frame, one per ego) are
predicted from as few passes as cover their egos, each pass giving every agent it keeps its own trajectory modes
(``model(b, every_agent=True)``: the paper's model, every agent's queries). Each window then gets its ego's
prediction moved from the pass's frame (the pass ego's) into its own, so scores and files are those of the
windows, as one ego-only pass per window gives them. A window that is its own pass keeps its pose prediction;
the others get trajectories only (the model queries pose for the ego alone)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..data import Batch
from ..model import MultiTransmotion


def every_agent_capable(model: Any) -> bool:
    """Whether ``model`` is one model (not an ensemble or a test-time mirror) querying every agent's future."""
    return isinstance(model, MultiTransmotion) and bool(model.cfg.neighbour_queries)


def covering_passes(b: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The windows of ``b`` to run (``bases``), and for each window the base pass predicting it and the agent slot
    it has there: a window is a base unless an earlier base of its scene keeps its ego. Needs ``meta["agent_ids"]``
    (None there: every window is its own pass)."""
    W = b.size
    ids = b.meta.get("agent_ids")
    base_of, slot_of = np.arange(W), np.zeros(W, np.int64)
    if ids is None:
        return np.arange(W), base_of, slot_of
    seq, start, ego = (np.asarray(b.meta[k]) for k in ("sequence", "start_frame", "ego"))
    covered: dict[tuple, tuple[int, int]] = {}  # (sequence, start, agent) -> (base window, slot)
    bases = []
    for w in range(W):
        key = (seq[w], int(start[w]), int(ego[w]))
        if key in covered:
            base_of[w], slot_of[w] = covered[key]
            continue
        bases.append(w)
        for slot, a in enumerate(ids[w]):
            if a >= 0:
                covered.setdefault((seq[w], int(start[w]), int(a)), (w, slot))
    return np.asarray(bases, np.int64), base_of, slot_of


def select(b: Batch, rows: np.ndarray) -> Batch:
    """The windows ``rows`` of ``b``."""
    r = torch.as_tensor(rows, dtype=torch.long)
    take = lambda t: t[r.to(t.device)]  # noqa: E731
    meta = {k: (np.asarray(v)[rows] if isinstance(v, (np.ndarray, list)) else v) for k, v in b.meta.items()}
    return dataclasses.replace(b.map(take), meta=meta)


def reframe(traj: Tensor, src_origin: Tensor, src_angle: Tensor, dst_origin: Tensor, dst_angle: Tensor) -> Tensor:
    """(N, Tp, K, 2) points from frames (origin, angle) ``src`` into frames ``dst`` (world -> frame: subtract the
    origin, turn by the angle)."""
    def turn(p: Tensor, a: Tensor) -> Tensor:
        c, s = torch.cos(a)[:, None, None], torch.sin(a)[:, None, None]
        return torch.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1)
    world = turn(traj, -src_angle) + src_origin[:, None, None, :]
    return turn(world - dst_origin[:, None, None, :], dst_angle)


def every_agent_outputs(model: Any, b: Batch, inputs: Any = None) -> tuple[dict[str, Tensor], int]:
    """What ``model(b)`` returns for every window of ``b`` (its ego's trajectory modes and scores in its own frame;
    pose where the window is its own pass), computed from the covering passes' every-agent predictions; and the
    number of passes' windows run."""
    bases, base_of, slot_of = covering_passes(b)
    if len(bases) == b.size:  # nothing shared: each window its own pass
        return model(b, inputs=inputs), b.size
    bb = select(b, bases)
    o = model(bb, inputs=inputs, every_agent=True)
    at = np.full(b.size, -1, np.int64)
    at[bases] = np.arange(len(bases))
    dev = o["traj"].device
    src = torch.as_tensor(at[base_of], device=dev)
    slot = torch.as_tensor(slot_of, device=dev)
    traj = reframe(o["agents_traj"][src, slot], bb.origin[src], bb.angle[src], b.origin.to(dev), b.angle.to(dev))
    own = torch.as_tensor(base_of == np.arange(b.size), device=dev)
    traj = torch.where(own[:, None, None, None], o["traj"][src], traj)  # a base's ego: the ego head's own numbers
    out = {"traj": traj, "scores": torch.where(own[:, None], o["scores"][src], o["agents_scores"][src, slot])}
    if "pose" in o:
        out["pose"] = o["pose"][src]
        out["pose_valid"] = o["pose_valid"][src] & own[:, None, None]
    return out, len(bases)
