"""Predictions per window, in world coordinates, with the window ids, to Parquet.

Columns: dataset, split, setting, sequence, ego, start_frame, fps, pred_frames, k, best (index of the best-scored
mode), scores (K), traj (K x Tp x 2 flattened, world metres), pose_frames, pose_mode, pose (Tpp x 39 x 3 flattened:
world metres for the displacement representation, root-relative metres otherwise; null when no pose is predicted).
With ``scenes`` (the source's own benchmark scenes, e.g. Trajnet++ scene records) a ``scene_id`` column follows
``start_frame``. ``--format trajnetpp`` writes the same predictions as Trajnet++ submission files instead
(:func:`write_trajnetpp_predictions`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from unihumotion.reader import UnifiedDataset, rotate_xy

from ..checkpoint import load_checkpoint
from ..config import ConfigError
from ..data import Batch, batches, open_data, open_sources
from ..outputs import check_writable, check_writable_folder, write_atomic
from ..scope import describe, scope_sources, trained_settings, without_split
from .every_agent import every_agent_capable, every_agent_outputs
from .loading import model_from_checkpoint

FORMATS = ("parquet", "trajnetpp")


def to_world(b: Batch, traj: torch.Tensor) -> torch.Tensor:
    """Undo the normalisation of (B, Tp, K, 2) trajectories: rotate back by -angle, add the origin."""
    c, s = torch.cos(-b.angle)[:, None, None], torch.sin(-b.angle)[:, None, None]
    x, y = traj[..., 0], traj[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1) + b.origin[:, None, None, :]


def world_pose(b: Batch, o: dict[str, torch.Tensor], pose_mode: str) -> np.ndarray | None:
    """The ego's predicted pose (B, Tpp, J, 3) turned back from the model's frame (and, for the "displacement"
    pose mode, added to the world pose it counts from); NaN where not predicted, None when no pose is."""
    if "pose" not in o or not bool(o["pose_valid"].any()):
        return None
    p = o["pose"].cpu().numpy()
    angle = b.angle.cpu().numpy()
    if np.any(angle):
        p = rotate_xy(p, -angle)
    if pose_mode == "displacement":
        p = p + b.pose_ref.cpu().numpy()[:, None]
    return np.where(o["pose_valid"].cpu().numpy()[..., None], p, np.nan).astype(np.float32)


COLUMNS = ["dataset", "split", "setting", "sequence", "ego", "start_frame", "scene_id", "fps", "pred_frames", "k",
           "best", "scores", "traj", "pose_frames", "pose_mode", "pose"]


def use_every_agent(model: Any, every_agent: bool | None) -> bool:
    """Whether to predict in every-agent mode: only when asked (True refused for a model that cannot).

    Not the default, on NBA either, though its benchmark scores every player. Trained on the ego's future alone,
    a neighbour's modes come from untrained queries (minADE 3.604 against 1.394 ego only on the NBA sample);
    trained on every agent's (``train.every_agent_loss``), they still trail one ego-only pass per window, 1.491
    against 1.313 (``results/every-agent-nba``). The mode is for speed: 7x per trajectory."""
    if every_agent and not every_agent_capable(model):
        raise ConfigError("every-agent mode needs one model with every agent's queries (model.neighbour_queries = "
                          "true; not an ensemble or --test-mirror)")
    return bool(every_agent)


@torch.no_grad()
def predict(checkpoint: str | Path, data: str | Path, out: str | Path, *, split: str = "test", setting: str = "",
            datasets: Sequence[str] = (), batch_size: int = 64, scenes: bool = False, verify: bool = True,
            fmt: str = "parquet", frame_step: int | None = None, progress: bool | None = False,
            any_setting: bool = False, every_agent: bool | None = None,
            log: Callable[[str], None] | None = None) -> int:
    """Write the predictions to ``out`` (atomically) and return their number; ``verify`` checks the shards'
    sha256 first. ``fmt="trajnetpp"``: ``out`` is a folder of Trajnet++ prediction files instead (see
    :func:`write_trajnetpp_predictions`). Only the frame settings the checkpoint was trained on are predicted
    unless ``setting`` or ``any_setting`` asks for others (:func:`mtm.scope.scope_sources`); ``log`` gets the
    lines naming the skipped ones and the warning for settings unlike training's. ``every_agent``: predict each
    scene's windows from one every-agent pass (:mod:`mtm.inference.every_agent`; None or
    False: one ego-only pass per window, see :func:`use_every_agent`)."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown prediction format {fmt!r}; valid: {', '.join(FORMATS)}")
    if fmt == "parquet":
        check_writable(out)
    else:
        check_writable_folder(out)
    ck = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ck, checkpoint)
    model.eval()
    ds = open_data(data, verify)  # opened once: the Trajnet++ writer reads its window tables too
    sources = _scoped_sources(ds, ck, data, split, setting, any_setting, datasets, scenes, log)
    cols: dict[str, list] = {k: [] for k in COLUMNS if scenes or k != "scene_id"}
    for src in sources:
        every = use_every_agent(model, every_agent)
        scene_ids = src.windows.index["scene_id"].to_numpy() if scenes else None
        for idx, b in batches(src, cfg, batch_size, progress=progress):
            if scene_ids is not None:
                cols["scene_id"].extend(scene_ids[idx].tolist())
            o = every_agent_outputs(model, b)[0] if every else model(b)
            _append_rows(cols, src, b, o, cfg.train.pose_mode)
    types = {"traj": pa.list_(pa.float32()), "scores": pa.list_(pa.float32()), "pose": pa.list_(pa.float32())}
    table = pa.table({k: pa.array(v, type=types.get(k)) for k, v in cols.items()})
    if fmt == "trajnetpp":
        write_trajnetpp_predictions(table, ds, out, frame_step=frame_step)
        return table.num_rows
    write_atomic(out, lambda tmp: pq.write_table(table, tmp))  # a failed run never leaves half a file at OUT
    return table.num_rows


