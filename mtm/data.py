"""From reader windows to model tensors: neighbour selection, normalisation, and batch plans.

Data come only through ``unihumotion.open(OUT)``: a ``WindowSet.batch(indices)`` gives raw world coordinates with
NaN where absent. Here we:
  * keep the ego and up to N neighbours, nearest by distance over the OBSERVED frames only;
  * translate everything so the ego's last observed position is the origin; optionally rotate about z, at random
    (training) or so that the ego's last observed step points along +x (``model.heading_frame``, always);
  * express pose as per-joint displacement since the last observation (as the reference) or root-relative;
  * turn NaN into (zero value, False validity) pairs; the model drops invalid tokens.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from unihumotion.cliutil import progress_bar
from unihumotion.errors import UnihumotionError
from unihumotion.loadtime import parse_setting_name
from unihumotion.reader import ego_transform, heading_angle, nearest_neighbours, rotate_xy, to_frame
from unihumotion.reader import last_valid as _last_valid
from unihumotion.schema import get_schema, model_modalities

from .config import Config, ConfigError

OBS_MODALITIES = model_modalities()  # the inputs a window batch can give the model, from the schema


@dataclass
class Batch:
    """Model input for B scenes of A agent slots (agent 0 = ego), all in the ego-centred frame."""

    fps: float
    obs_frames: int
    pred_frames: int
    pose_obs_frames: int  # the last Tpo observed frames carry pose tokens
    pose_pred_frames: int  # the first Tpp future frames are predicted for pose
    agent_mask: Tensor  # (B, A) bool
    x: dict[str, Tensor]  # observed inputs, zeros where invalid: traj (B,A,To,2), pose3d (B,A,Tpo,J,3), ...
    valid: dict[str, Tensor]  # (B,A,To) for traj/boxes, (B,A,Tpo,J) for pose
    y_traj: Tensor  # (B, Tp, 2) ego future
    y_traj_valid: Tensor  # (B, Tp)
    y_pose: Tensor  # (B, Tpp, J, 3) ego future pose, in the chosen pose representation
    y_pose_valid: Tensor  # (B, Tpp, J)
    origin: Tensor  # (B, 2) world position of the new origin
    angle: Tensor  # (B,) rotation applied about z (radians)
    pose_ref: Tensor  # (B, J, 3) world pose the ego's displacement is counted from (NaN if none)
    meta: dict[str, Any] = field(default_factory=dict)  # dataset, split, setting, sequence, ego, start_frame, agent_ids
    y_agents: Tensor | None = None  # (B, A, Tp, 2) every agent's future (train.every_agent_loss > 0), else None
    y_agents_valid: Tensor | None = None  # (B, A, Tp)

    @property
    def size(self) -> int:
        return int(self.agent_mask.shape[0])

    def map(self, fn: Callable[[Tensor], Tensor]) -> Batch:
        """The batch with ``fn`` applied to every tensor, those of ``x`` and ``valid`` too; the rest as it is."""
        def apply(v: Any) -> Any:
            if isinstance(v, Tensor):
                return fn(v)
            return {k: apply(t) for k, t in v.items()} if isinstance(v, dict) and v is not self.meta else v
        return dataclasses.replace(self, **{f.name: apply(getattr(self, f.name)) for f in dataclasses.fields(self)})

    def to(self, device: torch.device | str) -> Batch:
        return self.map(lambda t: t.to(device, non_blocking=True))


def _take(a: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Gather agent slots sel (W, A') from a (W, A, ...); -1 gives NaN / False."""
    if sel.shape[1] == a.shape[1] and bool((sel == np.arange(sel.shape[1])).all()):
        return a  # every slot kept in place (one agent per window, or no neighbour dropped)
    idx = np.maximum(sel, 0).reshape(sel.shape + (1,) * (a.ndim - 2))
    out = np.take_along_axis(a, idx, 1)
    pad = (sel < 0).reshape(idx.shape)
    return np.where(pad, False if a.dtype == bool else np.nan, out)


