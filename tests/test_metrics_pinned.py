"""MetricAccumulator pinned by hand-computed values where mutation testing (mutmut) found no test: the default
horizons and pose horizons at their edges, the result's keys, Top-3 only with several modes, groups of windows
and of pose samples, and the protocol's mean over groups (docs/mutation-testing.md)."""

from __future__ import annotations

import pytest
import torch

from mtm.evaluation.metrics import MetricAccumulator


@pytest.mark.parametrize("fps,pred,want", [
    (2.5, 12, {1.0: 2, 2.0: 5, 3.0: 8, 4.0: 10}),  # 4.8 s of future: 1..4 s, round(2.5) = 2, round(7.5) = 8
    (2.5, 10, {1.0: 2, 2.0: 5, 3.0: 8, 4.0: 10}),  # exactly 4 s: the last horizon is the last frame
    (1.0, 3, {1.0: 1, 2.0: 2, 3.0: 3}),            # a horizon of one frame
])
def test_default_horizons(fps, pred, want):
    assert MetricAccumulator(fps, pred).horizons == want


def test_pose_horizons_at_their_edges():
    # at 25 fps, t ms is frame t * 25 / 1000 - 1: 40 ms frame 0, 300 ms frame 7 (round(7.5) = 8), 1000 ms frame 24
    acc = MetricAccumulator(25.0, 25, pose_pred_frames=24, mpjpe_ms=(40, 300, 1000))
    assert acc.ms == {40: 0, 300: 7}
    assert MetricAccumulator(25.0, 25, pose_pred_frames=25, mpjpe_ms=(1000,)).ms == {1000: 24}


def test_empty_result():
    r = MetricAccumulator(2.5, 12).result()
    assert r["samples"] == 0 and r["k"] == 0 and r["ade"] is None
    assert "top3_ade" not in r and "by_group" not in r and "group_mean" not in r and "mpjpe" not in r


def _traj(k: int):
    """Two samples, 2 future frames at 1 fps, truth at the origin: mode m of sample b sits at x = (b + 1) * (m + 1)."""
    y = torch.zeros(2, 2, 2)
    traj = torch.zeros(2, 2, k, 2)
    for b in range(2):
        for m in range(k):
            traj[b, :, m, 0] = (b + 1) * (m + 1)
    scores = torch.zeros(2, k)
    scores[:, -1] = 1.0  # the last mode is the best-scored
    return traj, scores, y, torch.ones(2, 2, dtype=torch.bool)


@pytest.mark.parametrize("k", [1, 2])
def test_result_keys_and_values(k):
    acc = MetricAccumulator(1.0, 2)
    traj, scores, y, ok = _traj(k)
    acc.update(traj, scores, y, ok, groups=torch.tensor([0, 1]).numpy())
    r = acc.result()
    assert r["samples"] == 2 and r["k"] == k
    assert r["ade"] == pytest.approx((k + 2 * k) / 2)  # best-scored mode k: errors k and 2k
    assert r["min_ade"] == pytest.approx(1.5)
    assert r["mean_ade"] == pytest.approx((k + 1) / 2 * 1.5)
    assert ("top3_ade" in r) == (k > 1)
    assert sorted(r["per_horizon"]) == ["1", "2"] and r["per_horizon"]["1"]["min_fde"] == pytest.approx(1.5)
    assert r["by_group"] == {"0": {"samples": 1} | {key: pytest.approx(v) for key, v in _one(k, 1).items()},
                             "1": {"samples": 1} | {key: pytest.approx(v) for key, v in _one(k, 2).items()}}


def _one(k: int, scale: float) -> dict[str, float]:
    return {"ade": k * scale, "fde": k * scale, "min_ade": scale, "min_fde": scale, "fde_of_min_ade": scale,
            "mean_ade": (k + 1) / 2 * scale, "mean_fde": (k + 1) / 2 * scale}


def test_pose_errors_groups_and_their_mean():
    """Three pose samples, one frame, two joints; errors in metres along x: sample 0 (group 0): 0.1 and 0.3,
    sample 1 (group 0): 0.2 and 0.2, sample 2 (group 1): 0.6 and (an invalid joint) 9."""
    acc = MetricAccumulator(25.0, 1, pose_pred_frames=1, mpjpe_ms=(40,), world_pose=False)
    y_pose = torch.zeros(3, 1, 2, 3)
    pose = torch.zeros(3, 1, 2, 3)
    pose[:, 0, :, 0] = torch.tensor([[0.1, 0.3], [0.2, 0.2], [0.6, 9.0]])
    pose_ok = torch.tensor([[True, True], [True, True], [True, False]])[:, None, :]
    traj, scores, y, ok = (t[:1].expand(3, *t.shape[1:]) for t in _traj(1))
    acc.update(traj, scores, y[:, :1], ok[:, :1], pose, y_pose, pose_ok, groups=torch.tensor([0, 0, 1]).numpy())
    r = acc.result()
    assert "mpjpe_world" not in r  # world_pose=False; mpjpe (listed first) is there all the same
    assert r["mpjpe"] == pytest.approx((200 + 200 + 600) / 3) and r["mpjpe_ms"] == {"40": pytest.approx(1000 / 3)}
    assert r["by_group"]["0"]["mpjpe"] == pytest.approx(200) and r["by_group"]["1"]["mpjpe"] == pytest.approx(600)
    assert r["by_group"]["1"]["samples"] == 1 and r["by_group"]["1"]["mpjpe_ms"] == {"40": pytest.approx(600)}
    assert r["group_mean"] == {"mpjpe": pytest.approx(400), "mpjpe_ms": {"40": pytest.approx(400)}, "groups": 2}
    world = MetricAccumulator(25.0, 1, pose_pred_frames=1, mpjpe_ms=(40,))  # world_pose by default
    world.update(traj, scores, y[:, :1], ok[:, :1], pose, y_pose, pose_ok)
    assert world.result()["mpjpe_world"] == pytest.approx(1000 / 3)


