"""Evaluation metrics on the ego: ADE/FDE of the best-scored mode, minADE/minFDE over K (FDE chosen independently,
as LED), ADE/FDE of the mean of the modes, per-horizon values, and MPJPE (mm) at given milliseconds.

MPJPE comes in two frames. ``mpjpe``/``mpjpe_ms`` is the pose-forecasting protocol's local error on the datasets
that have one (:data:`POSE_PROTOCOLS`: Human3.6M, AMASS, 3DPW, as History Repeats Itself scores them): the global
translation is removed (prediction and truth each taken relative to their own pelvis, frame by frame) and only the
protocol's joints are scored. ``mpjpe_world``/``mpjpe_world_ms`` is the error of the joints where they are, which
counts the body's own travel (on other datasets the two are the same). Global rotation cannot be removed from
positions alone: convert with ``--local`` (h36m expmap, amass), which zeroes it as the protocol does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

LED_UNITS = (1 / 0.3048) * (28 / 94)  # metres -> LED's "metres" (feet x 28/94), NBA protocol
DEFAULT_MPJPE_MS = (160, 400, 720, 1000)
# min_fde picks its mode independently (LED); fde_of_min_ade is the FDE of the min-ADE mode (Trajnet++ Top-k);
# mean_ade / mean_fde score the mean of the K modes as one deterministic prediction (for K = 1, ade and fde)
TRAJ_KEYS = ("ade", "fde", "min_ade", "min_fde", "fde_of_min_ade", "mean_ade", "mean_fde")
POSE_KEYS = ("mpjpe", "mpjpe_world")  # each also per horizon, as <key>_ms
TOP_K = 3  # Trajnet++'s multimodal Top-k: the min-ADE mode among the 3 best-scored, and that mode's FDE
TOP_KEYS = (f"top{TOP_K}_ade", f"top{TOP_K}_fde")  # in results with K > 1


@dataclass(frozen=True)
class PoseProtocol:
    """A pose-forecasting protocol: the source skeleton's joints it scores, and its horizons."""

    convention: str  # the schema convention the joint ids refer to
    source_joints: tuple[int, ...]
    mpjpe_ms: tuple[int, ...]
    description: str

    def unified_joints(self) -> list[int]:
        """Unified joint ids carrying the protocol's joints (through the schema's joint map), ascending."""
        from unihumotion.schema import get_schema

        to_unified = get_schema().conventions[self.convention].to_unified
        return [u for u, src in enumerate(to_unified) if src is not None and src in self.source_joints]


# HRI (History Repeats Itself, wei-mao-2019/HisRepItself): Human3.6M scores 22 of the 32 joints (it drops
# [0, 1, 6, 11, 16, 20, 23, 24, 28, 31]: pelvis, hips and spine base are fixed once the global motion is removed,
# the others duplicate a joint); AMASS and 3DPW score SMPL joints 4..21 (no pelvis, hips or spine1).
H36M_HRI_JOINTS = (2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 15, 17, 18, 19, 21, 22, 25, 26, 27, 29, 30)
H36M_MPJPE_MS = (80, 160, 320, 400, 560, 720, 880, 1000)
POSE_PROTOCOLS: dict[str, PoseProtocol] = {
    "h36m": PoseProtocol("h36m", H36M_HRI_JOINTS, H36M_MPJPE_MS,
                         "HRI Human3.6M: 22 joints, root-relative, 80-1000 ms"),
    "amass": PoseProtocol("smplh", tuple(range(4, 22)), DEFAULT_MPJPE_MS,
                          "HRI AMASS: SMPL joints 4-21 (18), root-relative"),
    "3dpw": PoseProtocol("smpl", tuple(range(4, 22)), DEFAULT_MPJPE_MS,
                         "HRI 3DPW: SMPL joints 4-21 (18), root-relative"),
}
ROOT_JOINT = 0  # unified pelvis