# the ego frame (origin, heading rotation) and its helpers are the reader's, shared with users: heading_angle,
# ego_transform, to_frame and rotate_xy in unihumotion.reader (heading_angle stays importable from here)


def mirror_windows(raw: dict[str, np.ndarray], flip: np.ndarray) -> None:
    """Mirror the windows where ``flip`` (W,) is set: x negated on every agent's traj and pose, and each
    left joint swapped with its right twin (the schema's ``left_``/``right_`` names). A mirrored person is as
    plausible as the original, so this doubles the motions seen in training."""
    if not flip.any():
        return
    swap = list(get_schema().mirrored_joints())
    for m in ("traj", "pose3d", "pose2d"):
        if m in raw:
            v = raw[m][flip]
            if m != "traj":
                v = v[..., swap, :]
            v[..., 0] *= -1
            raw[m] = raw[m].copy()  # the reader's arrays stay untouched
            raw[m][flip] = v


def mirror_axis(heading_frame: bool) -> int:
    """The axis of a prepared batch on which world x negated shows: y in the heading frame, x without it."""
    return 1 if heading_frame else 0


def mirror_coords(v: Tensor, axis: int, joints: bool) -> Tensor:
    """``v`` (..., [J,] C) mirrored: coordinate ``axis`` negated and, with ``joints``, each left joint (dim -2)
    swapped with its right twin. Inputs and predictions alike."""
    v = v[..., list(get_schema().mirrored_joints()), :].clone() if joints else v.clone()
    v[..., axis] = -v[..., axis]
    return v


def mirror_batch(b: Batch, heading_frame: bool) -> Batch:
    """The mirror image of a prepared batch, as :func:`mirror_windows` before :func:`prepare` would give it (with no
    random rotation, as at evaluation): trajectories and 3D poses mirrored on :func:`mirror_axis`, 2D poses on
    image x, joint validity swapped with the joints. The targets are left as they are."""
    axis = mirror_axis(heading_frame)
    x, valid = dict(b.x), dict(b.valid)
    for m, ax in (("traj", axis), ("pose3d", axis), ("pose2d", 0)):
        if m in x:
            x[m] = mirror_coords(x[m], ax, joints=m != "traj")
            if m != "traj":
                valid[m] = valid[m][..., list(get_schema().mirrored_joints())]
    return dataclasses.replace(b, x=x, valid=valid)


def pose_frames(cfg: Config, fps: float, obs: int, pred: int) -> tuple[int, int]:
    m = cfg.model
    tpo = obs if m.pose_obs_seconds <= 0 else min(obs, max(1, round(m.pose_obs_seconds * fps)))
    tpp = pred if m.pose_pred_seconds <= 0 else min(pred, max(1, round(m.pose_pred_seconds * fps)))
    return tpo, tpp


