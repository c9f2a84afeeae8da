"""Episodes of the robot in the crowd, and their metrics with 95 % intervals over paired episodes.

An episode ends in success (the robot's centre within its radius of the goal), collision (a gap below 0 during a
step, see :func:`~mtm.navigate.navigator.step_gaps`) or timeout (the time limit, 25 s). Per episode we keep the
smallest gap to any human, the number of steps closer than the discomfort distance (0.2 m beyond contact) and
the predictor's time per control step. Episode ``i`` of a run with ``--seed S`` has the same humans whatever the
predictor, so two runs with the same seed are paired episode by episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..evaluation.metrics import cluster_bootstrap
from .navigator import RobotParams, robot_velocity, step_gaps
from .predictors import Predictor, timed
from .scenario import DISCOMFORT, RADIUS, Episode, Scenario, make_episode

OUTCOMES = ("success", "collision", "timeout")


@dataclass
class EpisodeResult:
    index: int
    outcome: str
    time: float  # s at the end of the episode (the completion time for a success)
    min_gap: float  # m, smallest surface distance to a human (0 or less at a collision)
    discomfort_steps: int
    steps: int
    predictor_ms: list[float] = field(default_factory=list)
    robot: np.ndarray | None = None  # (steps + 1, 2) positions, kept for the animation
    predictions: list[np.ndarray | None] = field(default_factory=list)  # per step (N, H, 2), kept for it

    def record(self) -> dict[str, Any]:
        return {"index": self.index, "outcome": self.outcome, "time": round(self.time, 4),
                "min_gap": round(self.min_gap, 4), "discomfort_steps": self.discomfort_steps, "steps": self.steps}


def run_episode(episode: Episode, predictor: Predictor, params: RobotParams | None = None,
                keep: bool = False) -> EpisodeResult:
    """Drive the robot through one episode; ``keep`` stores its path and the predictions (for the animation)."""
    params = params or RobotParams()
    dt, steps = episode.dt, episode.scenario.steps
    pos, vel = episode.robot_start.astype(float).copy(), np.zeros(2)
    path, preds, ms = [pos.copy()], [], []
    min_gap, discomfort, outcome, k = math.inf, 0, "timeout", 0
    for k in range(steps):
        humans = episode.humans[k]
        pred, weights, t_ms = timed(predictor, episode.humans[: k + 1], episode, k)
        if predictor.name != "none":
            ms.append(t_ms)
        vel = robot_velocity(pos, vel, episode.robot_goal, humans, dt, params, pred, predictor.times, RADIUS, weights)
        if pred is not None and pred.ndim == 4:  # the animation draws each human's most likely future
            pred = pred[np.arange(len(pred)), weights.argmax(1)]
        new = pos + vel * dt
        gaps = step_gaps(pos, new, humans, episode.humans[k + 1], params.radius, RADIUS)
        gap = float(gaps.min(initial=math.inf))
        min_gap = min(min_gap, gap)
        pos = new
        if keep:
            path.append(pos.copy())
            preds.append(pred)
        if gap < 0:
            outcome = "collision"
            break
        if gap < DISCOMFORT:
            discomfort += 1
        if float(np.hypot(*(pos - episode.robot_goal))) < params.radius:
            outcome = "success"
            break
    return EpisodeResult(episode.index, outcome, (k + 1) * dt, max(min_gap, 0.0) if outcome == "collision" else min_gap,
                         discomfort, k + 1, ms, np.array(path) if keep else None, preds)


def episodes(seed: int, count: int, scenario: Scenario, extra_seconds: float = 5.0) -> list[Episode]:
    """Episodes 0 .. count-1 of the run with ``seed``."""
    return [make_episode(seed, i, scenario, extra_seconds) for i in range(count)]


def wilson(k: int, n: int) -> list[float]:
    """95 % Wilson score interval of a rate k / n."""
    if n == 0:
        return [math.nan, math.nan]
    z, p = 1.959963984540054, k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, mid - half), min(1.0, mid + half)]


def mean_ci(x: Sequence[float]) -> tuple[float | None, list[float] | None]:
    """Mean and its 95 % interval (normal approximation; None without data)."""
    a = np.asarray(x, float)
    if not a.size:
        return None, None
    m = float(a.mean())
    half = 1.959963984540054 * float(a.std(ddof=1)) / math.sqrt(a.size) if a.size > 1 else 0.0
    return m, [m - half, m + half]


def summarise(results: Sequence[EpisodeResult], name: str, dt: float) -> dict[str, Any]:
    """The run's metrics: rates with Wilson intervals, mean completion time of the successes, smallest gap,
    discomfort frequency (steps closer than 0.2 m beyond contact over all steps), predictor latency."""
    n = len(results)
    out: dict[str, Any] = {"predictor": name, "episodes": n}
    for o in OUTCOMES:
        k = sum(r.outcome == o for r in results)
        out[f"{o}_rate"] = k / n if n else math.nan
        out[f"{o}_rate_95ci"] = wilson(k, n)
    out["time_mean"], out["time_95ci"] = mean_ci([r.time for r in results if r.outcome == "success"])
    out["min_gap_mean"], out["min_gap_95ci"] = mean_ci([r.min_gap for r in results])
    steps = sum(r.steps for r in results)
    out["discomfort_frequency"] = sum(r.discomfort_steps for r in results) / steps if steps else math.nan
    ms = np.concatenate([np.asarray(r.predictor_ms, float) for r in results]) if results else np.zeros(0)
    out["predictor_ms_mean"] = float(ms.mean()) if ms.size else 0.0
    out["predictor_ms_p95"] = float(np.percentile(ms, 95)) if ms.size else 0.0
    out["predictor_ms_max"] = float(ms.max()) if ms.size else 0.0
    out["control_step_ms"] = 1000.0 * dt
    return out


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pairs: ``only_a`` episodes where only A has the event,
    ``only_b`` where only B has it. Under no difference each discordant pair is a fair coin, so p is twice the
    smaller binomial(n, 1/2) tail, capped at 1 (1 when there is no discordant pair)."""
    n, k = int(only_a) + int(only_b), min(int(only_a), int(only_b))
    if min(only_a, only_b) < 0:
        raise ValueError("discordant counts cannot be negative")
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired_collisions(a: Sequence[bool], b: Sequence[bool], index: Sequence[int] | None = None) -> dict[str, Any]:
    """A's collisions against B's on the same episodes: the discordant and concordant counts, the rate
    difference A - B with a 95 % bootstrap interval over episodes, and the exact McNemar p-value."""
    x, y = np.asarray(a, bool), np.asarray(b, bool)
    if x.shape != y.shape:
        raise ValueError("paired collisions must cover the same episodes")
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    d = x.astype(float) - y.astype(float)
    idx = np.arange(d.size) if index is None else np.asarray(index)
    return {"episodes": int(d.size), "collision_only_this": only_a, "collision_only_baseline": only_b,
            "collision_both": int((x & y).sum()), "collision_rate_diff": float(d.mean()) if d.size else math.nan,
            "collision_rate_diff_95ci": list(cluster_bootstrap(d, idx)) if d.size else [math.nan, math.nan],
            "collision_mcnemar_p": mcnemar_exact(only_a, only_b)}


