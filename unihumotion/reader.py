"""The reader API shared by users and the model: ``unihumotion.open(OUT)``.

Tracks come back as Arrow tables or pandas frames; windows as dense numpy arrays (ego first, then every other
agent present in the window), sliced from per-sequence dense arrays that are built once per split and cached.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import UnihumotionError
from .manifest import Manifest
from .schema import FrameSetting, exact_fps, get_schema
from .shards import read_track_shard
from .tables import DenseSequence, table_to_dense

MODEL_MODALITIES = ("traj", "bbox3d", "bbox2d", "pose3d", "pose2d")


@dataclass
class WindowBatch:
    """W windows of T = obs_frames + pred_frames frames, A agents each (agent 0 is the ego)."""

    dataset: str
    split: str
    setting: str
    fps: float
    obs_frames: int
    pred_frames: int
    sequence: np.ndarray  # (W,) object
    ego: np.ndarray  # (W,) int64
    start_frame: np.ndarray  # (W,) int64
    agent_ids: np.ndarray  # (W, A) int64, -1 = padding
    agent_types: np.ndarray  # (W, A) object, "" = padding
    agent_mask: np.ndarray  # (W, A) bool
    data: dict[str, np.ndarray]  # name -> (W, A, T, *shape) float32, NaN where absent
    present: dict[str, np.ndarray]  # name -> (W, A, T) bool

    def __len__(self) -> int:
        return len(self.ego)


class WindowSet:
    """The windows of one (dataset, split, frame setting)."""

    def __init__(self, ds: UnifiedDataset, dataset: str, split: str, setting: FrameSetting, index: pa.Table):
        self._ds, self.dataset, self.split, self.setting = ds, dataset, split, setting
        self.index = index
        self.step = setting.step_at(exact_fps(ds.manifest.datasets[dataset].target_fps))
        self.length = setting.obs_frames + setting.pred_frames
        self._seq = index.column("sequence").to_numpy(zero_copy_only=False)
        self._ego = index.column("ego").to_numpy()
        self._start = index.column("start_frame").to_numpy()
        self._cache: dict[tuple[str, ...], tuple[dict[str, DenseSequence], dict[str, dict[int, int]]]] = {}

    def __len__(self) -> int:
        return self.index.num_rows

    def _dense(self, modalities: tuple[str, ...]):
        if modalities not in self._cache:
            table = self._ds.tracks(self.dataset, self.split,
                                    columns=["dataset", "split", "sequence", "agent", "agent_type", "frame", "time",
                                             *modalities])
            dense = {d.sequence: d for d in table_to_dense(table, list(modalities))}
            rows = {name: {int(a): i for i, a in enumerate(d.agents)} for name, d in dense.items()}
            self._cache = {modalities: (dense, rows)}  # keep one modality set: bounded memory
        return self._cache[modalities]

    def batch(self, indices, modalities: tuple[str, ...] | list[str] = MODEL_MODALITIES) -> WindowBatch:
        """Dense arrays for the windows at ``indices`` (positions in :attr:`index`)."""
        schema = get_schema()
        modalities = tuple(m for m in modalities if m in schema.modalities)
        dense, rows = self._dense(modalities)
        idx = np.asarray(indices, dtype=np.int64)
        t, step = self.length, self.step
        picks: list[tuple[DenseSequence, np.ndarray, slice]] = []
        for i in idx:
            d = dense[self._seq[i]]
            s = int(self._start[i]) - int(d.frames[0])
            sl = slice(s, s + (t - 1) * step + 1, step)
            ego_row = rows[d.sequence][int(self._ego[i])]
            here = d.row[:, sl].any(axis=1)
            here[ego_row] = False
            picks.append((d, np.concatenate([[ego_row], np.flatnonzero(here)]), sl))
        w = len(idx)
        a = max((len(p[1]) for p in picks), default=1)
        agent_ids = np.full((w, a), -1, dtype=np.int64)
        agent_types = np.full((w, a), "", dtype=object)
        agent_mask = np.zeros((w, a), dtype=bool)
        data = {m: np.full((w, a, t, *schema.modalities[m].shape), np.nan, dtype=np.float32) for m in modalities}
        present = {m: np.zeros((w, a, t), dtype=bool) for m in modalities}
        for k, (d, order, sl) in enumerate(picks):
            n = len(order)
            agent_ids[k, :n] = d.agents[order]
            agent_types[k, :n] = d.agent_types[order]
            agent_mask[k, :n] = True
            for m in modalities:
                data[m][k, :n] = d.data[m][order, sl].reshape((n, t, *schema.modalities[m].shape))
                present[m][k, :n] = d.present[m][order, sl]
        return WindowBatch(self.dataset, self.split, self.setting.name, float(self.setting.fps),
                           self.setting.obs_frames, self.setting.pred_frames, self._seq[idx], self._ego[idx],
                           self._start[idx], agent_ids, agent_types, agent_mask, data, present)


class UnifiedDataset:
    """A converted dataset directory: the manifest, the track shards and the window indexes."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.manifest = Manifest.load(self.path)

    @property
    def datasets(self) -> list[str]:
        return sorted(self.manifest.datasets)

    def splits(self, dataset: str) -> list[str]:
        return list(self._entry(dataset).splits)

    def settings(self, dataset: str, split: str) -> list[str]:
        return sorted({s.setting for s in self.manifest.shards_of("windows", dataset, split)})

    def frame_setting(self, name: str) -> FrameSetting:
        if name in self.manifest.frame_settings:
            fs = self.manifest.frame_settings[name]
            return FrameSetting(name, fs["obs_seconds"], fs["pred_seconds"], exact_fps(fs["fps"]))
        return get_schema().frame_setting(name)

    def track_fps(self, dataset: str) -> float:
        return self._entry(dataset).target_fps

    def _entry(self, dataset: str):
        try:
            return self.manifest.datasets[dataset]
        except KeyError:
            raise UnihumotionError(f"dataset {dataset!r} is not here; present: {', '.join(self.datasets)}",
                                   self.path) from None

    def tracks(self, dataset: str | None = None, split: str | None = None,
               columns: list[str] | None = None) -> pa.Table:
        """Track rows as one Arrow table (all datasets and splits unless narrowed)."""
        if dataset is not None:
            self._entry(dataset)
        shards = self.manifest.shards_of("tracks", dataset, split)
        schema = get_schema().track_arrow_schema()
        if not shards:
            return schema.empty_table() if columns is None else schema.empty_table().select(columns)
        return pa.concat_tables([read_track_shard(self.path / s.path, columns) for s in shards])

    def tracks_df(self, dataset: str | None = None, split: str | None = None,
                  columns: list[str] | None = None) -> pd.DataFrame:
        """Track rows as a pandas DataFrame (modalities as numpy arrays per row)."""
        return self.tracks(dataset, split, columns).to_pandas()

    def windows(self, dataset: str, split: str, setting: str) -> WindowSet:
        shard = self.manifest.shards_of("windows", dataset, split, setting)
        if not shard:
            have = ", ".join(self.settings(dataset, split)) or "none"
            raise UnihumotionError(
                f"no {setting!r} windows for {dataset}/{split} (have: {have}); build them with "
                f"`unihumotion windows {self.path} --setting {setting}`", self.path)
        return WindowSet(self, dataset, split, self.frame_setting(setting), pq.read_table(self.path / shard[0].path))
