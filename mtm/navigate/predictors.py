"""Predictors the robot can use: none, constant velocity, the oracle (the true future) and Multi-Transmotion.

Each one sees the humans only as the robot does: their positions at every control step up to now. A learned or
constant-velocity predictor observes them at its own frame setting (the checkpoint's; ``trajnetpp`` for ``cv``:
9 frames at 2.5 fps), linearly resampled from the 0.25 s control step, the last observed frame being now. Frames
before the episode began hold each human at its start, as if it had stood there: the model is trained on windows
whose observed frames are all present, and an ego that shows only its last one or two frames is far outside them
(with such frames absent instead, its error over the first 2.5 s of an episode was twice as large and most of
its collisions fell there: docs/navigation.md).
It returns every human's positions at the setting's future frames.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from unihumotion.errors import UnihumotionError
from unihumotion.schema import get_schema

from .scenario import Episode

PREDICTORS = ("none", "cv", "oracle", "mtm")
MODES = ("best", "all")  # what of an mtm forecast the robot is given


def resample_history(history: np.ndarray, dt: float, fps: float, frames: int) -> np.ndarray:
    """The last ``frames`` frames at ``fps`` (F, N, 2), oldest first, ending at the last row of ``history``
    (T, N, 2), which holds positions every ``dt`` seconds from t = 0. Linear interpolation in time; a frame
    before t = 0 holds the position at t = 0 (the humans stood at their starts before the episode began)."""
    k = len(history) - 1
    ratio = 1.0 / (fps * dt)  # control steps per predictor frame
    idx = k - ratio * np.arange(frames - 1, -1, -1)  # fractional rows, oldest first
    lo = np.floor(idx + 1e-9).astype(int)
    frac = np.clip(idx - lo, 0.0, 1.0)[:, None, None]
    frac = np.where(frac < 1e-9, 0.0, frac)
    lo_c, hi_c = np.clip(lo, 0, k), np.clip(lo + 1, 0, k)
    return history[lo_c] * (1 - frac) + history[hi_c] * frac


def positions_at(humans: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """Positions (len(times), N, 2) at ``times`` seconds, linearly interpolated from ``humans`` (T, N, 2), which
    holds them every ``dt`` seconds from t = 0; a time beyond the record is an error."""
    q = np.asarray(times, float) / dt
    last = len(humans) - 1
    if q.size and (float(q.max()) > last + 1e-9 or float(q.min()) < -1e-9):
        raise UnihumotionError(f"the episode holds {last * dt:g} s of human motion, {float(q.max()) * dt:g} s "
                               "were asked for")
    lo = np.clip(np.floor(q + 1e-9).astype(int), 0, last)
    hi = np.clip(lo + 1, 0, last)
    frac = np.clip(q - lo, 0.0, 1.0)
    frac = np.where(frac < 1e-9, 0.0, frac)[:, None, None]
    return humans[lo] * (1 - frac) + humans[hi] * frac


def future_at(episode: Episode, step: int, times: np.ndarray) -> np.ndarray:
    """The humans' true positions (N, H, 2) at ``times`` seconds after control step ``step``."""
    t = step * episode.dt + np.asarray(times, float)
    return np.transpose(positions_at(episode.humans, episode.dt, t), (1, 0, 2))


