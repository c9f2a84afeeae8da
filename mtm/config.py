"""Configuration: three dataclasses (model, masks, training) loaded from TOML and validated.

A config file has up to three tables, ``[model]``, ``[mask]`` and ``[train]``; every key is optional and
defaults to the paper's values. Sizes that depend on the data (joints, max fps) default to the schema.
Types are checked against the dataclass fields before anything else happens (an integer field takes no float,
string or bool; a float field takes an integer; lists hold their declared item type), then the values' ranges;
each problem is one line naming the file and the key.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from unihumotion.errors import UnihumotionError
from unihumotion.paths import check_name
from unihumotion.schema import get_schema, model_modalities

MODALITIES = model_modalities()  # the schema's modalities less the auxiliary ones (visibility)


class ConfigError(UnihumotionError):
    """A config file or value that cannot be used."""


_TYPE_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
_PLURAL = {int: "integers", float: "numbers", bool: "booleans", str: "strings"}
INIT_HEADS = ("mode_mean", "random")  # train.init_heads
MAX_INT = 2**31 - 1  # sizes, counts and seeds beyond this are typos, not requests


def _checked(value: Any, tp: Any, key: str, where: str) -> Any:
    """``value`` if it has type ``tp`` (an int is taken, as a float, for a float field); else the one-line error."""
    if get_origin(tp) is list:
        (item,) = get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} must be a list of {_PLURAL[item]}, got {_show(value)}")
        return [_checked(v, item, f"{key}[{i}]", where) for i, v in enumerate(value)]
    ok = isinstance(value, tp) and (tp is bool or not isinstance(value, bool))
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        ok = abs(value) <= 1e300
        value = float(value) if ok else value
    if not ok:
        raise ConfigError(f"{where}: {key} must be {_TYPE_WORDS[tp]}, got {_show(value)} ({type(value).__name__})")
    if tp is float and not math.isfinite(value):
        raise ConfigError(f"{where}: {key} must be finite, got {value!r}")
    if tp is int and not -MAX_INT <= value <= MAX_INT:
        raise ConfigError(f"{where}: {key} = {_show(value)} is out of range (at most {MAX_INT} in size)")
    return value


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_fields(obj: Any, prefix: str, where: str) -> None:
    """Type-check (and coerce ints to floats in float fields of) a config dataclass in place."""
    hints = get_type_hints(type(obj))
    for f in fields(obj):
        setattr(obj, f.name, _checked(getattr(obj, f.name), hints[f.name], f"{prefix}.{f.name}", where))


def dataclass_from_table(cls: type, raw: Any, prefix: str, where: str) -> Any:
    """A config or recipe dataclass from the TOML table ``[prefix]``: unknown keys and wrong types are one line
    naming the file and key (a ``dict[str, float]`` field holds numbers; a list of dataclasses is ``[[prefix.key]]``)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: [{prefix}] must be a table, got {_show(raw)} ({type(raw).__name__})")
    names = [f.name for f in fields(cls)]
    hints = get_type_hints(cls)
    kw: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in names:
            raise ConfigError(f"{where}: unknown key {prefix}.{key}; known: {', '.join(names)}")
        tp, name = hints[key], f"{prefix}.{key}"
        if get_origin(tp) is dict:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {name} must be a table, got {_show(value)} ({type(value).__name__})")
            if get_args(tp)[1] is float:
                value = {k: _checked(v, float, f"{name}.{k}", where) for k, v in value.items()}
            kw[key] = dict(value)
        elif get_origin(tp) is list and isinstance(get_args(tp)[0], type) and hasattr(get_args(tp)[0], "__dataclass_fields__"):
            if not isinstance(value, list):
                raise ConfigError(f"{where}: {name} must be an array of tables ([[{name}]]), got {_show(value)}")
            kw[key] = [dataclass_from_table(get_args(tp)[0], v, f"{name}[{i}]", where) for i, v in enumerate(value)]
        else:
            kw[key] = _checked(value, tp, name, where)
    return cls(**kw)


