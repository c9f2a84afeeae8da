"""Seeded synthetic crowds: people walking to goals with social-force avoidance (the fixture factory for the
trajectory datasets and the demo's embedded default). Converters turn these into their own raw layouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class WalkingTrack:
    agent: int
    frames: np.ndarray  # (T,) int64 sample indices
    xy: np.ndarray  # (T, 2) float64 metres


def walking_crowd(
    seed: int,
    num_frames: int,
    fps: float,
    num_agents: int = 20,
    area: float = 12.0,
    min_life_s: float = 6.0,
    max_life_s: float = 30.0,
    first_agent_id: int = 1,
) -> list[WalkingTrack]:
    """Agents enter at random times, walk at 1.0-1.6 m/s towards a goal across an ``area`` m square while
    avoiding each other (exponential repulsion), and leave after a random lifetime. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / fps
    start = rng.integers(0, max(1, num_frames - int(min_life_s * fps)), size=num_agents)
    life = rng.integers(int(min_life_s * fps), int(max_life_s * fps) + 1, size=num_agents)
    end = np.minimum(start + life, num_frames)
    pos = rng.uniform(-area / 2, area / 2, size=(num_agents, 2))
    goal = -pos + rng.normal(0, 1.5, size=(num_agents, 2))
    pref = rng.uniform(1.0, 1.6, size=num_agents)
    vel = np.zeros((num_agents, 2))
    out = np.full((num_frames, num_agents, 2), np.nan)
    for t in range(num_frames):
        idx = np.flatnonzero((start <= t) & (t < end))  # only the agents in the scene interact
        if len(idx) == 0:
            continue
        p, v = pos[idx], vel[idx]
        to_goal = goal[idx] - p
        dist = np.linalg.norm(to_goal, axis=1, keepdims=True) + 1e-9
        desired = to_goal / dist * pref[idx, None]
        force = (desired - v) / 0.5
        diff = p[:, None, :] - p[None, :, :]
        d = np.linalg.norm(diff, axis=2) + np.eye(len(idx)) * 1e6
        rep = 2.0 * np.exp(-(d - 0.6) / 0.3)
        force += (rep[:, :, None] * diff / d[:, :, None]).sum(axis=1)
        v = v + force * dt
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        cap = 1.3 * pref[idx, None]
        v = np.where(speed > cap, v / speed * cap, v)
        pos[idx], vel[idx] = p + v * dt, v
        reached = idx[dist[:, 0] < 0.5]
        goal[reached] = rng.uniform(-area / 2, area / 2, size=(len(reached), 2))
        out[t, idx] = pos[idx]
    tracks = []
    for i in range(num_agents):
        frames = np.arange(start[i], end[i], dtype=np.int64)
        if len(frames) >= 2:
            tracks.append(WalkingTrack(first_agent_id + i, frames, out[frames, i]))
    return tracks
