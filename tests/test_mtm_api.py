"""``mtm.load(checkpoint).predict(...)``: the numbers of ``mtm predict`` on the same windows, from a reader batch
or from plain arrays, in world coordinates (also out of the heading frame), and one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import mtm
import unihumotion
from mtm.checkpoint import load_checkpoint, save_atomic
from mtm.inference.predict import predict
from unihumotion.errors import UnihumotionError

torch.set_num_threads(1)
# trajnet_model, jta_model: (OUT, tiny checkpoint) fixtures of tests/conftest.py


def _mtm_predict(ck: Path, out: Path, tmp: Path) -> dict[str, list]:
    predict(ck, out, tmp / "pred.parquet")
    return pq.read_table(tmp / "pred.parquet").to_pydict()


def test_reader_batch_and_plain_arrays_equal_mtm_predict(trajnet_model: tuple[Path, Path],
                                                         tmp_path: Path) -> None:
    out, ck = trajnet_model
    want = _mtm_predict(ck, out, tmp_path)
    ws = unihumotion.open(out).windows("trajnetpp", "test", "trajnetpp")
    assert want["sequence"] == ws.index["sequence"].to_pylist()  # the same windows, in order
    predictor = mtm.load(ck)
    wb = ws.batch(range(len(ws)))
    p = predictor.predict(wb)
    K, Tp = p.modes.shape[1:3]
    assert p.modes.shape == (len(ws), K, Tp, 2) and p.scores.shape == (len(ws), K) and p.pose is None
    modes = np.asarray(want["traj"], np.float32).reshape(p.modes.shape)
    np.testing.assert_allclose(p.modes, modes, atol=1e-5)
    np.testing.assert_allclose(p.scores, np.asarray(want["scores"]), atol=1e-6)
    assert p.best.tolist() == want["best"]
    assert not np.allclose(p.modes, modes[::-1])  # windows differ: the comparison can fail
    obs = predictor.frame_settings["trajnetpp"]["obs_frames"]
    for i in (0, len(ws) // 2, len(ws) - 1):  # one scene as plain arrays: all agents' observed positions
        q = predictor.predict(wb.data["traj"][i, :, :obs])
        assert q.modes.shape == (K, Tp, 2) and q.scores.shape == (K,) and q.pose is None
        np.testing.assert_allclose(q.modes, modes[i], atol=1e-5)
        np.testing.assert_allclose(q.scores, want["scores"][i], atol=1e-6)
        assert q.best == want["best"][i] and q.fps == want["fps"][i]


def test_pose_equals_mtm_predict_and_plain_arrays_with_pose(jta_model: tuple[Path, Path],
                                                            tmp_path: Path) -> None:
    out, ck = jta_model
    want = _mtm_predict(ck, out, tmp_path)
    ws = unihumotion.open(out).windows("jta", "test", "default")
    predictor = mtm.load(ck)
    p = predictor.predict(ws.batch(range(len(ws))))
    assert p.pose is not None and p.pose.shape == (len(ws), want["pose_frames"][0], 39, 3)
    np.testing.assert_allclose(p.modes, np.asarray(want["traj"], np.float32).reshape(p.modes.shape), atol=1e-5)
    np.testing.assert_allclose(p.pose, np.asarray(want["pose"], np.float32).reshape(p.pose.shape), atol=1e-5)
    assert np.isfinite(p.pose).any()
    # plain arrays carry trajectories and 3D poses only: equal to a reader batch of just those
    wb = ws.batch(range(len(ws)), modalities=("traj", "pose3d"))
    r = predictor.predict(wb)
    obs = wb.obs_frames
    for i in (0, len(ws) - 1):
        q = predictor.predict(wb.data["traj"][i, :, :obs], torch.from_numpy(wb.data["pose3d"][i, :, :obs]))
        np.testing.assert_allclose(q.modes, r.modes[i], atol=1e-5)
        np.testing.assert_allclose(q.pose, r.pose[i], atol=1e-5)
        assert q.pose.shape == p.pose.shape[1:]
    assert predictor.predict(wb.data["traj"][0, :, :obs]).pose is None  # no observed pose, no predicted pose


def test_world_coordinates_out_of_the_heading_frame(jta_model: tuple[Path, Path], tmp_path: Path) -> None:
    """With ``model.heading_frame`` the model sees a scene the same however it lies in the world, so turning and
    moving the input must turn and move every output: modes and pose."""
    out, ck = jta_model
    state = load_checkpoint(ck)
    state["config"]["model"]["heading_frame"] = True
    save_atomic(state, tmp_path / "heading.pt")
    predictor = mtm.load(tmp_path / "heading.pt")
    wb = unihumotion.open(out).windows("jta", "test", "default").batch([3], modalities=("traj", "pose3d"))
    obs = wb.obs_frames
    xy, pose = wb.data["traj"][0, :, :obs], wb.data["pose3d"][0, :, :obs]
    th, shift = 2.0, np.array([4.0, -3.0], np.float32)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], np.float32)
    moved_pose = pose.copy()
    moved_pose[..., :2] = pose[..., :2] @ rot.T + shift
    a = predictor.predict(xy, pose)
    b = predictor.predict(xy @ rot.T + shift, moved_pose)
    np.testing.assert_allclose(b.modes, a.modes @ rot.T + shift, atol=1e-3)
    np.testing.assert_allclose(b.scores, a.scores, atol=1e-5)
    np.testing.assert_allclose(b.pose[..., :2], a.pose[..., :2] @ rot.T + shift, atol=1e-3)
    np.testing.assert_allclose(b.pose[..., 2], a.pose[..., 2], atol=1e-3)


def test_bad_inputs_are_one_line(trajnet_model: tuple[Path, Path]) -> None:
    _, ck = trajnet_model
    predictor = mtm.load(ck)
    obs = predictor.frame_settings["trajnetpp"]["obs_frames"]
    ok = np.zeros((3, obs, 2), np.float32)
    cases = [(np.zeros((3, obs + 1, 2)), f"observes {obs}"), (np.zeros((3, obs)), "must be \\(agents"),
             (np.where(np.arange(3)[:, None, None] == 0, np.nan, ok), "ego"),
             ([["a", "b"]], "not an array of numbers"), (np.full((2, obs, 2), np.inf), "infinity")]
    for bad, words in cases:
        with pytest.raises(UnihumotionError, match=words) as err:
            predictor.predict(bad)
        assert "\n" not in str(err.value)
    with pytest.raises(UnihumotionError, match="pose must be"):
        predictor.predict(ok, np.zeros((3, obs, 22, 3)))
    with pytest.raises(UnihumotionError, match="not one the checkpoint was trained on"):
        predictor.predict(ok, setting="default")
    predictor.frame_settings["other"] = dict(predictor.frame_settings["trajnetpp"])
    with pytest.raises(UnihumotionError, match="say which with setting="):
        predictor.predict(ok)
    assert predictor.predict(ok, setting="other").modes.shape[-1] == 2


def test_world_pose_turns_the_pose_back_out_of_the_heading_frame() -> None:
    """``mtm predict`` and ``mtm.load`` share this: a pose predicted in the heading frame is turned by -angle,
    then (displacement mode) added to the world pose it counts from."""
    from types import SimpleNamespace

    from mtm.inference.predict import world_pose

    joint = torch.tensor([1.0, 0.0, 0.5])  # one joint 1 m ahead of the ego in its heading frame
    o = {"pose": joint.expand(1, 2, 1, 3).clone(), "pose_valid": torch.tensor([[[True], [False]]])}  # (B, Tpp, J)
    ref = torch.tensor([[[10.0, 20.0, 0.0]]])  # (B, J, 3)
    # the ego heads along +y in the world, so the model frame is the world turned by -90 degrees
    b = SimpleNamespace(angle=torch.tensor([-np.pi / 2]), pose_ref=ref)
    got = world_pose(b, o, "displacement")
    np.testing.assert_allclose(got[0, 0, 0], [10.0, 21.0, 0.5], atol=1e-6)  # ahead = +y in the world
    assert np.isnan(got[0, 1]).all()
    np.testing.assert_allclose(world_pose(b, o, "root_relative")[0, 0, 0], [0.0, 1.0, 0.5], atol=1e-6)
    assert world_pose(b, {"traj": torch.zeros(1)}, "displacement") is None
