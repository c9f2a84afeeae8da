"""Configuration: three dataclasses (model, masks, training) loaded from TOML and validated.

A config file has up to three tables, ``[model]``, ``[mask]`` and ``[train]``; every key is optional and
defaults to the paper's values. Sizes that depend on the data (joints, max fps) default to the schema.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from unihumotion.errors import UnihumotionError
from unihumotion.schema import get_schema

MODALITIES = ("traj", "bbox3d", "bbox2d", "pose3d", "pose2d")


class ConfigError(UnihumotionError):
    """A config file or value that cannot be used."""


@dataclass
class ModelConfig:
    d_model: int = 128
    n_heads: int = 4
    d_ff: int = 512
    dropout: float = 0.1
    cmt_layers: int = 6  # cross-modality transformer, per agent
    social_layers: int = 4  # social transformer, over all agents
    k_modes: int = 20
    modalities: list[str] = field(default_factory=lambda: list(MODALITIES))  # inputs the model accepts
    predict_pose: bool = True  # deterministic 3D pose head for the ego
    num_joints: int = 0  # 0 = the schema's joint count
    max_fps: int = 0  # 0 = the schema's max_fps (the time grid is at this rate)
    max_obs_seconds: float = 4.0  # sizes of the bi-directional time tables
    max_pred_seconds: float = 6.0
    max_agents: int = 64  # rows of the agent-identity table
    pose_obs_seconds: float = 0.0  # pose tokens over the last N s of observation, 0 = all observed frames
    pose_pred_seconds: float = 1.0  # pose predicted over the first N s of the future, 0 = whole horizon
    pixel_scale: float = 0.01  # 2D boxes and 2D pose (pixels) are multiplied by this
    cv_anchor: bool = False  # trajectory modes are offsets from the ego's constant-velocity extrapolation
    anchor_time_scale: bool = False  # with cv_anchor: offsets = head output x seconds ahead (a mean-velocity correction)
    heading_frame: bool = False  # rotate each scene so the ego's last observed step points along +x (train and eval)

    def resolved(self) -> ModelConfig:
        """Copy with schema-dependent zeros filled in."""
        schema = get_schema()
        out = ModelConfig(**asdict(self))
        if out.num_joints == 0:
            out.num_joints = schema.num_joints
        if out.max_fps == 0:
            out.max_fps = schema.max_fps
        return out


@dataclass
class MaskConfig:
    enabled: bool = True  # pre-training masks; never applied at evaluation
    spatial: bool = True  # r_s ~ U(spatial_min, spatial_max) of pose joints dropped, drawn per sample
    spatial_min: float = 0.0
    spatial_max: float = 1.0
    temporal_ratio: float = 0.1  # r_t: trajectory and box frames dropped
    modality_drop_prob: float = 0.3  # per agent, each of bbox3d/bbox2d/pose3d/pose2d dropped whole


@dataclass
class TrainConfig:
    datasets: list[str] = field(default_factory=list)  # empty = every dataset in OUT
    weights: list[float] = field(default_factory=list)  # sampling weight per dataset, empty = by size
    setting: str = ""  # frame setting; empty = every setting each dataset has
    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 32
    epochs: int = 60
    lr: float = 1e-4
    lr_drop_fraction: float = 0.8  # lr x lr_drop_factor after this fraction of the steps
    lr_drop_factor: float = 0.1
    grad_clip: float = 1.0
    seed: int = 0
    neighbours: int = 8
    pose_mode: str = "displacement"  # "displacement" (per-joint since last obs, as the reference) or "root_relative"
    rotate: bool = False  # random rotation about z in training
    w_traj: float = 1.0
    w_score: float = 0.1
    w_pose: float = 1.0
    val_every: int = 1  # epochs
    val_batches: int = 0  # 0 = the whole val split
    save_every: int = 200  # steps between last.pt writes
    log_every: int = 10
    max_steps: int = 0  # 0 = epochs decide
    max_minutes: float = 0.0


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(raw: dict[str, Any], where: str = "config") -> Config:
        known = {"model": ModelConfig, "mask": MaskConfig, "train": TrainConfig}
        parts: dict[str, Any] = {}
        for key in raw:
            if key not in known:
                raise ConfigError(f"{where}: unknown table [{key}]; known: {', '.join(known)}")
        for name, cls in known.items():
            table = raw.get(name, {})
            names = {f.name: f for f in fields(cls)}
            for key in table:
                if key not in names:
                    raise ConfigError(f"{where}: unknown key {name}.{key}; known: {', '.join(names)}")
            parts[name] = cls(**table)
        cfg = Config(**parts)
        cfg.validate(where)
        return cfg

    def validate(self, where: str = "config") -> None:
        m, k, t = self.model, self.mask, self.train
        checks = [
            (m.d_model > 0 and m.d_model % m.n_heads == 0, "model.d_model must be a positive multiple of n_heads"),
            (m.cmt_layers >= 0 and m.social_layers >= 1, "model.social_layers must be >= 1, cmt_layers >= 0"),
            (m.k_modes >= 1, "model.k_modes must be >= 1"),
            (0.0 <= m.dropout < 1.0, "model.dropout must be in [0, 1)"),
            (set(m.modalities) <= set(MODALITIES) and "traj" in m.modalities,
             f"model.modalities must include traj and be among {', '.join(MODALITIES)}"),
            (m.max_obs_seconds > 0 and m.max_pred_seconds > 0, "model.max_obs/pred_seconds must be > 0"),
            (m.max_agents >= 1 + t.neighbours, "model.max_agents must be >= 1 + train.neighbours"),
            (0.0 <= k.spatial_min <= k.spatial_max <= 1.0, "mask.spatial_min <= spatial_max in [0, 1]"),
            (0.0 <= k.temporal_ratio < 1.0, "mask.temporal_ratio must be in [0, 1)"),
            (0.0 <= k.modality_drop_prob <= 1.0, "mask.modality_drop_prob must be in [0, 1]"),
            (t.batch_size >= 1 and t.epochs >= 1, "train.batch_size and train.epochs must be >= 1"),
            (t.lr > 0, "train.lr must be > 0"),
            (t.pose_mode in ("displacement", "root_relative"), "train.pose_mode: displacement or root_relative"),
            (not t.weights or len(t.weights) == len(t.datasets), "train.weights needs one weight per dataset"),
            (all(w >= 0 for w in t.weights), "train.weights must be >= 0"),
            (t.neighbours >= 0, "train.neighbours must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"{where}: {msg}")


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML file, or a shipped config by name ("tiny", "pretrain", ...); None = defaults."""
    if path is None:
        return Config()
    p = Path(path)
    if not p.exists() and not p.suffix:
        shipped = resources.files("mtm") / "configs" / f"{path}.toml"
        if shipped.is_file():
            return Config.from_dict(tomllib.loads(shipped.read_text()), where=f"{path}.toml")
        raise ConfigError(f"no config file {path!r} and no shipped config of that name; shipped: {', '.join(shipped_configs())}")
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return Config.from_dict(raw, where=str(p))


def shipped_configs() -> list[str]:
    return sorted(f.name[:-5] for f in (resources.files("mtm") / "configs").iterdir() if f.name.endswith(".toml"))