def test_no_pose_horizon_without_pose_frames():
    assert MetricAccumulator(25.0, 25, mpjpe_ms=(40,)).ms == {}  # pose_pred_frames defaults to 0


def test_pose_group_of_a_window_without_a_trajectory_future_and_a_missing_root():
    """Sample 2 (group 7) has no valid future position, so only its pose puts group 7 in by_group; its root joint
    (joint 0) is invalid, so its local error is unknown while its world error is not. Samples 0, 1: group 3."""
    acc = MetricAccumulator(25.0, 1, pose_pred_frames=1, mpjpe_ms=(40,), pose_root=0)
    traj, scores, y = torch.zeros(3, 1, 1, 2), torch.zeros(3, 1), torch.zeros(3, 1, 2)
    ok = torch.tensor([[True], [True], [False]])
    pose, y_pose = torch.zeros(3, 1, 2, 3), torch.zeros(3, 1, 2, 3)
    pose[:, 0, :, 0] = torch.tensor([[0.1, 0.3], [0.1, 0.3], [0.2, 0.4]])
    pose_ok = torch.tensor([[True, True], [True, True], [False, True]])[:, None, :]
    acc.update(traj, scores, y, ok, pose, y_pose, pose_ok, groups=torch.tensor([3, 3, 7]).numpy())
    r = acc.result()
    assert r["by_group"]["7"] == {"samples": 1, "mpjpe_world": pytest.approx(400),
                                  "mpjpe_world_ms": {"40": pytest.approx(400)}}
    assert r["by_group"]["3"]["samples"] == 2 and r["by_group"]["3"]["mpjpe"] == pytest.approx(100)  # (0 + 200) / 2


def test_pose_groups_when_no_window_has_a_trajectory_future():
    acc = MetricAccumulator(25.0, 1, pose_pred_frames=1, mpjpe_ms=(40,), world_pose=False)
    pose, y_pose = torch.zeros(1, 1, 1, 3), torch.zeros(1, 1, 1, 3)
    pose[0, 0, 0, 2] = 0.05
    acc.update(torch.zeros(1, 1, 1, 2), torch.zeros(1, 1), torch.zeros(1, 1, 2), torch.zeros(1, 1, dtype=torch.bool),
               pose, y_pose, torch.ones(1, 1, 1, dtype=torch.bool), groups=torch.tensor([5]).numpy())
    r = acc.result()
    assert r["samples"] == 0 and r["ade"] is None
    assert r["by_group"] == {"5": {"samples": 1, "mpjpe": pytest.approx(50), "mpjpe_ms": {"40": pytest.approx(50)}}}
    assert r["group_mean"] == {"mpjpe": pytest.approx(50), "mpjpe_ms": {"40": pytest.approx(50)}, "groups": 1}


def test_cluster_bootstrap_is_reproducible_and_pinned():
    """Seed 0, 2000 resamples, the 2.5 and 97.5 percentiles: the same interval every run (this one, recorded),
    inside the range of the cluster means and around their mean."""
    import numpy as np

    from mtm.evaluation.metrics import cluster_bootstrap

    d, c = np.arange(20, dtype=float) ** 1.5 / 10, np.arange(20) // 2
    lo, hi = cluster_bootstrap(d, c)
    assert (lo, hi) == cluster_bootstrap(d, c) == pytest.approx((1.824801646403357, 4.991995278146219), abs=1e-12)
    means = d.reshape(10, 2).mean(1)
    assert means.min() < lo < d.mean() < hi < means.max()


def test_paired_comparison_by_hand():
    """ADE differences -1, 0, 0.5 and one NaN pair (left out); FDE without any finite pair: no FDE entry."""
    import numpy as np

    from mtm.evaluation.metrics import paired_comparison

    model, base = MetricAccumulator(1.0, 1), MetricAccumulator(1.0, 1)
    nan = float("nan")
    model.vals = {"ade": [1.0, 2.0, 2.5, nan], "fde": [nan, nan, nan, nan]}
    base.vals = {"ade": [2.0, 2.0, 2.0, 7.0], "fde": [1.0, 1.0, 1.0, 1.0]}
    r = paired_comparison(base, model, np.array(["a", "b", "c", "d"]))  # (base minus model: 1, 0, -0.5)
    assert r["ade"]["diff"] == pytest.approx(0.5 / 3) and r["ade"]["baseline"] == pytest.approx(5.5 / 3)
    assert r["ade"]["share_better"] == pytest.approx(1 / 3)  # only the -0.5 is better; 0 is not
    r = paired_comparison(model, base, np.array(["a", "b", "c", "d"]))
    assert r["ade"]["baseline"] == 2.0 and r["ade"]["share_better"] == pytest.approx(1 / 3) and "fde" not in r
    model.vals["fde"], model.vals["ade"] = [0.5, 0.5, 0.5, 0.5], [nan] * 4
    r = paired_comparison(model, base, np.array(["a", "b", "c", "d"]))
    assert "ade" not in r and r["fde"]["diff"] == -0.5 and r["fde"]["share_better"] == 1.0 and r["clusters"] == 4
