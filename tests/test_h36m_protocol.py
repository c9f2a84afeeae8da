"""Human3.6M pose-forecasting protocol (HRI): local root-relative MPJPE on the 22 joints, the world error beside it,
HRI's 256 test windows per action, and the converter's --local variant. Synthetic walks from the converter's own
synthesize (expmap files, a body that translates and turns)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import unihumotion
from mtm.cli import main
from mtm.config import Config
from mtm.data import Source
from mtm.evaluation.evaluate import HRI_SEED, evaluate_source, hri256_indices
from mtm.evaluation.metrics import H36M_MPJPE_MS
from mtm.model.baselines import ConstantVelocity
from unihumotion.convert import convert_dataset
from unihumotion.converters.h36m import H36mConverter

# the HRI joints by hand: unified 0..24 carry the 25 Human3.6M joints kept by the joint map; HRI drops the pelvis and
# both hips (fixed once the global motion is removed), which are unified 0, 1 and 6
HRI_22 = [j for j in range(25) if j not in (0, 1, 6)]
OBS, PRED = 50, 25


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("h36m_protocol") / "raw"
    H36mConverter.synthesize(root, seed=3, size=14, frames=420)  # walking_1 and walking_2 for 7 subjects
    return root


@pytest.fixture(scope="module")
def world(raw: Path) -> Path:
    out = raw.parent / "world"
    convert_dataset("h36m", raw, out, split="test", settings=["h36m"])
    return out


def _poses(out: Path) -> dict[str, np.ndarray]:
    df = unihumotion.open(out).tracks_df("h36m", "test").sort_values(["sequence", "frame"])
    return {s: np.stack([np.asarray(p, float) for p in g.pose3d]).reshape(-1, 39, 3) for s, g in df.groupby("sequence")}


class _OneWindow:
    """One window of a WindowSet, as a Source's windows."""

    def __init__(self, ws, i: int):
        self.ws, self.i, self.setting = ws, i, ws.setting
        self.index = ws.index.slice(i, 1)

    def __len__(self) -> int:
        return 1

    def batch(self, indices, **kw):
        return self.ws.batch([self.i] * len(indices), **kw)


def test_zero_velocity_local_mpjpe_is_the_root_relative_error_by_hand(world: Path) -> None:
    ws = unihumotion.open(world).windows("h36m", "test", "h36m")
    poses = _poses(world)
    seqs, starts = ws.index.column("sequence").to_pylist(), ws.index.column("start_frame").to_pylist()

    def turn(i: int) -> float:  # heading change of the hips over the window
        p = poses[seqs[i]][starts[i]:starts[i] + OBS + PRED]
        hips = p[:, 6, :2] - p[:, 1, :2]
        a = np.unwrap(np.arctan2(hips[:, 1], hips[:, 0]))
        return float(abs(a[-1] - a[0]))

    i = max(range(0, len(ws), 7), key=turn)  # the most turning window
    p = poses[seqs[i]][starts[i]:starts[i] + OBS + PRED]
    assert np.linalg.norm(p[-1, 0, :2] - p[0, 0, :2]) > 1.5 and turn(i) > 0.05  # it walks and turns
    res = evaluate_source(ConstantVelocity(), Source("h36m", "test", "h36m", _OneWindow(ws, i)), Config())
    last = p[OBS - 1]
    for ms in H36M_MPJPE_MS:
        f = OBS + round(ms / 1000 * 25) - 1
        local = np.linalg.norm((p[f, HRI_22] - p[f, :1]) - (last[HRI_22] - last[:1]), axis=-1).mean() * 1000
        world_err = np.linalg.norm(p[f, :25] - last[:25], axis=-1).mean() * 1000
        assert res["mpjpe_ms"][str(ms)] == pytest.approx(local, rel=1e-4, abs=1e-3)
        assert res["mpjpe_world_ms"][str(ms)] == pytest.approx(world_err, rel=1e-4, abs=1e-3)
    assert res["mpjpe_world_ms"]["1000"] > 3 * res["mpjpe_ms"]["1000"]  # the walk itself, counted only in world
    assert set(res["by_action"]) == {"walking"} and res["action_mean"]["mpjpe_ms"] == res["mpjpe_ms"]
    assert len(res["mpjpe_protocol"]["joints"]) == 22 and "pelvis" not in res["mpjpe_protocol"]["joints"]


