"""Non-learned floors in the same harness as the model: constant velocity (trajectory), zero velocity (pose)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..data import Batch


def constant_velocity(b: Batch) -> Tensor:
    """The ego's last observed step rolled forward over the future frames: (B, Tp, 2) in the batch's frame.

    Uses the last two valid observed positions (a gap between them is divided out); no velocity without two.
    """
    return velocity_extrapolation(b.x["traj"][:, 0], b.valid["traj"][:, 0], b.pred_frames)


def velocity_extrapolation(x: Tensor, ok: Tensor, pred_frames: int) -> Tensor:
    """:func:`constant_velocity` of any tracks: observed positions x (N, To, 2), valid ok (N, To) -> (N, Tp, 2)."""
    B, To = ok.shape
    t = torch.arange(To, device=ok.device)
    last = torch.where(ok, t, -1).max(1).values  # (B,)
    prev = torch.where(ok & (t[None] < last[:, None]), t, -1).max(1).values
    rows = torch.arange(B, device=ok.device)
    p_last, p_prev = x[rows, last.clamp(min=0)], x[rows, prev.clamp(min=0)]
    gap = (last - prev).clamp(min=1).to(x.dtype)[:, None]
    v = torch.where((prev >= 0)[:, None], (p_last - p_prev) / gap, torch.zeros_like(p_last))  # per frame
    steps = torch.arange(1, pred_frames + 1, device=x.device, dtype=x.dtype) + (To - 1 - last).to(x.dtype)[:, None]
    return p_last[:, None] + steps[..., None] * v[:, None]


def zero_velocity(b: Batch) -> Tensor:
    """The ego's last valid observed position held over the future frames: (B, Tp, 2) in the batch's frame."""
    x, ok = b.x["traj"][:, 0], b.valid["traj"][:, 0]
    t = torch.arange(ok.shape[1], device=ok.device)
    last = torch.where(ok, t, -1).max(1).values.clamp(min=0)
    p_last = x[torch.arange(ok.shape[0], device=ok.device), last]
    return p_last[:, None].expand(-1, b.pred_frames, -1)


class ConstantVelocity(nn.Module):
    """Trajectory: the last observed step, rolled forward (K = 1; ``trajectory="zero"``: the last observed position
    held). Pose: zero velocity (the last observed pose).

    Works in the ego-centred frame of a Batch: the last observed position is the origin, and in both pose
    representations the last observed value is the prediction (displacement 0, or the last root-relative pose).
    """

    def __init__(self, predict_pose: bool = True, trajectory: str = "cv"):
        super().__init__()
        if trajectory not in ("cv", "zero"):
            raise ValueError(f"trajectory must be 'cv' or 'zero', got {trajectory!r}")
        self.predict_pose, self.trajectory = predict_pose, trajectory

    def forward(self, b: Batch, inputs: object = None) -> dict[str, Tensor]:
        traj = constant_velocity(b)
        if self.trajectory == "zero":
            traj = zero_velocity(b)
        B = traj.shape[0]
        out = {"traj": traj[:, :, None, :], "scores": torch.zeros(B, 1, device=traj.device)}
        if self.predict_pose and b.pose_pred_frames > 0 and "pose3d" in b.x:
            px, pok = b.x["pose3d"][:, 0], b.valid["pose3d"][:, 0]  # (B, Tpo, J, 3)
            Tpo = pok.shape[1]
            tt = torch.arange(Tpo, device=px.device)[None, :, None]
            li = torch.where(pok, tt, -1).max(1).values  # (B, J) last valid frame per joint
            lastpose = torch.take_along_dim(px, li.clamp(min=0)[:, None, :, None], dim=1)[:, 0]  # (B, J, 3)
            out["pose"] = lastpose[:, None].expand(B, b.pose_pred_frames, *lastpose.shape[1:])
            out["pose_valid"] = (li >= 0)[:, None].expand(B, b.pose_pred_frames, -1)
        return out
