"""In-memory windows as reader WindowBatches, for tests and benchmarks (no files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unihumotion.reader import WindowBatch

from .data import OBS_MODALITIES


class FakeWindowSet:
    """n windows of `agents` walkers; each window's motion is a deterministic function of (seed, window index)."""

    def __init__(self, n: int = 16, agents: int = 4, obs: int = 10, pred: int = 20, fps: float = 5.0,
                 joints: int = 39, modalities: Sequence[str] = OBS_MODALITIES, seed: int = 0,
                 missing: float = 0.0, dataset: str = "fake", setting: str = "default", split: str = "train"):
        self.n, self.agents, self.obs, self.pred, self.fps, self.J = n, agents, obs, pred, fps, joints
        self.modalities, self.seed, self.missing = tuple(modalities), seed, missing
        self.dataset, self.setting, self.split = dataset, setting, split

    def __len__(self) -> int:
        return self.n

    def window(self, i: int, t_offset: float = 0.0) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, int(i)])
        T, A, J = self.obs + self.pred, self.agents, self.J
        t = (np.arange(T) / self.fps + t_offset)[None, :, None]  # seconds
        p0 = rng.uniform(-5, 5, (A, 1, 2))
        v = rng.uniform(-1.5, 1.5, (A, 1, 2))
        turn = rng.uniform(-0.3, 0.3, (A, 1, 1))
        traj = p0 + v * t + turn * np.concatenate([-v[..., 1:], v[..., :1]], -1) * t**2 / 2  # (A, T, 2)
        out = {"traj": traj}
        heading = np.arctan2(v[..., 1], v[..., 0])[..., None]  # (A, 1, 1)
        out["bbox3d"] = np.concatenate([traj, np.full((A, T, 1), 0.9), np.full((A, T, 3), [0.5, 0.6, 1.8]),
                                        np.broadcast_to(heading, (A, T, 1))], -1)
        out["bbox2d"] = np.concatenate([traj * 50 + 600, np.full((A, T, 2), [40.0, 120.0])], -1)
        rest = rng.normal(0, 0.25, (1, 1, J, 3)) + np.array([0, 0, 0.9])
        phase = 2 * np.pi * 1.5 * t[..., None]  # (1, T, 1, 1)
        swing = 0.1 * np.sin(phase + np.linspace(0, np.pi, J)[None, None, :, None])
        pose3d = rest + swing + np.concatenate([traj, np.zeros((A, T, 1))], -1)[:, :, None, :]
        out["pose3d"] = pose3d
        out["pose2d"] = pose3d[..., :2] * 50 + 600
        return {m: out[m] for m in self.modalities}

    def batch(self, indices: Sequence[int], modalities: Sequence[str] = OBS_MODALITIES,
              neighbours: int | None = None) -> WindowBatch:
        """Like :meth:`unihumotion.reader.WindowSet.batch`; every agent is kept (``prepare`` caps neighbours)."""
        idx = np.asarray(indices, int)
        W, A, T = len(idx), self.agents, self.obs + self.pred
        mods = [m for m in modalities if m in self.modalities]
        data = {m: np.zeros((W, A, T) + shape, np.float32) for m, shape in
                {"traj": (2,), "bbox3d": (7,), "bbox2d": (4,), "pose3d": (self.J, 3), "pose2d": (self.J, 2)}.items()
                if m in mods}
        present = {m: np.ones((W, A, T), bool) for m in mods}
        for w, i in enumerate(idx):
            win = self.window(int(i))
            for m in mods:
                data[m][w] = win[m]
            if self.missing > 0:
                rng = np.random.default_rng([self.seed, int(i), 7])
                for m in mods:
                    gone = rng.random((A, T)) < self.missing
                    gone[0, :] = False  # the ego's trajectory stays complete
                    if m in ("pose3d", "pose2d"):
                        data[m][w][rng.random((A, T, self.J)) < self.missing] = np.nan
                    present[m][w] &= ~gone
        for m in mods:
            data[m][~present[m]] = np.nan
        return WindowBatch(self.dataset, self.split, self.setting, float(self.fps), self.obs, self.pred,
                           np.array([f"seq{i // 4}" for i in idx], object), idx.astype(np.int64),
                           (idx * 3).astype(np.int64), np.tile(np.arange(A), (W, 1)).astype(np.int64),
                           np.full((W, A), "pedestrian", object), np.ones((W, A), bool), data, present)


def make_synthetic_out(out: str | Path, dataset: str = "trajnetpp", size: int = 3, seed: int = 0,
                       **synth: Any) -> Path:
    """Demo data on disk: the converter's synthetic raw tree, converted into ``out`` with the last sequence held
    out as ``test`` and the one before as ``val`` (when there are enough). Uses the project's converters."""
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    out = Path(out)
    raw = out.parent / f"{out.name}_raw_{dataset}"
    cls = get_converter(dataset)
    cls.synthesize(raw, seed=seed, size=size, **synth)
    names = [r.name for r in cls(raw).sequences()]
    split = ["train"]
    if len(names) >= 2:
        split.append(f"{names[-1]}=test")
    if len(names) >= 3:
        split.append(f"{names[-2]}=val")
    convert_dataset(dataset, raw, out, split=tuple(split))
    return out
