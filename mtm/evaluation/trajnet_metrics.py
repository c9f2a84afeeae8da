"""Trajnet++'s interaction metrics on benchmark scenes: Col-I, Col-II, and results per interaction sub-category.

Definitions (the benchmark's, trajnetplusplustools ``metrics.collision`` and its evaluator; Kothari et al., "Human
Trajectory Forecasting in Crowds: A Deep Learning Perspective", T-ITS 2021, section on evaluation):

- two people collide when their paths come within ``2 x PERSON_RADIUS`` = 0.2 m of each other (radius 0.1 m);
- the paths are compared on the predicted frames they share: on every segment between two consecutive shared
  frames, at ``INTER_PARTS + 1`` equally spaced points of each path (linear interpolation between the frames, the
  same fraction of the segment on both), so a crossing between two frames counts;
- **Col-I**: the share of scenes (percent) where the primary pedestrian's prediction (the best-scored mode, the
  submission's prediction 0) collides with some neighbour's ground truth;
- **Col-II**: the same with the neighbours' predictions instead of their ground truth (here: the model's prediction
  for each neighbour as the ego of the window that starts on the same frame, where it has one);
- the scene tag is ``[type, [sub types]]``; the sub types of type III (interacting) are 1 leader-follower,
  2 collision avoidance, 3 group, 4 others, and a scene counts in each sub type it has.

Top-k ADE/FDE (k = 3, the mode of min ADE among the 3 best-scored and the FDE of that same mode) are computed by
:class:`mtm.evaluation.metrics.MetricAccumulator` (``top3_ade``, ``top3_fde``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

PERSON_RADIUS = 0.1  # metres: two people collide within 2 x this
INTER_PARTS = 2  # each segment between two frames is checked at this many equal parts (3 points)
SUB_TAGS = {1: "leader_follower", 2: "collision_avoidance", 3: "group", 4: "others"}


def collisions(primary: np.ndarray, others: np.ndarray, valid: np.ndarray, radius: float = PERSON_RADIUS,
               parts: int = INTER_PARTS) -> np.ndarray:
    """Whether each of N other paths collides with the primary's, per scene: ``primary`` (B, T, 2) on every
    frame, ``others`` (B, N, T, 2) with ``valid`` (B, N, T) where each is present; returns (B, N) bool.

    Only the frames where the other is present are compared (the shared frames); the segments between two
    consecutive shared frames are sampled at ``parts + 1`` equally spaced points of each path, and a distance of
    at most ``2 * radius`` at one of them is a collision. A path with fewer than two shared frames never collides.
    """
    primary, others = np.asarray(primary, np.float64), np.asarray(others, np.float64)
    valid = np.asarray(valid, bool)
    B, N, T = valid.shape
    if N == 0 or T < 2:
        return np.zeros((B, N), dtype=bool)
    order = np.argsort(~valid, axis=2, kind="stable")[..., None]  # shared frames first, in time order
    p = np.take_along_axis(np.broadcast_to(primary[:, None], (B, N, T, 2)), order, axis=2)
    q = np.take_along_axis(np.nan_to_num(others), order, axis=2)
    segment = np.arange(T - 1) < (valid.sum(2) - 1)[..., None]  # (B, N, T - 1): both ends are shared frames
    t = np.linspace(0.0, 1.0, parts + 1)[:, None]  # (P, 1)
    p0, p1, q0, q1 = p[:, :, :-1, None], p[:, :, 1:, None], q[:, :, :-1, None], q[:, :, 1:, None]
    gap = (p0 + t * (p1 - p0)) - (q0 + t * (q1 - q0))  # (B, N, T - 1, P, 2)
    near = (np.linalg.norm(gap, axis=-1) <= 2 * radius).any(-1)
    return (near & segment).any(-1)


def scene_collides(primary: np.ndarray, others: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B,) bool: the primary collides with at least one of the others (see :func:`collisions`)."""
    return collisions(primary, others, valid).any(1)


def percent(flags: np.ndarray) -> float | None:
    """The share of True (percent), None for none."""
    flags = np.asarray(flags, bool)
    return float(100.0 * flags.mean()) if flags.size else None


def interaction_results(values: dict[str, np.ndarray], sub_tags: Sequence[Sequence[int]]) -> dict[str, Any]:
    """Per interaction sub-category (:data:`SUB_TAGS`; a scene counts in each sub tag it has): the mean of each
    per-scene value (``col1``/``col2`` flags as percent, NaN values skipped) and the number of scenes."""
    out: dict[str, Any] = {}
    for tag, name in SUB_TAGS.items():
        pick = np.array([tag in tags for tags in sub_tags], dtype=bool)
        if not pick.any():
            continue
        entry: dict[str, Any] = {"samples": int(pick.sum())}
        for key, v in values.items():
            v = np.asarray(v)[pick]
            if key in ("col1", "col2"):
                v = v[v >= 0]  # -1: not scored (no neighbour prediction for Col-II)
                entry[key] = percent(v > 0) if v.size else None
            else:
                v = v[np.isfinite(v)]
                entry[key] = float(v.mean()) if v.size else None
        out[f"{tag} {name}"] = entry
    return out


