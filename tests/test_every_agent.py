"""Issue 29: every agent of a scene from one pass (``model(b, every_agent=True)``, ``mtm predict / eval
--every-agent``, ``mtm.load(...).predict(..., every_agent=True)``), trained by ``train.every_agent_loss``; asked
for, never the default."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from mtm.config import ConfigError, load_config
from mtm.data import prepare
from mtm.model import MultiTransmotion
from mtm.synthetic import FakeWindowSet

from .conftest import train_tiny


def _paper_batch(n: int = 3):
    cfg = load_config("tiny")
    cfg.model.neighbour_queries, cfg.train.neighbours = True, 5
    ws = FakeWindowSet(n=n, agents=6, obs=8, pred=12, fps=2.5, modalities=("traj",))
    cfg.model.modalities, cfg.model.predict_pose = ["traj"], False
    return cfg, prepare(ws.batch(range(n)), cfg)


def test_every_agent_pass_gives_each_agent_and_the_ego_as_the_ego_only_pass():
    torch.manual_seed(0)
    cfg, b = _paper_batch()
    model = MultiTransmotion(cfg.model).eval()
    with torch.no_grad():
        ego, every = model(b), model(b, every_agent=True)
    B, A = b.agent_mask.shape
    K, Tp = cfg.model.k_modes, b.pred_frames
    assert every["agents_traj"].shape == (B, A, Tp, K, 2) and every["agents_scores"].shape == (B, A, K)
    assert torch.equal(every["agents_valid"], b.agent_mask)
    assert torch.isfinite(every["agents_traj"]).all() and torch.isfinite(every["agents_scores"]).all()
    for k in ("traj", "scores"):  # the ego's prediction is the ego-only pass's
        torch.testing.assert_close(every[k], ego[k], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(every[f"agents_{k}"][:, 0], ego[k], atol=1e-5, rtol=1e-5)
    # a neighbour's modes are its own: anchored on its constant velocity, not the ego's
    assert not torch.allclose(every["agents_traj"][:, 1], every["agents_traj"][:, 0])


def test_every_agent_loss_trains_the_neighbours_queries():
    """With ``train.every_agent_loss`` the batch carries every agent's future and the loss counts each
    neighbour's best mode: the gradient reaches the trajectory head through a neighbour's prediction."""
    from mtm.model.losses import agents_loss, compute_loss

    torch.manual_seed(0)
    cfg, b = _paper_batch()
    assert b.y_agents is None  # not carried unless trained on
    cfg.train.every_agent_loss = 0.5
    cfg.validate()
    ws = FakeWindowSet(n=3, agents=6, obs=8, pred=12, fps=2.5, modalities=("traj",))
    b = prepare(ws.batch(range(3)), cfg)
    B, A = b.agent_mask.shape
    assert b.y_agents.shape == (B, A, b.pred_frames, 2) and b.y_agents_valid.shape == (B, A, b.pred_frames)
    torch.testing.assert_close(b.y_agents[:, 0], b.y_traj)  # the ego's row is the ego's future
    assert not b.y_agents_valid[~b.agent_mask].any()
    model = MultiTransmotion(cfg.model)
    out = model(b, every_agent=True)
    loss, parts = compute_loss(out, b, cfg.train)
    wta, ce = agents_loss(out, b)
    assert parts["wta_agents"] == pytest.approx(float(wta.detach()))
    assert parts["ce_agents"] == pytest.approx(float(ce.detach()))
    assert float(wta.detach()) > 0
    ego_only, _ = compute_loss(model(b), b, cfg.train)
    assert float(loss.detach()) == pytest.approx(float(ego_only.detach()) + 0.5 * (float(wta.detach()) + cfg.train.w_score * float(ce.detach())),
                                        rel=1e-5)
    model.zero_grad()
    wta.backward()
    assert model.traj_head.weight.grad.abs().sum() > 0


def test_every_agent_loss_needs_every_agents_queries():
    cfg = load_config("tiny")
    cfg.train.every_agent_loss = 1.0
    with pytest.raises(ConfigError, match="neighbour_queries"):
        cfg.validate()
    cfg.train.every_agent_loss = -1.0
    cfg.model.neighbour_queries = True
    with pytest.raises(ConfigError, match="every_agent_loss must be >= 0"):
        cfg.validate()


def test_every_agent_needs_every_agents_queries():
    cfg, b = _paper_batch(1)
    cfg.model.neighbour_queries = False
    with pytest.raises(ValueError, match="neighbour_queries"):
        MultiTransmotion(cfg.model)(b, every_agent=True)


@pytest.fixture(scope="module")
def paper_model(trajnet_out: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return trajnet_out, train_tiny(trajnet_out, tmp_path_factory.mktemp("every") / "run", "trajnetpp",
                                   neighbour_queries=True)


def test_predict_every_agent_gives_the_same_windows_and_the_bases_ego_only_numbers(paper_model, tmp_path):
    from mtm.inference.predict import predict

    out, ck = paper_model
    n_ego = predict(ck, out, tmp_path / "ego.parquet", every_agent=False)
    n_all = predict(ck, out, tmp_path / "all.parquet", every_agent=True)
    a, e = (pq.read_table(tmp_path / f).to_pandas() for f in ("all.parquet", "ego.parquet"))
    assert n_all == n_ego == len(a) == len(e)
    keys = ["sequence", "ego", "start_frame"]
    assert a[keys].values.tolist() == e[keys].values.tolist()
    traj_a, traj_e = np.stack(a["traj"].to_numpy()), np.stack(e["traj"].to_numpy())
    assert np.isfinite(traj_a).all()
    same = np.isclose(traj_a, traj_e, atol=1e-4).all(1)
    assert same.any() and not same.all()  # each scene's first window is its pass; the others come from it


def _mtm(*args: object):
    from click.testing import CliRunner

    from mtm.cli import main

    return CliRunner().invoke(main, [str(a) for a in args])


def test_eval_cli_every_agent_flag(paper_model):
    out, ck = paper_model
    res = {}
    for flag in ("--every-agent", "--ego-only"):
        r = _mtm("eval", "--checkpoint", ck, "--data", out, "--split", "test", flag, "--json")
        assert r.exit_code == 0, r.output
        res[flag] = json.loads(r.stdout)["results"][0]
    every, ego = res["--every-agent"], res["--ego-only"]
    assert every["every_agent"] is True and every["passes"] < every["samples"] == ego["samples"]
    assert "every_agent" not in ego and np.isfinite(every["min_ade"])


def test_eval_every_agent_refused_for_an_ego_only_model(trajnet_model, tmp_path):
    out, ck = trajnet_model
    r = _mtm("eval", "--checkpoint", ck, "--data", out, "--split", "test", "--every-agent")
    assert r.exit_code != 0 and "neighbour_queries" in r.output
    r = _mtm("predict", "--checkpoint", ck, "--data", out, "--every-agent", "-o", tmp_path / "p.parquet")
    assert r.exit_code != 0 and "neighbour_queries" in r.output


def test_api_every_agent_on_plain_arrays(paper_model):
    import mtm

    _, ck = paper_model
    p = mtm.load(ck)
    fs = next(iter(p.frame_settings.values()))
    To = int(fs["obs_frames"])
    t = np.arange(To, dtype=np.float32)[None, :, None] * 0.4
    observed = np.concatenate([t * [1, 0], t * [0, 1] + [1, 0], t * [-1, 0] + [0, 2]], 0).astype(np.float32)
    ego, every = p.predict(observed), p.predict(observed, every_agent=True)
    assert every.modes.shape == (3, *ego.modes.shape) and every.scores.shape == (3, *ego.scores.shape)
    assert every.agents is not None and every.agents[0] == 0 and sorted(every.agents) == [0, 1, 2]
    np.testing.assert_allclose(every.modes[0], ego.modes, atol=1e-4)
    np.testing.assert_allclose(every.scores[0], ego.scores, atol=1e-5)


def test_every_agent_mode_is_asked_for_even_on_nba(tmp_path):
    """Ego only unless asked, on NBA too: one ego-only pass per window predicts better (results/every-agent-nba)."""
    from mtm.data import open_data, open_sources
    from mtm.evaluation.evaluate import evaluate_source
    from mtm.inference.predict import use_every_agent
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    cfg = load_config("tiny")
    cfg.model.neighbour_queries = True
    model = MultiTransmotion(cfg.model)
    assert use_every_agent(model, True) and not use_every_agent(model, None) and not use_every_agent(model, False)
    cfg.model.neighbour_queries = False
    with pytest.raises(ConfigError, match="every agent's queries"):
        use_every_agent(MultiTransmotion(cfg.model), True)
    get_converter("nba").synthesize(tmp_path / "raw", seed=0, size=1)
    convert_dataset("nba", tmp_path / "raw", tmp_path / "out")
    src = open_sources(open_data(tmp_path / "out", False), "test", ["nba"], "")[0]
    cfg = load_config("tiny")
    cfg.model.neighbour_queries, cfg.train.neighbours, cfg.train.every_agent_loss = True, 10, 1.0
    model = MultiTransmotion(cfg.model)
    assert evaluate_source(model, src, cfg, every_agent=None, max_batches=1, batch_size=20).get("every_agent") is None
    r = evaluate_source(model, src, cfg, every_agent=True, max_batches=1, batch_size=20)
    assert r["every_agent"] is True and r["passes"] < r["samples"]


def test_training_with_every_agent_loss_logs_the_neighbours_loss(trajnet_out: Path, tmp_path: Path):
    """``mtm train`` with ``train.every_agent_loss``: the steps run the every-agent pass, the log has the
    neighbours' losses, and the checkpoint's config keeps the weight."""
    from mtm.checkpoint import load_checkpoint
    from mtm.training import train

    cfg = load_config("tiny")
    cfg.train.save_every, cfg.train.batch_size, cfg.train.setting = 0, 8, "trajnetpp"
    cfg.model.neighbour_queries, cfg.train.every_agent_loss = True, 1.0
    train(trajnet_out, cfg, tmp_path / "run", max_steps=2, progress=False, log=lambda *_: None)
    steps = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in steps if "wta_agents" in r]
    assert logged and all(np.isfinite(r["wta_agents"]) and r["wta_agents"] > 0 for r in logged)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["config"]["train"]["every_agent_loss"] == 1.0
