"""Evaluation of a model (or a baseline) on one split: metrics per (dataset, setting).

Pose datasets with a forecasting protocol (:data:`mtm.evaluation.metrics.POSE_PROTOCOLS`) are scored in the protocol's local
frame on its joints and horizons; Human3.6M also per action (``by_action``, and ``action_mean``: the mean over
actions), on every window or on HRI's 256 test windows per action (``windows="hri256"``).
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from unihumotion.schema import get_schema

from ..config import Config, ConfigError
from ..data import Batch, Source, batches
from ..inference.every_agent import every_agent_outputs
from ..inference.predict import use_every_agent
from ..inference.wrappers import MirrorAverage
from ..model.baselines import constant_velocity
from .metrics import (
    DEFAULT_MPJPE_MS,
    LED_UNITS,
    POSE_PROTOCOLS,
    ROOT_JOINT,
    MetricAccumulator,
    paired_comparison,
)
from .trajnet_metrics import SceneInteractions

WINDOW_CHOICES = ("all", "hri256")
HRI_SEED = 1234567890  # HRI's find_indices_256 (after SRNN): one RandomState per action, 128 draws per sub-action
_H36M_NAME = re.compile(r"^(?P<subject>[^/]+)/(?P<action>.+?)[_ ](?P<sub>\d+)$")


def h36m_action(sequence: str) -> str:
    """The action of a Human3.6M sequence name (``S11/walking_1`` -> ``walking``; ``S11/Walking 1`` -> ``walking``)."""
    m = _H36M_NAME.match(sequence)
    return (m.group("action") if m else sequence.split("/", 1)[-1]).lower()


def hri256_indices(index: Any, obs_frames: int, pred_frames: int) -> tuple[np.ndarray, dict[str, str]]:
    """Positions in a window index of HRI's Human3.6M test windows: per (subject, action), a RandomState(1234567890)
    draws 128 start frames for sub-action 1 and 128 for sub-action 2 in turn (``find_indices_256``, input 50,
    at 25 fps), each in [16, frames - 150). Sequence lengths come from the windows (every start is a window in
    gap-free mocap). Returns the positions (repeats kept, as HRI) and the actions left out, with the reason."""
    seq = np.asarray(index.column("sequence").to_pylist(), dtype=object)
    start = index.column("start_frame").to_numpy()
    length = obs_frames + pred_frames
    at = {(str(q), int(f)): i for i, (q, f) in enumerate(zip(seq, start))}
    frames: dict[str, int] = {}
    for q, f in zip(seq, start):
        frames[q] = max(frames.get(q, 0), int(f) + length)
    actions: dict[tuple[str, str], dict[str, str]] = {}
    for q in frames:
        m = _H36M_NAME.match(q)
        if m:
            actions.setdefault((m.group("subject"), m.group("action")), {})[m.group("sub")] = q
    picked: list[int] = []
    skipped: dict[str, str] = {}
    for (subject, action), subs in sorted(actions.items()):
        name = f"{subject}/{action}"
        if "1" not in subs or "2" not in subs:
            skipped[name] = f"sub-action {'1' if '1' not in subs else '2'} missing (HRI draws both in turn)"
            continue
        rng = np.random.RandomState(HRI_SEED)
        t1, t2 = frames[subs["1"]] - 150, frames[subs["2"]] - 150
        if min(t1, t2) <= 16:
            skipped[name] = "a sub-action is shorter than 167 frames"
            continue
        for _ in range(128):
            for q, s in ((subs["1"], rng.randint(16, t1)), (subs["2"], rng.randint(16, t2))):
                key = (q, int(s) + 50 - obs_frames)
                if key not in at:
                    raise ConfigError(f"{q}: no window starting at frame {key[1]} for HRI's test windows "
                                     f"(convert with the h36m frame setting and --stride 1)")
                picked.append(at[key])
    return np.asarray(picked, dtype=np.int64), skipped


def perturb_pose(b: Batch, noise_std_mm: float = 0.0, keep_ratio: float = 1.0, seed: int = 0) -> Batch:
    """Robustness inputs (appendix A.4): Gaussian noise (mm) on observed 3D joints, and only a random fraction of the
    joints kept per sample (the others removed from 3D and 2D pose inputs)."""
    g = torch.Generator().manual_seed(seed)
    if noise_std_mm > 0 and "pose3d" in b.x:
        noise = torch.randn(b.x["pose3d"].shape, generator=g) * (noise_std_mm / 1000.0)
        b.x["pose3d"] = b.x["pose3d"] + noise.to(b.x["pose3d"].device) * b.valid["pose3d"][..., None]
    if keep_ratio < 1.0:
        for m in ("pose3d", "pose2d"):
            if m in b.valid:
                B, J = b.valid[m].shape[0], b.valid[m].shape[-1]
                rank = torch.rand(B, J, generator=g).argsort(1).argsort(1)
                kept = (rank < round(keep_ratio * J)).to(b.valid[m].device)
                b.valid[m] = b.valid[m] & kept[:, None, None, :]
    return b


def check_finite_output(out: dict[str, torch.Tensor], b: Batch, idx: np.ndarray, where: str) -> None:
    """Refuse, in one line naming the first window, a prediction holding NaN or an infinity: the inputs are finite
    (zeros where missing), so it is the model's fault, and its metrics would only be nulls."""
    bad = ~torch.isfinite(out["traj"]).flatten(1).all(1) | ~torch.isfinite(out["scores"]).flatten(1).all(1)
    if out.get("pose") is not None and "pose_valid" in out:
        pose_bad = ~torch.isfinite(out["pose"]) & out["pose_valid"][..., None]
        bad |= pose_bad.flatten(1).any(1)
    if bool(bad.any()):
        k = int(torch.nonzero(bad)[0, 0])
        raise ConfigError(f"{where}: the model predicted non-finite values from finite input for {int(bad.sum())} of "
                          f"{len(bad)} windows; first: window {int(idx[k])} (sequence {b.meta['sequence'][k]!r}, "
                          f"ego {b.meta['ego'][k]}): its weights are broken (a diverged training?)")


