"""Weight averaging (train.ema_decay) and ensembles (train.members): checkpoints, exact resume, the mean
prediction, member processes and their errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mtm.checkpoint import load_checkpoint
from mtm.config import ConfigError, load_config
from mtm.data import load_batch, open_sources
from mtm.inference.loading import model_from_checkpoint
from mtm.inference.wrappers import Ensemble
from mtm.model import MultiTransmotion
from mtm.training import train

torch.set_num_threads(1)
QUIET = {"progress": False, "log": lambda *_: None}


def _cfg(**train_fields: object):
    cfg = load_config("tiny")
    cfg.model.k_modes = 1
    cfg.train.batch_size, cfg.train.save_every, cfg.train.log_every = 32, 0, 1
    for k, v in train_fields.items():
        setattr(cfg.train, k, v)
    return cfg


def _batch(data: Path, cfg):
    return load_batch(open_sources(data, "test", setting="trajnetpp")[0], list(range(6)), cfg, train=False)


def test_ema_checkpoint_and_exact_resume(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg(ema_decay=0.9)
    train(trajnet_out, cfg, tmp_path / "a", max_steps=12, **QUIET)
    assert train(trajnet_out, cfg, tmp_path / "b", max_steps=12, stop_after=7, **QUIET)["stopped"]
    train(trajnet_out, cfg, tmp_path / "b", max_steps=12, resume=True, **QUIET)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    for key in ("model", "train_model"):  # the average and the trained weights both resume exactly
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), (key, k)
    differs = [k for k in a["model"] if a["model"][k].is_floating_point()
               and not torch.allclose(a["model"][k], a["train_model"][k])]
    assert differs, "the average should lag the trained weights"
    # what eval loads is the average: ema_decay ~ 0 makes it the trained weights themselves
    train(trajnet_out, _cfg(ema_decay=1e-9), tmp_path / "c", max_steps=4, **QUIET)
    c = load_checkpoint(tmp_path / "c" / "last.pt")
    assert all(torch.allclose(c["model"][k], c["train_model"][k], atol=1e-6) for k in c["model"])


def test_ema_resume_needs_the_trained_weights(trajnet_out: Path, tmp_path: Path) -> None:
    train(trajnet_out, _cfg(), tmp_path / "plain", max_steps=3, **QUIET)  # no ema: no train_model in last.pt
    ck = load_checkpoint(tmp_path / "plain" / "last.pt")
    ck["config"]["train"]["ema_decay"] = 0.9
    from mtm.checkpoint import save_atomic

    save_atomic(ck, tmp_path / "plain" / "last.pt")
    with pytest.raises(ConfigError, match="no train_model"):
        train(trajnet_out, _cfg(ema_decay=0.9), tmp_path / "plain", max_steps=6, resume=True, **QUIET)


def test_ensemble_predicts_the_mean(trajnet_out: Path) -> None:
    cfg = _cfg()
    torch.manual_seed(0)
    members = [MultiTransmotion(cfg.model, cfg.mask).eval() for _ in range(3)]
    b = _batch(trajnet_out, cfg)
    outs = [m(b) for m in members]
    got = Ensemble(members)(b)
    assert torch.allclose(got["traj"], sum(o["traj"] for o in outs) / 3, atol=1e-6)
    assert not torch.allclose(outs[0]["traj"], outs[1]["traj"])  # the members do differ


def test_members_train_side_by_side_and_load_as_one(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg(members=2, seed=3)
    summary = train(trajnet_out, cfg, tmp_path / "ens", max_steps=4, **QUIET)
    assert [m["step"] for m in summary["members"]] == [4, 4]
    ck = load_checkpoint(tmp_path / "ens" / "last.pt")
    assert ck["member_steps"] == [4, 4] and ck["config"]["train"]["members"] == 2
    model, cfg2 = model_from_checkpoint(ck)
    assert isinstance(model, Ensemble) and len(model.members) == 2
    parts = [model_from_checkpoint(load_checkpoint(tmp_path / "ens" / f"member-{i}" / "last.pt"))[0].eval()
             for i in range(2)]
    seeds = [load_checkpoint(tmp_path / "ens" / f"member-{i}" / "last.pt")["config"]["train"]["seed"] for i in range(2)]
    assert seeds == [6, 7]  # seed x members + i: ensembles of other seeds share no member
    b = _batch(trajnet_out, cfg2)
    model.eval()
    one, two = parts[0](b)["traj"], parts[1](b)["traj"]
    assert not torch.allclose(one, two)
    assert torch.allclose(model(b)["traj"], (one + two) / 2, atol=1e-6)
    # a member is exactly the single run of its seed
    single = _cfg(seed=7)
    train(trajnet_out, single, tmp_path / "single", max_steps=4, **QUIET)
    s = load_checkpoint(tmp_path / "single" / "last.pt")["model"]
    m1 = load_checkpoint(tmp_path / "ens" / "member-1" / "last.pt")["model"]
    assert all(torch.equal(s[k], m1[k]) for k in s)
    # the summary line is what the experiment runner reads for minutes and steps
    last = json.loads((tmp_path / "ens" / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["summary"]["step"] == 4


def test_a_killed_ensemble_resumes_member_by_member(trajnet_out: Path, tmp_path: Path) -> None:
    cfg = _cfg(members=2)
    train(trajnet_out, cfg, tmp_path / "a", max_steps=6, **QUIET)
    assert train(trajnet_out, cfg, tmp_path / "b", max_steps=6, stop_after=3, **QUIET)["stopped"]
    assert not (tmp_path / "b" / "last.pt").exists()  # the ensemble checkpoint waits for the members
    train(trajnet_out, cfg, tmp_path / "b", max_steps=6, resume=True, **QUIET)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_members_need_one_mode() -> None:
    cfg = load_config("tiny")  # k_modes 6
    cfg.train.members = 2
    with pytest.raises(ConfigError, match="k_modes = 1"):
        cfg.validate()


def test_a_member_error_is_one_line(trajnet_out: Path, tmp_path: Path) -> None:
    """A resume checkpoint that does not fit fails inside the members: the parent prints one line naming the
    member, exits non-zero, no traceback."""
    cfg_file = tmp_path / "ens.toml"
    cfg_file.write_text('[model]\nd_model = 32\nn_heads = 2\nd_ff = 64\ncmt_layers = 1\nsocial_layers = 1\n'
                        'k_modes = 1\n[train]\nmembers = 2\nbatch_size = 16\n')
    for i in range(2):
        folder = tmp_path / "run" / f"member-{i}"
        folder.mkdir(parents=True)
        (folder / "last.pt").write_bytes(b"not a checkpoint")
    proc = subprocess.run([sys.executable, "-m", "mtm.cli", "train", "--data", str(trajnet_out), "--config",
                           str(cfg_file), "--out", str(tmp_path / "run"), "--max-steps", "2", "--resume",
                           "--no-progress"], capture_output=True, text=True)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: member ") and "last.pt" in lines[0], proc.stderr


def test_cli_ensemble_combines_runs(trajnet_out: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mtm.cli import main

    for seed in (0, 1):
        train(trajnet_out, _cfg(seed=seed), tmp_path / f"s{seed}", max_steps=2, **QUIET)
    runs = [str(tmp_path / f"s{seed}" / "last.pt") for seed in (0, 1)]
    r = CliRunner().invoke(main, ["ensemble", *runs, "-o", str(tmp_path / "ens.pt")])
    assert r.exit_code == 0, r.output
    model, cfg = model_from_checkpoint(load_checkpoint(tmp_path / "ens.pt"))
    assert isinstance(model, Ensemble) and cfg.train.members == 2
    import numpy as np

    import mtm

    walk = np.stack([np.arange(9) * 0.4, np.zeros(9)], -1)[None]  # one agent, 9 observed frames
    p = mtm.load(tmp_path / "ens.pt").predict(walk)  # the Python API takes an ensemble as any checkpoint
    one = [mtm.load(r).predict(walk).best for r in runs]
    assert np.allclose(p.best, (one[0] + one[1]) / 2, atol=1e-5)
    # an ensemble and a third run make three members, in order
    r = CliRunner().invoke(main, ["ensemble", str(tmp_path / "ens.pt"), runs[0], "-o", str(tmp_path / "ens3.pt"),
                                  "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["member_steps"] == [2, 2, 2], r.output
    three = load_checkpoint(tmp_path / "ens3.pt")
    assert three["member_steps"] == [2, 2, 2]
    s0 = load_checkpoint(runs[0])["model"]
    assert all(torch.equal(three["model"][f"members.2.{k}"], v) for k, v in s0.items())
    # another model is refused in one line
    other = _cfg()
    other.model.d_model = 16
    train(trajnet_out, other, tmp_path / "other", max_steps=1, **QUIET)
    r = CliRunner().invoke(main, ["ensemble", runs[0], str(tmp_path / "other" / "last.pt"), "-o",
                                  str(tmp_path / "bad.pt")])
    assert r.exit_code == 2 and "model config differs" in r.output and not (tmp_path / "bad.pt").exists()


# ------------------------------------------------------------------------------------ test-time mirroring
def _mirror_cfg(heading: bool):
    from mtm.config import Config

    cfg = Config()
    cfg.model.modalities, cfg.model.heading_frame, cfg.model.k_modes = ["traj", "pose3d"], heading, 1
    cfg.train.pose_mode = "root_relative"  # the last observed pose is not 0, so a joint swap shows
    return cfg


@pytest.mark.parametrize("heading", [True, False])
def test_mirror_batch_is_the_prepared_mirror_image(heading: bool) -> None:
    import dataclasses

    import numpy as np

    from mtm.data import mirror_batch, mirror_windows, prepare
    from mtm.synthetic import FakeWindowSet

    cfg = _mirror_cfg(heading)
    wb = FakeWindowSet(n=6, agents=3).batch(range(6))
    raw = {m: np.asarray(v, np.float32) for m, v in wb.data.items()}
    mirror_windows(raw, np.ones(6, bool))
    want = prepare(dataclasses.replace(wb, data=raw), cfg)  # mirrored in the world, then prepared
    got = mirror_batch(prepare(wb, cfg), heading)
    assert set(got.x) == set(want.x) == {"traj", "pose3d"}
    for m in want.x:
        assert torch.allclose(got.x[m], want.x[m], atol=1e-5), m
        assert torch.equal(got.valid[m], want.valid[m]), m
    assert not torch.allclose(got.x["pose3d"], prepare(wb, cfg).x["pose3d"], atol=1e-3)


@pytest.mark.parametrize("heading", [True, False])
def test_mirror_average_of_a_mirror_symmetric_predictor_is_itself(heading: bool) -> None:
    """Constant velocity and zero velocity predict the mirror image of a mirrored scene, so averaging changes
    nothing: a wrong axis or a missing joint swap on either side of the model would."""
    from mtm.data import prepare
    from mtm.inference.wrappers import MirrorAverage
    from mtm.model.baselines import ConstantVelocity
    from mtm.synthetic import FakeWindowSet

    cfg = _mirror_cfg(heading)
    b = prepare(FakeWindowSet(n=6, agents=3, obs=10, pred=20, fps=5.0).batch(range(6)), cfg)
    cv = ConstantVelocity()
    plain, averaged = cv(b), MirrorAverage(cv, heading)(b)
    assert plain["pose"].abs().max() > 0.05 and plain["traj"].abs().max() > 0.05
    for k in ("traj", "pose"):
        assert torch.allclose(averaged[k], plain[k], atol=1e-5), k
    assert torch.equal(averaged["pose_valid"], plain["pose_valid"])


def test_test_mirror_from_config_and_cli(trajnet_out: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mtm.cli import main
    from mtm.inference.wrappers import MirrorAverage

    cfg = _cfg()
    cfg.model.modalities = ["traj", "pose3d"]  # (the mirror has no rule for boxes)
    train(trajnet_out, cfg, tmp_path / "a", max_steps=2, **QUIET)
    ck = load_checkpoint(tmp_path / "a" / "last.pt")
    assert not isinstance(model_from_checkpoint(ck)[0], MirrorAverage)
    model, cfg = model_from_checkpoint(ck, test_mirror=True)
    assert isinstance(model, MirrorAverage) and cfg.model.test_mirror
    b = _batch(trajnet_out, cfg)
    plain = model.model(b)["traj"]
    assert not torch.allclose(model(b)["traj"], plain, atol=1e-4)  # an untrained model is not mirror-symmetric
    args = ["eval", "--checkpoint", str(tmp_path / "a" / "last.pt"), "--data", str(trajnet_out), "--json"]
    on, off = (CliRunner().invoke(main, args + flag) for flag in (["--test-mirror"], []))
    assert on.exit_code == 0 == off.exit_code, on.output + off.output
    on, off = json.loads(on.stdout), json.loads(off.stdout)
    assert on["test_mirror"] is True and "test_mirror" not in off and on["ade"] != off["ade"]
    bad = CliRunner().invoke(main, ["eval", "--model", "cv", "--data", str(trajnet_out), "--test-mirror"])
    assert bad.exit_code != 0 and "--test-mirror is for --model mtm" in bad.output
    wide = _cfg()
    wide.model.modalities, wide.model.k_modes, wide.model.test_mirror = ["traj"], 3, True
    with pytest.raises(ConfigError, match="test_mirror .*k_modes = 1"):
        wide.validate()
