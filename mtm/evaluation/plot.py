"""Figures like the paper's, in world coordinates (``mtm plot``). Needs matplotlib (extra ``plot``).

A window figure shows the ego's observed track, its ground truth, every predicted mode (one legend entry each: the
mode's number, as in ``mtm predict``'s ``traj``, and its probability; the best-scored one bold), the baselines asked
for (labelled as baselines) and the other agents the model saw. Where the ego has 3D pose the same axes are 3D: the
tracks lie on the ground (the ego's lowest joint) and the ego's skeleton stands beside its track at the last
observed frame and at two predicted times (prediction and ground truth; bones from the schema). Titles give times
in seconds.

``scene=True`` draws, per window, every agent that has a window of its own at the same start frame of the same
sequence as ego, with its predictions, in one figure (agents present without a window of their own in grey).
``gif`` animates one window (or its scene) frame by frame at the window's rate (matplotlib's pillow writer).

Predictions are turned into world coordinates by :func:`mtm.inference.predict.to_world` and :func:`mtm.inference.predict.world_pose`,
exactly as ``mtm predict`` writes them; observed tracks and ground truth are the reader's world coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unihumotion.schema import get_schema

from ..checkpoint import load_checkpoint
from ..config import Config, ConfigError
from ..data import Source, open_data, open_sources, prepare
from ..inference.loading import model_from_checkpoint
from ..inference.predict import to_world, world_pose
from ..model.baselines import ConstantVelocity
from ..outputs import check_writable, write_atomic

BASELINES = {"cv": "constant velocity"}  # --baseline NAME -> its label (drawn as "<label> (baseline)")
MAX_WINDOWS = 12  # rows of one figure
DPI_RANGE = (10, 1200)
POSE_TIMES = (0.5, 1.0)  # predicted skeletons at these fractions of the pose horizon


@dataclass
class WindowView:
    """One window, ready to draw: everything in world metres, NaN where absent, agent 0 the ego."""

    dataset: str
    sequence: str
    ego: int
    start_frame: int
    time: float  # seconds of the window's first frame in its sequence
    fps: float
    obs_frames: int
    pred_frames: int
    agent_ids: np.ndarray  # (A,)
    traj: np.ndarray  # (A, T, 2): the agents the model saw (with scene: every agent present)
    pose: np.ndarray | None = None  # (T, J, 3) the ego's pose; None where the split has no 3D pose
    modes: np.ndarray | None = None  # (K, Tp, 2); None without a model
    scores: np.ndarray | None = None  # (K,) probabilities
    pred_pose: np.ndarray | None = None  # (Tpp, J, 3); None where no pose is predicted
    baselines: dict[str, np.ndarray] = field(default_factory=dict)  # label -> (Tp, 2)

    @property
    def best(self) -> int | None:
        return None if self.scores is None else int(np.argmax(self.scores))

    @property
    def has_pose(self) -> bool:
        return self.pose is not None and bool(np.isfinite(self.pose).all(-1).any())

    @property
    def ground(self) -> float:
        """Height the tracks are drawn at in 3D: the ego's lowest joint over the window (0 without pose), since
        some sources' world frames (JTA's level camera) do not put the ground at z = 0."""
        zs = [p[..., 2] for p in (self.pose, self.pred_pose) if p is not None and np.isfinite(p[..., 2]).any()]
        return float(min(np.nanmin(z) for z in zs)) if zs else 0.0

    @property
    def last_observed(self) -> np.ndarray:
        """The ego's last observed position (2,), NaN if it has none."""
        seen = np.flatnonzero(np.isfinite(self.traj[0, :self.obs_frames]).all(-1))
        return self.traj[0, seen[-1]] if len(seen) else np.full(2, np.nan, np.float32)

    def timing(self) -> str:
        return (f"observed {_s(self.obs_frames / self.fps)} s, predicted {_s(self.pred_frames / self.fps)} s "
                f"at {_s(self.fps)} fps")


def _s(x: float) -> str:
    """Seconds (or a rate) for a title: 3.6, 4.8, 2.5, 0.04."""
    return f"{round(x, 2):g}"