class SceneInteractions:
    """Col-I, Col-II and the per sub-category results of one source of benchmark scenes, gathered batch by batch
    beside :class:`mtm.evaluation.metrics.MetricAccumulator` (:func:`mtm.evaluation.evaluate.evaluate_source` with ``--scenes``)."""

    def __init__(self, src: Any):
        from unihumotion.export import scene_sub_tags

        self.src = src
        index = src.windows.index
        self.sub_tags = [scene_sub_tags(v) for v in index.column("sub_tags").to_pylist()]
        self.tags = index.column("tag").to_numpy()
        self.col1: list[np.ndarray] = []
        self.rows: list[int] = []  # scene positions in the order scored
        self.pending: list[tuple[str, int, np.ndarray, np.ndarray]] = []  # sequence, start, neighbour ids, prediction

    def add(self, b: Any, idx: np.ndarray, out: dict) -> None:
        """One batch of scenes: the model's output ``out`` for the batch ``b`` of the scenes at ``idx``."""
        import torch

        from ..inference.predict import to_world

        with torch.no_grad():
            best = out["scores"].argmax(1)
            world = to_world(b, out["traj"])  # (B, Tp, K, 2)
            pred = world[torch.arange(len(best)), :, best].cpu().numpy().astype(np.float64)  # (B, Tp, 2)
        rb = self.src.windows.batch(idx, modalities=("traj",))
        obs = rb.obs_frames
        gt = rb.data["traj"][:, 1:, obs:]
        ok = rb.present["traj"][:, 1:, obs:]
        self.col1.append(scene_collides(pred, gt, ok))
        self.rows.extend(np.asarray(idx).tolist())
        for w in range(len(idx)):
            ids = rb.agent_ids[w, 1:]
            self.pending.append((str(rb.sequence[w]), int(rb.start_frame[w]), ids[ids >= 0], pred[w]))

    def _neighbour_predictions(self, model: Any, cfg: Any, batch_size: int, inputs: Any
                               ) -> dict[tuple[str, int, int], np.ndarray] | None:
        """The model's best-scored world prediction for every neighbour that is the ego of a window starting on
        its scene's first frame (the source's window set of the same frame setting); None without one."""
        import torch

        from ..data import Source, batches
        from ..inference.predict import to_world

        windows = getattr(self.src, "neighbour_windows", None)
        if windows is None:
            return None
        idx = windows.index
        at = {k: i for i, k in enumerate(zip(idx.column("sequence").to_pylist(), idx.column("ego").to_pylist(),
                                             idx.column("start_frame").to_pylist()))}
        want = sorted({at[(q, int(a), s)] for q, s, ids, _ in self.pending for a in ids if (q, int(a), s) in at})
        keys = {v: k for k, v in at.items()}
        got: dict[tuple[str, int, int], np.ndarray] = {}
        src = Source(self.src.dataset, self.src.split, self.src.setting, windows)
        for pos, b in batches(src, cfg, batch_size, indices=np.asarray(want, dtype=np.int64)):
            with torch.no_grad():
                o = model(b, inputs=inputs)
                best = o["scores"].argmax(1)
                pred = to_world(b, o["traj"])[torch.arange(len(best)), :, best].cpu().numpy()
            for p, path in zip(pos.tolist(), pred.astype(np.float64)):
                q, a, s = keys[p]
                got[(q, a, s)] = path
        return got

    def result(self, acc: Any, model: Any, cfg: Any, batch_size: int = 64, inputs: Any = None) -> dict[str, Any]:
        """``col1``, ``col2`` (percent of scenes), ``col2_scenes`` (scenes with a neighbour prediction, or none to
        collide with), per tag ``col1``/``col2`` and ``by_interaction`` (per sub-category of the scene tags)."""
        if not self.rows:
            return {}
        col1 = np.concatenate(self.col1)
        preds = self._neighbour_predictions(model, cfg, batch_size, inputs)
        col2 = np.full(len(self.rows), -1, dtype=np.int64)  # -1: not scored (neighbours, none of them predicted)
        if preds is not None:
            for i, (q, s, ids, path) in enumerate(self.pending):
                others = [preds[(q, int(a), s)] for a in ids if (q, int(a), s) in preds]
                if others:
                    o = np.stack(others)[None]
                    col2[i] = int(scene_collides(path[None], o, np.ones(o.shape[:3], dtype=bool))[0])
                elif not len(ids):
                    col2[i] = 0  # nobody to collide with
        scored = col2 >= 0
        res: dict[str, Any] = {"col1": percent(col1), "col2": percent(col2[scored] > 0) if preds is not None else None,
                               "col2_scenes": int(scored.sum()) if preds is not None else 0,
                               "collision_threshold_m": 2 * PERSON_RADIUS}
        rows = np.asarray(self.rows)
        tags = self.tags[rows]
        per: dict[str, np.ndarray] = {"col1": col1.astype(np.int64), "col2": col2}
        for key in ("ade", "fde", "min_ade", "min_fde") + (("top3_ade", "top3_fde") if acc.k > 1 else ()):
            v = np.asarray(acc.vals.get(key, []), float)
            if len(v) == len(rows):  # one value per scene (every scene has its primary's future)
                per[key] = v
        res["by_interaction"] = interaction_results(per, [self.sub_tags[r] for r in rows])
        res["by_tag_collisions"] = {str(t): {"col1": percent(col1[tags == t]),
                                             "col2": percent(col2[(tags == t) & scored] > 0) if preds is not None
                                             else None} for t in np.unique(tags)}
        return res