def prepare(wb: Any, cfg: Config, *, train: bool = False, rng: np.random.Generator | None = None,
            modalities: Sequence[str] | None = None) -> Batch:
    """WindowBatch (reader) -> Batch. ``rng`` drives the random rotation (training only)."""
    t = cfg.train
    To, Tp, fps = int(wb.obs_frames), int(wb.pred_frames), float(wb.fps)
    wanted = list(modalities or cfg.model.modalities)
    mods = [m for m in wanted if m in wb.data]
    raw = {m: np.asarray(wb.data[m], dtype=np.float32) for m in mods}
    if train and t.mirror and rng is not None:
        mirror_windows(raw, rng.random(len(wb.agent_mask)) < 0.5)
    ok = {}
    for m in mods:
        finite = np.isfinite(raw[m])
        ok[m] = np.asarray(wb.present[m], bool)[..., None] if raw[m].ndim == 5 else np.asarray(wb.present[m], bool)
        ok[m] = ok[m] & (finite.all(-1))  # pose: per joint; others: all components
    agent_mask = np.asarray(wb.agent_mask, bool)
    W = agent_mask.shape[0]
    # asked of the reader but absent from the whole split (left out of wb.data, never allocated there)
    absent = [m for m in wanted if m in tuple(getattr(wb, "absent", ())) and m in OBS_MODALITIES and m not in mods]
    traj_raw = raw["traj"] if "traj" in raw else np.full(agent_mask.shape + (To + Tp, 2), np.nan, np.float32)
    traj_ok = ok.get("traj", np.zeros(agent_mask.shape + (To + Tp,), bool))
    sel = nearest_neighbours(traj_raw, traj_ok, agent_mask, To, t.neighbours)
    ids = getattr(wb, "agent_ids", None)  # the reader's id in each kept slot, -1 for padding (every-agent passes)
    kept_ids = None if ids is None else np.where(sel >= 0, np.take_along_axis(np.asarray(ids), np.maximum(sel, 0), 1), -1)
    raw = {m: _take(v, sel) for m, v in raw.items()}
    ok = {m: _take(v, sel) for m, v in ok.items()}
    amask = sel >= 0

    # origin: the ego's last observed position (last valid observed one if the last frame is missing)
    if "traj" in raw:
        origin = ego_transform(raw["traj"], ok["traj"], To, heading=False)[0]  # (W, 2)
    else:
        origin = np.zeros((W, 2), np.float32)
    angle = rng.uniform(0, 2 * math.pi, W) if (train and t.rotate and rng is not None) else np.zeros(W)
    if cfg.model.heading_frame and "traj" in raw:
        angle = np.mod(angle + heading_angle(raw["traj"], ok["traj"], To), 2 * math.pi)

    J = cfg.model.resolved().num_joints
    norm, pose_ref = _in_ego_frame(raw, ok, origin, angle, cfg, To)
    for m in absent:  # the model sees them as before: zero inputs that are never valid (views, no allocation)
        size = {"traj": (2,), "bbox3d": (7,), "bbox2d": (4,), "pose3d": (J, 3), "pose2d": (J, 2)}[m]
        cells = (W, amask.shape[1], To + Tp)
        norm[m] = np.broadcast_to(np.zeros((), np.float32), cells + size)
        ok[m] = np.broadcast_to(np.zeros((), bool), cells + size[:-1] if len(size) > 1 else cells)
    norm = {m: norm[m] for m in wanted if m in norm}  # the order the modalities were asked in

    meta = {k: getattr(wb, k, None) for k in ("dataset", "split", "setting", "sequence", "ego", "start_frame")}
    meta["agent_ids"] = kept_ids
    return _batch(norm, ok, amask, origin, angle, pose_ref, cfg, fps, To, Tp, meta)


def _in_ego_frame(raw: dict[str, np.ndarray], ok: dict[str, np.ndarray], origin: np.ndarray, angle: np.ndarray,
                  cfg: Config, To: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every modality moved into the ego's frame (trajectories and 3D boxes about ``origin``, turned by
    ``angle``; boxes in pixels and poses about their last observed value, or root-relative), NaN set to 0 with
    ``ok`` (changed in place) saying what is valid; also the ego's 3D pose reference (W, J, 3)."""
    W, J = len(origin), cfg.model.resolved().num_joints
    rotating = bool(np.any(angle))
    norm: dict[str, np.ndarray] = {}
    pose_ref = np.full((W, J, 3), np.nan, np.float32)
    for m, v in raw.items():
        v = v.copy()
        if m in ("traj", "bbox3d"):
            v = to_frame(m, v, origin, angle)
        elif m == "bbox2d":
            v = (v - _last_valid(v, ok[m], To)) * cfg.model.pixel_scale
        elif m in ("pose3d", "pose2d"):
            if cfg.train.pose_mode == "root_relative":
                v = v - v[..., :1, :]
                ok[m] = ok[m] & ok[m][..., :1]
            else:
                ref = _last_valid(v, ok[m], To)  # (W, A, 1, J, C)
                if m == "pose3d":
                    pose_ref = ref[:, 0, 0]
                v = v - ref
            if m == "pose2d":
                v = v * cfg.model.pixel_scale
            elif rotating:
                v = rotate_xy(v, angle)
        ok[m] = ok[m] & np.isfinite(v).all(-1)
        norm[m] = np.nan_to_num(v)
    return norm, pose_ref


