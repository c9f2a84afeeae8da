"""Evaluation metrics on the ego: ADE/FDE of the best-scored mode, minADE/minFDE over K (FDE chosen independently,
as LED), per-horizon values, and MPJPE (mm) at given milliseconds."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

LED_UNITS = (1 / 0.3048) * (28 / 94)  # metres -> LED's "metres" (feet x 28/94), NBA protocol
DEFAULT_MPJPE_MS = (160, 400, 720, 1000)
# min_fde picks its mode independently (LED); fde_of_min_ade is the FDE of the min-ADE mode (Trajnet++ Top-k)
TRAJ_KEYS = ("ade", "fde", "min_ade", "min_fde", "fde_of_min_ade")


def _nanmean(v: list[float]) -> float | None:
    a = np.asarray(v, float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


class MetricAccumulator:
    def __init__(self, fps: float, pred_frames: int, pose_pred_frames: int = 0,
                 horizons_s: Sequence[float] | None = None, mpjpe_ms: Sequence[int] = DEFAULT_MPJPE_MS,
                 scale: float = 1.0):
        self.fps, self.Tp, self.Tpp, self.scale = fps, pred_frames, pose_pred_frames, scale
        if horizons_s is None:
            horizons_s = [float(h) for h in range(1, int(pred_frames / fps + 1e-9) + 1)]
        self.horizons = {h: round(h * fps) for h in horizons_s if 1 <= round(h * fps) <= pred_frames}
        self.ms = {int(ms): round(ms / 1000 * fps) - 1 for ms in mpjpe_ms}
        self.ms = {ms: f for ms, f in self.ms.items() if 0 <= f < pose_pred_frames}
        self.vals: dict[str, list[float]] = {}
        self.groups: list[int] = []  # per sample, when update() is given groups (e.g. Trajnet++ scene types)
        self.k = 0

    def _add(self, key: str, v: Tensor) -> None:
        self.vals.setdefault(key, []).extend(v.detach().double().cpu().tolist())

    @torch.no_grad()
    def update(self, traj: Tensor, scores: Tensor, y: Tensor, ok: Tensor, pose: Tensor | None = None,
               y_pose: Tensor | None = None, pose_ok: Tensor | None = None, groups: np.ndarray | None = None) -> None:
        """traj (B,Tp,K,2), scores (B,K), y (B,Tp,2), ok (B,Tp); pose (B,Tpp,J,3) with y_pose, pose_ok (B,Tpp,J);
        groups (B,) integer labels to also report trajectory metrics per group."""
        self.k = traj.shape[2]
        err = torch.linalg.vector_norm(traj - y[:, :, None], dim=-1).double() * self.scale  # (B, Tp, K)
        has = ok.any(1)
        if groups is not None:
            self.groups.extend(np.asarray(groups)[has.cpu().numpy()].tolist())
        err, okk, sc = err[has], ok[has], scores[has]
        best = sc.argmax(1)
        nan = torch.tensor(float("nan"), dtype=err.dtype)
        self._add("samples", torch.ones(err.shape[0]))
        for name, n in [("", self.Tp)] + [(f"{h:g}", n) for h, n in self.horizons.items()]:
            e, o = err[:, :n], okk[:, :n, None].double()
            ade_k = (e * o).sum(1) / o.sum(1)  # (B, K), NaN if no valid frame in the horizon
            last = torch.where(okk[:, n - 1, None], e[:, n - 1], nan)  # (B, K)
            pre = f"{name}/" if name else ""
            self._add(pre + "ade", ade_k.gather(1, best[:, None])[:, 0])
            self._add(pre + "fde", last.gather(1, best[:, None])[:, 0])
            self._add(pre + "min_ade", ade_k.min(1).values)
            self._add(pre + "min_fde", last.min(1).values)
            self._add(pre + "fde_of_min_ade", last.gather(1, ade_k.nan_to_num(float("inf")).argmin(1)[:, None])[:, 0])
        if pose is not None and y_pose is not None and pose_ok is not None and pose.shape[1] > 0:
            pe = torch.linalg.vector_norm(pose - y_pose, dim=-1).double() * 1000.0  # (B, Tpp, J) mm
            o = pose_ok.double()
            per_frame = (pe * o).sum(2) / o.sum(2)  # (B, Tpp), NaN where no valid joint
            self._add("mpjpe", (pe * o).sum((1, 2)) / o.sum((1, 2)))
            for ms, f in self.ms.items():
                self._add(f"mpjpe/{ms}", per_frame[:, f])

    def result(self) -> dict:
        r: dict = {"samples": int(len(self.vals.get("samples", []))), "k": self.k}
        for key in TRAJ_KEYS:
            r[key] = _nanmean(self.vals.get(key, []))
        r["per_horizon"] = {f"{h:g}": {key: _nanmean(self.vals.get(f"{h:g}/{key}", []))
                                       for key in TRAJ_KEYS} for h in self.horizons}
        if self.groups:
            g = np.asarray(self.groups)
            r["by_group"] = {str(v): {"samples": int((g == v).sum())} | {
                key: _nanmean(np.asarray(self.vals.get(key, []))[g == v].tolist())
                for key in TRAJ_KEYS} for v in np.unique(g)}
        if _nanmean(self.vals.get("mpjpe", [])) is not None:
            r["mpjpe"] = _nanmean(self.vals["mpjpe"])
            r["mpjpe_ms"] = {str(ms): _nanmean(self.vals.get(f"mpjpe/{ms}", [])) for ms in self.ms}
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