def test_hri_256_windows_per_action(world: Path, tmp_path: Path) -> None:
    ws = unihumotion.open(world).windows("h36m", "test", "h36m")
    picked, skipped = hri256_indices(ws.index, OBS, PRED)
    assert len(picked) == 7 * 256 and not skipped
    seq = np.asarray(ws.index.column("sequence").to_pylist())
    start = ws.index.column("start_frame").to_numpy()
    n1 = int(start[seq == "S1/walking_1"].max()) + OBS + PRED  # frames of sub-action 1 at 25 fps
    n2 = int(start[seq == "S1/walking_2"].max()) + OBS + PRED
    rng = np.random.RandomState(HRI_SEED)
    first = [rng.randint(16, n1 - 150), rng.randint(16, n2 - 150)]  # HRI's first draws: sub-action 1, then 2
    s1 = [int(start[k]) for k in picked if seq[k] == "S1/walking_1"]
    s2 = [int(start[k]) for k in picked if seq[k] == "S1/walking_2"]
    assert [s1[0], s2[0]] == first and len(s1) == len(s2) == 128
    res = tmp_path / "zv.json"
    r = CliRunner().invoke(main, ["eval", "--model", "zero-velocity", "--data", str(world), "--split", "test",
                                  "--windows", "hri256", "-o", str(res)])
    assert r.exit_code == 0, r.output
    obj = json.loads(res.read_text())
    assert obj["samples"] == 7 * 256 and obj["hri_windows"] is True
    assert list(obj["mpjpe_ms"]) == [str(ms) for ms in H36M_MPJPE_MS] and "mpjpe_world_ms" in obj
    assert obj["by_action"]["walking"]["samples"] == 7 * 256 and "mean over actions" in r.output


def test_local_conversion_removes_global_motion(raw: Path) -> None:
    out = raw.parent / "local"
    convert_dataset("h36m", raw, out, split="test", settings=["h36m"], options={"local": True})
    p = np.concatenate(list(_poses(out).values()))
    assert np.abs(p[:, 0]).max() == 0.0  # pelvis at the origin on every frame
    hips = p[:, 6] - p[:, 1]
    assert np.allclose(hips / np.linalg.norm(hips, axis=-1, keepdims=True), [1.0, 0.0, 0.0], atol=1e-6)  # no turn
    traj = np.stack(unihumotion.open(out).tracks_df("h36m", "test").traj.to_numpy())
    assert np.abs(traj).max() == 0.0
    assert unihumotion.open(out).manifest.datasets["h36m"].options["local"] is True


@pytest.mark.parametrize("pose_mode", ["displacement", "root_relative"])
def test_pose_query_knots_anchor_at_the_last_observed_pose(pose_mode: str) -> None:
    import torch

    from mtm.data import prepare
    from mtm.model import MultiTransmotion
    from mtm.model.transformer import knot_weights
    from mtm.synthetic import FakeWindowSet

    assert torch.equal(knot_weights(25, 25), torch.eye(25))  # one knot per frame: the frames themselves
    assert torch.allclose(knot_weights(5, 2)[:, 1], torch.tensor([0.0, 0.0, 0.2, 0.6, 1.0]))
    cfg = Config.from_dict({"model": {"d_model": 16, "n_heads": 2, "d_ff": 32, "cmt_layers": 1, "social_layers": 1,
                                      "k_modes": 1, "modalities": ["traj", "pose3d"], "pose_query_knots": 4,
                                      "pose_obs_seconds": 0.4, "pose_pred_seconds": 0.0},
                            "train": {"neighbours": 0, "pose_mode": pose_mode}})
    b = prepare(FakeWindowSet(n=3, agents=1, obs=10, pred=8, fps=25.0, modalities=("traj", "pose3d")).batch([0, 1, 2]),
                cfg)
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    with torch.no_grad():
        model.pose_head.weight.zero_()
        model.pose_head.bias.zero_()
        out = model(b)
    last = b.x["pose3d"][:, 0, -1]
    assert out["pose"].shape == (3, 8, 39, 3) and bool(out["pose_valid"].any())
    assert torch.allclose(out["pose"], last[:, None].expand_as(out["pose"]))  # zero offsets = zero velocity