@dataclass
class ModelConfig:
    """The model. The defaults are the CPU-scale model that beat constant velocity on held-out real Trajnet++ in 14
    minutes on 2 cores (docs/results.md, run I), with only the ego's future queried (``neighbour_queries``); the
    paper's size and model are in the ``*-paper`` configs."""

    d_model: int = 64  # paper: 128
    n_heads: int = 4
    d_ff: int = 256  # paper: 512
    dropout: float = 0.0  # paper: 0.1
    cmt_layers: int = 4  # cross-modality transformer, per agent (paper: 6)
    social_layers: int = 2  # social transformer, over all agents (paper: 4)
    k_modes: int = 1  # paper: 20; one deterministic mode scores best top-1 at this scale
    modalities: list[str] = field(default_factory=lambda: list(MODALITIES))  # inputs the model accepts
    predict_pose: bool = True  # deterministic 3D pose head for the ego
    # false: a pose-only model, with no trajectory token at all (observed or queried), whose trajectory output is the
    # ego's constant-velocity extrapolation: for local (root-relative) data, whose trajectory is zero, where the
    # trajectory tokens would be most of the sequence and carry nothing
    predict_traj: bool = True
    # false (the CPU default): only the ego has trajectory query tokens; neighbours bring their observed tokens alone,
    # so their predicted futures (which no output reads) are not computed: 100 instead of 240 tokens for 8 agents,
    # 10 + 20 frames. true: every agent's future is queried, as the paper's model (the *-paper configs)
    neighbour_queries: bool = False
    num_joints: int = 0  # 0 = the schema's joint count
    max_fps: int = 0  # 0 = the schema's max_fps (the time grid is at this rate)
    max_obs_seconds: float = 4.0  # sizes of the bi-directional time tables
    max_pred_seconds: float = 6.0
    max_agents: int = 64  # rows of the agent-identity table
    pose_obs_seconds: float = 0.0  # pose tokens over the last N s of observation, 0 = all observed frames
    pose_pred_seconds: float = 1.0  # pose predicted over the first N s of the future, 0 = whole horizon
    pixel_scale: float = 0.01  # 2D boxes and 2D pose (pixels) are multiplied by this
    cv_anchor: bool = True  # trajectory modes are offsets from the ego's constant-velocity extrapolation
    heading_frame: bool = True  # rotate each scene so the ego's last observed step points along +x (train and eval)
    # 0: one pose query per (future frame, joint), as the paper. N > 0: one query per joint, whose head gives that
    # joint's offsets from its last observed position at N knots evenly spread over the predicted horizon (linear in
    # between, 0 at the last observation): far fewer tokens, and a zero-velocity anchor in either pose_mode
    pose_query_knots: int = 0
    # 0: one observed pose token per (frame, joint), as the paper. N > 0: one per joint, carrying its last observed
    # position and its offsets from it at N times back over the pose observation (pose_obs_seconds), spaced
    # quadratically (denser near the present), each divided by its time back (the joint's mean velocity since then,
    # m/s): a long history for the price of one token per joint
    pose_history_knots: int = 0
    # with pose_query_knots: each joint's query also carries the motion that followed the past 0.4 s segments most
    # like the last 0.4 s (a softmax over their distances, as HRI's motion attention but without learned keys), and
    # the head adds that motion with a learned gain per knot (from 0): what a repeating motion did after its last cycle
    pose_retrieval: bool = False
    # at evaluation and prediction: the mean of the prediction and the mirrored-back prediction of the mirror image
    # (mtm.inference.wrappers.MirrorAverage), for a model trained on mirrored windows too (train.mirror); twice the compute
    test_mirror: bool = False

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
    weights: list[float] = field(default_factory=list)  # per train.datasets entry (others named: 1); empty: by size
    setting: str = ""  # frame setting; empty = every setting each dataset has
    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 64  # paper: 32
    epochs: int = 7  # paper: 60 (pre-training), 25-50 (fine-tuning)
    lr: float = 1e-3  # paper: 1e-4
    lr_drop_fraction: float = 0.8  # lr x lr_drop_factor after this fraction of the steps
    lr_drop_factor: float = 0.1
    grad_clip: float = 1.0
    ema_decay: float = 0.0  # > 0: checkpoints and validation use an exponential moving average of the weights
    seed: int = 0
    members: int = 1  # > 1: an ensemble trained side by side in processes (seeds seed x members + i); mtm.training.members
    neighbours: int = 8
    pose_mode: str = "displacement"  # "displacement" (per-joint since last obs, as the reference) or "root_relative"
    rotate: bool = False  # random rotation about z in training
    mirror: bool = False  # in training, half the windows mirrored (x negated, left and right joints swapped)
    w_traj: float = 1.0
    w_score: float = 1.0  # paper: 0.1
    w_pose: float = 1.0
    # > 0: every other agent's future is trained too, its WTA and score losses weighted by this (the model then
    # needs model.neighbour_queries); 0: the ego's alone. What makes --every-agent predict (results/every-agent-nba)
    every_agent_loss: float = 0.0
    val_every: int = 1  # epochs
    val_batches: int = 0  # 0 = the whole val split
    save_every: int = 200  # steps between last.pt writes
    log_every: int = 10
    max_steps: int = 0  # 0 = epochs decide
    max_minutes: float = 0.0
    # few-shot: keep only this many training windows (0 = all), drawn over all training sources by subset_seed
    # (nested: the first N of one seeded permutation); subset_scenes draws from the sources' own benchmark scenes
    # (Trajnet++ scene records) instead of every window
    subset: int = 0
    subset_seed: int = 0
    subset_scenes: bool = False
    # this fraction of the training windows (of the subset, when one is drawn: its last positions in the
    # permutation) is the val set instead of the val split, scored before the first step too, so that best.pt is
    # never worse on it than the starting weights (a pre-training); for few-shot fine-tuning
    holdout: float = 0.0
    # how an output head that differs in shape from the --init checkpoint's starts: "mode_mean" starts a one-mode
    # trajectory head as the mean of the checkpoint's K modes (the head is linear, so it predicts the mean of the
    # K trajectories) and any other head at random; "random" starts every such head at random
    init_heads: str = "mode_mean"