# ---------------------------------------------------------------------------------------------------- data
def collect(data: Any, *, checkpoint: str | Path | None = None, split: str = "test", setting: str = "",
            dataset: str = "", windows: Sequence[int] = (0,), baselines: Sequence[str] = (), scene: bool = False,
            verify: bool = True) -> list[list[WindowView]]:
    """The views to draw: per window index, ``[that window]`` or, with ``scene``, that window then every other
    window of the same sequence and start frame (each its own agent as ego). Without a checkpoint only the
    baselines are drawn (constant velocity when none is named)."""
    unknown = [n for n in baselines if n not in BASELINES]
    if unknown:
        raise ConfigError(f"unknown baseline(s) {', '.join(map(repr, unknown))}; valid: {', '.join(BASELINES)}")
    if not windows:
        raise ConfigError("--window: no window index given")
    model, datasets = None, [dataset] if dataset else []
    if checkpoint is not None:
        ck = load_checkpoint(checkpoint)
        model, cfg = model_from_checkpoint(ck, checkpoint)
        model.eval()
        setting = setting or ck.get("setting", "")  # as mtm predict: the checkpoint's setting and datasets
        datasets = datasets or list(ck.get("datasets", []))
    else:
        cfg = Config()
        baselines = list(baselines) or ["cv"]
    ds = open_data(data, verify)
    sources = open_sources(ds, split, datasets, setting, verify=verify)
    if not sources:
        raise ConfigError(f"no {split!r} windows in {data}")
    src = sources[0]
    bad = [w for w in windows if not 0 <= w < len(src)]
    if bad:
        raise ConfigError(f"window(s) {bad} out of range: {src.name} has {len(src)} windows")
    seqs = src.windows.index["sequence"].to_numpy(zero_copy_only=False)
    starts = src.windows.index["start_frame"].to_numpy()
    groups = []
    for w in windows:
        idx = [w]
        if scene:
            same = np.flatnonzero((seqs == seqs[w]) & (starts == starts[w]))
            idx += [int(i) for i in same if i != w]
        groups.append(_views(src, np.asarray(idx), model, cfg, baselines, float(ds.track_fps(src.dataset)), scene))
    return groups


@torch.no_grad()
def _views(src: Source, idx: np.ndarray, model: Any, cfg: Config, baselines: Sequence[str], track_fps: float,
           every_agent: bool) -> list[WindowView]:
    model_mods = tuple(cfg.model.modalities)
    mods = tuple(dict.fromkeys((*model_mods, "traj", "pose3d")))  # one tuple: the reader's cache serves both calls
    wb = src.windows.batch(idx, modalities=mods, neighbours=cfg.train.neighbours)
    b = prepare(wb, cfg, train=False, modalities=model_mods)  # what load_batch (and mtm predict) give the model
    shown = src.windows.batch(idx, modalities=mods, neighbours=None) if every_agent else wb
    modes = scores = pose = None
    if model is not None:
        o = model(b)
        modes = to_world(b, o["traj"]).permute(0, 2, 1, 3).numpy()  # (W, K, Tp, 2)
        scores = torch.softmax(o["scores"], -1).numpy()
        pose = world_pose(b, o, cfg.train.pose_mode)  # (W, Tpp, J, 3) or None
    base = {f"{BASELINES[n]} (baseline)": to_world(b, ConstantVelocity(predict_pose=False)(b)["traj"])[:, :, 0].numpy()
            for n in baselines}
    traj = np.where(shown.present["traj"][..., None], shown.data["traj"], np.nan) if "traj" in shown.data else \
        np.full(shown.agent_mask.shape + (wb.obs_frames + wb.pred_frames, 2), np.nan, np.float32)
    true_pose = None
    if "pose3d" in wb.data:
        true_pose = np.where(wb.present["pose3d"][:, 0, :, None, None], wb.data["pose3d"][:, 0], np.nan)
    views = []
    for i in range(len(idx)):
        p = None if pose is None else pose[i]
        if p is not None and cfg.train.pose_mode == "root_relative":  # pelvis at 0: stand it on the best mode,
            best = int(scores[i].argmax())  # at the height of the last observed pelvis
            z = _last_finite(true_pose[i, :wb.obs_frames, 0, 2]) if true_pose is not None else np.nan
            at = np.concatenate([modes[i, best, :len(p)], np.full((len(p), 1), z, np.float32)], -1)
            p = p + at[:, None, :]
        if p is not None and not np.isfinite(p).any():
            p = None
        views.append(WindowView(
            src.dataset, str(wb.sequence[i]), int(wb.ego[i]), int(wb.start_frame[i]),
            float(wb.start_frame[i]) / track_fps, float(wb.fps), int(wb.obs_frames), int(wb.pred_frames),
            shown.agent_ids[i][shown.agent_mask[i]], traj[i][shown.agent_mask[i]],
            None if true_pose is None else true_pose[i], None if modes is None else modes[i],
            None if scores is None else scores[i], p, {k: v[i] for k, v in base.items()}))
    return views