def _batch(norm: dict[str, np.ndarray], ok: dict[str, np.ndarray], amask: np.ndarray, origin: np.ndarray,
           angle: np.ndarray, pose_ref: np.ndarray, cfg: Config, fps: float, To: int, Tp: int,
           meta: dict[str, Any]) -> Batch:
    """The model's inputs (the observed frames; pose over its own history) and targets, as tensors."""
    W, J = amask.shape[0], cfg.model.resolved().num_joints
    tpo, tpp = pose_frames(cfg, fps, To, Tp)
    if "pose3d" not in norm or not cfg.model.predict_pose:
        tpp = 0
    x, valid = {}, {}
    for m, v in norm.items():
        lo = To - tpo if m in ("pose3d", "pose2d") else 0
        x[m] = torch.from_numpy(np.ascontiguousarray(v[:, :, lo:To]))
        valid[m] = torch.from_numpy(np.ascontiguousarray(ok[m][:, :, lo:To]))
    if "traj" not in x:
        x["traj"] = torch.zeros(W, amask.shape[1], To, 2)
        valid["traj"] = torch.zeros(W, amask.shape[1], To, dtype=torch.bool)
    y_traj = torch.from_numpy(norm["traj"][:, 0, To:].copy()) if "traj" in norm else torch.zeros(W, Tp, 2)
    y_traj_ok = torch.from_numpy(ok["traj"][:, 0, To:].copy()) if "traj" in norm else torch.zeros(W, Tp, dtype=torch.bool)
    if tpp > 0:
        y_pose = torch.from_numpy(norm["pose3d"][:, 0, To:To + tpp].copy())
        y_pose_ok = torch.from_numpy(ok["pose3d"][:, 0, To:To + tpp].copy())
    else:
        y_pose, y_pose_ok = torch.zeros(W, 0, J, 3), torch.zeros(W, 0, J, dtype=torch.bool)
    return Batch(fps, To, Tp, tpo, tpp, torch.from_numpy(amask), x, valid, y_traj, y_traj_ok, y_pose, y_pose_ok,
                 torch.from_numpy(origin), torch.from_numpy(angle.astype(np.float32)), torch.from_numpy(pose_ref), meta,
                 *_agent_futures(norm, ok, amask, cfg, To))


def _agent_futures(norm: dict[str, np.ndarray], ok: dict[str, np.ndarray], amask: np.ndarray, cfg: Config,
                   To: int) -> tuple[Tensor | None, Tensor | None]:
    """Every agent slot's future (B, A, Tp, 2) and its validity, in the ego's frame, where training needs them
    (``train.every_agent_loss``); else (None, None)."""
    if cfg.train.every_agent_loss <= 0 or "traj" not in norm:
        return None, None
    y = torch.from_numpy(np.ascontiguousarray(norm["traj"][:, :, To:]))
    y_ok = torch.from_numpy(np.ascontiguousarray(ok["traj"][:, :, To:] & amask[:, :, None]))
    return y, y_ok


# ---------------------------------------------------------------------------------------------- sources and plans
@dataclass
class Source:
    dataset: str
    split: str
    setting: str
    windows: Any  # unihumotion WindowSet (or anything with len() and .batch(indices, modalities=...))
    scenes: bool = False  # the source's own benchmark scenes rather than every window
    neighbour_windows: Any = None  # with scenes: every window of the same setting (Col-II predicts neighbours)

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def name(self) -> str:
        return f"{self.dataset}/{self.split}/{self.setting}" + (" scenes" if self.scenes else "")