@dataclass(frozen=True)
class Removed:
    """A config field this version no longer has: the value its one code path now always takes, the result that
    retired the other, and what a config or checkpoint asking for the other is to be retrained with."""

    kept: Any
    retired_by: str
    retrain: str
    # whether the field decided anything in a config (its raw tables): where it did not, any value of it is taken
    acts: Callable[[dict[str, Any]], bool] = lambda raw: True


def _history_acts(raw: dict[str, Any]) -> bool:
    model = raw.get("model")
    return not isinstance(model, dict) or model.get("pose_history_knots", 0) != 0


# Fields removed in issue 29 (docs/results.md, "Options removed (issue 29)"), the one list of them. A checkpoint or
# config that names one at its kept value, or where it did not act, loads with it dropped; any other value is one
# line. The experiment keys put them back at the recorded value (mtm.experiments.plan._keyed).
REMOVED: dict[tuple[str, str], Removed] = {
    ("model", "anchor_time_scale"): Removed(
        False, "docs/results.md, Real data at CPU scale, run J: ADE / FDE 0.472 / 1.007 against run I's 0.471 / 1.002 "
        "on the held-out Trajnet++ file", "the offsets from constant velocity as they are, not scaled by the time "
        "ahead (no model.anchor_time_scale)"),
    ("model", "pose_history_rates"): Removed(
        True, "docs/results.md, Human3.6M, the second round on S9: 117.0 mm at 1000 ms with the history as mean "
        "velocities against 117.8 as offsets (both mirrored, 3,000 steps)", "the pose history as mean velocities "
        "(no model.pose_history_rates)", acts=_history_acts),
}