def _last_finite(x: np.ndarray) -> float:
    ok = np.flatnonzero(np.isfinite(x))
    return float(x[ok[-1]]) if len(ok) else math.nan


# ---------------------------------------------------------------------------------------------------- drawing
def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError("mtm plot needs matplotlib: pip install 'unihumotion[plot]'") from None
    return plt


def figure(groups: Sequence[Sequence[WindowView]], *, scene: bool = False) -> Any:
    """A matplotlib figure, one row per group of :func:`collect`: the window (3D where the ego has pose) or, with
    ``scene``, every agent as ego in one top view."""
    plt = _pyplot()
    three = [not scene and g[0].has_pose for g in groups]
    fig = plt.figure(figsize=(10, sum(7.0 if t else 6.0 for t in three)), layout="constrained")
    for r, g in enumerate(groups):
        ax = fig.add_subplot(len(groups), 1, r + 1, projection="3d" if three[r] else None)
        if scene:
            draw_scene(ax, g)
        else:
            draw_window(ax, g[0])
    return fig


def _plot(ax: Any, xy: np.ndarray, *args: Any, z: float = 0.0, box: tuple | None = None, **kw: Any) -> Any:
    """A line on the ground plane; a 3D axes gets it at height ``z``, cut (NaN) outside its xy ``box``
    ((x0, x1), (y0, y1)), as mplot3d does not clip lines to its limits."""
    xy = np.array(xy, np.float64).reshape(-1, 2)
    if hasattr(ax, "zaxis"):
        if box is not None:
            out = (xy[:, 0] < box[0][0]) | (xy[:, 0] > box[0][1]) | (xy[:, 1] < box[1][0]) | (xy[:, 1] > box[1][1])
            xy[out] = np.nan
        return ax.plot(xy[:, 0], xy[:, 1], np.full(len(xy), z), *args, **kw)[0]
    return ax.plot(xy[:, 0], xy[:, 1], *args, **kw)[0]


def _skeleton(ax: Any, pose: np.ndarray, **kw: Any) -> Any:
    """One line through every bone of the schema whose two joints are known (NaN rows break it), or None."""
    segs = [np.stack([pose[i], pose[j], np.full(3, np.nan)]) for i, j, _ in get_schema().bones
            if np.isfinite(pose[i]).all() and np.isfinite(pose[j]).all()]
    if not segs:
        return None
    s = np.concatenate(segs)
    return ax.plot(s[:, 0], s[:, 1], s[:, 2], "-", **kw)[0]


def _limits(ax: Any, views: Sequence[WindowView]) -> tuple | None:
    """Equal-scale limits (the same in every frame of an animation); returns the xy box. A 3D axes is fitted to
    the ego: its tracks, modes, baselines and skeletons (other agents are cut at the box); a top view to all."""
    three = hasattr(ax, "zaxis")
    pts = [(v.traj[:1] if three else v.traj).reshape(-1, 2) for v in views]
    pts += [m.reshape(-1, 2) for v in views for m in ([v.modes] if v.modes is not None else []) + list(v.baselines.values())]
    poses = [p for v in views for p in (v.pose, v.pred_pose) if p is not None] if three else []
    pts += [p[..., :2].reshape(-1, 2) for p in poses]
    xy = np.concatenate(pts)
    xy = xy[np.isfinite(xy).all(-1)]
    if not len(xy):
        return None
    lo, hi = xy.min(0) - 0.5, xy.max(0) + 0.5
    if not three:  # the data limits widen to the axes' shape (equal scale); the same in every frame
        ax.update_datalim(np.stack([lo, hi]))
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        return (lo[0], hi[0]), (lo[1], hi[1])
    span = float(max(hi - lo))
    mid = (lo + hi) / 2
    ground = min(v.ground for v in views)
    zs = np.concatenate([p[..., 2].ravel() for p in poses]) if poses else np.zeros(1)
    top = max(float(np.nanmax(zs)) if np.isfinite(zs).any() else ground + 2.0, ground + 0.3 * span)
    box = (mid[0] - span / 2, mid[0] + span / 2), (mid[1] - span / 2, mid[1] + span / 2)
    ax.set_xlim(*box[0])
    ax.set_ylim(*box[1])
    ax.set_zlim(ground, top)
    ax.set_box_aspect((span, span, top - ground))
    return box