def open_data(path: Any, verify: bool = True) -> Any:
    """``unihumotion.open(path, verify=verify)``: with ``verify`` the shards' sha256 are checked against the
    manifest (a damaged shard is a one-line error, never silently trained on). An opened dataset passes through."""
    import unihumotion
    from unihumotion.reader import UnifiedDataset

    return path if isinstance(path, UnifiedDataset) else unihumotion.open(path, verify=verify)


def open_sources(path: Any, split: str, datasets: Sequence[str] = (), setting: str = "",
                 scenes: bool = False, verify: bool = True) -> list[Source]:
    """Every (dataset, setting) with windows in ``split`` (with ``scenes``: with source-defined benchmark scenes,
    e.g. Trajnet++ scene records); raises ConfigError naming what is there otherwise. A ``setting`` named as
    :func:`unihumotion.loadtime.setting_name` writes them (``h3.2_f4.8_2.5fps``) that OUT did not write is made
    from the tracks when opened, for every dataset whose track rate it fits. ``path`` is an OUT folder
    (opened with :func:`open_data`) or an already opened dataset."""
    ds = open_data(path, verify)
    names = list(datasets) or list(ds.datasets)
    unknown = [n for n in names if n not in ds.datasets]
    if unknown:
        raise ConfigError(f"dataset(s) {', '.join(unknown)} not in {ds.path}; it has "
                          f"{', '.join(ds.datasets) or 'none'}")
    out = []
    made = None if scenes or not setting else parse_setting_name(setting)  # windows made when loading
    for name in names:
        if split not in ds.splits(name):
            continue
        present = ds.scene_settings(name, split) if scenes else ds.settings(name, split)
        for st in [setting] if setting else present:
            if st in present:
                ws = ds.windows(name, split, st, scenes=scenes)
            elif made is not None:  # h3.2_f4.8_2.5fps: made from the tracks (unihumotion.loadtime), cached in OUT
                try:
                    ws = ds.windows_at(name, split, *made)
                except UnihumotionError as err:
                    if datasets:  # asked for by name: say why it does not fit
                        raise ConfigError(err.message) from None
                    continue  # a dataset whose track rate the setting does not fit
            else:
                continue
            if len(ws) > 0:
                every = ds.windows(name, split, st) if scenes and st in ds.settings(name, split) else None
                out.append(Source(name, split, st, ws, scenes, every))
    return out


class WindowSubset:
    """The windows at positions ``keep`` of a window set, as a window set (few-shot training on N samples)."""

    def __init__(self, base: Any, keep: np.ndarray):
        self.base, self.keep = base, np.asarray(keep, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.keep)

    @property
    def setting(self) -> Any:
        return self.base.setting

    @property
    def index(self) -> Any:
        return self.base.index.take(self.keep)

    def batch(self, indices: Any, modalities: Sequence[str] = OBS_MODALITIES, neighbours: int | None = None) -> Any:
        return self.base.batch(self.keep[np.asarray(indices, dtype=np.int64)], modalities=modalities,
                               neighbours=neighbours)


def subset_sources(sources: Sequence[Source], n: int, seed: int, part: slice = slice(None)) -> list[Source]:
    """Keep ``n`` windows over all ``sources`` together (0: all): the first n of one permutation drawn from
    ``seed``, so that for one seed a smaller subset is inside every larger one. ``part`` keeps only those positions
    of the n (``slice(0, n - h)`` to train on, ``slice(n - h, n)`` held out). Raises ConfigError when the sources
    hold fewer than ``n``."""
    if n <= 0:
        return list(sources)
    sizes = [len(s) for s in sources]
    total = sum(sizes)
    if n > total:
        kind = "scenes" if any(s.scenes for s in sources) else "windows"
        raise ConfigError(f"train.subset = {n}, but only {total} training {kind} in "
                          f"{', '.join(s.name for s in sources) or 'no source'}")
    keep = np.sort(np.random.default_rng(seed).permutation(total)[:n][part])
    bounds = np.cumsum([0, *sizes])
    out = []
    for s, lo, hi in zip(sources, bounds[:-1], bounds[1:]):
        mine = keep[(keep >= lo) & (keep < hi)] - lo
        if len(mine):
            out.append(Source(s.dataset, s.split, s.setting, WindowSubset(s.windows, mine), s.scenes))
    return out


