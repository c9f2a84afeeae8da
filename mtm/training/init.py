"""Starting a training from pre-trained weights (``--init``): the backbone where names and shapes match, the output
heads free to differ in shape (another number of modes), or averaged over the modes into a one-mode head."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..checkpoint import load_checkpoint
from ..config import ConfigError

HEADS = ("traj_head.", "score_head.", "pose_head.")  # may change shape between pre-training and fine-tuning


def load_init(model: torch.nn.Module, src: str | Path | dict[str, Any],
              where: str | Path | None = None, heads: str = "mode_mean") -> tuple[list[str], list[str]]:
    """Load pre-trained weights (a checkpoint path, or what :func:`load_checkpoint` returned) where names and
    shapes match; returns (missing, unexpected) keys, where a key whose shape differs counts as both. Only the
    output heads may differ in shape (fine-tuning to another number of modes); a backbone tensor of another
    shape is refused with one line naming it and both shapes. With ``heads = "mode_mean"`` (``train.init_heads``)
    a one-mode trajectory head loads as the mean of the checkpoint's K modes, and is not counted as differing."""
    where = where or (src if not isinstance(src, dict) else "--init checkpoint")
    state = dict((load_checkpoint(src) if not isinstance(src, dict) else src)["model"])
    own = model.state_dict()
    if heads == "mode_mean":
        state.update(mode_mean_head(state, own))
    bad_shape = [k for k in own if k in state and own[k].shape != state[k].shape]
    backbone = [k for k in bad_shape if not k.startswith(HEADS)]
    if backbone:
        k = backbone[0]
        raise ConfigError(f"--init: tensor {k} has shape {tuple(state[k].shape)} in the checkpoint but "
                          f"{tuple(own[k].shape)} in this model (only the output heads may differ)", where)
    usable = {k: v for k, v in state.items() if k in own and k not in bad_shape}
    if not usable:
        raise ConfigError("--init: the checkpoint has no tensor of this model", where)
    res = model.load_state_dict(usable, strict=False)
    return sorted(res.missing_keys), sorted(list(res.unexpected_keys) + [f"{k} (shape)" for k in bad_shape])


def mode_mean_head(state: dict[str, torch.Tensor], own: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The trajectory head of ``state`` (K modes) averaged over its modes, where ``own`` has one mode; else {}.

    ``traj_head`` maps each query token to K x 2 offsets (mode-major, as the model's ``view(B, Tp, K, 2)``), so
    averaging its weight rows and biases per coordinate gives exactly the mean of the K predicted trajectories.
    """
    w, b = state.get("traj_head.weight"), state.get("traj_head.bias")
    if w is None or b is None or "traj_head.weight" not in own or own["traj_head.weight"].shape[0] != 2:
        return {}
    if w.shape[0] == 2 or w.shape[0] % 2 or w.shape[1:] != own["traj_head.weight"].shape[1:]:
        return {}
    k, d = w.shape[0] // 2, w.shape[1]
    return {"traj_head.weight": w.view(k, 2, d).mean(0), "traj_head.bias": b.view(k, 2).mean(0)}
