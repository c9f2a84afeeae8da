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
        alive = (start <= t) & (t < end)
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=1, keepdims=True) + 1e-9
        desired = to_goal / dist * pref[:, None]
        force = (desired - vel) / 0.5
        diff = pos[:, None, :] - pos[None, :, :]
        d = np.linalg.norm(diff, axis=2) + np.eye(num_agents) * 1e6
        both = alive[:, None] & alive[None, :]
        rep = np.where(both, 2.0 * np.exp(-(d - 0.6) / 0.3), 0.0)
        force += (rep[:, :, None] * diff / d[:, :, None]).sum(axis=1)
        vel = vel + force * dt
        speed = np.linalg.norm(vel, axis=1, keepdims=True)
        vel = np.where(speed > 1.3 * pref[:, None], vel / speed * 1.3 * pref[:, None], vel)
        pos = np.where(alive[:, None], pos + vel * dt, pos)
        reached = dist[:, 0] < 0.5
        goal[reached] = rng.uniform(-area / 2, area / 2, size=(int(reached.sum()), 2))
        out[t, alive] = pos[alive]
    tracks = []
    for i in range(num_agents):
        frames = np.arange(start[i], end[i], dtype=np.int64)
        if len(frames) >= 2:
            tracks.append(WalkingTrack(first_agent_id + i, frames, out[frames, i]))
    return tracks
