"""An LSTM encoder-decoder trajectory baseline, trained and scored in the same harness as Multi-Transmotion.

It stands in for the paper's Social-LSTM comparison, honestly smaller: the ego's observed steps go through an LSTM
encoder; its neighbours' last observed position and step (in the same ego-centred frame) go through a small MLP and
are mean-pooled into the decoder's initial state (a simplification of Social-LSTM's occupancy-grid pooling of
hidden states); an LSTM decoder then rolls out one step per future frame. One deterministic output (K = 1),
trajectory only. It reads the same :class:`mtm.data.Batch` as the model, so data preparation (neighbours, ego frame,
rotations), the training loop (:func:`mtm.training.train` with ``build=LSTMBaseline.from_config``), the loss and the
metrics are shared. The hidden size is ``model.d_model``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..config import Config, ModelConfig
from ..data import Batch


class LSTMBaseline(nn.Module):
    """Trajectory-only LSTM encoder-decoder with mean-pooled neighbours; ``forward`` returns what the model does
    (``traj`` (B, Tp, 1, 2), ``scores`` (B, 1))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.step_in = nn.Linear(3, d)  # (dx, dy, valid) of one step
        self.encoder = nn.LSTM(d, d, batch_first=True)
        self.neighbour = nn.Sequential(nn.Linear(4, d), nn.ReLU(), nn.Linear(d, d))
        self.decoder = nn.LSTMCell(d, d)
        self.step_out = nn.Linear(d, 2)

    @staticmethod
    def from_config(cfg: Config) -> LSTMBaseline:
        return LSTMBaseline(cfg.model)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, b: Batch, inputs: Sequence[str] | None = None) -> dict[str, Tensor]:
        x, ok = b.x["traj"], b.valid["traj"] & b.agent_mask[:, :, None]  # (B, A, To, 2), (B, A, To)
        B, A, To, _ = x.shape
        step = x[:, :, 1:] - x[:, :, :-1]
        step_ok = ok[:, :, 1:] & ok[:, :, :-1]
        step = step * step_ok[..., None]
        if To < 2:  # one observed frame: no step to read
            step, step_ok = x.new_zeros(B, A, 1, 2), torch.zeros(B, A, 1, dtype=torch.bool, device=x.device)
        ego_in = torch.cat([step[:, 0], step_ok[:, 0, :, None].to(x.dtype)], -1)  # (B, To-1, 3)
        _, (h, c) = self.encoder(self.step_in(ego_in))
        h, c = h[0], c[0]
        if A > 1:  # neighbours: last observed position and step, masked mean over those present at the end
            last_ok = ok[:, 1:, -1] & step_ok[:, 1:, -1]
            feat = torch.cat([x[:, 1:, -1], step[:, 1:, -1]], -1) * last_ok[..., None]
            pooled = (self.neighbour(feat) * last_ok[..., None]).sum(1) / last_ok.sum(1, keepdim=True).clamp(min=1)
            h = h + pooled
        prev = torch.cat([step[:, 0, -1], step_ok[:, 0, -1, None].to(x.dtype)], -1)  # the last observed step
        pos = x.new_zeros(B, 2)  # the batch's origin is the ego's last observed position
        out = []
        for _ in range(b.pred_frames):
            h, c = self.decoder(self.step_in(prev), (h, c))
            d = self.step_out(h)
            pos = pos + d
            out.append(pos)
            prev = torch.cat([d, torch.ones_like(d[:, :1])], -1)
        traj = torch.stack(out, 1)[:, :, None, :]  # (B, Tp, 1, 2)
        return {"traj": traj, "scores": traj.new_zeros(B, 1)}