def _scoped_sources(ds: UnifiedDataset, ck: dict, data: str | Path, split: str, setting: str, any_setting: bool,
                    datasets: Sequence[str], scenes: bool, log: Callable[[str], None] | None) -> list:
    """The sources to predict: the split's windows (or scenes) at the frame settings in scope."""
    sources = open_sources(ds, split, list(datasets), setting, scenes=scenes)
    if not sources:
        raise ConfigError(f"no {split!r} {'scenes' if scenes else 'windows'} to predict in {data}")
    scope = scope_sources(sources, ck, setting=setting, any_setting=any_setting, datasets=datasets)
    scope.skipped.update(without_split(ds, split, datasets, ck))
    for line in (scope.warning, scope.skipped_line()):
        if line and log is not None:
            log(line)
    if not scope.sources:
        was = ", ".join(f"{n} ({describe(f)})" for n, f in sorted(trained_settings(ck).items()))
        raise ConfigError(f"no {split!r} {'scenes' if scenes else 'windows'} to predict in {data} at the frame "
                          f"settings the checkpoint was trained on ({was}); --setting NAME or --any-setting "
                          "predicts another")
    return scope.sources


def _append_rows(cols: dict[str, list], src: Any, b: Batch, o: dict[str, torch.Tensor], pose_mode: str) -> None:
    """One row per window of ``b`` (the model's outputs ``o``) onto the columns."""
    traj = to_world(b, o["traj"]).permute(0, 2, 1, 3)  # (B, K, Tp, 2)
    pose = world_pose(b, o, pose_mode)
    for i in range(b.size):
        cols["dataset"].append(src.dataset)
        cols["split"].append(src.split)
        cols["setting"].append(src.setting)
        cols["sequence"].append(str(b.meta["sequence"][i]))
        cols["ego"].append(int(b.meta["ego"][i]))
        cols["start_frame"].append(int(b.meta["start_frame"][i]))
        cols["fps"].append(float(b.fps))
        cols["pred_frames"].append(int(b.pred_frames))
        cols["k"].append(int(traj.shape[1]))
        cols["best"].append(int(o["scores"][i].argmax()))
        cols["scores"].append(torch.softmax(o["scores"][i], 0).tolist())
        cols["traj"].append(traj[i].reshape(-1).tolist())
        has = pose is not None and bool(o["pose_valid"][i].any())
        cols["pose_frames"].append(int(b.pose_pred_frames) if has else 0)
        cols["pose_mode"].append(pose_mode)
        cols["pose"].append(np.asarray(pose[i]).reshape(-1).tolist() if has else None)


