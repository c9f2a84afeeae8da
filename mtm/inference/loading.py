"""From a checkpoint to a model that predicts: sized before it is built, built from the checkpoint's own config,
its weights checked tensor by tensor, and wrapped as an ensemble or with test-time mirroring where the config says.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..checkpoint import check_state
from ..config import Config, ConfigError
from ..model import MultiTransmotion
from ..model.sizing import expected_state, parameter_lower_bound
from .wrappers import Ensemble, MirrorAverage


def build_model(cfg: Config, build: Callable[[Config], torch.nn.Module] | None = None) -> torch.nn.Module:
    """The model ``cfg`` describes (``build`` another maker, as :func:`mtm.training.train`'s), an ensemble of
    ``train.members`` when above 1, on the current default device."""
    make = build or (lambda c: MultiTransmotion(c.model, c.mask))
    model = make(cfg)
    if cfg.train.members > 1:
        model = Ensemble([model] + [make(cfg) for _ in range(cfg.train.members - 1)])
    return model


class _StateOnly:
    """What :func:`check_state` reads of a model: its state dict (here the meta tensors of one not built)."""

    def __init__(self, state: dict[str, torch.Tensor]):
        self._state = state

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self._state


def model_from_checkpoint(ck: dict[str, Any], where: str | Path = "checkpoint",
                          build: Callable[[Config], torch.nn.Module] | None = None,
                          test_mirror: bool | None = None) -> tuple[MultiTransmotion, Config]:
    """The model a checkpoint's config builds, with its weights (strict: every tensor, every shape). ``build``
    makes another model from the config (as :func:`mtm.training.train`'s, e.g. the LSTM baseline's). With
    ``model.test_mirror`` (``test_mirror`` None: the checkpoint's) the model predicts with its mirror image."""
    cfg = Config.from_dict(ck["config"], where=f"{where} config")
    if test_mirror is not None and test_mirror != cfg.model.test_mirror:
        cfg.model.test_mirror = test_mirror
        cfg.validate(f"{where} config, with test_mirror = {str(test_mirror).lower()}")
    # sized before anything is allocated: by arithmetic, then shape by shape on the meta device
    held = sum(v.numel() for v in ck["model"].values())
    low = parameter_lower_bound(cfg) if build is None else 0
    if low > held:
        raise ConfigError(f"the config asks for at least {low:,} parameters, the checkpoint holds {held:,} values: "
                          "its config does not describe its weights", where)
    check_state(_StateOnly(expected_state(cfg, build)), ck["model"], where)
    model = build_model(cfg, build)  # an ensemble checkpoint: weights members.<i>.*
    check_state(model, ck["model"], where)
    model.load_state_dict(ck["model"])
    if cfg.model.test_mirror:
        model = MirrorAverage(model, cfg.model.heading_frame)
    return model, cfg
