"""Predictions per window, in world coordinates, with the window ids, to Parquet.

Columns: dataset, split, setting, sequence, ego, start_frame, fps, pred_frames, k, best (index of the best-scored
mode), scores (K), traj (K x Tp x 2 flattened, world metres), pose_frames, pose_mode, pose (Tpp x 39 x 3 flattened:
world metres for the displacement representation, root-relative metres otherwise; null when no pose is predicted).
With ``scenes`` (the source's own benchmark scenes, e.g. Trajnet++ scene records) a ``scene_id`` column follows
``start_frame``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from .checkpoint import load_checkpoint, model_from_checkpoint
from .config import ConfigError
from .data import Batch, open_sources
from .evaluate import batches
from .outputs import check_writable, writing


def to_world(b: Batch, traj: torch.Tensor) -> torch.Tensor:
    """Undo the normalisation of (B, Tp, K, 2) trajectories: rotate back by -angle, add the origin."""
    c, s = torch.cos(-b.angle)[:, None, None], torch.sin(-b.angle)[:, None, None]
    x, y = traj[..., 0], traj[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1) + b.origin[:, None, None, :]


@torch.no_grad()
def predict(checkpoint: str | Path, data: str | Path, out: str | Path, *, split: str = "test", setting: str = "",
            datasets: Sequence[str] = (), batch_size: int = 64, scenes: bool = False, verify: bool = True) -> int:
    """Write the predictions to ``out`` (atomically) and return their number; ``verify`` checks the shards'
    sha256 first."""
    check_writable(out)
    ck = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ck, checkpoint)
    model.eval()
    sources = open_sources(data, split, list(datasets) or ck.get("datasets", []), setting or ck.get("setting", ""),
                           scenes=scenes, verify=verify)
    if not sources:
        raise ConfigError(f"no {split!r} {'scenes' if scenes else 'windows'} to predict in {data}")
    names = ["dataset", "split", "setting", "sequence", "ego", "start_frame", "scene_id", "fps", "pred_frames", "k",
             "best", "scores", "traj", "pose_frames", "pose_mode", "pose"]
    cols: dict[str, list] = {k: [] for k in names if scenes or k != "scene_id"}
    for src in sources:
        scene_ids = src.windows.index["scene_id"].to_numpy() if scenes else None
        for idx, b in batches(src, cfg, batch_size):
            if scene_ids is not None:
                cols["scene_id"].extend(scene_ids[idx].tolist())
            o = model(b)
            traj = to_world(b, o["traj"]).permute(0, 2, 1, 3)  # (B, K, Tp, 2)
            pose = None
            if "pose" in o and bool(o["pose_valid"].any()):
                p = o["pose"].clone()
                if cfg.train.pose_mode == "displacement":
                    p = p + b.pose_ref[:, None]
                pose = torch.where(o["pose_valid"][..., None], p, torch.nan)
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
                cols["pose_mode"].append(cfg.train.pose_mode)
                cols["pose"].append(np.asarray(pose[i]).reshape(-1).tolist() if has else None)
    types = {"traj": pa.list_(pa.float32()), "scores": pa.list_(pa.float32()), "pose": pa.list_(pa.float32())}
    table = pa.table({k: pa.array(v, type=types.get(k)) for k, v in cols.items()})
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    with writing(out):
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, tmp)
            tmp.replace(out)  # a failed run never leaves half a file at OUT
        finally:
            if tmp.exists():
                tmp.unlink()
    return table.num_rows