def write_trajnetpp_predictions(table: pa.Table, data: str | Path | UnifiedDataset, out: str | Path, *,
                                frame_step: int | None = None) -> list[Path]:
    """Predictions (the Parquet layout of :func:`predict`) as Trajnet++ submission files: ``out/<sequence>.ndjson``
    per sequence, i.e. per input file name for Trajnet++ data (a file's sequence is its name).

    Each file holds, per scene, a scene record ``{"scene": {"id", "p", "s", "e", "fps", "tag"}}`` (observed and
    predicted frames) and the primary pedestrian's predicted track records ``{"track": {"f", "p", "x", "y",
    "prediction_number", "scene_id"}}``, one set per mode, ``prediction_number`` 0 the best-scored mode. Scene ids
    are the source's scene ids for ``--scenes`` predictions, else each window's position in its window table (as
    ``unihumotion export trajnetpp --scenes windows`` numbers them); frames are the source's own frame numbers
    where OUT records them (schema 1.4.0) and ``frame_step`` is None, else OUT's frame numbers times
    ``frame_step`` (default 1), as ``unihumotion export trajnetpp`` writes them. Files are written atomically.
    """
    from unihumotion.export import write_ndjson
    from unihumotion.paths import check_name, inside

    if frame_step is not None and (isinstance(frame_step, bool) or not isinstance(frame_step, int) or frame_step < 1):
        raise ConfigError(f"frame step must be an integer >= 1, got {frame_step!r}")
    ds = open_data(data, verify=False)  # a path, or the dataset predict() opened
    files: dict[str, dict] = {}
    owner: dict[str, tuple[str, str]] = {}
    keys = ["dataset", "split", "setting"]
    groups = table.group_by(keys).aggregate([]).to_pylist() if table.num_rows else []
    for g in groups:
        rows = table.filter(pc.and_(pc.and_(pc.equal(table["dataset"], g["dataset"]),
                                            pc.equal(table["split"], g["split"])),
                                    pc.equal(table["setting"], g["setting"])))
        _trajnet_records(g, rows, ds, frame_step, owner, files)
    paths = {seq: inside(out, f"{check_name(seq, 'sequence name (a Trajnet++ file name)')}.ndjson",
                         "prediction file") for seq in files}  # every name checked before anything is written
    written = []
    for seq, f in files.items():
        cat = {k: np.concatenate(v) for k, v in f.items() if k != "scenes"}
        written.append(write_ndjson(paths[seq], cat["f"], cat["p"], cat["x"], cat["y"], f["scenes"],
                                    prediction_number=cat["pn"], scene_id=cat["sid"]))
    return written


def _trajnet_records(g: dict, rows: pa.Table, ds: UnifiedDataset, frame_step: int | None,
                     owner: dict[str, tuple[str, str]], files: dict[str, dict]) -> None:
    """The scene and track records of one (dataset, split, setting)'s prediction ``rows``, onto ``files`` (per
    sequence); ``owner`` names the (dataset, setting) each sequence's file belongs to."""
    from unihumotion.export import TrajnetScene, scene_sub_tags

    has_scenes = "scene_id" in rows.column_names
    ws = ds.windows(g["dataset"], g["split"], g["setting"], scenes=has_scenes)
    obs, step, idx = ws.setting.obs_frames, ws.step, ws.index
    if has_scenes:
        tags = {(s, i): (t, scene_sub_tags(u)) for s, i, t, u in zip(
            idx["sequence"].to_pylist(), idx["scene_id"].to_pylist(), idx["tag"].to_pylist(),
            idx["sub_tags"].to_pylist())}
    else:
        position = {k: i for i, k in enumerate(zip(idx["sequence"].to_pylist(), idx["ego"].to_pylist(),
                                                   idx["start_frame"].to_pylist()))}
    r = rows.to_pydict()
    for i, seq in enumerate(r["sequence"]):
        if owner.setdefault(seq, (g["dataset"], g["setting"])) != (g["dataset"], g["setting"]):
            a, b = owner[seq], (g["dataset"], g["setting"])
            raise ConfigError(f"predictions of {a[0]}/{a[1]} and {b[0]}/{b[1]} both name sequence {seq!r}, one "
                              "Trajnet++ file: choose one with --datasets / --setting")
        ego, start, tp, k = r["ego"][i], r["start_frame"][i], r["pred_frames"][i], r["k"][i]
        if has_scenes:
            sid = r["scene_id"][i]
            tag, subs = tags.get((seq, sid), (0, ()))
        else:
            sid, tag, subs = position[(seq, ego, start)], 0, ()
        f = files.setdefault(seq, {"scenes": [], "f": [], "x": [], "y": [], "pn": [], "sid": [], "p": []})
        ends = np.array([start, start + (obs + tp - 1) * step])
        frames = start + (obs + np.arange(tp)) * step
        if frame_step is None and ds.source(g["dataset"], g["split"], seq) is not None:
            ends, frames = (ds.source_frames(g["dataset"], g["split"], seq, v) for v in (ends, frames))
        else:
            ends, frames = ends * (frame_step or 1), frames * (frame_step or 1)
        f["scenes"].append(TrajnetScene(sid, ego, int(ends[0]), int(ends[1]), r["fps"][i], tag, subs))
        traj = np.asarray(r["traj"][i], np.float32).reshape(k, tp, 2)
        order = np.argsort(-np.asarray(r["scores"][i]), kind="stable")
        for m, mode in enumerate(order):
            f["f"].append(frames)
            f["x"].append(traj[mode, :, 0])
            f["y"].append(traj[mode, :, 1])
            f["pn"].append(np.full(tp, m))
            f["sid"].append(np.full(tp, sid))
            f["p"].append(np.full(tp, ego))
