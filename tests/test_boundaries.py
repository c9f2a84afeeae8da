"""Issue 27, tests that pin the boundaries with hand-computed values: the first target frame of a resampled track
(rounded up, never before the first sample), the last window of a track (a track that ends exactly on a window
boundary keeps it), and the trajectory loss's future-validity mask (invalid frames count for nothing)."""

from __future__ import annotations

from fractions import Fraction
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pytest
import torch

from mtm.config import load_config
from mtm.model.losses import compute_loss, mode_ade
from unihumotion.resample import resample_agent
from unihumotion.schema import FrameSetting
from unihumotion.sequence import AgentTrack
from unihumotion.windows import window_table


# ---------------------------------------------------------------- resample: the first target frame
def test_first_target_frame_is_rounded_up_not_extrapolated():
    """25 -> 10 fps: target frame n sits at source frame 2.5 n. A track on source frames 1..11 (x = the source
    frame) covers source 1..11, so target frames 1..4 (source 2.5, 5, 7.5, 10): frame 0 (source 0) lies before
    its first sample and must not appear, extrapolated to x = 0."""
    frames = np.arange(1, 12)
    xy = np.stack([frames, -2 * frames], axis=1).astype(np.float32)
    f, data, present = resample_agent(AgentTrack(1, "pedestrian", frames, {"traj": xy}), Fraction(25), Fraction(10))
    assert f.tolist() == [1, 2, 3, 4]
    assert data["traj"].tolist() == [[2.5, -5.0], [5.0, -10.0], [7.5, -15.0], [10.0, -20.0]]
    assert present["traj"].all()
    # the last target frame is rounded down the same way: a track ending on source 12 still ends on target 4
    f2, _, _ = resample_agent(AgentTrack(1, "pedestrian", np.arange(1, 13), {"traj": np.zeros((12, 2), np.float32)}),
                              Fraction(25), Fraction(10))
    assert f2.tolist() == [1, 2, 3, 4]


# ---------------------------------------------------------------- windows: the last window of a track
def _tracks(rows: list[tuple[int, int, bool]]) -> pa.Table:
    """A track table of one sequence: (agent, frame, has a position) rows, sorted."""
    agent, frame, has = (list(c) for c in zip(*rows))
    traj = pa.array([[float(f), 0.0] if h else None for f, h in zip(frame, has)], pa.list_(pa.float32(), 2))
    n = len(rows)
    return pa.table({"dataset": pa.array(["d"] * n), "split": pa.array(["train"] * n), "sequence": pa.array(["s"] * n),
                     "agent": pa.array(agent, pa.int64()), "frame": pa.array(frame, pa.int64()), "traj": traj})


def _brute_force(rows: list[tuple[int, int, bool]], length: int, step: int, stride: int) -> list[tuple[int, int]]:
    """Every (agent, start) whose ``length`` frames start + i * step all have a position, by enumeration."""
    present = {(a, f) for a, f, h in rows if h}
    return sorted((a, s) for a, s in present
                  if s % stride == 0 and all((a, s + i * step) in present for i in range(length)))


# agent 1: frames 0..9, the last window (6..9 at step 1) ends exactly on the last frame;
# agent 2: a missing position at frame 4 splits 0..8 in two; agent 3: frames 0..13 (step 2: last window 7..13);
# agent 4: frames 14, 15 go on where agent 3's end (no window may span two agents); agent 5: no position at all
ROWS = ([(1, f, True) for f in range(10)] + [(2, f, f != 4) for f in range(9)]
        + [(3, f, True) for f in range(14)] + [(4, 14, True), (4, 15, True)] + [(5, f, False) for f in range(6)])


@pytest.mark.parametrize("track_fps,stride", [(2, 1), (4, 1), (2, 2), (6, 1)])
def test_window_table_matches_brute_force_up_to_the_last_window(track_fps, stride):
    setting = FrameSetting("t", obs_seconds=1.0, pred_seconds=1.0, fps=Fraction(2))  # 2 + 2 frames
    step = track_fps // 2
    args = (stride,) if stride != 1 else ()  # (stride 1 is the default)
    table = window_table(_tracks(ROWS), setting, Fraction(track_fps), *args)
    got = sorted(zip(table.column("ego").to_pylist(), table.column("start_frame").to_pylist()))
    want = _brute_force(ROWS, 4, step, stride)
    assert got == want
    if (track_fps, stride) == (2, 1):  # by hand: the windows that end on each track's last frame are there
        assert (1, 6) in got and (2, 5) in got and (3, 10) in got and len(got) == 7 + 2 + 11
    if track_fps == 4:
        assert (3, 7) in got and (1, 3) in got and (3, 8) not in got
    assert not any(a in (4, 5) for a, _ in got)