@torch.no_grad()
def evaluate_source(model: nn.Module, src: Source, cfg: Config, *, batch_size: int = 64, inputs: Sequence[str] | None = None,
                    pose_noise_std: float = 0.0, pose_keep_ratio: float = 1.0,
                    mpjpe_ms: Sequence[int] | None = None, horizons: Sequence[float] | None = None,
                    nba_units: bool = False, max_batches: int = 0, device: torch.device | str = "cpu",
                    paired_cv: bool = False, windows: str = "all", progress: bool | None = False,
                    deadline: float | None = None, refuse_non_finite: bool = True,
                    interactions: bool = False, every_agent: bool | None = False) -> dict[str, Any]:
    """Metrics of ``model`` on every window of ``src`` (``windows="hri256"``: Human3.6M's HRI test windows); with
    ``paired_cv`` also its paired difference from constant velocity on the same windows, with a 95 % interval from
    a bootstrap over agents (``vs_cv``). ``mpjpe_ms`` None: the dataset protocol's horizons (else 160-1000 ms).
    ``deadline`` (a ``time.time()``): after the first batch, none starts that would end past it (each taken to
    last as long as the mean batch so far); the result then has ``cut_short``.
    A prediction holding NaN or an infinity is refused in one line (:func:`check_finite_output`) unless
    ``refuse_non_finite`` is false (training's validation: its metrics are then null). ``interactions``: on the
    source's benchmark scenes with interaction tags (Trajnet++), also Col-I, Col-II and the results per
    interaction sub-category (:class:`mtm.evaluation.trajnet_metrics.SceneInteractions`; Col-II predicts the neighbours too).
    ``every_agent``: each scene's windows scored from one every-agent pass (:mod:`mtm.inference.every_agent`; None
    or False: one ego-only pass per window, see :func:`mtm.inference.predict.use_every_agent`); the result then has
    ``every_agent`` and ``passes`` (windows run)."""
    if windows not in WINDOW_CHOICES:
        raise ConfigError(f"windows must be one of {', '.join(WINDOW_CHOICES)}, got {windows!r}")
    protocol = POSE_PROTOCOLS.get(src.dataset)
    if mpjpe_ms is None or not len(mpjpe_ms):
        mpjpe_ms = protocol.mpjpe_ms if protocol else DEFAULT_MPJPE_MS
    every = use_every_agent(model, every_agent)
    was = model.training
    model.eval()
    w = _WindowGroups(src, windows, interactions)
    run = _Scoring(model, src, cfg, w, inputs, mpjpe_ms, horizons, nba_units, paired_cv, refuse_non_finite, every)
    n_batches = -(-(len(src) if w.picked is None else len(w.picked)) // batch_size)
    n_batches = min(n_batches, max_batches) if max_batches else n_batches
    t_start, cut = time.time(), False
    for i, (idx, b) in enumerate(batches(src, cfg, batch_size, max_batches, indices=w.picked, progress=progress)):
        run.add(idx, perturb_pose(b, pose_noise_std, pose_keep_ratio, seed=i).to(device))
        now = time.time()
        if deadline is not None and i + 1 < n_batches and now + (now - t_start) / (i + 1) >= deadline:
            cut = True  # a time budget (mtm train --max-minutes): the next batch, as long as the mean one so far,
            break  # would end past it; the batches scored so far
    model.train(was)
    res = run.result(batch_size)
    res.update({"dataset": src.dataset, "split": src.split, "setting": src.setting,
                "units": "LED (feet x 28/94)" if nba_units else "m", "windows": "scenes" if src.scenes else "all"})
    _name_groups(res, w, windows)
    if protocol is not None and run.acc is not None and run.acc.ms:
        res["mpjpe_protocol"] = {"description": protocol.description, "frame": "local (root-relative)",
                                 "joints": [get_schema().joints[j] for j in protocol.unified_joints()]}
    extra = {"test_mirror": isinstance(model, MirrorAverage) or None, "inputs": list(inputs) if inputs is not None
             else None, "cut_short": cut or None, "pose_noise_std_mm": pose_noise_std or None,
             "pose_keep_ratio": pose_keep_ratio if pose_keep_ratio < 1 else None,
             "every_agent": every or None, "passes": run.passes if every else None}
    res.update({k: v for k, v in extra.items() if v is not None})
    return res


class _WindowGroups:
    """What the windows of a source are scored by: HRI's picked windows, scene tags or actions, interactions."""

    def __init__(self, src: Source, windows: str, interactions: bool):
        index = src.windows.index if hasattr(src.windows, "index") else None
        self.tags = index["tag"].to_numpy() if index is not None and "tag" in index.column_names else None
        self.picked, self.skipped = None, {}
        if windows == "hri256":
            if src.dataset != "h36m" or index is None:
                raise ConfigError(f"--windows hri256 is Human3.6M's protocol; {src.name} is not h36m")
            self.picked, self.skipped = hri256_indices(index, src.windows.setting.obs_frames,
                                                       src.windows.setting.pred_frames)
            if not len(self.picked):
                raise ConfigError(f"{src.name}: no action has both sub-actions for HRI's 256 test windows")
        self.scenes = (SceneInteractions(src) if interactions and src.scenes and index is not None
                       and "sub_tags" in index.column_names
                       and "traj" in getattr(src.windows, "modalities", ()) else None)  # Col-I/II, sub-categories
        self.actions = None
        if src.dataset == "h36m" and index is not None:
            self.actions = np.asarray([h36m_action(q) for q in index.column("sequence").to_pylist()], dtype=object)

    def groups(self, idx: np.ndarray) -> np.ndarray | None:
        return self.tags[idx] if self.tags is not None else self.actions[idx] if self.actions is not None else None


class _Scoring:
    """The accumulators of one source's evaluation, fed a batch at a time."""

    def __init__(self, model: nn.Module, src: Source, cfg: Config, w: _WindowGroups, inputs: Sequence[str] | None,
                 mpjpe_ms: Sequence[int], horizons: Sequence[float] | None, nba_units: bool, paired_cv: bool,
                 refuse_non_finite: bool, every: bool):
        self.model, self.src, self.cfg, self.w, self.inputs = model, src, cfg, w, inputs
        self.mpjpe_ms, self.horizons, self.units = mpjpe_ms, horizons, LED_UNITS if nba_units else 1.0
        self.paired_cv, self.refuse, self.every = paired_cv, refuse_non_finite, every
        self.protocol = POSE_PROTOCOLS.get(src.dataset)
        self.acc: MetricAccumulator | None = None
        self.cv_acc: MetricAccumulator | None = None
        self.agents: list[str] = []
        self.passes = 0

    def add(self, idx: np.ndarray, b: Batch) -> None:
        if self.acc is None:
            p = self.protocol
            self.acc = MetricAccumulator(b.fps, b.pred_frames, b.pose_pred_frames, self.horizons, self.mpjpe_ms,
                                         self.units, pose_joints=p.unified_joints() if p else None,
                                         pose_root=ROOT_JOINT if p else None,
                                         world_pose=self.cfg.train.pose_mode == "displacement")
            if self.paired_cv:
                self.cv_acc = MetricAccumulator(b.fps, b.pred_frames, 0, self.horizons, (), self.units)
        if self.every:
            out, n = every_agent_outputs(self.model, b, self.inputs)
        else:
            out, n = self.model(b, inputs=self.inputs), b.size
        self.passes += n
        if self.refuse:
            check_finite_output(out, b, idx, self.src.name)
        pose = out.get("pose")
        pose_ok = (b.y_pose_valid & out["pose_valid"]) if pose is not None else None
        self.acc.update(out["traj"], out["scores"], b.y_traj, b.y_traj_valid, pose, b.y_pose, pose_ok,
                        groups=self.w.groups(idx))
        if self.w.scenes is not None:
            self.w.scenes.add(b, idx, out)
        if self.cv_acc is not None:
            cv = constant_velocity(b)[:, :, None]
            self.cv_acc.update(cv, torch.zeros(b.size, 1, device=cv.device), b.y_traj, b.y_traj_valid)
            has = b.y_traj_valid.any(1).cpu().numpy()
            self.agents += [f"{s}/{e}" for s, e, h in zip(b.meta["sequence"], b.meta["ego"], has) if h]

    def result(self, batch_size: int) -> dict[str, Any]:
        res = self.acc.result() if self.acc is not None else {"samples": 0}
        if self.w.scenes is not None and self.acc is not None:
            res.update(self.w.scenes.result(self.acc, self.model, self.cfg, batch_size, self.inputs))
        if self.cv_acc is not None and self.acc is not None:
            res["vs_cv"] = paired_comparison(self.acc, self.cv_acc, np.asarray(self.agents, dtype=object))
        return res


def _name_groups(res: dict[str, Any], w: _WindowGroups, windows: str) -> None:
    """The accumulator's groups under their names: Human3.6M's actions (and their mean), or scene tags."""
    if "by_group" in res and w.actions is not None:  # Human3.6M: per action, and the mean over actions
        res["by_action"] = res.pop("by_group")
        if "group_mean" in res:
            res["action_mean"] = res.pop("group_mean")
        res["hri_windows"] = windows == "hri256"
        if w.skipped:
            res["actions_left_out"] = w.skipped
    elif "by_group" in res:  # the groups are the source's scene tags (Trajnet++: 1 static ... 4 non-interacting)
        res["by_tag"] = res.pop("by_group")
        res.pop("group_mean", None)


def val_score(results: Sequence[dict[str, Any]]) -> float:
    """One number to keep the best checkpoint by: mean over sources of minADE (m) + MPJPE (m) when predicted."""
    vals = []
    for r in results:
        if not r.get("samples"):
            continue
        v = r.get("min_ade") or 0.0
        if r.get("mpjpe") is not None:
            v += r["mpjpe"] / 1000.0
        vals.append(v)
    return float(np.mean(vals)) if vals else float("inf")
