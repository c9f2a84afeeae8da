"""How big a config's model is, before any of it is allocated.

A config (a ``--config`` file, or the config inside a checkpoint, which an attacker can write) sets the model's
width and depth. These helpers size it without allocating weights: :func:`parameter_lower_bound` by arithmetic
(what the transformer blocks and heads alone hold), :func:`expected_state` by building the model on PyTorch's
``meta`` device (shapes and dtypes only, no storage), and :func:`check_fits_memory` refuses, with the estimate, a
model whose training state would not fit the machine's memory.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import torch

from ..config import Config, ConfigError
from . import MultiTransmotion

TRAIN_BYTES_PER_PARAMETER = 16
"""float32 weights, their gradients and Adam's two moments: 4 x 4 bytes per parameter (an EMA copy adds 4)."""


def parameter_lower_bound(cfg: Config) -> int:
    """Parameters that the transformer blocks and output heads of ``cfg``'s model hold at least (every member of
    an ensemble): pure arithmetic, so it costs nothing however large the config asks."""
    m = cfg.model
    d, dff, k = m.d_model, m.d_ff, m.k_modes
    block = 4 * d * d + 2 * d * dff + dff + 9 * d  # q, kv, proj, the MLP and two layer norms (weights and biases)
    heads = (d + 1) * 3 * k  # trajectory (2 per mode) and score (1 per mode) heads
    return ((m.cmt_layers + m.social_layers) * block + heads) * max(cfg.train.members, 1)


def expected_state(cfg: Config, build: Callable[[Config], torch.nn.Module] | None = None
                   ) -> dict[str, torch.Tensor]:
    """The state dict ``cfg``'s model has, as ``meta`` tensors (shape and dtype, no storage; the RNG is not
    touched); an ensemble of ``train.members`` names its members' tensors ``members.<i>.<tensor>``."""
    make = build or (lambda c: MultiTransmotion(c.model, c.mask))
    with torch.device("meta"):
        one = make(cfg).state_dict()
    if cfg.train.members <= 1:
        return one
    return {f"members.{i}.{k}": v for i in range(cfg.train.members) for k, v in one.items()}


def parameter_count(cfg: Config, build: Callable[[Config], torch.nn.Module] | None = None) -> int:
    """The exact number of values in ``cfg``'s model state (weights and persistent buffers)."""
    return sum(t.numel() for t in expected_state(cfg, build).values())


def machine_memory(device: torch.device | str = "cpu") -> int:
    """Bytes of memory of ``device``: the GPU's own for CUDA, else the machine's physical RAM."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def _gib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB"


def check_fits_memory(cfg: Config, where: str = "config", device: torch.device | str = "cpu",
                      build: Callable[[Config], torch.nn.Module] | None = None, available: int | None = None) -> int:
    """Refuse, in one line with the estimate, a config whose model's training state (weights, gradients, Adam's
    moments, the EMA copy) exceeds ``available`` bytes (default: :func:`machine_memory`); returns the estimate.
    Activations come on top, so passing is no promise that training fits."""
    per = TRAIN_BYTES_PER_PARAMETER + (4 if cfg.train.ema_decay > 0 else 0)
    limit = machine_memory(device) if available is None else available
    low = parameter_lower_bound(cfg)
    if low * per > limit:  # refused by arithmetic alone, before even a meta model is built
        raise ConfigError(f"{where}: the model needs at least {low:,} parameters, about {_gib(low * per)} to train "
                          f"(weights, gradients, optimiser), more than the {_gib(limit)} of memory here")
    n = parameter_count(cfg, build)
    if n * per > limit:
        raise ConfigError(f"{where}: the model has {n:,} parameters, about {_gib(n * per)} to train (weights, "
                          f"gradients, optimiser), more than the {_gib(limit)} of memory here")
    return n * per