class BatchPlan:
    """Batches for one epoch over several sources, each batch from one source (one frame setting).

    Each batch picks its source with probability proportional to the weights (default: source sizes), and takes the
    next indices of that source's shuffled order. Reshuffled every epoch (``set_epoch``), deterministic from the seed,
    and split across ranks: rank r takes batches r, r + world, ... of a list truncated to a multiple of world.
    """

    def __init__(self, sizes: Sequence[int], batch_size: int, seed: int = 0, weights: Sequence[float] = (),
                 rank: int = 0, world: int = 1, shuffle: bool = True):
        if not sizes or min(sizes) <= 0:
            raise ValueError("a batch plan needs at least one non-empty source")
        self.sizes, self.bs, self.seed = list(sizes), batch_size, seed
        w = np.asarray(weights if len(weights) else sizes, float)
        if w.sum() <= 0:
            raise ValueError("sampling weights sum to zero")
        self.p = w / w.sum()
        self.rank, self.world, self.shuffle, self.epoch = rank, world, shuffle, 0
        self.total = sum(math.ceil(n / batch_size) for n in self.sizes)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def batches(self) -> list[tuple[int, np.ndarray]]:
        if not self.shuffle:
            out = [(i, np.arange(j, min(j + self.bs, n))) for i, n in enumerate(self.sizes) for j in range(0, n, self.bs)]
        else:
            rng = np.random.default_rng([self.seed, self.epoch])
            perms = [rng.permutation(n) for n in self.sizes]
            cursor = [0] * len(self.sizes)
            picks = rng.choice(len(self.sizes), size=self.total, p=self.p)
            out = []
            for i in picks:
                n = self.sizes[i]
                take = min(self.bs, n)
                if cursor[i] + take > n:
                    perms[i], cursor[i] = rng.permutation(n), 0
                out.append((int(i), perms[i][cursor[i]:cursor[i] + take]))
                cursor[i] += take
        usable = len(out) - len(out) % self.world if len(out) >= self.world else len(out)
        return out[:usable][self.rank::self.world]

    def __len__(self) -> int:
        return len(self.batches()) if not self.shuffle else (self.total - self.total % self.world) // self.world \
            if self.total >= self.world else self.total

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return iter(self.batches())


def load_batch(src: Source, idx: np.ndarray, cfg: Config, *, train: bool, rng: np.random.Generator | None = None,
               modalities: Sequence[str] | None = None) -> Batch:
    mods = tuple(modalities or cfg.model.modalities)
    wb = src.windows.batch(np.asarray(idx), modalities=mods, neighbours=cfg.train.neighbours)
    return prepare(wb, cfg, train=train, rng=rng, modalities=mods)


def batches(src: Source, cfg: Config, batch_size: int, max_batches: int = 0,
            modalities: Sequence[str] | None = None,
            indices: np.ndarray | None = None, progress: bool | None = False) -> Iterator[tuple[np.ndarray, Batch]]:
    """Batches over every window of ``src`` in order, or over the window positions ``indices``; ``progress``: a
    bar on stderr (None: when stderr is a terminal, True forces it; see :func:`unihumotion.cliutil.want_progress`)."""
    n = len(src) if indices is None else len(indices)
    if indices is None:
        chunks: Iterator[np.ndarray] = (idx for _, idx in BatchPlan([len(src)], batch_size, shuffle=False))
    else:
        chunks = (indices[j:j + batch_size] for j in range(0, len(indices), batch_size))
    total = -(-n // batch_size)
    with progress_bar(min(total, max_batches) if max_batches else total, src.name, progress, unit="batch") as bar:
        for i, idx in enumerate(chunks):
            if max_batches and i >= max_batches:
                break
            yield idx, load_batch(src, idx, cfg, train=False, modalities=modalities)
            bar.update(1)
