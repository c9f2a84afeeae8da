"""The typed manifest of a converted dataset directory (``OUT/manifest.json``), validated on load."""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from . import __version__
from .errors import UnihumotionError
from .schema import check_version, get_schema
from .shards import MANIFEST


@dataclass
class ShardEntry:
    path: str  # relative to OUT
    rows: int
    sha256: str
    format: str  # parquet | hdf5
    kind: str  # tracks | windows | scenes (the source's own benchmark scenes, window columns + scene columns)
    dataset: str
    split: str
    setting: str | None = None


@dataclass
class DatasetEntry:
    converter: str
    source_fps: list[float]  # every distinct source rate seen (exact rates as floats)
    target_fps: float
    splits: list[str]
    sequences: dict[str, int]  # per split
    agents: dict[str, int]
    frames: dict[str, int]  # track rows per split
    settings: list[str]
    stride: int
    max_gap: int
    options: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)  # converter facts: source unit, layout variant
    synthetic: bool = False
    format: str = "parquet"


@dataclass
class Manifest:
    schema_version: str
    created_by: dict[str, str]
    datasets: dict[str, DatasetEntry] = field(default_factory=dict)
    shards: list[ShardEntry] = field(default_factory=list)
    frame_settings: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def new(cls) -> Manifest:
        return cls(get_schema().version, {"tool": "unihumotion", "version": __version__})

    @classmethod
    def from_dict(cls, raw: dict[str, Any], where: str | Path) -> Manifest:
        if not isinstance(raw, dict) or "schema_version" not in raw:
            raise UnihumotionError("not a unihumotion manifest (no schema_version)", where)
        check_version(raw["schema_version"], where)
        known = {"schema_version", "created_by", "datasets", "shards", "frame_settings"}
        for key in set(raw) - known:
            warnings.warn(f"{where}: unknown manifest key {key!r} ignored", stacklevel=2)
        try:
            datasets = {}
            for name, d in raw.get("datasets", {}).items():
                fields = DatasetEntry.__dataclass_fields__
                datasets[name] = DatasetEntry(**{k: v for k, v in d.items() if k in fields})
            shards = [ShardEntry(**s) for s in raw.get("shards", [])]
            m = cls(str(raw["schema_version"]), dict(raw.get("created_by", {})), datasets, shards,
                    dict(raw.get("frame_settings", {})))
        except TypeError as err:
            raise UnihumotionError(f"malformed manifest: {err}", where) from None
        for s in m.shards:
            if s.dataset not in m.datasets:
                raise UnihumotionError(f"shard {s.path} belongs to unknown dataset {s.dataset!r}", where)
        return m

    @classmethod
    def load(cls, out: str | Path) -> Manifest:
        path = Path(out) / MANIFEST
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise UnihumotionError("no manifest.json: not a converted dataset directory", out) from None
        except (OSError, json.JSONDecodeError) as err:
            raise UnihumotionError(f"unreadable manifest: {err}", path) from None
        return cls.from_dict(raw, path)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema_version": self.schema_version,
            "created_by": self.created_by,
            "datasets": {k: asdict(v) for k, v in sorted(self.datasets.items())},
            "shards": [asdict(s) for s in sorted(self.shards, key=lambda s: s.path)],
            "frame_settings": dict(sorted(self.frame_settings.items())),
        }

    def save(self, out: str | Path) -> None:
        path = Path(out) / MANIFEST
        tmp = path.with_name(f".{MANIFEST}.tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)

    def drop_dataset(self, dataset: str) -> None:
        self.datasets.pop(dataset, None)
        self.shards = [s for s in self.shards if s.dataset != dataset]

    def shards_of(self, kind: str, dataset: str | None = None, split: str | None = None,
                  setting: str | None = None) -> list[ShardEntry]:
        return [s for s in self.shards if s.kind == kind and (dataset is None or s.dataset == dataset)
                and (split is None or s.split == split) and (setting is None or s.setting == setting)]
