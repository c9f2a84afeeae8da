"""Keypoint conventions as ordered name lists (from the schema) and the one function that maps them."""

from __future__ import annotations

import numpy as np

from .errors import UnihumotionError
from .schema import Convention, get_schema


def convention(name: str) -> Convention:
    conventions = get_schema().conventions
    try:
        return conventions[name]
    except KeyError:
        raise UnihumotionError(f"unknown joint convention {name!r}; known: {', '.join(conventions)}") from None


def to_unified(points: np.ndarray, source: str) -> np.ndarray:
    """Map ``(..., J_source, C)`` keypoints of convention ``source`` to ``(..., 39, C)`` unified joints.

    Unified joints the source does not have are NaN. The map is the schema's ``conventions.<source>.to_unified``.
    """
    conv = convention(source)
    points = np.asarray(points)
    if points.ndim < 2 or points.shape[-2] != len(conv.joints):
        raise UnihumotionError(
            f"convention {source!r} has {len(conv.joints)} joints, got keypoints of shape {points.shape}"
        )
    out = np.full(points.shape[:-2] + (len(conv.to_unified), points.shape[-1]), np.nan, dtype=np.float32)
    idx = [(u, s) for u, s in enumerate(conv.to_unified) if s is not None]
    uni = np.array([u for u, _ in idx], dtype=np.int64)
    src = np.array([s for _, s in idx], dtype=np.int64)
    out[..., uni, :] = points[..., src, :]
    return out


def from_unified(points: np.ndarray, target: str) -> np.ndarray:
    """The inverse map: ``(..., 39, C)`` unified joints to ``(..., J_target, C)``; joints with no slot are NaN."""
    conv = convention(target)
    points = np.asarray(points)
    out = np.full(points.shape[:-2] + (len(conv.joints), points.shape[-1]), np.nan, dtype=np.float32)
    for u, s in enumerate(conv.to_unified):
        if s is not None:
            out[..., s, :] = points[..., u, :]
    return out


def mapped_joints(source: str) -> np.ndarray:
    """Boolean mask (39,) of the unified joints that convention ``source`` fills."""
    return np.array([s is not None for s in convention(source).to_unified])


def bone_lengths(points: np.ndarray, rigid_only: bool = True) -> np.ndarray:
    """Lengths ``(..., B)`` of the schema's bones (rigid ones by default) for unified joints ``(..., 39, 3)``."""
    bones = [(a, b) for a, b, rigid in get_schema().bones if rigid or not rigid_only]
    a = np.array([p for p, _ in bones])
    b = np.array([q for _, q in bones])
    return np.linalg.norm(points[..., a, :] - points[..., b, :], axis=-1)
