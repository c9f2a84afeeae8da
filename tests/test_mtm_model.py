"""Model: shapes across frame settings, masking invariance, fps-consistent time encodings, overfitting."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from mtm.config import Config
from mtm.data import prepare
from mtm.model import MultiTransmotion
from mtm.model.losses import compute_loss
from mtm.model.transformer import (
    POSE3D_OBS,
    POSE3D_QUERY,
    TRAJ_OBS,
    Block,
    dropout_add,
    grid_indices,
    key_mask,
)
from mtm.synthetic import FakeWindowSet

torch.set_num_threads(1)


def tiny_cfg(k: int = 4) -> Config:
    cfg = Config()
    m = cfg.model
    m.d_model, m.n_heads, m.d_ff, m.dropout, m.cmt_layers, m.social_layers, m.k_modes = 32, 2, 64, 0.0, 2, 2, k
    m.cv_anchor = m.heading_frame = False  # the paper's mechanism (the CPU defaults' anchor and frame have own tests)
    cfg.train.neighbours = 3
    return cfg


@pytest.mark.parametrize("obs,pred,fps", [(9, 12, 2.5), (10, 20, 5.0), (50, 25, 25.0), (8, 12, 2.5)])
def test_shapes_across_frame_settings(obs: int, pred: int, fps: float) -> None:
    cfg = tiny_cfg()
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    b = prepare(FakeWindowSet(n=3, agents=3, obs=obs, pred=pred, fps=fps, missing=0.1).batch([0, 1, 2]), cfg)
    out = model(b)
    tpp = min(pred, round(fps * cfg.model.pose_pred_seconds))
    assert out["traj"].shape == (3, pred, 4, 2)
    assert out["scores"].shape == (3, 4)
    assert out["pose"].shape == (3, tpp, 39, 3)
    assert torch.isfinite(out["traj"]).all() and torch.isfinite(out["pose"]).all()
    model.train()
    loss, _ = compute_loss(model(b), b, cfg.train)
    loss.backward()
    assert torch.isfinite(loss)


def _batch(cfg: Config):
    ws = FakeWindowSet(n=2, agents=4, obs=10, pred=20, fps=5.0, missing=0.2, seed=3)
    return prepare(ws.batch([0, 1]), cfg)


def test_masked_or_padded_tokens_cannot_change_the_ego_output() -> None:
    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    b = _batch(cfg)
    ref = model(b)
    # 1) invalid tokens (absent frames, missing joints) get arbitrary values
    b1 = copy.deepcopy(b)
    for m in b1.x:
        noise = torch.randn_like(b1.x[m]) * 100
        inv = ~b1.valid[m]
        b1.x[m] = torch.where(inv[..., None], noise, b1.x[m])
    assert any(bool((~b.valid[m]).any()) for m in b.valid)
    out1 = model(b1)
    assert torch.allclose(out1["traj"], ref["traj"], atol=1e-5)
    assert torch.allclose(out1["pose"], ref["pose"], atol=1e-5)
    # 2) a padded agent slot with garbage (valid flags set, but agent_mask False)
    b2 = copy.deepcopy(b)
    b2.agent_mask = torch.cat([b.agent_mask, torch.zeros(2, 1, dtype=torch.bool)], 1)
    for m in b2.x:
        extra = torch.randn_like(b2.x[m][:, :1]) * 100
        b2.x[m] = torch.cat([b2.x[m], extra], 1)
        b2.valid[m] = torch.cat([b2.valid[m], torch.ones_like(b2.valid[m][:, :1])], 1)
    out2 = model(b2)
    assert torch.allclose(out2["traj"], ref["traj"], atol=1e-5)
    # 3) control: changing a VALID neighbour token does change the ego's output
    b3 = copy.deepcopy(b)
    b3.x["traj"][:, 1] += 5.0
    assert not torch.allclose(model(b3)["traj"], ref["traj"], atol=1e-4)


def test_ego_queries_alone_keep_the_neighbours_observations() -> None:
    """model.neighbour_queries = false: the social transformer gets the ego's queries and every agent's observed
    tokens, no neighbour query; a scene of the ego alone predicts as before; neighbours still count."""
    cfg = tiny_cfg()
    cfg.model.modalities, cfg.model.predict_pose = ["traj"], False
    cfg.model.neighbour_queries = True  # every agent's queries, as the paper's model
    torch.manual_seed(0)
    full = MultiTransmotion(cfg.model, cfg.mask).eval()
    ego_only = copy.deepcopy(cfg.model)
    ego_only.neighbour_queries = False
    lean = MultiTransmotion(ego_only, cfg.mask).eval()
    lean.load_state_dict(full.state_dict())  # the same weights: the option adds or drops no tensor
    b = _batch(cfg)
    seen = []
    social = lean.social_transformer
    lean.social_transformer = lambda st, rows, B: seen.append(st) or social(st, rows, B)  # type: ignore[method-assign]
    ref, out = full(b), lean(b)
    obs_tokens = int(b.valid["traj"][b.agent_mask].sum())
    assert seen[0].h.shape[0] == obs_tokens + b.size * b.pred_frames  # observed + the ego's queries
    assert not torch.allclose(out["traj"], ref["traj"], atol=1e-5)  # the neighbours' queries did count before
    alone = copy.deepcopy(b)
    alone.agent_mask = alone.agent_mask & (torch.arange(alone.agent_mask.shape[1]) == 0)
    assert torch.allclose(lean(alone)["traj"], full(alone)["traj"], atol=1e-6)
    moved = copy.deepcopy(b)
    moved.x["traj"][:, 1] += 5.0  # a neighbour's observed track still reaches the ego
    assert not torch.allclose(lean(moved)["traj"], out["traj"], atol=1e-4)
    lean.train()
    loss, _ = compute_loss(lean(b), b, cfg.train)
    loss.backward()
    assert torch.isfinite(loss)


def test_inputs_restriction_removes_modalities() -> None:
    cfg = tiny_cfg()
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    b = _batch(cfg)
    t_only = model(b, inputs=["traj"])
    b1 = copy.deepcopy(b)
    b1.x["pose3d"] += 1.0
    assert torch.allclose(model(b1, inputs=["traj"])["traj"], t_only["traj"], atol=1e-6)
    assert not t_only["pose_valid"].any()  # no pose input: no pose prediction


def test_time_encoding_consistent_across_fps() -> None:
    max_fps = 50
    o5, f5 = grid_indices(10, 20, 5.0, max_fps)
    o25, f25 = grid_indices(50, 100, 25.0, max_fps)
    # same seconds before the last observation / after the first prediction -> same grid slot
    assert o5[-1] == o25[-1] == 0
    for i in range(10):  # 5 fps obs step i is 25 fps obs step 5i + 4 (both end at the last observation)
        assert o5[i] == o25[5 * i + 4]
    for j in range(20):
        assert f5[j] == f25[5 * j]
    cfg = tiny_cfg()
    model = MultiTransmotion(cfg.model, cfg.mask)
    for typ in (TRAJ_OBS, POSE3D_OBS):
        joint = torch.full((10,), 7 if typ == POSE3D_OBS else 2 * 39)
        e5 = model.positional(torch.full((10,), typ), o5, joint)
        e25 = model.positional(torch.full((10,), typ), o25[4::5], joint)
        assert torch.equal(e5, e25)
    q5 = model.positional(torch.full((20,), POSE3D_QUERY), f5, torch.full((20,), 3))
    q25 = model.positional(torch.full((20,), POSE3D_QUERY), f25[::5], torch.full((20,), 3))
    assert torch.equal(q5, q25)
    # different joints at the same time differ; the same joint at different times differs
    a = model.positional(torch.tensor([POSE3D_OBS] * 2), torch.tensor([0, 0]), torch.tensor([1, 2]))
    assert not torch.equal(a[0], a[1])


def test_same_motion_at_5_and_25_fps_tokens_agree() -> None:
    """End to end through prepare(): the ego's pose token at the last observation and 1 s before are identical
    inputs at 5 and 25 fps (same coordinates, same time slot, same joint)."""
    cfg = tiny_cfg()
    b5 = prepare(FakeWindowSet(n=1, agents=1, obs=10, pred=5, fps=5.0).batch([0]), cfg)
    ws25 = FakeWindowSet(n=1, agents=1, obs=46, pred=25, fps=25.0)
    b25 = prepare(ws25.batch([0]), cfg)
    # ws25 starts 0.0 s like ws5, so align by time: 5 fps frame 9 is t=1.8 s; 25 fps frame 45 is t=1.8 s
    assert torch.allclose(b5.x["traj"][0, 0, -1] + b5.origin[0], b25.x["traj"][0, 0, -1] + b25.origin[0], atol=1e-5)
    o5, _ = grid_indices(10, 0, 5.0, 50)
    o25, _ = grid_indices(46, 0, 25.0, 50)
    assert o5[-1] == o25[-1] and o5[-6] == o25[-26]  # 1 s before the last observation
    assert torch.allclose(b5.x["pose3d"][0, 0, -6], b25.x["pose3d"][0, 0, -26], atol=1e-5)


def test_overfit_one_small_batch() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg(k=2)
    cfg.mask.enabled = False
    model = MultiTransmotion(cfg.model, cfg.mask)
    b = prepare(FakeWindowSet(n=4, agents=2, obs=8, pred=6, fps=2.5, modalities=("traj",)).batch(range(4)), cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(300):
        loss, parts = compute_loss(model(b), b, cfg.train)
        first = first if first is not None else parts["wta"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["wta"] < 0.05 * first and parts["wta"] < 0.1


def test_pretraining_masks_are_per_sample_and_off_in_eval() -> None:
    cfg = tiny_cfg()
    model = MultiTransmotion(cfg.model, cfg.mask)
    b = prepare(FakeWindowSet(n=16, agents=2, obs=10, pred=10, fps=5.0).batch(range(16)), cfg)
    torch.manual_seed(1)
    model.train()
    valid, pose_q = model.token_validity(b)
    kept_per_sample = valid["pose3d"][:, 0].any(1).sum(1)  # joints left per scene (before modality drop)
    assert len(set(kept_per_sample.tolist())) > 2  # r_s drawn per sample
    model.eval()
    valid_e, _ = model.token_validity(b)
    for m in valid_e:
        assert torch.equal(valid_e[m], b.valid[m] & b.agent_mask.view(*b.agent_mask.shape, *[1] * (b.valid[m].dim() - 2)))


def test_cv_anchor_starts_from_constant_velocity() -> None:
    from mtm.model.baselines import ConstantVelocity

    cfg = tiny_cfg()
    cfg.model.cv_anchor = True
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    torch.nn.init.zeros_(model.traj_head.weight)
    torch.nn.init.zeros_(model.traj_head.bias)
    b = _batch(cfg)
    out = model(b)
    cv = ConstantVelocity()(b)["traj"][:, :, 0]
    for k in range(cfg.model.k_modes):  # every mode is the extrapolation until the head learns an offset
        torch.testing.assert_close(out["traj"][:, :, k], cv)


def _reference_block(blk: Block, x: torch.Tensor, key_ok: torch.Tensor, n_query: int | None = None) -> torch.Tensor:
    """The layer written out plainly: separate q, k and v projections, a softmax over the real keys only."""
    N, L, d = x.shape
    H = blk.n_heads
    h = blk.ln1(x)
    q = F.linear(h, blk.q.weight, blk.q.bias)
    k = F.linear(h, blk.kv.weight[:d], blk.kv.bias[:d])
    v = F.linear(h, blk.kv.weight[d:], blk.kv.bias[d:])
    if n_query is not None:
        q, x = q[:, :n_query], x[:, :n_query]
    heads = lambda t: t.reshape(N, -1, H, d // H).transpose(1, 2)  # noqa: E731
    att = heads(q) @ heads(k).transpose(-1, -2) / math.sqrt(d // H)  # (N, H, Lq, L)
    att = att.masked_fill(~key_ok[:, None, None, :], float("-inf")).softmax(-1)
    x = x + blk.proj((att @ heads(v)).transpose(1, 2).reshape(N, -1, d))
    return x + blk.mlp[2](torch.relu(blk.mlp[0](blk.ln2(x))))


@pytest.mark.parametrize("n_query", [None, 3])
def test_block_matches_a_plain_reference(n_query: int | None) -> None:
    torch.manual_seed(0)
    blk = Block(32, 4, 64, dropout=0.1).eval()
    x = torch.randn(5, 9, 32)
    key_ok = torch.arange(9)[None, :] < torch.tensor([9, 4, 1, 7, 9])[:, None]  # padded rows, one fully real
    with torch.no_grad():
        torch.testing.assert_close(blk(x, key_mask(key_ok), n_query), _reference_block(blk, x, key_ok, n_query))
        full = torch.ones(5, 9, dtype=torch.bool)
        assert key_mask(full) is None
        torch.testing.assert_close(blk(x, None, n_query), _reference_block(blk, x, full, n_query))
    blk.train()  # no dropout in the reference: with p = 0 training is the same function, gradients included
    blk.dropout = 0.0
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = blk(xa, key_mask(key_ok), n_query), _reference_block(blk, xb, key_ok, n_query)
    torch.testing.assert_close(ya, yb)
    g = torch.randn_like(ya)
    ya.backward(g)
    yb.backward(g)
    torch.testing.assert_close(xa.grad, xb.grad)


def test_checkpoint_keys_and_shapes_are_the_published_layout() -> None:
    """Checkpoints already written (q and kv as two linears per layer) load strictly: the fused projection is
    built from them at run time, so the layout must not change."""
    cfg = tiny_cfg()
    sd = MultiTransmotion(cfg.model, cfg.mask).state_dict()
    d, f = cfg.model.d_model, cfg.model.d_ff
    want = {"ln1.weight": (d,), "ln1.bias": (d,), "ln2.weight": (d,), "ln2.bias": (d,), "q.weight": (d, d),
            "q.bias": (d,), "kv.weight": (2 * d, d), "kv.bias": (2 * d,), "proj.weight": (d, d), "proj.bias": (d,),
            "mlp.0.weight": (f, d), "mlp.0.bias": (f,), "mlp.2.weight": (d, f), "mlp.2.bias": (d,)}
    for stack, n in (("cmt", cfg.model.cmt_layers), ("social", cfg.model.social_layers)):
        for i in range(n):
            got = {k[len(f"{stack}.{i}."):]: tuple(v.shape) for k, v in sd.items() if k.startswith(f"{stack}.{i}.")}
            assert got == want, (stack, i)
    assert {k.split(".")[0] for k in sd} == {"tokenizer", "type_emb", "time_emb", "joint_emb", "agent_emb", "cmt",
                                            "social", "ln_f", "traj_head", "score_head", "pose_head"}


def test_dropout_add_keeps_the_rate_and_the_expectation() -> None:
    torch.manual_seed(0)
    x, y = torch.full((1000, 1000), 2.0), torch.ones(1000, 1000, requires_grad=True)
    out = dropout_add(x, y, 0.1, training=True)
    kept = out > 2.0
    assert abs(kept.float().mean().item() - 0.9) < 3e-3
    torch.testing.assert_close(out[kept], torch.full_like(out[kept], 2.0 + 1 / 0.9))
    assert torch.equal(out[~kept], torch.full_like(out[~kept], 2.0))
    out.sum().backward()
    assert torch.equal(y.grad > 0, kept)  # the gradient flows through the kept elements only, scaled
    assert torch.equal(dropout_add(x, y, 0.1, training=False), x + y)
    odd = dropout_add(None, torch.ones(7, 3), 0.5, training=True)  # an odd element count
    assert odd.shape == (7, 3) and set(odd.unique().tolist()) <= {0.0, 2.0}
    torch.manual_seed(1)
    a = dropout_add(None, torch.ones(64), 0.3, training=True)
    torch.manual_seed(1)
    assert torch.equal(a, dropout_add(None, torch.ones(64), 0.3, training=True))  # seeded like the rest of torch


def test_one_model_across_frame_settings_matches_fresh_models() -> None:
    """The token layout is reused per frame setting: alternating settings gives what a fresh model gives."""
    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = MultiTransmotion(cfg.model, cfg.mask).eval()
    state = model.state_dict()
    b5 = prepare(FakeWindowSet(n=2, agents=3, obs=10, pred=20, fps=5.0, missing=0.1).batch([0, 1]), cfg)
    b25 = prepare(FakeWindowSet(n=2, agents=2, obs=25, pred=25, fps=25.0, missing=0.1).batch([0, 1]), cfg)
    with torch.no_grad():
        seen = [model(b)["traj"] for b in (b5, b25, b5, b25)]
        for b, got in zip((b5, b25, b5, b25), seen, strict=True):
            fresh = MultiTransmotion(cfg.model, cfg.mask).eval()
            fresh.load_state_dict(state)
            assert torch.equal(fresh(b)["traj"], got)
