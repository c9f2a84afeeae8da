"""In-memory form of one converted sequence, as converters hand it to the core (before resampling).

A converter reads one raw sequence and returns a :class:`Sequence`: its agents, each with integer source sample
indices (0 = the first source frame of the sequence) and, per modality, an array of rows at those samples. The core
resamples to the target fps, builds the Arrow track table and writes the shards; converters never touch files
of the output.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from .errors import UnihumotionError
from .schema import exact_fps, get_schema


@dataclass
class AgentTrack:
    """One agent of a sequence at the source sampling rate.

    ``frames``: int64 (T,) strictly increasing source sample indices.
    ``data``: modality name -> float array of shape (T, *modality.shape) (or (T, size)); a row that is all NaN,
    or False in ``present[name]``, means the agent does not have that modality on that frame.
    """

    agent: int
    agent_type: str
    frames: np.ndarray
    data: dict[str, np.ndarray]
    present: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        schema = get_schema()
        self.frames = np.asarray(self.frames, dtype=np.int64)
        t = len(self.frames)
        if self.frames.ndim != 1:
            raise UnihumotionError(f"agent {self.agent}: frames must be one-dimensional")
        if t > 1 and not np.all(np.diff(self.frames) > 0):
            raise UnihumotionError(f"agent {self.agent}: frames must be strictly increasing")
        if self.agent_type not in schema.agent_types:
            raise UnihumotionError(f"agent {self.agent}: unknown agent type {self.agent_type!r}")
        flat: dict[str, np.ndarray] = {}
        for name, values in self.data.items():
            mod = schema.modality(name)
            arr = np.asarray(values, dtype=np.float32)
            if arr.shape[:1] != (t,) or int(np.prod(arr.shape[1:])) != mod.size:
                raise UnihumotionError(
                    f"agent {self.agent}: {name} has shape {arr.shape}, expected ({t}, {', '.join(map(str, mod.shape))})"
                )
            flat[name] = arr.reshape(t, mod.size)
        self.data = flat
        for name, arr in flat.items():
            mask = self.present.get(name)
            mask = ~np.all(np.isnan(arr), axis=1) if mask is None else np.asarray(mask, dtype=bool)
            if mask.shape != (t,):
                raise UnihumotionError(f"agent {self.agent}: present[{name!r}] must have shape ({t},)")
            self.present[name] = mask


@dataclass(frozen=True)
class SourceScene:
    """A benchmark scene the source defines itself (a Trajnet++ scene record): one primary agent (the ego) over
    ``length`` consecutive samples from source sample index ``start``, with the source's category tags."""

    scene_id: int
    ego: int
    start: int
    length: int
    tag: int = 0
    sub_tags: tuple[int, ...] = ()


@dataclass
class Sequence:
    """One sequence (scene, clip, motion or sample) of a dataset, at its source sampling rate."""

    dataset: str
    split: str
    name: str
    source_fps: Fraction | float
    agents: list[AgentTrack]
    meta: dict = field(default_factory=dict)
    annotation_step: int = 1
    """Source frames between two annotated samples when frames index a video annotated sparsely (ETH obsmat:
    every 6th frame of a 15 fps video); ``--max-gap`` counts annotated samples."""
    scenes: list[SourceScene] = field(default_factory=list)
    """Benchmark scenes defined by the source; they become ``SETTING.scenes.parquet`` for each frame setting at the
    source rate whose window length equals theirs."""

    def __post_init__(self) -> None:
        self.source_fps = exact_fps(self.source_fps, f"sequence {self.name}: source fps")
        ids = [a.agent for a in self.agents]
        if len(set(ids)) != len(ids):
            raise UnihumotionError(f"sequence {self.name}: agent ids are not unique")


def tracks_from_points(agent: np.ndarray, frame: np.ndarray, traj: np.ndarray, agent_type: str,
                       path: str, lines: np.ndarray | None = None) -> list[AgentTrack]:
    """Point rows (agent id, source sample index, x, y) in any order -> one AgentTrack per agent.

    Exact duplicate rows are dropped; two different positions of one agent at one frame are an error naming
    the file and line (``lines`` holds each row's line number).
    """
    from .errors import FormatError

    agent, frame = np.asarray(agent, np.int64), np.asarray(frame, np.int64)
    traj = np.asarray(traj, np.float64)
    order = np.lexsort((frame, agent))
    agent, frame, traj = agent[order], frame[order], traj[order]
    same = (agent[1:] == agent[:-1]) & (frame[1:] == frame[:-1])
    if same.any():
        clash = np.flatnonzero(same & np.any(traj[1:] != traj[:-1], axis=1))
        if len(clash):
            k = clash[0] + 1
            line = None if lines is None else int(np.asarray(lines)[order][k])
            raise FormatError(f"agent {agent[k]} has two positions at frame {frame[k]}", path, line)
        keep = np.concatenate([[True], ~same])
        agent, frame, traj = agent[keep], frame[keep], traj[keep]
    bounds = np.flatnonzero(agent[1:] != agent[:-1]) + 1
    return [AgentTrack(int(a[0]), agent_type, f, {"traj": t})
            for a, f, t in zip(np.split(agent, bounds), np.split(frame, bounds), np.split(traj, bounds))]