def paired(results: Sequence[EpisodeResult], baseline: Sequence[EpisodeResult]) -> dict[str, Any]:
    """This run minus the baseline on the same episodes: collision and success rate differences and the completion
    time difference over the episodes both completed, each with a 95 % bootstrap interval over episodes; the
    collisions' discordant counts and exact McNemar p-value (:func:`paired_collisions`)."""
    if [r.index for r in results] != [r.index for r in baseline]:
        raise ValueError("paired results must cover the same episodes")
    idx = np.array([r.index for r in results])
    out: dict[str, Any] = {"baseline": "none", "episodes": len(results)}
    for o in ("collision", "success"):
        d = np.array([float(a.outcome == o) - float(b.outcome == o) for a, b in zip(results, baseline)])
        out[f"{o}_rate_diff"] = float(d.mean()) if d.size else math.nan
        out[f"{o}_rate_diff_95ci"] = list(cluster_bootstrap(d, idx)) if d.size else [math.nan, math.nan]
    col = paired_collisions([r.outcome == "collision" for r in results], [r.outcome == "collision" for r in baseline],
                            idx)
    out.update({k: v for k, v in col.items() if k.startswith("collision_") and "rate_diff" not in k})
    both = [(a.time, b.time, a.index) for a, b in zip(results, baseline) if a.outcome == b.outcome == "success"]
    if both:
        d = np.array([a - b for a, b, _ in both])
        base = float(np.mean([b for _, b, _ in both]))
        lo, hi = cluster_bootstrap(d, np.array([i for _, _, i in both]))
        out.update({"time_both_success": len(both), "time_baseline": base, "time_diff": float(d.mean()),
                    "time_diff_95ci": [lo, hi], "time_diff_pct": 100 * float(d.mean()) / base})
    return out


def run_benchmark(scenario: Scenario, predictor: Predictor, count: int, seed: int = 0,
                  params: RobotParams | None = None, baseline: bool = True,
                  progress: Callable[[int], None] | None = None) -> tuple[dict[str, Any], list[EpisodeResult]]:
    """Run ``count`` episodes with ``predictor`` (and, with ``baseline``, the same episodes without one) and
    return the summary (per-episode records under ``per_episode``, the paired difference under ``vs_none``) and
    the results."""
    extra = predictor.horizon + 2 * scenario.dt
    results, base = [], []
    for i in range(count):
        ep = make_episode(seed, i, scenario, extra)
        results.append(run_episode(ep, predictor, params))
        if baseline and predictor.name != "none":
            base.append(run_episode(ep, Predictor(), params))
        if progress is not None:
            progress(i + 1)
    summary = summarise(results, predictor.name, scenario.dt)
    summary.update({"seed": seed, "scenario": scenario.kind, "humans": scenario.humans,
                    "human_model": scenario.human_model, "time_limit": scenario.time_limit, "dt": scenario.dt,
                    "predictor_fps": predictor.fps, "predictor_horizon_s": predictor.horizon})
    if base:
        summary["vs_none"] = paired(results, base)
    summary["per_episode"] = [r.record() for r in results]
    return summary, results