def _future(last: np.ndarray, xy: np.ndarray, shown: int) -> np.ndarray:
    """The first ``shown`` predicted positions, joined to the last observed one (nothing before the first)."""
    return np.concatenate([last, xy[:shown]]) if shown else np.empty((0, 2))


def _mode_colours(k: int) -> list[Any]:
    import matplotlib

    cmap = matplotlib.colormaps["YlOrRd"]
    return [cmap(0.95 - 0.55 * r / max(k - 1, 1)) for r in range(k)]  # by rank: dark red = best-scored


def _clock(v: WindowView, upto: int | None) -> str:
    if upto is None:
        return ""
    rel = (upto - (v.obs_frames - 1)) / v.fps
    return f"\nt = {v.time + upto / v.fps:.2f} s ({rel:+.2f} s, {'observed' if rel <= 0 else 'predicted'})"


def _pose_frames(v: WindowView) -> list[int]:
    """Future frame offsets (0 = the first predicted frame) that get a skeleton in a still figure."""
    h = len(v.pred_pose) if v.pred_pose is not None else v.pred_frames
    return sorted({max(0, round(h * f) - 1) for f in POSE_TIMES})


def draw_window(ax: Any, v: WindowView, upto: int | None = None) -> None:
    """One window on ``ax`` (a 3D axes when ``v.has_pose``): frames up to ``upto`` (all when None)."""
    To, T = v.obs_frames, v.obs_frames + v.pred_frames
    cut = T if upto is None else upto + 1
    three = hasattr(ax, "zaxis")
    box = _limits(ax, [v])
    at = {"z": v.ground, "box": box}
    last = v.last_observed[None]
    for a in range(1, len(v.traj)):
        _plot(ax, v.traj[a, :min(cut, To)], "-", color="0.55", lw=1, label="other agents (observed)" if a == 1 else None,
              **at)
        _plot(ax, v.traj[a, To - 1:cut if cut > To else 0], ":", color="0.55", lw=1, label="other agents (future)" if a == 1 else None,
              **at)
    _plot(ax, v.traj[0, :min(cut, To)], "o-", color="tab:blue", ms=3, lw=1.5, label=f"observed ({_s(To / v.fps)} s)",
          **at)
    _plot(ax, v.traj[0, To - 1:cut if cut > To else 0], "o-", color="tab:green", ms=3, lw=1.5, label="ground truth", **at)
    shown = max(0, cut - To)
    if v.modes is not None and v.scores is not None:
        order = np.argsort(-v.scores, kind="stable")
        for rank, (k, colour) in enumerate(zip(order, _mode_colours(len(order)))):
            best = rank == 0
            _plot(ax, _future(last, v.modes[k], shown), "-", color=colour, lw=2.6 if best else 1.2,
                  label=f"mode {k}: p = {v.scores[k]:.2f}" + (" (best-scored)" if best else ""), zorder=4 if best else 3,
                  **at)
    for label, xy in v.baselines.items():
        _plot(ax, _future(last, xy, shown), "x--", color="black", ms=3, lw=1.2, label=label, **at)
    if three:
        _window_poses(ax, v, upto)
        ax.set_zlabel("z (m)")
        ax.view_init(elev=22, azim=-60)
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    ax.set_title(f"{v.dataset} {v.sequence}, ego {v.ego}, window from t = {v.time:.1f} s\n{v.timing()}{_clock(v, upto)}",
                 fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def _window_poses(ax: Any, v: WindowView, upto: int | None) -> None:
    """The ego's skeletons: still, at the last observed frame and at predicted times (prediction and truth);
    animated, at frame ``upto`` (observed or true, and predicted while the model predicts pose)."""
    To = v.obs_frames
    pose = v.pose if v.pose is not None else np.full((To + v.pred_frames, 1, 3), np.nan)
    if upto is None:
        seen = [t for t in range(To) if np.isfinite(pose[t]).all(-1).any()]
        if seen:
            lag = "" if seen[-1] == To - 1 else f" ({_s((seen[-1] - To + 1) / v.fps)} s)"
            _skeleton(ax, pose[seen[-1]], color="tab:blue", lw=1.6, label=f"last observed pose{lag}")
        frames = _pose_frames(v)
        when = ", ".join(f"+{_s((f + 1) / v.fps)}" for f in frames) + " s"
        pred, true = [], []
        for n, f in enumerate(frames):
            alpha = 0.45 + 0.55 * (n + 1) / len(frames)  # later: darker
            if v.pred_pose is not None and f < len(v.pred_pose):
                pred.append(_skeleton(ax, v.pred_pose[f], color="tab:red", lw=1.6, alpha=alpha))
            if To + f < len(pose):
                true.append(_skeleton(ax, pose[To + f], color="tab:green", lw=0.9, alpha=alpha))
        for lines, label in ((pred, f"predicted pose ({when})"), (true, f"true pose ({when})")):
            drawn = [ln for ln in lines if ln is not None]
            if drawn:
                drawn[-1].set_label(label)
        return
    if upto < To:
        _skeleton(ax, pose[upto], color="tab:blue", lw=1.6, label="observed pose")
        return
    f = upto - To
    _skeleton(ax, pose[upto], color="tab:green", lw=0.9, alpha=0.8, label="true pose")
    if v.pred_pose is not None and f < len(v.pred_pose):
        _skeleton(ax, v.pred_pose[f], color="tab:red", lw=1.6, label="predicted pose")


def draw_scene(ax: Any, views: Sequence[WindowView], upto: int | None = None) -> None:
    """Every agent of a scene as ego (``views[0]`` holds every agent present) on a top view: each ego's
    observed track, ground truth (dashed), best-scored mode (bold) and other modes (faint) in its own colour."""
    import matplotlib

    v0 = views[0]
    To, T = v0.obs_frames, v0.obs_frames + v0.pred_frames
    cut = T if upto is None else upto + 1
    shown = max(0, cut - To)
    egos = {v.ego for v in views}
    first = True
    for a, aid in enumerate(v0.agent_ids):
        if int(aid) in egos:
            continue
        _plot(ax, v0.traj[a, :cut], "-", color="0.6", lw=1, label="agents without a window" if first else None)
        first = False
    colours = [c for cmap in ("tab10", "Dark2") for i, c in enumerate(matplotlib.colormaps[cmap].colors)
               if i != 7]  # both palettes' greys (index 7) are the grey of agents without a window
    for i, v in enumerate(views):
        c = colours[i % len(colours)]
        last = v.last_observed[None]
        label = f"agent {v.ego}" + (f": best mode p = {v.scores[v.best]:.2f}" if v.scores is not None else "")
        _plot(ax, v.traj[0, :min(cut, To)], "o-", color=c, ms=2.5, lw=1.5, label=label)
        _plot(ax, v.traj[0, To - 1:cut if cut > To else 0], "--", color=c, lw=1)
        if v.modes is not None:
            for k in range(len(v.modes)):
                best = k == v.best
                _plot(ax, _future(last, v.modes[k], shown), "-", color=c, lw=2.2 if best else 0.8,
                      alpha=1.0 if best else 0.35)
        for xy in v.baselines.values():
            _plot(ax, _future(last, xy, shown), ":", color="black", lw=1.2)
    styles = [(dict(ls="--", lw=1), "ground truth (dashed)")]
    if v0.modes is not None:
        styles += [(dict(ls="-", lw=2.2), "best-scored mode (bold)"), (dict(ls="-", lw=0.8, alpha=0.35),
                                                                       "other modes (faint)")]
    styles += [(dict(ls=":", lw=1.2), f"{name} (dotted)") for name in v0.baselines]
    for style, label in styles:
        ax.plot([], [], color="black", label=label, **style)
    _limits(ax, views)
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    ax.set_title(f"{v0.dataset} {v0.sequence}: {len(views)} agent(s) as ego, window from t = {v0.time:.1f} s\n"
                 f"{v0.timing()}{_clock(v0, upto)}", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def animate(views: Sequence[WindowView], path: str | Path, *, scene: bool = False, dpi: int = 100) -> None:
    """Write one window (or, with ``scene``, its scene) as an animation, one image per frame of the window,
    observed then predicted, at the window's rate: matplotlib's pillow writer (pillow chooses the format from
    ``path``'s suffix). Not atomic by itself: :func:`plot_windows` writes to a temporary file."""
    plt = _pyplot()
    from matplotlib.animation import PillowWriter

    v = views[0]
    three = not scene and v.has_pose
    fig = plt.figure(figsize=(10, 7.0 if three else 6.0), layout="constrained")
    ax = fig.add_subplot(1, 1, 1, projection="3d" if three else None)

    def frame(t: int) -> None:
        ax.clear()
        if scene:
            draw_scene(ax, views, upto=t)
        else:
            draw_window(ax, v, upto=t)

    try:
        frame(v.obs_frames + v.pred_frames - 1)  # lay the figure out once, on its fullest frame, then keep it:
        fig.canvas.draw()  # every frame gets the same axes and limits, and no frame pays for the layout
        fig.set_layout_engine("none")
        writer = PillowWriter(fps=v.fps)
        with writer.saving(fig, str(path), dpi):
            for t in range(v.obs_frames + v.pred_frames):
                frame(t)
                writer.grab_frame()
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------------------------------- files
def _figure_format(out: Path) -> str:
    from matplotlib.backend_bases import FigureCanvasBase

    fmt = out.suffix[1:].lower() or "png"
    kinds = FigureCanvasBase.get_supported_filetypes()
    if fmt not in kinds:
        raise ConfigError(f"unknown figure format {fmt!r}; use one of {', '.join(sorted(kinds))}", out)
    return fmt


def plot_windows(data: str | Path, out: str | Path | None = None, *, checkpoint: str | Path | None = None,
                 split: str = "test", setting: str = "", dataset: str = "", windows: Sequence[int] = (0,),
                 verify: bool = True, baselines: Sequence[str] = (), dpi: int = 100, scene: bool = False,
                 gif: str | Path | None = None) -> list[Path]:
    """Write the figure of ``windows`` to ``out`` (any matplotlib format, by suffix) and/or the animation of the
    one window to ``gif``, each atomically; returns the paths written. See :func:`collect` for the rest."""
    plt = _pyplot()
    if out is None and gif is None:
        raise ConfigError("nothing to write: give --out FILE (a figure) and/or --gif FILE (an animation)")
    if isinstance(dpi, bool) or not isinstance(dpi, int) or not DPI_RANGE[0] <= dpi <= DPI_RANGE[1]:
        raise ConfigError(f"--dpi must be an integer in {DPI_RANGE[0]}..{DPI_RANGE[1]}, got {dpi!r}")
    if len(windows) > MAX_WINDOWS:
        raise ConfigError(f"--window: {len(windows)} windows; one figure draws at most {MAX_WINDOWS}")
    fmt = _figure_format(Path(out)) if out is not None else ""
    if gif is not None:
        if Path(gif).suffix.lower() != ".gif":
            raise ConfigError("--gif: the animation is a .gif file", gif)
        if len(windows) != 1:
            raise ConfigError(f"--gif animates one window; {len(windows)} given with --window")
    for path in (out, gif):
        if path is not None:
            check_writable(path)
    groups = collect(data, checkpoint=checkpoint, split=split, setting=setting, dataset=dataset, windows=windows,
                     baselines=baselines, scene=scene, verify=verify)
    written = []
    if out is not None:
        fig = figure(groups, scene=scene)
        try:
            written.append(write_atomic(out, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt)))
        finally:
            plt.close(fig)
    if gif is not None:
        written.append(write_atomic(gif, lambda tmp: animate(groups[0], tmp, scene=scene, dpi=dpi)))
    return written