def _without_removed(raw: dict[str, Any], where: str) -> dict[str, Any]:
    """``raw`` less the :data:`REMOVED` fields, each at its kept value or where it did not act; any other value is
    one line naming the field, the result that retired it and what to retrain with."""
    out = dict(raw)
    for (table, name), r in REMOVED.items():
        part = out.get(table)
        if not isinstance(part, dict) or name not in part:
            continue
        value = part[name]
        if r.acts(raw) and not (type(value) is type(r.kept) and value == r.kept):
            shown = json.dumps(value) if isinstance(value, bool | int | float | str) else _show(value)
            raise ConfigError(f"{where}: {table}.{name} = {shown} was removed in this version (the result that "
                              f"retired it: {r.retired_by}); retrain with {r.retrain}")
        out[table] = {k: v for k, v in part.items() if k != name}
    return out


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(raw: dict[str, Any], where: str = "config") -> Config:
        """A checked config from its tables; a field of :data:`REMOVED` is dropped at its kept value (an old
        checkpoint's config names every field it had) and refused at any other."""
        known = {"model": ModelConfig, "mask": MaskConfig, "train": TrainConfig}
        parts: dict[str, Any] = {}
        for key in raw:
            if key not in known:
                raise ConfigError(f"{where}: unknown table [{key}]; known: {', '.join(known)}")
        raw = _without_removed(raw, where)
        for name, cls in known.items():
            parts[name] = dataclass_from_table(cls, raw.get(name, {}), name, where)
        cfg = Config(**parts)
        cfg.validate(where)
        return cfg

    def validate(self, where: str = "config") -> None:
        """Types first (one line naming the key), then ranges; raises ConfigError."""
        if not all(isinstance(p, c) for p, c in ((self.model, ModelConfig), (self.mask, MaskConfig),
                                                   (self.train, TrainConfig))):
            raise ConfigError(f"{where}: model, mask and train must be ModelConfig, MaskConfig and TrainConfig")
        for prefix in ("model", "mask", "train"):
            _check_fields(getattr(self, prefix), prefix, where)
        m, k, t = self.model, self.mask, self.train
        for ok, msg in [*_model_checks(m, t), *_mask_checks(k), *_train_checks(t, m)]:
            if not ok:
                raise ConfigError(f"{where}: {msg}")
        for key, names in (("train.datasets", t.datasets), ("train.setting", [t.setting] if t.setting else []),
                           ("train.train_split", [t.train_split]), ("train.val_split", [t.val_split])):
            for n in names:
                check_name(n, key, where)


def _model_checks(m: ModelConfig, t: TrainConfig) -> list[tuple[bool, str]]:
    """The model's ranges (and those it shares with the training), each with its message, in order."""
    schema = get_schema()
    return [
        (m.n_heads >= 1, "model.n_heads must be >= 1"),
        (m.d_model > 0 and m.n_heads >= 1 and m.d_model % m.n_heads == 0,
         "model.d_model must be a positive multiple of n_heads"),
        (m.d_model <= 16384 and m.d_ff <= 65536, "model.d_model must be <= 16384 and model.d_ff <= 65536"),
        (m.d_ff >= 1, "model.d_ff must be >= 1"),
        (m.cmt_layers >= 0 and m.social_layers >= 1, "model.social_layers must be >= 1, cmt_layers >= 0"),
        (m.cmt_layers <= 256 and m.social_layers <= 256, "model.cmt_layers and social_layers must be <= 256"),
        (1 <= m.k_modes <= 1024, "model.k_modes must be in [1, 1024]"),
        (m.num_joints in (0, schema.num_joints), f"model.num_joints must be 0 or the schema's {schema.num_joints}"),
        (0 <= m.max_fps <= 1000, "model.max_fps must be in [0, 1000] (0 = the schema's)"),
        (m.max_obs_seconds <= 3600 and m.max_pred_seconds <= 3600, "model.max_obs/pred_seconds must be <= 3600"),
        (1 <= m.max_agents <= 4096, "model.max_agents must be in [1, 4096]"),
        (m.pose_obs_seconds >= 0 and m.pose_pred_seconds >= 0, "model.pose_obs/pred_seconds must be >= 0"),
        (m.pose_query_knots >= 0, "model.pose_query_knots must be >= 0"),
        (m.pose_history_knots >= 0, "model.pose_history_knots must be >= 0"),
        (not m.pose_retrieval or m.pose_query_knots > 0, "model.pose_retrieval needs model.pose_query_knots > 0"),
        (m.predict_traj or (m.predict_pose and "pose3d" in m.modalities),
         "model.predict_traj = false needs model.predict_pose and pose3d in model.modalities"),
        (m.predict_traj or t.w_traj == t.w_score == 0,
         "model.predict_traj = false leaves nothing for train.w_traj and w_score: set both to 0"),
        (m.pixel_scale > 0, "model.pixel_scale must be > 0"),
        (0.0 <= m.dropout < 1.0, "model.dropout must be in [0, 1)"),
        (set(m.modalities) <= set(MODALITIES) and "traj" in m.modalities,
         f"model.modalities must include traj and be among {', '.join(MODALITIES)}"),
        (m.max_obs_seconds > 0 and m.max_pred_seconds > 0, "model.max_obs/pred_seconds must be > 0"),
        (m.max_agents >= 1 + t.neighbours, "model.max_agents must be >= 1 + train.neighbours"),
    ]