def test_pose_retrieval_finds_the_motion_that_followed_the_matching_past() -> None:
    """pose_retrieval: on a periodic motion the past segment that matches the last frames is followed by the
    future, and the model carries that motion on its pose queries and adds it with a gain trained from 0."""
    import torch

    from mtm.data import prepare
    from mtm.model import MultiTransmotion
    from mtm.model.losses import compute_loss
    from mtm.model.transformer import knot_frames, retrieved_motion
    from mtm.synthetic import FakeWindowSet

    t = torch.arange(60.0)
    circle = torch.stack([torch.sin(2 * torch.pi * t / 12), torch.cos(2 * torch.pi * t / 12), 0 * t], -1)  # period 12
    x = circle[None, None, :50, None].expand(1, 1, 50, 2, 3)  # (B, A, Tpo, J, 3): two joints on the circle
    got = retrieved_motion(x, n_match=6, n_future=10, tau=1e-3)  # (1, 1, 2, 10, 3)
    truth = circle[50:60] - circle[49]  # frames 8, 20 and 32 begin the segments that match frames 44-49
    assert torch.allclose(got[0, 0, 0], truth, atol=1e-4)
    assert torch.equal(retrieved_motion(x, 30, 30), torch.zeros(1, 1, 2, 30, 3))  # no earlier segment fits
    # on a random walk, the definition written out: every segment gathered, weighted, its continuation averaged
    walk = torch.randn(3, 2, 40, 4, 3, generator=torch.Generator().manual_seed(0)).cumsum(2)
    S = 40 - 8 - 12 + 1
    seg = torch.stack([walk[:, :, s:s + 8] for s in range(S)], 2)  # (B, A, S, 8, J, 3)
    dist = (seg - walk[:, :, None, -8:]).square().sum(-1).mean((-1, -2))
    w = torch.softmax(-dist / (0.25 * dist.mean(-1, keepdim=True)), -1)
    after = torch.stack([walk[:, :, s + 8:s + 20] - walk[:, :, s + 7, None] for s in range(S)], 2)  # (B, A, S, T, J, 3)
    want = (w[..., None, None, None] * after).sum(2).transpose(2, 3)
    assert torch.allclose(retrieved_motion(walk, 8, 12), want, atol=1e-5)
    assert knot_frames(25, 25).tolist() == list(range(25)) and knot_frames(25, 5).tolist() == [4, 9, 14, 19, 24]

    with pytest.raises(Exception, match="pose_query_knots"):
        Config.from_dict({"model": {"pose_retrieval": True}})
    cfg = Config.from_dict({"model": {"d_model": 16, "n_heads": 2, "d_ff": 32, "cmt_layers": 1, "social_layers": 1,
                                      "k_modes": 1, "modalities": ["traj", "pose3d"], "pose_query_knots": 8,
                                      "pose_history_knots": 5, "pose_retrieval": True, "pose_obs_seconds": 0.0,
                                      "pose_pred_seconds": 0.0},
                            "mask": {"enabled": False},  # a pre-training mask could drop the ego's pose
                            "train": {"neighbours": 0, "pose_mode": "root_relative", "w_traj": 0.0, "w_score": 0.0}})
    b = prepare(FakeWindowSet(n=2, agents=1, obs=30, pred=8, fps=25.0, modalities=("traj", "pose3d")).batch([0, 1]),
                cfg)
    model = MultiTransmotion(cfg.model, cfg.mask)
    tokens = model.agent_tokens(b, *model.token_validity(b), model.agent_rows(b))
    assert tokens.feat.shape[-1] == 18 + 3 * 5 + 3 * 8 and tokens.motion.shape == (2, 39, 8, 3)
    assert bool(tokens.motion.abs().sum() > 0)
    loss, _ = compute_loss(model(b), b, cfg.train)
    loss.backward()
    assert bool(model.motion_gain.grad.abs().sum() > 0)


