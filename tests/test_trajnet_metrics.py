"""Trajnet++'s metrics on hand-computed cases: collisions (0.2 m, segments checked at 2 equal parts), Top-3, and
results per interaction sub-category."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtm.evaluation.metrics import MetricAccumulator
from mtm.evaluation.trajnet_metrics import collisions, interaction_results, scene_collides


def _one(primary: list, other: list, valid: list | None = None) -> bool:
    p, o = np.array([primary], float), np.array([[other]], float)
    v = np.ones(o.shape[:3], bool) if valid is None else np.array([[valid]], bool)
    return bool(collisions(p, o, v)[0, 0])


def test_a_crossing_between_two_frames_collides() -> None:
    # at both frames the two are 1.005 m apart; halfway, (0.5, 0) and (0.5, 0.1): 0.1 m
    assert _one([[0, 0], [1, 0]], [[1, 0.1], [0, 0.1]])
    # the same paths a metre apart never meet
    assert not _one([[0, 0], [1, 0]], [[1, 1.1], [0, 1.1]])


def test_the_threshold_is_twice_a_person_radius_of_a_tenth_metre() -> None:
    assert _one([[0, 0], [1, 0], [2, 0]], [[0, 0.2], [1, 0.2], [2, 0.2]])  # exactly 0.2 m: a collision
    assert not _one([[0, 0], [1, 0], [2, 0]], [[0, 0.2001], [1, 0.2001], [2, 0.2001]])


def test_only_shared_frames_are_compared() -> None:
    # the other is missing on frame 1: the segment from frame 0 to frame 2 is compared, on which the primary
    # goes (0, 0) -> (1, 0) and the other (1, 0.1) -> (0, 0.1): they meet halfway, though the primary's frame 1 is
    # far off and the other's frame 1 (which is not there) would sit on the primary's
    assert _one([[0, 0], [5, 5], [1, 0]], [[1, 0.1], [5, 5], [0, 0.1]], [True, False, True])
    # a single shared frame is no path: never a collision, even on the same spot
    assert not _one([[0, 0], [1, 0], [2, 0]], [[0, 0], [9, 9], [9, 9]], [True, False, False])


def test_scene_collides_with_any_neighbour() -> None:
    p = np.zeros((2, 3, 2))
    others = np.full((2, 2, 3, 2), 5.0)
    others[1, 1] = 0.15  # scene 1's second neighbour stands 0.21 m away: (0.15, 0.15)
    others[0, 0, 2] = [0.1, 0.0]  # scene 0's first neighbour steps next to the primary on the last frame
    valid = np.ones((2, 2, 3), bool)
    assert scene_collides(p, others, valid).tolist() == [True, False]


def test_top3_is_the_min_ade_mode_of_the_three_best_scored_and_its_fde() -> None:
    y = torch.zeros(1, 2, 2)
    ok = torch.ones(1, 2, dtype=torch.bool)
    # errors per mode (frame 1, frame 2): m0 (1, 1) ADE 1 FDE 1; m1 (0.5, 2) ADE 1.25 FDE 2;
    # m2 (0.2, 1.4) ADE 0.8 FDE 1.4; m3 (0, 0) ADE 0 FDE 0, but scored worst of four
    e = torch.tensor([[1, 1], [0.5, 2], [0.2, 1.4], [0, 0]], dtype=torch.float32)  # (K, Tp)
    traj = torch.stack([e.T, torch.zeros(2, 4)], -1)[None]  # (1, Tp, K, 2): the error along x
    scores = torch.tensor([[3.0, 2.0, 1.0, 0.0]])
    acc = MetricAccumulator(fps=1.0, pred_frames=2)
    acc.update(traj, scores, y, ok)
    r = acc.result()
    assert r["top3_ade"] == pytest.approx(0.8) and r["top3_fde"] == pytest.approx(1.4)  # mode 2
    assert r["min_ade"] == pytest.approx(0.0) and r["ade"] == pytest.approx(1.0)  # all four; the best-scored
    one = MetricAccumulator(fps=1.0, pred_frames=2)
    one.update(traj[:, :, :1], scores[:, :1], y, ok)
    assert "top3_ade" not in one.result()  # one mode: no Top-k


def test_results_per_interaction_sub_category() -> None:
    sub_tags = [(1,), (1, 2), (), (3,)]
    values = {"ade": np.array([1.0, 2.0, 4.0, 8.0]), "col1": np.array([1, 0, 1, 0]),
              "col2": np.array([-1, 1, 0, 0])}  # -1: Col-II not scored there
    r = interaction_results(values, sub_tags)
    assert r == {"1 leader_follower": {"samples": 2, "ade": 1.5, "col1": 50.0, "col2": 100.0},
                 "2 collision_avoidance": {"samples": 1, "ade": 2.0, "col1": 0.0, "col2": 100.0},
                 "3 group": {"samples": 1, "ade": 8.0, "col1": 0.0, "col2": 0.0}}