def _nanmean(v: list[float]) -> float | None:
    a = np.asarray(v, float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


class MetricAccumulator:
    """Per-sample metrics, averaged in :meth:`result`.

    Pose: ``pose_root`` (a unified joint id) makes ``mpjpe`` the local error (prediction and truth relative to their
    own root joint, every frame) over ``pose_joints`` (None: every valid joint); without it ``mpjpe`` is the world
    error. ``world_pose``: the pose tensors are world positions up to one rigid motion shared by prediction and truth
    (the displacement representation), so ``mpjpe_world`` is reported too.
    """

    def __init__(self, fps: float, pred_frames: int, pose_pred_frames: int = 0,
                 horizons_s: Sequence[float] | None = None, mpjpe_ms: Sequence[int] = DEFAULT_MPJPE_MS,
                 scale: float = 1.0, pose_joints: Sequence[int] | None = None, pose_root: int | None = None,
                 world_pose: bool = True):
        self.fps, self.Tp, self.Tpp, self.scale = fps, pred_frames, pose_pred_frames, scale
        self.pose_joints = None if pose_joints is None else list(pose_joints)
        self.pose_root, self.world_pose = pose_root, world_pose
        if horizons_s is None:
            horizons_s = [float(h) for h in range(1, int(pred_frames / fps + 1e-9) + 1)]
        self.horizons = {h: round(h * fps) for h in horizons_s if 1 <= round(h * fps) <= pred_frames}
        self.ms = {int(ms): round(ms / 1000 * fps) - 1 for ms in mpjpe_ms}
        self.ms = {ms: f for ms, f in self.ms.items() if 0 <= f < pose_pred_frames}
        self.vals: dict[str, list[float]] = {}
        self.groups: list = []  # per sample, when update() is given groups (e.g. Trajnet++ scene types)
        self.pose_groups: list = []  # per pose sample, the same groups (e.g. Human3.6M actions)
        self.k = 0

    def _add(self, key: str, v: Tensor) -> None:
        self.vals.setdefault(key, []).extend(v.detach().double().cpu().tolist())

    @torch.no_grad()
    def update(self, traj: Tensor, scores: Tensor, y: Tensor, ok: Tensor, pose: Tensor | None = None,
               y_pose: Tensor | None = None, pose_ok: Tensor | None = None, groups: np.ndarray | None = None) -> None:
        """traj (B,Tp,K,2), scores (B,K), y (B,Tp,2), ok (B,Tp); pose (B,Tpp,J,3) with y_pose, pose_ok (B,Tpp,J);
        groups (B,) integer labels to also report trajectory metrics per group."""
        self.k = traj.shape[2]
        # the K modes, then their mean as one more trajectory, scored alike
        paths = torch.cat([traj, traj.mean(2, keepdim=True)], 2)  # (B, Tp, K + 1, 2)
        err = torch.linalg.vector_norm(paths - y[:, :, None], dim=-1).double() * self.scale  # (B, Tp, K + 1)
        has = ok.any(1)
        if groups is not None:
            self.groups.extend(np.asarray(groups)[has.cpu().numpy()].tolist())
        err, okk, sc = err[has], ok[has], scores[has]
        best = sc.argmax(1)
        nan = torch.tensor(float("nan"), dtype=err.dtype)
        self._add("samples", torch.ones(err.shape[0]))
        for name, n in [("", self.Tp)] + [(f"{h:g}", n) for h, n in self.horizons.items()]:
            e, o = err[:, :n], okk[:, :n, None].double()
            ade_all = (e * o).sum(1) / o.sum(1)  # (B, K + 1), NaN if no valid frame in the horizon
            last_all = torch.where(okk[:, n - 1, None], e[:, n - 1], nan)  # (B, K + 1)
            ade_k, last = ade_all[:, :-1], last_all[:, :-1]  # (B, K): the modes
            pre = f"{name}/" if name else ""
            self._add(pre + "mean_ade", ade_all[:, -1])
            self._add(pre + "mean_fde", last_all[:, -1])
            self._add(pre + "ade", ade_k.gather(1, best[:, None])[:, 0])
            self._add(pre + "fde", last.gather(1, best[:, None])[:, 0])
            self._add(pre + "min_ade", ade_k.min(1).values)
            self._add(pre + "min_fde", last.min(1).values)
            self._add(pre + "fde_of_min_ade", last.gather(1, ade_k.nan_to_num(float("inf")).argmin(1)[:, None])[:, 0])
            if not name:  # Top-k over the whole horizon: the k best-scored modes, in the order submissions number them
                top = torch.sort(sc, dim=1, descending=True, stable=True).indices[:, :TOP_K]
                a, f = ade_k.gather(1, top), last.gather(1, top)
                pick = a.nan_to_num(float("inf")).argmin(1)[:, None]
                self._add(TOP_KEYS[0], a.gather(1, pick)[:, 0])
                self._add(TOP_KEYS[1], f.gather(1, pick)[:, 0])
        if pose is not None and y_pose is not None and pose_ok is not None and pose.shape[1] > 0:
            if groups is not None:
                self.pose_groups.extend(np.asarray(groups).tolist())
            e = (pose - y_pose).double()  # (B, Tpp, J, 3)
            if self.world_pose:
                self._add_pose("mpjpe_world", e, pose_ok)
            if self.pose_root is None:
                self._add_pose("mpjpe", e, pose_ok)
            else:
                r = self.pose_root
                e_loc, ok_loc = e - e[:, :, r:r + 1], pose_ok & pose_ok[:, :, r:r + 1]
                if self.pose_joints is not None:
                    e_loc, ok_loc = e_loc[:, :, self.pose_joints], ok_loc[:, :, self.pose_joints]
                self._add_pose("mpjpe", e_loc, ok_loc)

    def _add_pose(self, key: str, e: Tensor, ok: Tensor) -> None:
        """Mean per-joint L2 (mm) of error vectors e (B, Tpp, J, 3) over the valid joints ok (B, Tpp, J)."""
        pe = torch.linalg.vector_norm(e, dim=-1) * 1000.0
        o = ok.double()
        per_frame = (pe * o).sum(2) / o.sum(2)  # (B, Tpp), NaN where no valid joint
        self._add(key, (pe * o).sum((1, 2)) / o.sum((1, 2)))
        for ms, f in self.ms.items():
            self._add(f"{key}/{ms}", per_frame[:, f])

    def _pose_result(self, select: np.ndarray | None = None) -> dict:
        out: dict = {}
        for key in POSE_KEYS:
            vals = np.asarray(self.vals.get(key, []), float)
            if select is not None and vals.size:
                vals = vals[select]
            mean = _nanmean(vals.tolist())
            if mean is None:
                continue
            out[key] = mean
            per = {}
            for ms in self.ms:
                v = np.asarray(self.vals.get(f"{key}/{ms}", []), float)
                per[str(ms)] = _nanmean((v[select] if select is not None else v).tolist())
            out[f"{key}_ms"] = per
        return out

    def result(self) -> dict:
        r: dict = {"samples": int(len(self.vals.get("samples", []))), "k": self.k}
        for key in TRAJ_KEYS:
            r[key] = _nanmean(self.vals.get(key, []))
        if self.k > 1:
            r.update({key: _nanmean(self.vals.get(key, [])) for key in TOP_KEYS})
        r["per_horizon"] = {f"{h:g}": {key: _nanmean(self.vals.get(f"{h:g}/{key}", []))
                                       for key in TRAJ_KEYS} for h in self.horizons}
        if self.groups:
            g = np.asarray(self.groups)
            r["by_group"] = {str(v): {"samples": int((g == v).sum())} | {
                key: _nanmean(np.asarray(self.vals.get(key, []))[g == v].tolist())
                for key in TRAJ_KEYS} for v in np.unique(g)}
        r.update(self._pose_result())
        if self.pose_groups and len(self.pose_groups) == len(self.vals.get("mpjpe", [])):
            pg = np.asarray(self.pose_groups)
            by = r.setdefault("by_group", {})
            for v in np.unique(pg):
                by.setdefault(str(v), {"samples": int((pg == v).sum())}).update(self._pose_result(pg == v))
            # the protocol's average: over groups (e.g. actions) of each group's mean, not over windows
            mean: dict = {}
            for key in POSE_KEYS:
                per = [b[f"{key}_ms"] for b in by.values() if f"{key}_ms" in b]
                if per:
                    mean[f"{key}_ms"] = {str(ms): _nanmean([p[str(ms)] for p in per if p[str(ms)] is not None])
                                         for ms in self.ms}
                    mean[key] = _nanmean([b[key] for b in by.values() if b.get(key) is not None])
            r["group_mean"] = mean | {"groups": len(by)}
        return r


def cluster_bootstrap(diff: np.ndarray, cluster: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % interval of the mean of ``diff`` when whole clusters (e.g. agents, whose stride-1 windows overlap and
    are not independent) are resampled with replacement."""
    _, inverse = np.unique(np.asarray(cluster), return_inverse=True)
    sums = np.bincount(inverse, weights=diff)
    counts = np.bincount(inverse)
    pick = np.random.default_rng(seed).integers(0, len(sums), size=(n, len(sums)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def paired_comparison(model: MetricAccumulator, baseline: MetricAccumulator, cluster: np.ndarray) -> dict:
    """Model minus baseline on the same samples, for ADE and FDE (best-scored mode): the mean difference, its 95 %
    interval over clusters, and the share of samples where the model is closer (negative differences are better)."""
    out: dict = {"clusters": int(len(np.unique(cluster)))}
    for key in ("ade", "fde"):
        a, b = np.asarray(model.vals.get(key, []), float), np.asarray(baseline.vals.get(key, []), float)
        ok = np.isfinite(a) & np.isfinite(b)
        d = a[ok] - b[ok]
        if not d.size:
            continue
        lo, hi = cluster_bootstrap(d, np.asarray(cluster)[ok])
        out[key] = {"baseline": float(b[ok].mean()), "diff": float(d.mean()), "diff_95ci": [lo, hi],
                    "share_better": float((d < 0).mean())}
    return out