@pytest.mark.parametrize("track_fps", [2, 4])
def test_window_table_without_any_window_is_empty(track_fps):
    setting = FrameSetting("t", obs_seconds=1.0, pred_seconds=1.0, fps=Fraction(2))
    rows = [(1, f, True) for f in range(3)] + [(2, f, f % 3 == 0) for f in range(8)]  # too short, too gapped
    for table in (window_table(_tracks(rows), setting, Fraction(track_fps)),
                  window_table(_tracks(rows[:1]), setting, Fraction(track_fps))):  # (one row)
        assert table.num_rows == 0 and table.schema == window_table(_tracks(ROWS), setting, Fraction(2)).schema


# ---------------------------------------------------------------- losses: the future-validity mask
def _loss_batch(seed: int, rewrite: bool = False, junk: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    B, Tp, K = 4, 6, 3
    traj = torch.randn(B, Tp, K, 2, generator=g)
    y = torch.randn(B, Tp, 2, generator=g)
    ok = torch.rand(B, Tp, generator=g) > 0.4
    ok[0] = True
    ok[3] = False  # a sample with no valid future frame does not count at all
    if rewrite:  # rewrite the targets and predictions of every invalid frame
        traj = torch.where((~ok)[..., None, None], junk + 100 * torch.randn(B, Tp, K, 2, generator=g), traj)
        y = torch.where((~ok)[..., None], -junk + 50 * torch.randn(B, Tp, 2, generator=g), y)
    out = {"traj": traj, "scores": torch.randn(B, K, generator=torch.Generator().manual_seed(seed + 1))}
    b = SimpleNamespace(y_traj=y, y_traj_valid=ok, y_pose=None, y_pose_valid=None)
    return out, b


def test_trajectory_loss_ignores_invalid_future_frames():
    w = load_config("tiny").train
    out, b = _loss_batch(0)
    loss, parts = compute_loss(out, b, w)
    for junk in (0.0, 1e3, -7.5):
        out2, b2 = _loss_batch(0, rewrite=True, junk=junk)
        assert not torch.equal(out2["traj"], out["traj"]) and torch.equal(b2.y_traj_valid, b.y_traj_valid)
        loss2, parts2 = compute_loss(out2, b2, w)
        assert torch.equal(loss2, loss) and parts2 == parts


def test_mode_ade_by_hand():
    """One sample, two modes, three future frames of which the middle one is invalid: the mean over the two
    valid frames only (a mask ignored would average 3 frames, 10 of them off the middle one)."""
    y = torch.zeros(1, 3, 2)
    traj = torch.zeros(1, 3, 2, 2)
    traj[0, :, 0] = torch.tensor([[3.0, 4.0], [60.0, 80.0], [0.0, 1.0]])  # mode 0 errors 5, (100), 1
    traj[0, :, 1] = torch.tensor([[0.0, 2.0], [0.0, 0.0], [0.0, 2.0]])  # mode 1 errors 2, (0), 2
    ok = torch.tensor([[True, False, True]])
    assert mode_ade(traj, y, ok).tolist() == [[3.0, 2.0]]
    assert mode_ade(traj, y, torch.zeros(1, 3, dtype=torch.bool)).tolist() == [[0.0, 0.0]]


# ---------------------------------------------------------------- scenes: the source's own windows
def test_scene_table_by_hand():
    """Scene records (ids 10..13) over ROWS at a window step of 2 track frames (4 fps tracks, 2 fps setting):
    10 (agent 1, frames 0, 2, 4, 6) is kept; 11 (agent 2, frames 2..8) is dropped, agent 2 has no position on
    frame 4; 12 spans 3 samples, not the setting's 4, so it is neither; 13 (agent 3, frames 6..12) is kept."""
    from unihumotion.sequence import SourceScene
    from unihumotion.windows import scene_table

    setting = FrameSetting("t", obs_seconds=1.0, pred_seconds=1.0, fps=Fraction(2))
    scenes = [SourceScene(10, 1, 0, 4, tag=1), SourceScene(11, 2, 1, 4, tag=2), SourceScene(12, 3, 2, 3, tag=3),
              SourceScene(13, 3, 3, 4, tag=4, sub_tags=(1, 2))]
    tracks = _tracks(ROWS)
    dropped: list[int] = []
    table, n = scene_table(scenes, "s", tracks, setting, Fraction(4), Fraction(2), dropped)
    assert (n, dropped) == (1, [11])
    got = table.select(["sequence", "ego", "start_frame", "scene_id", "tag", "sub_tags"]).to_pylist()
    assert got == [{"sequence": "s", "ego": 1, "start_frame": 0, "scene_id": 10, "tag": 1, "sub_tags": []},
                   {"sequence": "s", "ego": 3, "start_frame": 6, "scene_id": 13, "tag": 4, "sub_tags": [1, 2]}]
    # records sampled at another rate than the setting's fit none of its windows
    assert scene_table(scenes, "s", tracks, setting, Fraction(4), Fraction(4), dropped)[0].num_rows == 0
    # no track row at all: every fitting record is dropped, and named
    dropped = []
    table, n = scene_table(scenes, "s", tracks.slice(0, 0), setting, Fraction(4), Fraction(2), dropped)
    assert (table.num_rows, n, dropped) == (0, 3, [10, 11, 13])