def _mask_checks(k: MaskConfig) -> list[tuple[bool, str]]:
    return [
        (0.0 <= k.spatial_min <= k.spatial_max <= 1.0, "mask.spatial_min <= spatial_max in [0, 1]"),
        (0.0 <= k.temporal_ratio < 1.0, "mask.temporal_ratio must be in [0, 1)"),
        (0.0 <= k.modality_drop_prob <= 1.0, "mask.modality_drop_prob must be in [0, 1]"),
    ]


def _train_checks(t: TrainConfig, m: ModelConfig) -> list[tuple[bool, str]]:
    """The training's ranges (and the mirroring and ensembles' needs of the model), each with its message."""
    return [
        (t.batch_size >= 1 and t.epochs >= 1, "train.batch_size and train.epochs must be >= 1"),
        (t.lr > 0, "train.lr must be > 0"),
        (t.pose_mode in ("displacement", "root_relative"), "train.pose_mode: displacement or root_relative"),
        (not t.weights or len(t.weights) == len(t.datasets), "train.weights needs one weight per dataset"),
        (all(w >= 0 for w in t.weights), "train.weights must be >= 0"),
        (not t.weights or sum(t.weights) > 0, "train.weights must not all be 0"),
        (t.neighbours >= 0, "train.neighbours must be >= 0"),
        (0.0 <= t.lr_drop_fraction <= 1.0, "train.lr_drop_fraction must be in [0, 1]"),
        (t.lr_drop_factor > 0, "train.lr_drop_factor must be > 0"),
        (t.grad_clip > 0, "train.grad_clip must be > 0"),
        (not t.mirror or not {"bbox2d", "bbox3d"} & set(m.modalities),
         "train.mirror handles traj, pose3d and pose2d only: drop the bbox modalities or the mirror"),
        (not m.test_mirror or not {"bbox2d", "bbox3d"} & set(m.modalities),
         "model.test_mirror handles traj, pose3d and pose2d only: drop the bbox modalities or the mirror"),
        (not m.test_mirror or m.k_modes == 1, "model.test_mirror averages two trajectory predictions, which "
         "needs model.k_modes = 1"),
        (t.seed >= 0, "train.seed must be >= 0"),
        (1 <= t.members <= 64, "train.members must be in 1..64"),
        (t.members == 1 or m.k_modes == 1, "train.members > 1 averages the members' trajectories, which needs "
         "model.k_modes = 1"),
        (0.0 <= t.ema_decay < 1.0, "train.ema_decay must be in [0, 1) (0 = no weight average)"),
        (min(t.w_traj, t.w_score, t.w_pose) >= 0, "train.w_traj, w_score and w_pose must be >= 0"),
        (t.every_agent_loss >= 0, "train.every_agent_loss must be >= 0"),
        (t.every_agent_loss == 0 or (m.neighbour_queries and m.predict_traj),
         "train.every_agent_loss > 0 trains every agent's queries: it needs model.neighbour_queries = true"),
        (t.val_every >= 1 and t.log_every >= 1, "train.val_every and train.log_every must be >= 1"),
        (min(t.val_batches, t.save_every, t.max_steps) >= 0, "train.val_batches, save_every and max_steps "
         "must be >= 0"),
        (t.max_minutes >= 0, "train.max_minutes must be >= 0"),
        (t.subset >= 0 and t.subset_seed >= 0, "train.subset and train.subset_seed must be >= 0"),
        (0.0 <= t.holdout < 1.0, "train.holdout must be in [0, 1)"),
        (t.init_heads in INIT_HEADS, f"train.init_heads must be one of {', '.join(INIT_HEADS)}"),
    ]


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML file, or a shipped config by name ("tiny", "trajnetpp", "pretrain-paper", ...); None = defaults."""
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
    return Config.from_dict(read_toml(p), where=str(p))


def read_toml(p: Path) -> dict[str, Any]:
    """The tables of a TOML file (a config or a recipe); one that cannot be read, is not UTF-8 or not TOML is one
    line naming the file (and the line)."""
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        line = e.object[:e.start].count(b"\n") + 1
        raise ConfigError(f"{p}:{line}: not UTF-8 text (byte {e.object[e.start]:#04x})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def shipped_configs() -> list[str]:
    return sorted(f.name[:-5] for f in (resources.files("mtm") / "configs").iterdir() if f.name.endswith(".toml"))
