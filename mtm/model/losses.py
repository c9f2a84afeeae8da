"""Training losses: winner-takes-all over the K modes, cross-entropy on the mode scores, MPJPE on the ego's pose."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config import TrainConfig
from ..data import Batch


def mode_ade(traj: Tensor, y: Tensor, ok: Tensor) -> Tensor:
    """Per-mode mean Euclidean error over valid future frames. traj (B,Tp,K,2), y (B,Tp,2), ok (B,Tp) -> (B,K)."""
    err = torch.linalg.vector_norm(traj - y[:, :, None, :], dim=-1)  # (B, Tp, K)
    okf = ok[..., None].to(err.dtype)
    return (err * okf).sum(1) / okf.sum(1).clamp(min=1.0)


def mpjpe(pose: Tensor, y: Tensor, ok: Tensor) -> Tensor:
    """Mean per-joint position error over valid (sample, frame, joint) entries; 0 when none is valid."""
    err = torch.linalg.vector_norm(pose - y, dim=-1)  # (B, Tpp, J)
    okf = ok.to(err.dtype)
    return (err * okf).sum() / okf.sum().clamp(min=1.0)


def compute_loss(out: dict[str, Tensor], b: Batch, w: TrainConfig) -> tuple[Tensor, dict[str, float]]:
    """Total loss and its parts. Samples without any valid future frame do not count."""
    wta, ce = winner_takes_all(out["traj"], out["scores"], b.y_traj, b.y_traj_valid)
    total = w.w_traj * wta + w.w_score * ce
    parts = {"wta": float(wta.detach()), "ce": float(ce.detach())}
    ok = (b.y_pose_valid & out["pose_valid"]) if "pose" in out else None
    if ok is not None and bool(ok.any()):
        pj = mpjpe(out["pose"], b.y_pose, ok)
        total = total + w.w_pose * pj
        parts["mpjpe"] = float(pj.detach())
    if w.every_agent_loss > 0 and "agents_traj" in out and b.y_agents is not None:
        wta_n, ce_n = agents_loss(out, b)
        total = total + w.every_agent_loss * (w.w_traj * wta_n + w.w_score * ce_n)
        parts["wta_agents"], parts["ce_agents"] = float(wta_n.detach()), float(ce_n.detach())
    parts["loss"] = float(total.detach())
    return total, parts


def winner_takes_all(traj: Tensor, scores: Tensor, y: Tensor, ok: Tensor,
                     counted: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The best mode's ADE and the cross-entropy of the scores against it, averaged over the samples with a valid
    future frame (and ``counted``). traj (N,Tp,K,2), scores (N,K), y (N,Tp,2), ok (N,Tp)."""
    ade = mode_ade(traj, y, ok)  # (N, K)
    has = ok.any(1) if counted is None else ok.any(1) & counted
    best = ade.argmin(1)
    n = has.sum().clamp(min=1)
    wta = (ade.gather(1, best[:, None])[:, 0] * has).sum() / n
    ce = (F.cross_entropy(scores, best, reduction="none") * has).sum() / n
    return wta, ce


def agents_loss(out: dict[str, Tensor], b: Batch) -> tuple[Tensor, Tensor]:
    """The WTA and score losses of every agent but the ego (``out["agents_traj"]``, the every-agent pass), over
    the agents with a query and a valid future frame."""
    traj = out["agents_traj"][:, 1:]  # (B, A-1, Tp, K, 2)
    B, A1, Tp, K, _ = traj.shape
    return winner_takes_all(traj.reshape(B * A1, Tp, K, 2), out["agents_scores"][:, 1:].reshape(B * A1, K),
                            b.y_agents[:, 1:].reshape(B * A1, Tp, 2), b.y_agents_valid[:, 1:].reshape(B * A1, Tp),
                            out["agents_valid"][:, 1:].reshape(-1))
