"""Metrics on a hand-computed case, the constant-velocity baseline, and the eval CLI's JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mtm.cli import main
from mtm.config import Config
from mtm.data import prepare
from mtm.evaluation.metrics import LED_UNITS, MetricAccumulator, cluster_bootstrap, paired_comparison
from mtm.model.baselines import ConstantVelocity
from mtm.synthetic import FakeWindowSet


def test_metrics_hand_computed() -> None:
    # one sample, 2 future frames at 1 fps, K = 2 modes; truth at (1,0), (2,0)
    y = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    ok = torch.ones(1, 2, dtype=torch.bool)
    # mode 0: errors 0 and 3 (ADE 1.5, FDE 3); mode 1: errors 1 and 1 (ADE 1, FDE 1)... make FDE pick differ:
    # mode 0: (1,0) and (2,1): errors 0, 1 -> ADE 0.5, FDE 1;  mode 1: (1,2) and (2,0.5): errors 2, 0.5 -> ADE 1.25, FDE 0.5
    traj = torch.tensor([[[[1.0, 0.0], [1.0, 2.0]], [[2.0, 1.0], [2.0, 0.5]]]])  # (1, 2, 2, 2)
    scores = torch.tensor([[0.0, 1.0]])  # mode 1 scored best
    acc = MetricAccumulator(fps=1.0, pred_frames=2, horizons_s=[1.0])
    acc.update(traj, scores, y, ok)
    r = acc.result()
    assert r["ade"] == pytest.approx(1.25) and r["fde"] == pytest.approx(0.5)
    assert r["min_ade"] == pytest.approx(0.5) and r["min_fde"] == pytest.approx(0.5)  # FDE chosen independently
    assert r["fde_of_min_ade"] == pytest.approx(1.0)  # Trajnet++ Top-k: the FDE of the min-ADE mode (mode 0)
    # the mean of the modes: (1, 1) and (2, 0.75): errors 1 and 0.75
    assert r["mean_ade"] == pytest.approx(0.875) and r["mean_fde"] == pytest.approx(0.75)
    assert r["per_horizon"]["1"] == pytest.approx({"ade": 2.0, "fde": 2.0, "min_ade": 0.0, "min_fde": 0.0,
                                                   "fde_of_min_ade": 0.0, "mean_ade": 1.0, "mean_fde": 1.0})
    assert r["samples"] == 1 and r["k"] == 2
    # pose: one frame at 160 ms (25 fps -> frame 3), error 10 mm on one of two valid joints
    acc = MetricAccumulator(fps=25.0, pred_frames=4, pose_pred_frames=4, mpjpe_ms=[160])
    pose = torch.zeros(1, 4, 2, 3)
    yp = pose.clone()
    yp[0, 3, 0, 0] = 0.010
    acc.update(torch.zeros(1, 4, 1, 2), torch.zeros(1, 1), torch.zeros(1, 4, 2), torch.ones(1, 4, dtype=torch.bool),
               pose, yp, torch.ones(1, 4, 2, dtype=torch.bool))
    r = acc.result()
    assert r["mpjpe_ms"]["160"] == pytest.approx(5.0)
    assert r["mpjpe"] == pytest.approx(10.0 / 8)
    assert LED_UNITS == pytest.approx(0.97727, abs=1e-5)


def test_constant_velocity_is_exact_on_constant_velocity_motion() -> None:
    cfg = Config()
    ws = FakeWindowSet(n=3, agents=2, modalities=("traj", "pose3d"))
    wb = ws.batch([0, 1, 2])
    T = 30
    t = torch.arange(T, dtype=torch.float32)
    for w in range(3):
        wb.data["traj"][w, 0] = (torch.stack([0.3 * t + w, -0.2 * t], -1)).numpy()
    b = prepare(wb, cfg)
    out = ConstantVelocity()(b)
    assert torch.allclose(out["traj"][:, :, 0], b.y_traj, atol=1e-4)
    assert torch.allclose(out["pose"], torch.zeros_like(out["pose"]))  # zero velocity = last pose (displacement 0)


def test_eval_cli_json_for_baseline(trajnet_out: Path, tmp_path: Path) -> None:
    res = tmp_path / "cv.json"
    r = CliRunner().invoke(main, ["eval", "--model", "cv", "--data", str(trajnet_out), "--split", "test", "-o",
                                  str(res)])
    assert r.exit_code == 0, r.output
    obj = json.loads(res.read_text())
    for key in ("ade", "fde", "min_ade", "min_fde", "k", "samples", "dataset", "split", "setting", "per_horizon"):
        assert key in obj
    assert obj["k"] == 1 and obj["ade"] == pytest.approx(obj["min_ade"]) and obj["samples"] > 0
    assert obj["dataset"] == "trajnetpp" and obj["split"] == "test" and obj["setting"] == "trajnetpp"
    assert math.isfinite(obj["ade"]) and obj["fde"] >= 0
    # constant velocity against itself: every paired difference is zero, and so is its interval
    r = CliRunner().invoke(main, ["eval", "--model", "cv", "--data", str(trajnet_out), "--split", "test", "--paired-cv",
                                  "-o", str(res)])
    assert r.exit_code == 0, r.output
    vs = json.loads(res.read_text())["vs_cv"]
    assert vs["ade"]["diff"] == 0 and vs["ade"]["diff_95ci"] == [0, 0] and vs["fde"]["share_better"] == 0
    assert vs["ade"]["baseline"] == pytest.approx(obj["ade"]) and vs["clusters"] > 1


def test_paired_comparison_bootstraps_over_clusters() -> None:
    model, base = MetricAccumulator(1.0, 1), MetricAccumulator(1.0, 1)
    model.vals = {"ade": [1.0, 1.0, 3.0, 3.0], "fde": [0.0, 0.0, 0.0, 0.0]}
    base.vals = {"ade": [2.0, 2.0, 2.0, 2.0], "fde": [1.0, 1.0, 1.0, 1.0]}
    r = paired_comparison(model, base, np.array(["a", "a", "b", "b"]))
    assert r["clusters"] == 2 and r["ade"]["diff"] == 0 and r["ade"]["share_better"] == 0.5
    # two clusters, mean difference -1 or +1 each: resampling them spans exactly [-1, 1]
    assert r["ade"]["diff_95ci"] == [-1.0, 1.0]
    assert r["fde"]["diff"] == -1 and r["fde"]["diff_95ci"] == [-1.0, -1.0] and r["fde"]["share_better"] == 1
    lo, hi = cluster_bootstrap(np.array([-1.0, 1.0] * 50), np.arange(100) // 2)  # every cluster averages 0
    assert lo == hi == 0


def test_cli_user_errors_are_one_line(trajnet_out: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(main, ["eval", "--data", str(trajnet_out)])
    assert r.exit_code != 0 and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["eval", "--model", "cv", "--data", str(trajnet_out), "--datasets", "nope"])
    assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1 and "nope" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nd_model = 30\nn_heads = 4\n")
    r = CliRunner().invoke(main, ["train", "--data", str(trajnet_out), "--config", str(bad), "--out",
                                  str(tmp_path / "r")])
    assert r.exit_code != 0 and "n_heads" in r.output and len(r.output.strip().splitlines()) == 1


def test_robustness_flags_change_the_inputs() -> None:
    from mtm.data import Source
    from mtm.evaluation.evaluate import evaluate_source

    cfg = Config()
    ws = FakeWindowSet(n=8, agents=2, obs=50, pred=25, fps=25.0, modalities=("traj", "pose3d"))
    src = Source("fake", "test", "amass", ws)
    clean = evaluate_source(ConstantVelocity(), src, cfg, batch_size=8)
    noisy = evaluate_source(ConstantVelocity(), src, cfg, batch_size=8, pose_noise_std=50.0)
    fewer = evaluate_source(ConstantVelocity(), src, cfg, batch_size=8, pose_keep_ratio=0.5)
    # zero velocity repeats the last observed pose: its 50 mm of noise adds to every horizon's error
    assert noisy["mpjpe_ms"]["160"] > clean["mpjpe_ms"]["160"] + 5
    assert noisy["mpjpe_ms"]["1000"] > clean["mpjpe_ms"]["1000"]
    assert noisy["pose_noise_std_mm"] == 50.0 and fewer["pose_keep_ratio"] == 0.5
    assert fewer["mpjpe_ms"]["1000"] != pytest.approx(clean["mpjpe_ms"]["1000"])  # half the joints scored
    assert noisy["ade"] == pytest.approx(clean["ade"])  # trajectory inputs untouched
