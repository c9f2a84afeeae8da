"""Starting a training from pre-trained weights (``--init``): the backbone where names and shapes match, the output
heads free to differ in shape (another number of modes), or a one-mode head made from the checkpoint's modes: the
mode its score head picks most often on the training windows, or their mean."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ..checkpoint import load_checkpoint
from ..config import ConfigError
from ..data import Source, batches
from ..inference.loading import model_from_checkpoint

HEADS = ("traj_head.", "score_head.", "pose_head.")  # may change shape between pre-training and fine-tuning


def load_init(model: torch.nn.Module, src: str | Path | dict[str, Any], where: str | Path | None = None,
              heads: str = "mode_mean", mode: int | None = None) -> tuple[list[str], list[str]]:
    """Load pre-trained weights (a checkpoint path, or what :func:`load_checkpoint` returned) where names and
    shapes match; returns (missing, unexpected) keys, where a key whose shape differs counts as both. Only the
    output heads may differ in shape (fine-tuning to another number of modes); a backbone tensor of another
    shape is refused with one line naming it and both shapes. ``heads`` (``train.init_heads``): with
    ``"scored_mode"`` a one-mode trajectory head loads as the checkpoint's mode ``mode`` (:func:`scored_mode`),
    with ``"mode_mean"`` as the mean of its K modes; either is not counted as differing."""
    where = where or (src if not isinstance(src, dict) else "--init checkpoint")
    state = dict((load_checkpoint(src) if not isinstance(src, dict) else src)["model"])
    own = model.state_dict()
    if heads == "mode_mean" or (heads == "scored_mode" and mode is not None):
        state.update(one_mode_head(state, own, mode if heads == "scored_mode" else None))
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


def one_mode_head(state: dict[str, torch.Tensor], own: dict[str, torch.Tensor],
                  mode: int | None = None) -> dict[str, torch.Tensor]:
    """The trajectory head of ``state`` (K modes) cut to its mode ``mode``, or averaged over its modes (None),
    where ``own`` has one mode; else {}.

    ``traj_head`` maps each query token to K x 2 offsets (mode-major, as the model's ``view(B, Tp, K, 2)``), so
    the weight rows and biases of one mode predict exactly that mode's trajectory, and their mean per coordinate
    exactly the mean of the K predicted trajectories.
    """
    w, b = state.get("traj_head.weight"), state.get("traj_head.bias")
    if w is None or b is None or "traj_head.weight" not in own or own["traj_head.weight"].shape[0] != 2:
        return {}
    if w.shape[0] == 2 or w.shape[0] % 2 or w.shape[1:] != own["traj_head.weight"].shape[1:]:
        return {}
    k, d = w.shape[0] // 2, w.shape[1]
    if mode is None:
        return {"traj_head.weight": w.view(k, 2, d).mean(0), "traj_head.bias": b.view(k, 2).mean(0)}
    if not 0 <= mode < k:
        raise ConfigError(f"--init: mode {mode} of a checkpoint with {k} modes")
    return {"traj_head.weight": w.view(k, 2, d)[mode].clone(), "traj_head.bias": b.view(k, 2)[mode].clone()}


def scored_mode(ck: dict[str, Any], sources: Sequence[Source], max_windows: int = 2048,
                batch_size: int = 256) -> tuple[int, float, int]:
    """(mode, share, windows): the mode of ``ck``'s K that its score head picks most often (the lowest on a tie)
    over the first windows of each training source, at most ``max_windows`` in all, and the share of them it
    picks it on. The pre-trained model's prediction is its best-scored mode, so a one-mode head made from it
    starts the fine-tuning where the zero-shot model is (a mean of modes that spread wide does not)."""
    with torch.random.fork_rng(devices=[]):  # building the checkpoint's model draws no number of the training's
        model, cfg = model_from_checkpoint(ck, "--init checkpoint")
    model.eval()
    counts = torch.zeros(cfg.model.k_modes, dtype=torch.long)
    per_source = -(-max_windows // max(len(sources), 1))
    with torch.no_grad():
        for src in sources:
            for _, b in batches(src, cfg, batch_size, max_batches=-(-per_source // batch_size)):
                scores = model(b)["scores"][b.y_traj_valid.any(1)]  # (B', K)
                counts += torch.bincount(scores.argmax(1), minlength=cfg.model.k_modes)
    n = int(counts.sum())
    if not n:
        raise ConfigError("--init: train.init_heads = \"scored_mode\" found no training window with a future "
                          "trajectory to score the checkpoint's modes on")
    return int(counts.argmax()), float(counts.max()) / n, n
