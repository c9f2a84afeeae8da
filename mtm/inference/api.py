"""The model from Python: ``mtm.load(checkpoint)`` gives a :class:`Predictor`, whose ``predict`` takes a reader
batch or plain arrays and returns K trajectory modes, their scores and (when the model predicts it) the ego's
future 3D pose, in world coordinates. The same numbers as ``mtm predict`` on the same windows.

Plain arrays are one scene: observed positions ``(agents, observed frames, 2)`` in world metres, agent 0 the
ego, NaN where an agent is not seen, at the checkpoint's frame setting; optionally observed 3D poses
``(agents, observed frames, 39, 3)`` in world metres (unified joints, NaN for missing joints).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unihumotion.errors import UnihumotionError
from unihumotion.reader import WindowBatch

from ..checkpoint import load_checkpoint
from ..config import Config
from ..data import OBS_MODALITIES, prepare
from ..model import MultiTransmotion
from .every_agent import every_agent_capable, every_agent_outputs, reframe
from .loading import model_from_checkpoint
from .predict import to_world, world_pose


@dataclass
class Prediction:
    """What :meth:`Predictor.predict` returns. For plain arrays (one scene): ``modes`` (K, Tp, 2) world metres,
    ``scores`` (K,) probabilities (softmax of the model's mode scores; ``best`` is the highest), ``pose``
    (Tpp, J, 3) or None. For a reader batch of W windows each gets a leading W axis. In every-agent mode on plain
    arrays, ``modes`` (N, K, Tp, 2) and ``scores`` (N, K) are the N agents the model keeps (``agents``: their rows
    of the input, the ego first), and ``pose`` the ego's."""

    modes: np.ndarray
    scores: np.ndarray
    pose: np.ndarray | None  # world metres ("displacement" pose_mode) or root-relative metres; NaN: not predicted
    fps: float
    pose_mode: str
    agents: np.ndarray | None = None  # every-agent mode, plain arrays: the input agent (row) of each prediction

    @property
    def best(self) -> np.ndarray | int:
        """Index of the best-scored mode (per window for a batch)."""
        b = self.scores.argmax(-1)
        return int(b) if np.ndim(b) == 0 else b

    @property
    def pred_frames(self) -> int:
        return int(self.modes.shape[-2])


class Predictor:
    """A trained model and the frame settings it was trained on; see :func:`load`."""

    def __init__(self, model: MultiTransmotion, cfg: Config, frame_settings: dict[str, dict[str, Any]],
                 where: str | Path = "checkpoint", device: torch.device | str = "cpu"):
        self.model, self.cfg, self.where = model.to(device).eval(), cfg, str(where)
        self.frame_settings, self.device = dict(frame_settings), torch.device(device)

    def _setting(self, name: str | None) -> dict[str, Any]:
        have = sorted(self.frame_settings)
        if not have:
            raise UnihumotionError("the checkpoint records no frame setting: predict from a reader batch",
                                   self.where)
        if name is None:
            if len(have) != 1:
                raise UnihumotionError(f"the checkpoint was trained on frame settings {', '.join(have) or 'none'}: "
                                       "say which with setting=...", self.where)
            name = have[0]
        if name not in self.frame_settings:
            raise UnihumotionError(f"frame setting {name!r} is not one the checkpoint was trained on "
                                   f"({', '.join(have) or 'none'})", self.where)
        fs = self.frame_settings[name]
        try:
            out = {"obs_frames": int(fs["obs_frames"]), "pred_frames": int(fs["pred_frames"]), "fps": float(fs["fps"])}
        except (KeyError, TypeError, ValueError):
            raise UnihumotionError(f"the checkpoint records no readable frames for setting {name!r}",
                                   self.where) from None
        if min(out.values()) <= 0:
            raise UnihumotionError(f"the checkpoint's frame setting {name!r} has no frames", self.where)
        return out

    @torch.no_grad()
    def predict(self, observed: WindowBatch | Any, pose: Any = None, *, setting: str | None = None,
                every_agent: bool = False) -> Prediction:
        """Predict from a reader :class:`~unihumotion.reader.WindowBatch` (world coordinates, any frame setting
        the model's time tables hold) or from plain arrays: ``observed`` (A, To, 2) and optional ``pose``
        (A, To, J, 3), with To the observed frames of the checkpoint's frame setting (``setting`` picks one when
        it was trained on several). As in training, the model keeps the ego and its ``train.neighbours`` nearest
        agents over the observed frames. A reader batch gives ``mtm predict``'s numbers when it holds the model's
        modalities (the reader's default). ``every_agent`` (a model with every agent's queries): every agent
        from one pass; for a reader batch, each window's ego from the pass of its scene that keeps it, the same
        windows as without (:mod:`mtm.inference.every_agent`)."""
        if every_agent and not every_agent_capable(self.model):
            raise UnihumotionError("every-agent prediction needs a model with every agent's queries "
                                   "(model.neighbour_queries = true)", self.where)
        if isinstance(observed, WindowBatch) or hasattr(observed, "agent_mask"):
            if pose is not None:
                raise UnihumotionError("a reader batch carries its own poses: give pose only with plain arrays")
            if getattr(observed, "origin", None) is not None:
                raise UnihumotionError("this batch is in an ego frame: give the reader's world-coordinate batch")
            return self._run(observed, single=False, every_agent=every_agent)
        return self._run(self._arrays_batch(observed, pose, self._setting(setting)), single=True,
                         every_agent=every_agent)

    def _arrays_batch(self, observed: Any, pose: Any, fs: dict[str, Any]) -> WindowBatch:
        To, Tp, fps = int(fs["obs_frames"]), int(fs["pred_frames"]), float(fs["fps"])
        xy = _array(observed, "observed")
        if xy.ndim != 3 or xy.shape[2] != 2 or xy.shape[0] < 1:
            raise UnihumotionError(f"observed must be (agents, observed frames, 2), got shape {xy.shape}")
        A = xy.shape[0]
        if xy.shape[1] != To:
            raise UnihumotionError(f"observed has {xy.shape[1]} frames; the checkpoint's frame setting observes "
                                   f"{To} ({To / fps:g} s at {fps:g} fps)")
        seen = np.isfinite(xy).all(-1)  # (A, To)
        if not seen[0].any():
            raise UnihumotionError("agent 0 (the ego) has no observed position")
        data = {"traj": _future_nan(xy, Tp)}
        present = {"traj": _future_false(seen, Tp)}
        if pose is not None:
            J = self.model.cfg.num_joints
            p = _array(pose, "pose")
            if p.shape != (A, To, J, 3):
                raise UnihumotionError(f"pose must be (agents, observed frames, joints, 3) = {(A, To, J, 3)}, "
                                       f"got shape {p.shape}")
            data["pose3d"] = _future_nan(p, Tp)
            present["pose3d"] = _future_false(np.isfinite(p).all(-1).any(-1), Tp)
        asked = [m for m in self.cfg.model.modalities if m in OBS_MODALITIES]
        return WindowBatch("arrays", "", "", fps, To, Tp, np.array([""], object), np.zeros(1, np.int64),
                           np.zeros(1, np.int64), np.arange(A, dtype=np.int64)[None], np.full((1, A), "", object),
                           seen.any(1)[None] | (np.arange(A) == 0)[None], data, present,
                           absent=tuple(m for m in asked if m not in data))

    def _run(self, wb: Any, single: bool, every_agent: bool = False) -> Prediction:
        try:
            b = prepare(wb, self.cfg, train=False)
            if every_agent and not single:
                o = every_agent_outputs(self.model, b.to(self.device))[0]
            else:
                o = self.model(b.to(self.device), every_agent=every_agent) if every_agent else self.model(b.to(self.device))
        except ValueError as err:  # frame rates or horizons the model's time tables do not hold
            raise UnihumotionError(f"{err}", self.where) from None
        o = {k: v.cpu() for k, v in o.items()}
        if every_agent and single:
            return self._every_agent_prediction(b, o)
        modes = to_world(b, o["traj"]).permute(0, 2, 1, 3).numpy()  # (B, K, Tp, 2), as mtm predict
        scores = torch.softmax(o["scores"], -1).numpy()
        pose = world_pose(b, o, self.cfg.train.pose_mode)
        if single:
            modes, scores, pose = modes[0], scores[0], None if pose is None else pose[0]
        return Prediction(modes, scores, pose, float(b.fps), self.cfg.train.pose_mode)

    def _every_agent_prediction(self, b: Any, o: dict[str, torch.Tensor]) -> Prediction:
        """One scene's every-agent outputs as a :class:`Prediction` of the agents the model kept, in world metres."""
        ok = o["agents_valid"][0]
        traj = o["agents_traj"][0][ok]  # (N, Tp, K, 2) in the ego's frame
        zero = torch.zeros(traj.shape[0])
        world = reframe(traj, b.origin.expand(traj.shape[0], 2), b.angle.expand(traj.shape[0]),
                        torch.zeros(traj.shape[0], 2), zero)
        pose = world_pose(b, o, self.cfg.train.pose_mode)
        agents = b.meta["agent_ids"][0][ok.numpy()]
        return Prediction(world.permute(0, 2, 1, 3).numpy(), torch.softmax(o["agents_scores"][0][ok], -1).numpy(),
                          None if pose is None else pose[0], float(b.fps), self.cfg.train.pose_mode, agents)


def load(checkpoint: str | Path, device: torch.device | str = "cpu") -> Predictor:
    """A :class:`Predictor` from an ``mtm train`` checkpoint (checked and loaded safely by
    :func:`mtm.checkpoint.load_checkpoint`: footer checksum first, tensors and plain values only)."""
    ck = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ck, checkpoint)
    fs = ck.get("frame_settings")
    return Predictor(model, cfg, fs if isinstance(fs, dict) else {}, checkpoint, device)


def _array(x: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise UnihumotionError(f"{name} is not an array of numbers: {err}") from None
    if np.isinf(a).any():
        raise UnihumotionError(f"{name} holds an infinity (NaN marks what is missing)")
    return a


def _future_nan(a: np.ndarray, Tp: int) -> np.ndarray:
    """(A, To, ...) observed values -> (1, A, To + Tp, ...) with NaN for the future."""
    out = np.full((a.shape[0], a.shape[1] + Tp, *a.shape[2:]), np.nan, np.float32)
    out[:, :a.shape[1]] = a
    return out[None]


def _future_false(ok: np.ndarray, Tp: int) -> np.ndarray:
    return np.concatenate([ok, np.zeros((ok.shape[0], Tp), bool)], 1)[None]
