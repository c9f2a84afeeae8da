"""Training: checkpoint round trip, init reporting, exact resume, CLI train -> eval, 2-process torchrun on CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mtm.checkpoint import load_checkpoint
from mtm.cli import main
from mtm.config import ConfigError, load_config
from mtm.data import load_batch, open_sources
from mtm.inference.loading import model_from_checkpoint
from mtm.model import MultiTransmotion
from mtm.training import train
from mtm.training.init import load_init

torch.set_num_threads(1)


def _cfg():
    cfg = load_config("tiny")
    cfg.train.batch_size = 32
    cfg.train.save_every = 0
    cfg.train.log_every = 1
    return cfg


def test_checkpoint_round_trip(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg()
    train(trajnet_out, cfg, tmp_path / "run", max_steps=3, progress=False, log=lambda *_: None)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["schema_version"].startswith("1.") and ck["config"]["model"]["d_model"] == 32
    assert ck["frame_settings"]["trajnetpp"]["obs_frames"] == 9 and ck["step"] == 3
    model, cfg2 = model_from_checkpoint(ck)
    assert cfg2.to_dict() == cfg.to_dict()
    src = open_sources(trajnet_out, "test", setting="trajnetpp")[0]
    b = load_batch(src, list(range(4)), cfg, train=False)
    model.eval()
    again, _ = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "best.pt"))
    again.eval()
    assert torch.allclose(model(b)["traj"], again(b)["traj"])  # no val improvement after step 3 -> same weights
    # --init into a different head size: mismatched keys are reported, the rest loads
    cfg3 = load_config("tiny")
    cfg3.model.k_modes = 3
    other = MultiTransmotion(cfg3.model)
    missing, unexpected = load_init(other, tmp_path / "run" / "last.pt")
    heads = {"traj_head.weight", "traj_head.bias", "score_head.weight", "score_head.bias"}
    assert set(missing) == heads and "traj_head.weight (shape)" in unexpected
    assert torch.equal(other.tokenizer.weight, model.tokenizer.weight)


def test_one_mode_head_starts_as_the_mean_of_the_pretrained_modes(trajnet_out: Path, tmp_path: Path) -> None:
    cfg6 = load_config("tiny")  # 6 modes; the constant-velocity anchor and heading frame, as the few-shot recipe has
    cfg6.model.cv_anchor = cfg6.model.heading_frame = True
    torch.manual_seed(0)
    pre = MultiTransmotion(cfg6.model).eval()
    for p in pre.traj_head.parameters():  # modes well apart, so a wrong average cannot pass by chance
        torch.nn.init.normal_(p, std=0.5)
    cfg1 = load_config("tiny")
    cfg1.model.cv_anchor = cfg1.model.heading_frame = True
    cfg1.model.k_modes = 1
    b = load_batch(open_sources(trajnet_out, "test", setting="trajnetpp")[0], list(range(6)), cfg1, train=False)
    mean = pre(b)["traj"].mean(2)  # (B, Tp, 2): the mean of the 6 predicted trajectories
    one = MultiTransmotion(cfg1.model).eval()
    missing, unexpected = load_init(one, {"model": pre.state_dict()})  # heads = "mode_mean", the default
    assert missing == ["score_head.bias", "score_head.weight"] and "traj_head.weight (shape)" not in unexpected
    assert torch.allclose(one(b)["traj"][:, :, 0], mean, atol=1e-5)
    rnd = MultiTransmotion(cfg1.model).eval()
    missing, _ = load_init(rnd, {"model": pre.state_dict()}, heads="random")
    assert "traj_head.weight" in missing and not torch.allclose(rnd(b)["traj"][:, :, 0], mean, atol=1e-3)
    # a fine-tuning says so in its log
    train(trajnet_out, _cfg(), tmp_path / "pre", max_steps=1, progress=False, log=lambda *_: None)
    cfg = _cfg()
    cfg.model.k_modes = 1
    lines: list[str] = []
    train(trajnet_out, cfg, tmp_path / "ft", init=tmp_path / "pre" / "last.pt", max_steps=1, progress=False,
          log=lines.append)
    assert any("traj_head: the mean of the checkpoint's 6 modes" in x for x in lines), lines


def test_resume_gives_the_same_weights(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg()
    cfg.mask.enabled = True  # masks are random: resume must replay them
    quiet = {"progress": False, "log": lambda *_: None}
    train(trajnet_out, cfg, tmp_path / "a", max_steps=12, **quiet)
    r = train(trajnet_out, cfg, tmp_path / "b", max_steps=12, stop_after=10, **quiet)  # killed after step 10 ...
    assert r["stopped"]
    train(trajnet_out, cfg, tmp_path / "b", max_steps=12, resume=True, **quiet)  # ... and resumed
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["step"] == b["step"] == 12
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    la = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    loss = lambda rows: [r["loss"] for r in rows if "loss" in r]  # noqa: E731
    assert loss(la) == loss(lb)
    assert any("val_score" in r for r in la)  # the run crossed an epoch: validation ran


def test_holdout_validates_on_held_out_windows_from_the_start(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg()
    cfg.train.subset, cfg.train.holdout, cfg.train.batch_size = 40, 0.25, 8
    train(trajnet_out, cfg, tmp_path / "run", max_steps=6, progress=False, log=lambda *_: None)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val_score" in r]
    assert val[0]["step"] == 0  # the starting weights are scored before the first step
    assert {r["results"][0]["samples"] for r in val} == {10}  # on the 10 held-out windows, not the val split
    assert sum(1 for r in rows if "loss" in r) == 6  # 30 training windows, batch 8: 4 steps an epoch
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["best_val"] == min(r["val_score"] for r in val)
    # a fine-tuning that only makes things worse (lr 1e4) keeps its starting weights as best.pt
    toml = tmp_path / "wild.toml"
    tiny = (resources.files("mtm") / "configs" / "tiny.toml").read_text()  # where load_config finds it
    toml.write_text(tiny.replace("lr = 1e-3", "lr = 1e-3\nsubset = 40"))  # the same model as the first run
    r = CliRunner().invoke(main, ["train", "--data", str(trajnet_out), "--config", str(toml), "--max-steps", "4",
                                  "--init", str(tmp_path / "run" / "last.pt"), "--holdout", "0.25", "--lr", "1e4",
                                  "--out", str(tmp_path / "ft"), "--no-progress"])
    assert r.exit_code == 0, r.output
    start, kept = load_checkpoint(tmp_path / "run" / "last.pt"), load_checkpoint(tmp_path / "ft" / "best.pt")
    assert kept["step"] == 0 and all(torch.equal(start["model"][k], kept["model"][k]) for k in start["model"])
    assert load_checkpoint(tmp_path / "ft" / "last.pt")["step"] == 4
    assert load_checkpoint(tmp_path / "ft" / "last.pt")["config"]["train"]["lr"] == 1e4  # --lr over the config's
    cfg.train.holdout = 0.01  # 40 x 0.01 rounds to no window
    with pytest.raises(ConfigError, match="train.holdout = 0.01 of 40 training windows leaves none to validate on"):
        train(trajnet_out, cfg, tmp_path / "run2", max_steps=1, progress=False, log=lambda *_: None)


def test_cli_train_then_eval(trajnet_out: Path, tmp_path: Path) -> None:
    run, data = tmp_path / "cli", str(trajnet_out)
    r = CliRunner().invoke(main, ["train", "--data", data, "--config", "tiny", "--max-steps", "6", "--out", str(run),
                                  "--no-progress"])
    assert r.exit_code == 0, r.output
    res = tmp_path / "e.json"
    r = CliRunner().invoke(main, ["eval", "--checkpoint", str(run / "best.pt"), "--data", data, "-o", str(res)])
    assert r.exit_code == 0, r.output
    obj = json.loads(res.read_text())
    assert obj["k"] == 6 and obj["samples"] > 0 and obj["min_ade"] <= obj["ade"] + 1e-9
    assert obj["mean_ade"] > 0 and obj["mean_fde"] > 0 and "mean_ade" in r.output  # K > 1: the mean of the modes too
    pred = tmp_path / "p.parquet"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run / "best.pt"), "--data", data, "--out", str(pred)])
    assert r.exit_code == 0, r.output
    import pyarrow.parquet as pq

    t = pq.read_table(pred)
    assert t.num_rows == obj["samples"] and {"sequence", "ego", "start_frame", "traj", "scores"} <= set(t.column_names)
    # the Trajnet++ scene records only: eval per type, predictions with their scene ids
    r = CliRunner().invoke(main, ["eval", "--checkpoint", str(run / "best.pt"), "--data", data, "--scenes",
                                  "-o", str(res)])
    assert r.exit_code == 0, r.output
    sc = json.loads(res.read_text())
    assert sc["windows"] == "scenes" and 0 < sc["samples"] < obj["samples"]
    assert sum(v["samples"] for v in sc["by_tag"].values()) == sc["samples"]
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run / "best.pt"), "--data", data, "--scenes",
                                  "--out", str(pred)])
    assert r.exit_code == 0, r.output
    t = pq.read_table(pred)
    assert t.num_rows == sc["samples"] and t.column_names.index("scene_id") == t.column_names.index("start_frame") + 1


def test_torchrun_two_processes_on_cpu(trajnet_out: Path, tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "mtm.cli",
           "train", "--data", str(trajnet_out), "--config", "tiny", "--max-steps", "3", "--out", str(run),
           "--no-progress"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-3000:]
    ck = load_checkpoint(run / "last.pt")
    assert ck["world_size"] == 2 and ck["step"] == 3
