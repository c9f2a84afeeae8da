"""Predictor wrappers: an ensemble's mean over its members, and test-time mirroring. Each is an ``nn.Module``
with the model's own call, ``model(batch, inputs=...) -> outputs``, so evaluation and serving take any of them
where they take a model.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from unihumotion.schema import get_schema

from ..data import mirror_axis, mirror_batch, mirror_coords


class Ensemble(nn.Module):
    """The mean of its members' predictions: trajectories, scores and poses averaged; a pose joint counts as
    predicted where every member predicts it."""

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.cfg = getattr(members[0], "cfg", None)  # the members' model config (resolved, e.g. num_joints)

    def forward(self, b: Any, inputs: Sequence[str] | None = None) -> dict[str, Tensor]:
        return mean_outputs([m(b, inputs=inputs) for m in self.members])


class MirrorAverage(nn.Module):
    """Test-time mirroring (``model.test_mirror``): the mean of the prediction of the scene and the mirrored-back
    prediction of its mirror image (:func:`mtm.data.mirror_batch`), for a model trained on both (``train.mirror``)."""

    def __init__(self, model: nn.Module, heading_frame: bool):
        super().__init__()
        self.model, self.heading_frame = model, heading_frame
        self.cfg = getattr(model, "cfg", None)  # the model's config, as an unwrapped model has it

    def forward(self, b: Any, inputs: Sequence[str] | None = None) -> dict[str, Tensor]:
        plain = self.model(b, inputs=inputs)
        out = dict(self.model(mirror_batch(b, self.heading_frame), inputs=inputs))
        axis = mirror_axis(self.heading_frame)
        out["traj"] = mirror_coords(out["traj"], axis, joints=False)  # (B, Tp, K, 2)
        if "pose" in out:
            out["pose"] = mirror_coords(out["pose"], axis, joints=True)  # (B, Tpp, J, 3)
            out["pose_valid"] = out["pose_valid"][..., list(get_schema().mirrored_joints())]
        return mean_outputs([plain, out])


def mean_outputs(outs: Sequence[dict[str, Tensor]]) -> dict[str, Tensor]:
    """The mean of several predictions of one batch; a pose joint counts as predicted where every one predicts it."""
    mean = {k: torch.stack([o[k] for o in outs]).mean(0) for k in outs[0] if k != "pose_valid"}
    if "pose_valid" in outs[0]:
        mean["pose_valid"] = torch.stack([o["pose_valid"] for o in outs]).all(0)
    return mean