class Predictor:
    """No predictor: the robot reacts to the humans' current positions only."""

    name = "none"
    fps: float = 0.0
    obs_frames: int = 0
    times: np.ndarray = np.zeros(0)

    @property
    def horizon(self) -> float:
        """Seconds ahead of the farthest prediction (0 for none)."""
        return float(self.times.max(initial=0.0))

    def predict(self, history: np.ndarray, episode: Episode, step: int) -> np.ndarray | None:
        """Predicted positions (N, H, 2) at ``self.times`` ahead, from ``history`` (step + 1, N, 2)."""
        return None

    def forecast(self, history: np.ndarray, episode: Episode, step: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """What the robot is given: positions (N, H, 2), or (N, M, H, 2) with weights (N, M) for several futures."""
        return self.predict(history, episode, step), None


class _Setting(Predictor):
    def __init__(self, setting: str = "trajnetpp", obs_frames: int | None = None, pred_frames: int | None = None,
                 fps: float | None = None):
        fs = get_schema().frame_setting(setting)
        self.setting = setting
        self.fps = float(fps if fps is not None else fs.fps)
        self.obs_frames = int(obs_frames if obs_frames is not None else fs.obs_frames)
        pred = int(pred_frames if pred_frames is not None else fs.pred_frames)
        self.times = np.arange(1, pred + 1) / self.fps


class ConstantVelocity(_Setting):
    """The last observed step at the frame setting, rolled forward (zero velocity with one observed frame)."""

    name = "cv"

    def predict(self, history: np.ndarray, episode: Episode, step: int) -> np.ndarray:
        obs = resample_history(history, episode.dt, self.fps, 2)
        v = np.nan_to_num(obs[1] - obs[0]) * self.fps  # (N, 2) m/s
        return obs[1][:, None, :] + self.times[None, :, None] * v[:, None, :]


class Oracle(_Setting):
    """The true future at the frame setting's future frames (the humans never react to the robot, so it is
    exact)."""

    name = "oracle"

    def predict(self, history: np.ndarray, episode: Episode, step: int) -> np.ndarray:
        return future_at(episode, step, self.times)


class MultiTransmotionPredictor(_Setting):
    """A checkpoint's trajectory modes for every human, each human the ego of one scene whose other agents are the
    other humans (the robot is not shown: the humans never see it). ``modes="all"`` (the default: fewer collisions in
    docs/navigation.md) gives the robot every mode, weighted by the model's probabilities; ``"best"`` the best-scored
    mode alone."""

    name = "mtm"

    def __init__(self, checkpoint: str | Path, threads: int = 1, modes: str = "all"):
        if modes not in MODES:
            raise UnihumotionError(f"unknown modes {modes!r}; known: {', '.join(MODES)}")
        self.modes = modes
        from ..checkpoint import load_checkpoint
        from ..inference.loading import model_from_checkpoint

        ck = load_checkpoint(checkpoint)
        self.model, self.cfg = model_from_checkpoint(ck, checkpoint)
        self.model.eval()
        setting = ck.get("setting") or next(iter(ck.get("frame_settings") or {}), "") or "trajnetpp"
        if not isinstance(setting, str):
            raise UnihumotionError("the checkpoint's setting is not a name", checkpoint)
        raw = (ck.get("frame_settings") or {}).get(setting) or {}
        try:
            fs = get_schema().frame_setting(setting)
            fps = float(raw.get("fps", fs.fps)) if not isinstance(raw.get("fps"), str) else float(fs.fps)
            obs = round(float(raw.get("obs_seconds", fs.obs_seconds)) * fps)
            pred = round(float(raw.get("pred_seconds", fs.pred_seconds)) * fps)
        except (TypeError, ValueError):
            raise UnihumotionError(f"the checkpoint's frame setting {setting!r} is not readable", checkpoint) from None
        super().__init__(setting, obs, pred, fps)
        self.threads = threads
        if threads:
            torch.set_num_threads(threads)

    def predict(self, history: np.ndarray, episode: Episode, step: int) -> np.ndarray:
        positions, probs = self._modes(history, episode, step)
        return positions[np.arange(len(positions)), probs.argmax(1)]  # (N, Tp, 2)

    def forecast(self, history: np.ndarray, episode: Episode, step: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self.modes == "best":
            return self.predict(history, episode, step), None
        return self._modes(history, episode, step)

    @torch.no_grad()
    def _modes(self, history: np.ndarray, episode: Episode, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Every mode (N, K, Tp, 2) in world coordinates and its probability (N, K)."""
        from unihumotion.reader import WindowBatch

        from ..data import prepare
        from ..inference.predict import to_world

        obs = resample_history(history, episode.dt, self.fps, self.obs_frames)  # (To, N, 2)
        n, to, tp = obs.shape[1], self.obs_frames, len(self.times)
        order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)])  # (N, N): ego first
        traj = np.full((n, n, to + tp, 2), np.nan, np.float32)
        traj[:, :, :to] = np.transpose(obs, (1, 0, 2))[order]
        present = np.isfinite(traj).all(-1)
        wb = WindowBatch(dataset="crowdnav", split="test", setting=self.setting, fps=self.fps, obs_frames=to,
                         pred_frames=tp, sequence=np.array([f"episode-{episode.index}"] * n, object),
                         ego=np.arange(n), start_frame=np.zeros(n, np.int64), agent_ids=order,
                         agent_types=np.full((n, n), "pedestrian", object), agent_mask=np.ones((n, n), bool),
                         data={"traj": traj}, present={"traj": present})
        b = prepare(wb, self.cfg, modalities=("traj",))
        out = self.model(b)
        world = to_world(b, out["traj"])  # (N, Tp, K, 2)
        probs = torch.softmax(out["scores"].double(), dim=1)  # (N, K)
        return world.double().permute(0, 2, 1, 3).numpy(), probs.numpy()


def make_predictor(name: str, checkpoint: str | Path | None = None, setting: str = "trajnetpp",
                   modes: str = "all") -> Predictor:
    """One of :data:`PREDICTORS`; ``mtm`` needs a checkpoint (``modes``: what of it the robot is given)."""
    if name == "none":
        return Predictor()
    if name == "cv":
        return ConstantVelocity(setting)
    if name == "oracle":
        return Oracle(setting)
    if name == "mtm":
        if checkpoint is None:
            raise UnihumotionError("--predictor mtm needs --checkpoint")
        return MultiTransmotionPredictor(checkpoint, modes=modes)
    raise UnihumotionError(f"unknown predictor {name!r}; known: {', '.join(PREDICTORS)}")


def timed(predictor: Predictor, history: np.ndarray, episode: Episode,
          step: int) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """The forecast (positions, mode weights) and the milliseconds it took."""
    t0 = time.perf_counter()
    positions, weights = predictor.forecast(history, episode, step)
    return positions, weights, 1000.0 * (time.perf_counter() - t0)


__all__ = ["MODES", "PREDICTORS", "ConstantVelocity", "MultiTransmotionPredictor", "Oracle", "Predictor", "future_at", "positions_at",
           "make_predictor", "resample_history", "timed"]