def test_a_pose_only_model_has_no_trajectory_tokens() -> None:
    """model.predict_traj = false: the sequence holds only pose tokens (the zero trajectory of local data would be
    most of it), the trajectory output is constant velocity, and the pose is predicted and trained as before."""
    import torch

    from mtm.data import prepare
    from mtm.model import MultiTransmotion
    from mtm.model.baselines import constant_velocity
    from mtm.model.losses import compute_loss
    from mtm.model.transformer import POSE3D_OBS, POSE3D_QUERY
    from mtm.synthetic import FakeWindowSet

    model_cfg = {"d_model": 16, "n_heads": 2, "d_ff": 32, "cmt_layers": 1, "social_layers": 1, "k_modes": 2,
                 "modalities": ["traj", "pose3d"], "pose_query_knots": 5, "pose_history_knots": 4,
                 "pose_obs_seconds": 0.0, "pose_pred_seconds": 0.0, "predict_traj": False}
    train_cfg = {"neighbours": 0, "pose_mode": "root_relative", "w_traj": 0.0, "w_score": 0.0}
    cfg = Config.from_dict({"model": model_cfg, "mask": {"enabled": False}, "train": train_cfg})
    b = prepare(FakeWindowSet(n=3, agents=1, obs=20, pred=10, fps=25.0, modalities=("traj", "pose3d")).batch([0, 1, 2]),
                cfg)
    model = MultiTransmotion(cfg.model, cfg.mask)
    tokens = model.agent_tokens(b, *model.token_validity(b), model.agent_rows(b))
    assert sorted(set(tokens.typ.tolist())) == [POSE3D_OBS, POSE3D_QUERY] and tokens.typ.numel() == 2 * 39
    out = model(b)
    assert torch.equal(out["traj"], constant_velocity(b)[:, :, None].expand(3, 10, 2, 2))
    assert out["pose"].shape == (3, 10, 39, 3)
    loss, parts = compute_loss(out, b, cfg.train)
    loss.backward()
    assert parts["mpjpe"] > 0 and bool(model.pose_head.weight.grad.abs().sum() > 0)
    with pytest.raises(Exception, match="w_traj"):
        Config.from_dict({"model": model_cfg, "train": {**train_cfg, "w_traj": 1.0}})
    with pytest.raises(Exception, match="predict_pose"):
        Config.from_dict({"model": {**model_cfg, "predict_pose": False}, "train": train_cfg})


def test_pose_history_tokens_carry_the_long_observation() -> None:
    """pose_history_knots: one 3D-pose token per joint, whose features are the joint's mean velocities since
    quadratically spaced times back (a joint moving at constant velocity gives its velocity at every knot), and
    whose output depends on frames far before the last ones."""
    import torch

    from mtm.data import prepare
    from mtm.model import MultiTransmotion
    from mtm.model.transformer import POSE3D_OBS, history_weights
    from mtm.synthetic import FakeWindowSet

    w = history_weights(11, 5)
    assert torch.allclose(w.sum(1), torch.ones(5)) and w[-1, 0] == 1.0  # the last knot is the first frame
    back = (w * torch.arange(10, -1, -1.0)).sum(1)  # frames back from the last, per knot
    assert torch.allclose(back, 10 * (torch.arange(1, 6) / 5.0) ** 2)
    assert torch.equal(history_weights(1, 3), torch.ones(3, 1))  # one observed frame: every knot is that frame

    cfg = Config.from_dict({"model": {"d_model": 16, "n_heads": 2, "d_ff": 32, "cmt_layers": 1, "social_layers": 1,
                                      "k_modes": 1, "modalities": ["traj", "pose3d"], "pose_query_knots": 4,
                                      "pose_history_knots": 5, "pose_obs_seconds": 0.0, "pose_pred_seconds": 0.0},
                            "train": {"neighbours": 0, "pose_mode": "root_relative"}})
    b = prepare(FakeWindowSet(n=2, agents=1, obs=11, pred=8, fps=25.0, modalities=("traj", "pose3d")).batch([0, 1]),
                cfg)
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    x, ok = b.x["pose3d"], b.valid["pose3d"]
    v = torch.tensor([0.1, -0.2, 0.3])
    moving = x[:, :, -1:] + v * (torch.arange(11.0) - 10)[None, None, :, None, None]  # constant velocity into the last
    feat, seen = model.pose_history(moving, torch.ones_like(ok), 25.0)
    assert feat.shape == (2, 1, 1, 39, 5 + 15) and bool(seen.all())
    assert torch.allclose(feat[..., :3], x[:, :, -1:])
    # as mean velocities: the offset back[n] frames back is -back[n] v, and v per frame is 25 v per second
    assert torch.allclose(feat[..., 5:].unflatten(-1, (5, 3)), -25.0 * v.expand(5, 3), atol=1e-4)
    tokens = model.agent_tokens(b, *model.token_validity(b), model.agent_rows(b))
    assert int((tokens.typ == POSE3D_OBS).sum()) == 39  # one per joint, not one per (frame, joint)
    with torch.no_grad():
        before = model(b)["pose"]
        b.x["pose3d"][:, :, 0] += 0.5  # the first observed frame only
        assert not torch.allclose(model(b)["pose"], before)
