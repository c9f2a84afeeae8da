"""``train``: one model in this process (:mod:`.loop`), or an ensemble's members side by side (:mod:`.members`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from ..config import Config
from ..outputs import check_writable_folder
from .loop import train_one
from .members import train_members


def train(data: str | Path, cfg: Config, out_dir: str | Path, *, init: str | Path | None = None, resume: bool = False,
          setting: str = "", datasets: Sequence[str] = (), max_steps: int = 0, max_minutes: float = 0.0,
          progress: bool | None = None, stop_after: int = 0, log: Any = print, verify: bool = True,
          build: Callable[[Config], torch.nn.Module] | None = None, piece_minutes: float = 0.0,
          started: float | None = None) -> dict[str, Any]:
    """Train ``cfg``'s model on the shards in ``data`` into ``out_dir`` and return a summary; the options are
    :func:`.loop.train_one`'s. With ``train.members`` above 1, the members train in parallel processes
    (:func:`.members.train_members`; ``piece_minutes`` and ``started`` then do not apply)."""
    if cfg.train.members <= 1:
        return train_one(data, cfg, out_dir, init=init, resume=resume, setting=setting, datasets=datasets,
                         max_steps=max_steps, max_minutes=max_minutes, progress=progress, stop_after=stop_after,
                         log=log, verify=verify, build=build, piece_minutes=piece_minutes, started=started)
    cfg.validate()
    out = Path(out_dir)
    check_writable_folder(out)
    return train_members(data, cfg, out, init=init, resume=resume, setting=setting, datasets=datasets,
                         max_steps=max_steps, max_minutes=max_minutes, progress=progress, stop_after=stop_after,
                         log=log, verify=verify, build=build)
