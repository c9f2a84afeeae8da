"""A social-force robot (Helbing and Molnar 1995) and CrowdNav's collision geometry.

The robot is holonomic, of radius 0.3 m and preferred speed 1 m/s; each control step it sets a new velocity

    v' = clip(v + dt * (k (v_pref e_goal - v) + sum_i F_i), v_pref)

as CrowdNav++'s social-force policy does: ``k (v_pref e_goal - v)`` relaxes towards the desired velocity (slower
within one step of the goal, so as not to overshoot it), and without a predictor each human i at distance d_i
pushes with ``F_i = f(x - h_i) = A exp((r_i + r - d_i) / B) n_i`` (n_i the unit vector from the human to the
robot). With a predictor, the predicted positions p_ik of human i at tau_k seconds ahead (k = 1..H) push too,
each on the point where the robot will be then if it keeps its velocity, x_k = x + v tau_k (stopping at the
goal), with the same kernel, weighted by time; the current position is the tau_0 = 0 term of the same sum:

    F_i = (f(x - h_i) + sum_k w_k f(x_k - p_ik)) / (1 + g),   w_k = g exp(-tau_k / T) / sum_j exp(-tau_j / T)

so the near future counts most, the weights do not depend on the horizon's number of steps, and the weights sum
to one: a prediction spreads a human's push over where the two will be, it does not add to it (a standing robot
and a standing human give exactly the push without a predictor).

Collisions are checked as CrowdNav checks them: both move in a straight line during a step, and the step
collides when the smallest centre distance along the way is below the sum of the radii (touching is no collision).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario import RADIUS, V_PREF


@dataclass(frozen=True)
class RobotParams:
    """The social-force robot's constants (chosen on tuning seeds that the reported runs do not use)."""

    radius: float = RADIUS
    v_pref: float = V_PREF
    relax: float = 2.0  # k, 1/s: reaches the desired velocity in about 0.5 s (Helbing's tau)
    strength: float = 10.0  # A, m/s^2
    range: float = 0.3  # B, m
    # g: weight of the predicted positions together, relative to the current one (1 : g); 4 was chosen on seed 0
    # among 1, 2 and 4 with the mtm predictor, then held out on seeds 2 and 3 (docs/navigation.md)
    pred_gain: float = 4.0
    pred_tau: float = 1.0  # T, s: how fast the weight of a prediction falls with its time ahead


def step_min_distance(r0: np.ndarray, r1: np.ndarray, h0: np.ndarray, h1: np.ndarray) -> np.ndarray:
    """Smallest centre distance (N,) between a robot moving r0 -> r1 (2,) and humans moving h0 -> h1 (N, 2) in
    straight lines during the same step."""
    p = np.asarray(h0, float) - np.asarray(r0, float)  # relative position at the start of the step
    d = (np.asarray(h1, float) - np.asarray(h0, float)) - (np.asarray(r1, float) - np.asarray(r0, float))
    dd = (d * d).sum(-1)
    s = np.where(dd > 0, np.clip(-(p * d).sum(-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0), 0.0)
    return np.hypot(*(p + s[..., None] * d).T) if p.ndim == 2 else np.atleast_1d(np.hypot(*(p + s * d)))


def step_gaps(r0: np.ndarray, r1: np.ndarray, h0: np.ndarray, h1: np.ndarray, robot_radius: float = RADIUS,
              human_radius: float = RADIUS) -> np.ndarray:
    """Smallest surface gap (N,) during the step: negative means a collision."""
    return step_min_distance(r0, r1, h0, h1) - (robot_radius + human_radius)


def collides(r0: np.ndarray, r1: np.ndarray, h0: np.ndarray, h1: np.ndarray, robot_radius: float = RADIUS,
             human_radius: float = RADIUS) -> bool:
    """Whether the robot touches any human during the step (gap < 0)."""
    return bool((step_gaps(r0, r1, h0, h1, robot_radius, human_radius) < 0).any())


def _push(x: np.ndarray, others: np.ndarray, p: RobotParams, human_radius: float,
          weights: np.ndarray | None = None) -> np.ndarray:
    """Repulsions (P, 2) on points ``x`` (P, 2), each summed over its row of humans ``others`` (P, N, 2), each
    human's push times its ``weights`` (N,) if given; a NaN position (an absent prediction) pushes nothing."""
    ok = np.isfinite(others).all(-1)
    diff = x[:, None, :] - np.where(ok[..., None], others, 0.0)
    dist = np.maximum(np.hypot(diff[..., 0], diff[..., 1]), 1e-6)
    mag = np.where(ok, p.strength * np.exp((p.radius + human_radius - dist) / p.range), 0.0)
    if weights is not None:
        mag = mag * weights
    return (mag[..., None] * diff / dist[..., None]).sum(1)


def robot_velocity(pos: np.ndarray, vel: np.ndarray, goal: np.ndarray, humans: np.ndarray, dt: float,
                   params: RobotParams, predicted: np.ndarray | None = None, pred_times: np.ndarray | None = None,
                   human_radius: float = RADIUS, mode_weights: np.ndarray | None = None) -> np.ndarray:
    """The robot's velocity (2,) for the next step, from its position and velocity, the goal, the humans' current
    positions (N, 2) and, optionally, their predicted positions (N, H, 2) at ``pred_times`` (H,) seconds ahead
    (NaN entries are ignored). Several futures per human are (N, M, H, 2) with ``mode_weights`` (N, M), each row
    summing to one: a human's predicted push is then the weighted mean of its futures' pushes."""
    to_goal = goal - pos
    dist = float(np.hypot(*to_goal))
    desired = to_goal / dist * min(params.v_pref, dist / dt) if dist > 1e-9 else np.zeros(2)
    force = params.relax * (desired - vel)
    if not len(humans):
        return _clip(vel + dt * force, params.v_pref)
    if predicted is None or pred_times is None or not predicted.size or params.pred_gain <= 0:
        force = force + _push(pos[None, :], humans[None], params, human_radius)[0]
    else:
        tau = np.asarray(pred_times, float)
        w = np.exp(-tau / params.pred_tau)
        w = np.concatenate([[1.0], params.pred_gain * w / w.sum()]) / (1 + params.pred_gain)  # (1 + H,)
        speed = float(np.hypot(*vel))
        travel = np.minimum(tau * speed, dist)  # it will not go past its goal
        ahead = pos[None, :] + (travel / max(speed, 1e-9))[:, None] * vel[None, :]  # (H, 2)
        if predicted.ndim == 3:  # one future per human
            predicted, mode_weights = predicted[:, None], np.ones((len(predicted), 1))
        elif mode_weights is None:
            mode_weights = np.full(predicted.shape[:2], 1.0 / predicted.shape[1])
        futures = np.transpose(predicted, (2, 0, 1, 3)).reshape(len(tau), -1, 2)  # (H, N M, 2)
        now = _push(pos[None, :], humans[None], params, human_radius)[0]
        later = _push(ahead, futures, params, human_radius, np.asarray(mode_weights, float).reshape(-1))  # (H, 2)
        force = force + w[0] * now + (w[1:, None] * later).sum(0)
    return _clip(vel + dt * force, params.v_pref)


def _clip(v: np.ndarray, v_max: float) -> np.ndarray:
    speed = float(np.hypot(*v))
    return v * (v_max / speed) if speed > v_max else v
