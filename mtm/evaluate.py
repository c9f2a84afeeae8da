"""Evaluation of a model (or a baseline) on one split: metrics per (dataset, setting)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from .baselines import constant_velocity
from .config import Config
from .data import Batch, BatchPlan, Source, load_batch
from .metrics import DEFAULT_MPJPE_MS, LED_UNITS, MetricAccumulator, paired_comparison


def perturb_pose(b: Batch, noise_std_mm: float = 0.0, keep_ratio: float = 1.0, seed: int = 0) -> Batch:
    """Robustness inputs (appendix A.4): Gaussian noise (mm) on observed 3D joints, and only a random fraction of the
    joints kept per sample (the others removed from 3D and 2D pose inputs)."""
    g = torch.Generator().manual_seed(seed)
    if noise_std_mm > 0 and "pose3d" in b.x:
        noise = torch.randn(b.x["pose3d"].shape, generator=g) * (noise_std_mm / 1000.0)
        b.x["pose3d"] = b.x["pose3d"] + noise.to(b.x["pose3d"].device) * b.valid["pose3d"][..., None]
    if keep_ratio < 1.0:
        for m in ("pose3d", "pose2d"):
            if m in b.valid:
                B, J = b.valid[m].shape[0], b.valid[m].shape[-1]
                rank = torch.rand(B, J, generator=g).argsort(1).argsort(1)
                kept = (rank < round(keep_ratio * J)).to(b.valid[m].device)
                b.valid[m] = b.valid[m] & kept[:, None, None, :]
    return b


def batches(src: Source, cfg: Config, batch_size: int, max_batches: int = 0,
            modalities: Sequence[str] | None = None) -> Iterator[tuple[np.ndarray, Batch]]:
    plan = BatchPlan([len(src)], batch_size, shuffle=False)
    for i, (_, idx) in enumerate(plan):
        if max_batches and i >= max_batches:
            break
        yield idx, load_batch(src, idx, cfg, train=False, modalities=modalities)


@torch.no_grad()
def evaluate_source(model: nn.Module, src: Source, cfg: Config, *, batch_size: int = 64, inputs: Sequence[str] | None = None,
                    pose_noise_std: float = 0.0, pose_keep_ratio: float = 1.0, mpjpe_ms: Sequence[int] = DEFAULT_MPJPE_MS,
                    horizons: Sequence[float] | None = None, nba_units: bool = False, max_batches: int = 0,
                    device: torch.device | str = "cpu", paired_cv: bool = False) -> dict[str, Any]:
    """Metrics of ``model`` on every window of ``src``; with ``paired_cv`` also its paired difference from constant
    velocity on the same windows, with a 95 % interval from a bootstrap over agents (``vs_cv``)."""
    was = model.training
    model.eval()
    acc = cv_acc = None
    agents: list[str] = []
    index = src.windows.index if hasattr(src.windows, "index") else None
    tags = index["tag"].to_numpy() if index is not None and "tag" in index.column_names else None
    for i, (idx, b) in enumerate(batches(src, cfg, batch_size, max_batches)):
        b = perturb_pose(b, pose_noise_std, pose_keep_ratio, seed=i).to(device)
        if acc is None:
            acc = MetricAccumulator(b.fps, b.pred_frames, b.pose_pred_frames, horizons, mpjpe_ms,
                                    LED_UNITS if nba_units else 1.0)
            if paired_cv:
                cv_acc = MetricAccumulator(b.fps, b.pred_frames, 0, horizons, (), LED_UNITS if nba_units else 1.0)
        out = model(b, inputs=inputs)
        pose = out.get("pose")
        pose_ok = (b.y_pose_valid & out["pose_valid"]) if pose is not None else None
        acc.update(out["traj"], out["scores"], b.y_traj, b.y_traj_valid, pose, b.y_pose, pose_ok,
                   groups=None if tags is None else tags[idx])
        if cv_acc is not None:
            cv = constant_velocity(b)[:, :, None]
            cv_acc.update(cv, torch.zeros(b.size, 1, device=cv.device), b.y_traj, b.y_traj_valid)
            has = b.y_traj_valid.any(1).cpu().numpy()
            agents += [f"{s}/{e}" for s, e, h in zip(b.meta["sequence"], b.meta["ego"], has) if h]
    model.train(was)
    res = acc.result() if acc is not None else {"samples": 0}
    if cv_acc is not None:
        res["vs_cv"] = paired_comparison(acc, cv_acc, np.asarray(agents, dtype=object))
    res.update({"dataset": src.dataset, "split": src.split, "setting": src.setting,
                "units": "LED (feet x 28/94)" if nba_units else "m", "windows": "scenes" if src.scenes else "all"})
    if "by_group" in res:  # the groups are the source's scene tags (Trajnet++: 1 static ... 4 non-interacting)
        res["by_tag"] = res.pop("by_group")
    if inputs is not None:
        res["inputs"] = list(inputs)
    if pose_noise_std:
        res["pose_noise_std_mm"] = pose_noise_std
    if pose_keep_ratio < 1:
        res["pose_keep_ratio"] = pose_keep_ratio
    return res


def val_score(results: Sequence[dict[str, Any]]) -> float:
    """One number to keep the best checkpoint by: mean over sources of minADE (m) + MPJPE (m) when predicted."""
    vals = []
    for r in results:
        if not r.get("samples"):
            continue
        v = r.get("min_ade") or 0.0
        if r.get("mpjpe") is not None:
            v += r["mpjpe"] / 1000.0
        vals.append(v)
    return float(np.mean(vals)) if vals else float("inf")
