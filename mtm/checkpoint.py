"""Checkpoints: one torch file with the weights, the config, the schema version and the frame settings; written
atomically (temporary file in the same folder, then os.replace), so a kill never leaves a half-written file."""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unihumotion.schema import get_schema

from .config import Config, ConfigError
from .model import MultiTransmotion


def save_atomic(obj: dict[str, Any], path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(s: dict[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])


def make_checkpoint(model: MultiTransmotion, cfg: Config, frame_settings: dict[str, dict], **extra: Any) -> dict[str, Any]:
    return {"model": model.state_dict(), "config": cfg.to_dict(), "schema_version": get_schema().version,
            "frame_settings": frame_settings, **extra}


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"checkpoint not found: {path}")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise ConfigError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ConfigError(f"{path}: not an mtm checkpoint")
    major = str(ck.get("schema_version", "0")).split(".")[0]
    if major != str(get_schema().major):
        raise ConfigError(f"{path}: written for schema {ck.get('schema_version')}, this is {get_schema().version}")
    return ck


def model_from_checkpoint(ck: dict[str, Any]) -> tuple[MultiTransmotion, Config]:
    cfg = Config.from_dict(ck["config"], where="checkpoint config")
    model = MultiTransmotion(cfg.model, cfg.mask)
    model.load_state_dict(ck["model"])
    return model, cfg


def load_init(model: MultiTransmotion, path: str | Path) -> tuple[list[str], list[str]]:
    """Load pre-trained weights where names and shapes match; returns (missing, unexpected) keys, where a key
    whose shape differs counts as both."""
    src = load_checkpoint(path)["model"]
    own = model.state_dict()
    usable = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    bad_shape = [k for k in src if k in own and own[k].shape != src[k].shape]
    res = model.load_state_dict(usable, strict=False)
    return sorted(res.missing_keys), sorted(list(res.unexpected_keys) + [f"{k} (shape)" for k in bad_shape])
