"""Checkpoints: weights, config, optimiser and RNG state as tensors and plain values only, so that loading runs no
code (``torch.load(weights_only=True)``), followed by a checksum footer.

File layout: the ``torch.save`` bytes, then ``FOOTER_MAGIC`` + the sha256 of those bytes in hex + a newline. The
footer is checked before ``torch.load`` sees any byte: a damaged file (a flipped byte, a truncation) is refused
with one line. A file without the footer (a foreign file, or a checkpoint written before checksums) is refused
too: retrain it. Written atomically (temporary file in the same folder, then os.replace), so a kill never leaves a
half-written file.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import random
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unihumotion.schema import get_schema

from .config import ConfigError
from .outputs import write_bytes_atomic
from .shipped import checkpoint_path

FOOTER_MAGIC = b"\nmtm-checkpoint sha256 "
FOOTER_LEN = len(FOOTER_MAGIC) + 64 + 1


def checkpoint_bytes(obj: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint file: ``torch.save(obj)`` followed by the checksum footer."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    body = buf.getvalue()
    return body + FOOTER_MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n"


def save_atomic(obj: dict[str, Any], path: str | Path) -> None:
    """Write a checkpoint (with its footer) atomically; an OSError becomes the one-line error."""
    write_bytes_atomic(path, checkpoint_bytes(obj))


def checked_body(data: bytes, path: str | Path) -> bytes:
    """The torch.save bytes of a checkpoint file, after its footer's sha256 matched; else the one-line error."""
    footer = data[-FOOTER_LEN:]
    if len(data) <= FOOTER_LEN or not footer.startswith(FOOTER_MAGIC) or not footer.endswith(b"\n"):
        raise ConfigError("no mtm checksum footer: not an mtm checkpoint, or one written before checkpoints carried "
                          "a checksum (refused, as loading it could run code); retrain it", path)
    body, want = data[:-FOOTER_LEN], footer[len(FOOTER_MAGIC):-1].decode("ascii", "replace")
    got = hashlib.sha256(body).hexdigest()
    if got != want:
        raise ConfigError(f"checksum mismatch (sha256 {got[:12]}..., footer says {want[:12]}...): the file is "
                          "damaged", path)
    return body


def _dtype(v: torch.Tensor) -> str:
    return str(v.dtype).removeprefix("torch.")


_REAL_DTYPES = {torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.bool, torch.uint8, torch.int8,
                torch.int16, torch.int32, torch.int64}


def check_tensors(state: dict[str, torch.Tensor], where: str | Path) -> None:
    """Refuse, naming the first such tensor, one that is not a dense, real tensor of a plain dtype (sparse,
    quantized, complex, ...), and a floating-point one holding NaN or an infinity."""
    for k, v in state.items():
        if v.layout != torch.strided or v.is_quantized or v.is_meta or type(v) not in (torch.Tensor,
                                                                                     torch.nn.Parameter):
            kind = "quantized" if v.is_quantized else str(v.layout).removeprefix("torch.")
            raise ConfigError(f"tensor {k} is not a dense tensor ({kind}, {type(v).__name__}); refused", where)
        if v.dtype not in _REAL_DTYPES:
            raise ConfigError(f"tensor {k} has dtype {_dtype(v)}, not a real number type; refused", where)
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            n = int((~torch.isfinite(v)).sum())
            raise ConfigError(f"tensor {k} holds {n:,} NaN or infinite values of {v.numel():,}: the weights are "
                              "broken (a diverged training?); refused", where)


def rng_state() -> dict[str, Any]:
    """torch, numpy and python RNG states as tensors and plain values (loadable with weights_only=True)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": {"version": int(version), "state": [int(v) for v in internal], "gauss_next": gauss_next}}


def set_rng_state(s: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    n, p = s["numpy"], s["python"]
    torch.set_rng_state(s["torch"])
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


# config fields whose default has changed, with their old default: a checkpoint written before the change, whose
# config has no such field, was trained with the old value
OLD_DEFAULTS = {("model", "neighbour_queries"): True}


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint: footer checksum first, then ``torch.load(weights_only=True)``, so no code runs; every
    problem is one line naming the file."""
    path = checkpoint_path(path)  # a file, or the name of shipped weights (mtm/weights/NAME.pt)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read checkpoint: {e.strerror or e}", path) from None
    body = checked_body(data, path)
    try:
        with warnings.catch_warnings():  # e.g. sparse tensors' invariant checks: such tensors are refused below
            warnings.simplefilter("ignore")
            ck = torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:  # weights_only refused a global: the file wants to build Python objects
        raise ConfigError("refused: holds Python objects beyond tensors and plain values (loading them could run "
                          "code)", path) from None
    except Exception as e:  # a foreign or inconsistent file behind a valid footer
        raise ConfigError(f"not a readable checkpoint ({type(e).__name__})", path) from None
    if not isinstance(ck, dict) or not isinstance(ck.get("model"), dict) or not isinstance(ck.get("config"), dict):
        raise ConfigError("not an mtm checkpoint (no model weights and config)", path)
    bad = next((k for k, v in ck["model"].items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise ConfigError(f"not an mtm checkpoint: model entry {bad!r} is not a tensor", path)
    for key in ("model", "train_model"):
        if isinstance(ck.get(key), dict):
            check_tensors(ck[key], path)
    major = str(ck.get("schema_version", "0")).split(".")[0]
    if major != str(get_schema().major):
        raise ConfigError(f"written for schema {ck.get('schema_version')}, this is {get_schema().version}", path)
    for (table, name), old in OLD_DEFAULTS.items():
        if isinstance(ck["config"].get(table), dict):
            ck["config"][table].setdefault(name, old)
    return ck


def check_state(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str | Path) -> None:
    """Refuse, with one line naming the first tensor, weights that do not fit ``model`` exactly."""
    own = model.state_dict()
    counts = (f" (the config builds {sum(v.numel() for v in own.values()):,} values, the checkpoint holds "
              f"{sum(v.numel() for v in state.values()):,})")
    for k, v in own.items():
        if k not in state:
            raise ConfigError(f"tensor {k} {tuple(v.shape)} of the model is missing from the checkpoint{counts}",
                              where)
        if tuple(state[k].shape) != tuple(v.shape):
            raise ConfigError(f"tensor {k} has shape {tuple(state[k].shape)} in the checkpoint but "
                              f"{tuple(v.shape)} in the model its config builds{counts}", where)
        if state[k].dtype != v.dtype:
            raise ConfigError(f"tensor {k} is {_dtype(state[k])} in the checkpoint, the model has {_dtype(v)}",
                              where)
    extra = [k for k in state if k not in own]
    if extra:
        raise ConfigError(f"tensor {extra[0]} of the checkpoint is not in the model its config builds", where)
