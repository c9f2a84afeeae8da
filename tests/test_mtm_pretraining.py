"""The shipped pre-training (mtm/experiments/pretraining.py): pieces that continue bit for bit on another machine, the
zero-shot choice, shipped weights loaded by name; and the weights that ship with this package."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import mtm
import mtm.shipped
from mtm.checkpoint import load_checkpoint
from mtm.cli import main
from mtm.config import ConfigError
from mtm.experiments.pretraining import Pretraining, load_pretraining, run_piece, ship
from mtm.training import train

TINY = """
[model]
d_model = 16
n_heads = 2
d_ff = 32
cmt_layers = 1
social_layers = 1
k_modes = 3
[mask]
enabled = true
[train]
datasets = ["trajnetpp"]
batch_size = 16
epochs = 50
max_steps = 3
log_every = 1
save_every = 0
"""


@pytest.fixture
def recipe(tmp_path: Path) -> Pretraining:
    (tmp_path / "tiny-pre.toml").write_text(TINY)
    return Pretraining(config=str(tmp_path / "tiny-pre.toml"), weights="pretrained", piece_minutes=1e-9)


def test_pieces_continue_bit_for_bit_on_another_machine(trajnet_out: Path, tmp_path: Path, recipe) -> None:
    from mtm.config import load_config

    quiet = {"progress": False, "log": lambda *_: None}
    train(trajnet_out, load_config(recipe.config), tmp_path / "whole", **quiet)  # the uninterrupted run
    first = tmp_path / "machine-1" / "state"
    rec = run_piece(trajnet_out, first, recipe=recipe, **quiet)
    assert (rec["piece"], rec["start_step"], rec["end_step"], rec["total_steps"], rec["done"]) == (1, 0, 1, 3, False)
    state = tmp_path / "machine-2" / "state"  # the committed state, checked out elsewhere
    shutil.copytree(first, state)
    while not rec["done"]:
        rec = run_piece(trajnet_out, state, recipe=recipe, **quiet)
    assert rec["end_step"] == 3 and rec["piece"] >= 3
    whole, pieces = load_checkpoint(tmp_path / "whole" / "last.pt"), load_checkpoint(state / "last.pt")
    for k in whole["model"]:
        assert torch.equal(whole["model"][k], pieces["model"][k]), k
    assert (state / ".gitignore").read_text().split() == ["best.pt", "*.tmp"]
    log = (state / "metrics.jsonl").read_text()
    assert '"summary"' in log and str(tmp_path) not in log  # committed as it is: no machine's paths
    records = [json.loads(x) for x in (state / "pieces.jsonl").read_text().splitlines()]
    assert [r["end_step"] for r in records] == sorted(r["end_step"] for r in records)


def test_a_piece_on_other_data_is_refused(trajnet_out: Path, jta_out: Path, tmp_path: Path, recipe) -> None:
    state = tmp_path / "state"
    run_piece(trajnet_out, state, recipe=recipe, progress=False, log=lambda *_: None)
    other = tmp_path / "other"
    shutil.copytree(trajnet_out, other)
    (other / "windows" / "trajnetpp" / "test" / "trajnetpp.parquet").unlink()
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["shards"] = [s for s in manifest["shards"] if "windows/trajnetpp/test/" not in s["path"]]
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ConfigError, match="made on other data"):
        run_piece(other, state, recipe=recipe, progress=False, log=lambda *_: None, verify=False)


def test_zero_shot_choice_ships_weights_that_load_by_name(trajnet_out: Path, tmp_path: Path, recipe,
                                                         monkeypatch) -> None:
    state = tmp_path / "state"
    rec = run_piece(trajnet_out, state, recipe=recipe, val=[trajnet_out], progress=False, log=lambda *_: None)
    zs = rec["zero_shot"][trajnet_out.name]
    assert zs["samples"] > 0 and zs["cv_ade"] > 0 and rec["zero_shot_ratio"] == round(zs["ade"] / zs["cv_ade"], 5)
    assert rec["chosen"] and (state / "chosen.pt").is_file()
    weights = tmp_path / "weights"
    dest = ship(state, recipe, folder=weights)
    shipped = load_checkpoint(dest)
    assert "optimizer" not in shipped and "rng" not in shipped and shipped["step"] == 1
    card = (weights / "pretrained.md").read_text()
    assert "## Sources and their terms" in card and f"`{rec['data']}`" in card and "| 1 (shipped) | 1 |" in card
    monkeypatch.setattr(mtm.shipped, "weights_folder", lambda: weights)
    p = mtm.load("pretrained").predict(np.random.default_rng(0).normal(size=(3, 9, 2)).cumsum(1))
    assert p.modes.shape == (3, 12, 2) and np.isfinite(p.modes).all()
    r = CliRunner().invoke(main, ["list-weights", "--json"])
    assert r.exit_code == 0 and [w["name"] for w in json.loads(r.output)["weights"]] == ["pretrained"]
    r = CliRunner().invoke(main, ["eval", "--checkpoint", "pretrained", "--data", str(trajnet_out), "--split", "test",
                                  "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["eval", "--checkpoint", "nothing-by-that-name", "--data", str(trajnet_out)])
    assert r.exit_code == 2 and "shipped: pretrained" in r.output and r.output.count("\n") == 1


def test_the_shipped_recipe_checks_its_config() -> None:
    rec = load_pretraining()
    assert rec.weights == "pretrained" and rec.piece_minutes > 0
    assert {s.dataset for s in rec.source} == set(mtm.config.load_config(rec.config).train.datasets)


def test_pretraining_arm_configs_change_only_their_keys(tmp_path: Path) -> None:
    """scripts/pretrain_size.py's arms: the shipped config with the arm's keys replaced where it sets them and
    added to their table where it does not, and nothing else changed."""
    import importlib.util

    from mtm.config import load_config

    script = Path(__file__).parents[1] / "scripts" / "pretrain_size.py"
    spec = importlib.util.spec_from_file_location("pretrain_size", script)
    arms = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(arms)
    base = load_config("pretrain").to_dict()
    for arm, changes in arms.ARMS.items():
        for seed in (0, 1):
            path = arms.arm_config(tmp_path, "pretrain", arm, seed)
            assert path.name == (f"{arm}-s1.toml" if seed else f"{arm}.toml")
            got = load_config(str(path)).to_dict()
            want = json.loads(json.dumps(base))
            for key, value in {**changes, **({"train.seed": 1} if seed else {})}.items():
                table, name = key.split(".")
                want[table][name] = value
            assert got == want, arm
    crowds = load_config(str(tmp_path / "crowds.toml")).train
    assert crowds.datasets[-1] == "trajnetpp" and len(crowds.weights) == len(crowds.datasets)
    assert (crowds.max_steps, crowds.lr_drop_fraction) == (731, 1.0)
