"""Figures like the paper's: observed, predicted (all modes, best-scored bold) and true trajectories, and skeletons
(last observed, predicted and true final pose) when pose is predicted. Needs matplotlib (extra ``plot``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from unihumotion.schema import get_schema

from .baselines import ConstantVelocity
from .checkpoint import load_checkpoint, model_from_checkpoint
from .config import Config, ConfigError
from .data import load_batch, open_sources
from .outputs import check_writable, writing


def plot_windows(data: str | Path, out: str | Path, *, checkpoint: str | Path | None = None, split: str = "test",
                 setting: str = "", dataset: str = "", windows: Sequence[int] = (0,), verify: bool = True) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError("mtm plot needs matplotlib: pip install 'unihumotion[plot]'") from None
    from matplotlib.backend_bases import FigureCanvasBase

    out = Path(out)
    fmt = out.suffix[1:].lower() or "png"
    if fmt not in FigureCanvasBase.get_supported_filetypes():
        raise ConfigError(f"unknown figure format {fmt!r}; use one of "
                          f"{', '.join(sorted(FigureCanvasBase.get_supported_filetypes()))}", out)
    if not windows:
        raise ConfigError("--window: no window index given")
    check_writable(out)
    if checkpoint is not None:
        ck = load_checkpoint(checkpoint)
        model, cfg = model_from_checkpoint(ck, checkpoint)
        setting = setting or ck.get("setting", "")
    else:
        model, cfg = ConstantVelocity(), Config()
    model.eval()
    sources = open_sources(data, split, [dataset] if dataset else [], setting, verify=verify)
    if not sources:
        raise ConfigError(f"no {split!r} windows in {data}")
    src = sources[0]
    bad = [w for w in windows if not 0 <= w < len(src)]
    if bad:
        raise ConfigError(f"window(s) {bad} out of range: {src.name} has {len(src)} windows")
    with torch.no_grad():
        b = load_batch(src, list(windows), cfg, train=False)
        o = model(b)
    has_pose = "pose" in o and bool(o["pose_valid"].any())
    n = len(windows)
    fig, axes = plt.subplots(n, 2 if has_pose else 1, figsize=(10 if has_pose else 5, 4.5 * n), squeeze=False)
    best = o["scores"].argmax(1)
    for r in range(n):
        ax = axes[r, 0]
        x, v = b.x["traj"][r].numpy(), b.valid["traj"][r].numpy()
        for a in range(1, int(b.agent_mask[r].sum())):
            ax.plot(x[a, v[a], 0], x[a, v[a], 1], "-", color="0.6", lw=1, label="neighbours (observed)" if a == 1 else None)
        ax.plot(x[0, v[0], 0], x[0, v[0], 1], "o-", color="tab:blue", ms=3, label="observed")
        y, yv = b.y_traj[r].numpy(), b.y_traj_valid[r].numpy()
        ax.plot(y[yv, 0], y[yv, 1], "o-", color="tab:green", ms=3, label="ground truth")
        modes = o["traj"][r].numpy()  # (Tp, K, 2)
        for k in range(modes.shape[1]):
            ax.plot(modes[:, k, 0], modes[:, k, 1], "-", color="tab:red", alpha=0.25, lw=1)
        kb = int(best[r])
        ax.plot(modes[:, kb, 0], modes[:, kb, 1], "-", color="tab:red", lw=2, label="prediction (best-scored)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{src.dataset} {b.meta['sequence'][r]} ego {b.meta['ego'][r]} frame {b.meta['start_frame'][r]}")
        ax.set_xlabel("x (m, ego frame)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7, loc="best")
        if has_pose:
            _skeletons(axes[r, 1], b, o, r, cfg)
    fig.tight_layout()
    tmp = out.with_name(f".{out.name}.tmp")
    with writing(out):
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(tmp, dpi=100, format=fmt)
            tmp.replace(out)
        finally:
            plt.close(fig)
            if tmp.exists():
                tmp.unlink()


def _skeletons(ax, b, o, r: int, cfg: Config) -> None:
    """Side view (x-z) of the last predicted frame: truth vs prediction, plus the last observed pose."""
    bones = get_schema().bones
    ref = b.pose_ref[r].numpy() if cfg.train.pose_mode == "displacement" else np.zeros_like(b.pose_ref[r].numpy())
    t = int(o["pose"].shape[1]) - 1
    pred = o["pose"][r, t].numpy() + ref
    true = b.y_pose[r, t].numpy() + ref
    ok = (o["pose_valid"][r, t] & b.y_pose_valid[r, t]).numpy()
    last = b.x["pose3d"][r, 0, -1].numpy() + ref
    lok = b.valid["pose3d"][r, 0, -1].numpy()
    for pose, valid, color, label in ((last, lok, "tab:blue", "last observed"), (true, ok, "tab:green", "ground truth"),
                                      (pred, ok, "tab:red", "prediction")):
        first = True
        for i, j, _ in bones:
            if valid[i] and valid[j]:
                ax.plot([pose[i, 0], pose[j, 0]], [pose[i, 2], pose[j, 2]], "-", color=color, lw=1.5,
                        label=label if first else None)
                first = False
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"pose at +{(t + 1) / b.fps:.2f} s (side view)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.legend(fontsize=7)
