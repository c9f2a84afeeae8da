"""Data preparation: neighbours from observed frames only, normalisation, pose representations, batch plans."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mtm.config import Config
from mtm.data import BatchPlan, prepare
from mtm.synthetic import FakeWindowSet
from unihumotion.reader import nearest_neighbours as select_neighbours


def test_neighbours_use_observed_frames_only() -> None:
    obs, T = 3, 6
    traj = np.zeros((1, 4, T, 2), np.float32)
    traj[0, 1, :, 0] = 1.0  # always 1 m away
    traj[0, 2, :obs, 0] = 5.0  # far while observed ...
    traj[0, 2, obs:, 0] = 0.1  # ... very close in the future (must not count)
    traj[0, 3, :, 0] = 3.0
    ok = np.ones((1, 4, T), bool)
    sel = select_neighbours(traj, ok, np.ones((1, 4), bool), obs, n=2)
    assert sel.tolist() == [[0, 1, 3]]
    # an agent never seen during the observation is not a neighbour
    ok[0, 1, :obs] = False
    sel = select_neighbours(traj, ok, np.ones((1, 4), bool), obs, n=8)
    assert sel.tolist() == [[0, 3, 2]]


def test_normalisation_and_pose_displacement() -> None:
    cfg = Config()
    cfg.model.heading_frame = False  # translation only (the heading frame's turn has its own test)
    ws = FakeWindowSet(n=2, agents=3, obs=10, pred=20, fps=5.0)
    wb = ws.batch([0, 1])
    b = prepare(wb, cfg)
    # the ego's last observed position is the origin
    assert np.allclose(b.x["traj"][:, 0, -1].numpy(), 0.0, atol=1e-6)
    assert np.allclose(b.origin.numpy(), wb.data["traj"][:, 0, 9], atol=1e-5)
    # the ego's future target is in the same frame
    assert np.allclose(b.y_traj.numpy(), wb.data["traj"][:, 0, 10:] - wb.data["traj"][:, 0, 9:10], atol=1e-5)
    # pose: per-joint displacement since the last observed frame
    assert np.allclose(b.x["pose3d"][:, :, -1].numpy(), 0.0, atol=1e-6)
    want = wb.data["pose3d"][:, 0, 10:15] - wb.data["pose3d"][:, 0, 9:10]
    assert np.allclose(b.y_pose.numpy(), want, atol=1e-5)
    cfg.train.pose_mode = "root_relative"
    r = prepare(wb, cfg)
    assert np.allclose(r.y_pose[..., 0, :].numpy(), 0.0, atol=1e-6)
    want = wb.data["pose3d"][:, 0, 10:15] - wb.data["pose3d"][:, 0, 10:15, :1]
    assert np.allclose(r.y_pose.numpy(), want, atol=1e-5)


def test_random_rotation_preserves_distances() -> None:
    cfg = Config()
    cfg.train.rotate = True
    wb = FakeWindowSet(n=4, agents=2).batch(range(4))
    a = prepare(wb, cfg)
    b = prepare(wb, cfg, train=True, rng=np.random.default_rng(0))
    assert not np.allclose(a.y_traj.numpy(), b.y_traj.numpy())
    assert np.allclose(np.linalg.norm(a.y_traj.numpy(), axis=-1), np.linalg.norm(b.y_traj.numpy(), axis=-1), atol=1e-4)


def test_nan_becomes_invalid_never_value() -> None:
    cfg = Config()
    b = prepare(FakeWindowSet(n=4, agents=3, missing=0.3).batch(range(4)), cfg)
    for m in b.x:
        assert np.isfinite(b.x[m].numpy()).all()
        assert (~b.valid[m]).any()
        assert (b.x[m].numpy()[~b.valid[m].numpy()] == 0).all()


def test_batch_plan_weights_epochs_and_ranks() -> None:
    plan = BatchPlan([100, 10], batch_size=8, seed=0, weights=[0.0, 1.0])
    assert all(s == 1 for s, _ in plan.batches())  # weight 0: never drawn
    plan = BatchPlan([50, 30], batch_size=8, seed=0)
    e0 = [i.tolist() for _, i in plan.batches()]
    plan.set_epoch(1)
    e1 = [i.tolist() for _, i in plan.batches()]
    plan.set_epoch(0)
    assert e0 != e1 and e0 == [i.tolist() for _, i in plan.batches()]  # reshuffled per epoch, reproducible
    r0 = BatchPlan([50, 30], 8, 0, rank=0, world=2).batches()
    r1 = BatchPlan([50, 30], 8, 0, rank=1, world=2).batches()
    assert len(r0) == len(r1) == len(BatchPlan([50, 30], 8, 0, rank=0, world=2))
    both = [(s, i.tolist()) for s, i in r0] + [(s, i.tolist()) for s, i in r1]
    full = [(s, i.tolist()) for s, i in BatchPlan([50, 30], 8, 0).batches()]
    assert sorted(map(str, both)) == sorted(map(str, full[: len(both)]))


def test_batch_plan_rejects_empty() -> None:
    with pytest.raises(ValueError):
        BatchPlan([], 4)


def test_heading_frame_turns_the_last_step_to_x_and_ignores_world_rotation() -> None:
    cfg = Config()
    cfg.model.heading_frame = True
    wb = FakeWindowSet(n=4, agents=3, obs=8, pred=12, fps=2.5).batch(range(4))
    a = prepare(wb, cfg, modalities=["traj"])
    step = (a.x["traj"][:, 0, -1] - a.x["traj"][:, 0, -2]).numpy()
    assert np.allclose(step[:, 1], 0.0, atol=1e-5) and (step[:, 0] > 0).all()
    # the same scenes turned and moved in the world give the same model input and target
    th, shift = 1.1, np.array([3.0, -2.0], np.float32)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], np.float32)
    moved = dataclasses.replace(wb, data={"traj": wb.data["traj"] @ rot.T + shift}, present={"traj": wb.present["traj"]})
    b = prepare(moved, cfg, modalities=["traj"])
    assert np.allclose(a.x["traj"].numpy(), b.x["traj"].numpy(), atol=1e-4)
    assert np.allclose(a.y_traj.numpy(), b.y_traj.numpy(), atol=1e-4)
    assert not np.allclose(a.angle.numpy(), b.angle.numpy())


def test_mirror_negates_x_swaps_joint_twins_and_leaves_the_reader_arrays() -> None:
    from unihumotion.schema import get_schema

    swap = get_schema().mirrored_joints()
    names = get_schema().joints
    assert names[swap[names.index("left_wrist")]] == "right_wrist" and swap[names.index("pelvis")] == 0
    assert [swap[i] for i in swap] == list(range(len(names)))  # an involution
    cfg = Config()
    cfg.model.modalities = ["traj", "pose3d"]
    cfg.model.heading_frame = False  # (in the heading frame the mirror shows as y negated instead)
    cfg.train.mirror = True
    wb = FakeWindowSet(n=8, agents=2).batch(range(8))
    before = {m: np.array(v) for m, v in wb.data.items()}
    plain = prepare(wb, cfg)
    mirrored = prepare(wb, cfg, train=True, rng=np.random.default_rng(0))
    assert all(np.array_equal(before[m], np.asarray(v), equal_nan=True) for m, v in wb.data.items())
    px, mx = plain.x["pose3d"].numpy(), mirrored.x["pose3d"].numpy()  # (W, A, T, J, 3)
    flipped = ~np.isclose(px, mx).all(axis=(1, 2, 3, 4))
    assert 0 < flipped.sum() < 8  # about half the windows
    want = px[flipped][..., list(swap), :] * np.array([-1.0, 1.0, 1.0], np.float32)
    assert np.allclose(mx[flipped], want, atol=1e-5)
    assert np.allclose(mirrored.y_traj.numpy()[flipped], plain.y_traj.numpy()[flipped] * [-1.0, 1.0], atol=1e-5)
    cfg.model.modalities = ["traj", "bbox3d"]
    with pytest.raises(Exception, match="mirror"):
        cfg.validate()
