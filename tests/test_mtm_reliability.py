"""mtm reliability: checkpoints that run no code and carry a checksum, config types checked up front, one-line errors
for user errors (and a traceback plus a report request for bugs), verified reads, and tests that catch real bugs
(the pose loss mask, neighbours chosen from the observed frames in ``prepare``)."""

from __future__ import annotations

import ast
import builtins
import errno
import io
import pickle
import random
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import mtm.outputs as outmod
from mtm.checkpoint import (
    FOOTER_LEN,
    checkpoint_bytes,
    load_checkpoint,
    rng_state,
    save_atomic,
    set_rng_state,
)
from mtm.cli import BUG_LINE, main
from mtm.config import Config, ConfigError, TrainConfig, load_config
from mtm.data import prepare
from mtm.model import MultiTransmotion
from mtm.model.losses import compute_loss
from unihumotion.errors import UnihumotionError
from unihumotion.reader import WindowBatch
from unihumotion.schema import get_schema

from .conftest import one_error_line

torch.set_num_threads(1)
MTM = Path(__file__).resolve().parents[1] / "mtm"


def _invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def _tiny() -> Config:
    cfg = load_config("tiny")
    cfg.train.batch_size, cfg.train.save_every, cfg.train.log_every = 32, 0, 1
    return cfg


def _ck(cfg: Config, model: MultiTransmotion | None = None, **extra: object) -> dict:
    model = model or MultiTransmotion(cfg.model)
    return {"model": model.state_dict(), "config": cfg.to_dict(), "schema_version": get_schema().version, **extra}


# ------------------------------------------------------------------------------------------ payload checkpoints
class _Payload:
    """Unpickling this runs code: it writes the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return builtins.exec, (f"open({self.marker!r}, 'w').write('pwned')",)


def _payload_files(tmp: Path, marker: Path) -> dict[str, bytes]:
    evil = {"model": {}, "config": {}, "optimizer": _Payload(marker)}
    buf = io.BytesIO()
    torch.save(evil, buf)
    files = {"raw pickle": pickle.dumps(evil), "torch.save": buf.getvalue(),
             "torch.save + valid footer": checkpoint_bytes(evil)}
    # the payload is real: loading it the unsafe way writes the marker (so the tests below can fail)
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    assert marker.exists()
    marker.unlink()
    return files


@pytest.mark.parametrize("command", ["eval --checkpoint", "train --init", "train --resume"])
def test_payload_checkpoints_are_refused_and_run_nothing(tmp_path: Path, command: str) -> None:
    marker = tmp_path / "marker"
    data = tmp_path / "data"  # never read: the checkpoint is refused first
    data.mkdir()
    for kind, blob in _payload_files(tmp_path, marker).items():
        run = tmp_path / kind.replace(" ", "_").replace("+", "")
        run.mkdir()
        path = run / ("last.pt" if command == "train --resume" else "evil.pt")
        path.write_bytes(blob)
        args = {"eval --checkpoint": ["eval", "--checkpoint", path, "--data", data],
                "train --init": ["train", "--data", data, "--config", "tiny", "--init", path, "--out", run / "r"],
                "train --resume": ["train", "--data", data, "--config", "tiny", "--resume", "--out", run]}[command]
        line = one_error_line(_invoke(*args))
        assert str(path) in line, (kind, line)
        assert ("refused" in line) if "footer" in kind else ("no mtm checksum footer" in line), (kind, line)
        assert not marker.exists(), kind


def test_every_torch_load_in_mtm_is_weights_only() -> None:
    calls = [(p.name, node) for p in MTM.rglob("*.py") for node in ast.walk(ast.parse(p.read_text()))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load"
             and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"]
    assert calls, "mtm loads checkpoints somewhere"
    for name, call in calls:
        kw = {k.arg: k.value for k in call.keywords}
        assert isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True, \
            f"{name}:{call.lineno}"


# ------------------------------------------------------------------------------------------ checksums, old files
def test_flipped_byte_truncation_and_old_checkpoints_are_refused(tmp_path: Path) -> None:
    cfg = _tiny()
    good = tmp_path / "good.pt"
    save_atomic(_ck(cfg), good)
    assert load_checkpoint(good)["config"] == cfg.to_dict()
    data = good.read_bytes()
    for i in (10, len(data) // 2, len(data) - FOOTER_LEN - 1, len(data) - 5):  # body bytes and a footer byte
        bad = tmp_path / f"flip{i}.pt"
        bad.write_bytes(data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:])
        with pytest.raises(ConfigError, match="checksum mismatch|no mtm checksum footer") as e:
            load_checkpoint(bad)
        assert str(bad) in str(e.value) and "\n" not in str(e.value)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(ConfigError, match="no mtm checksum footer"):
        load_checkpoint(cut)
    old = tmp_path / "old.pt"  # the format before checksums: a bare torch.save, refused with a hint to retrain
    torch.save(_ck(cfg), old)
    with pytest.raises(ConfigError, match="retrain"):
        load_checkpoint(old)
    r = _invoke("eval", "--checkpoint", tmp_path / f"flip{len(data) // 2}.pt", "--data", tmp_path)
    assert "checksum mismatch" in one_error_line(r)


def test_a_checkpoint_from_before_a_default_changed_loads_as_it_was_trained(tmp_path: Path) -> None:
    """neighbour_queries became false by default; a checkpoint whose config predates the field had every agent's
    queries, and loads with them (one whose config names the field keeps its value)."""
    from mtm.checkpoint import OLD_DEFAULTS
    from mtm.inference.loading import model_from_checkpoint

    assert Config().model.neighbour_queries is False and OLD_DEFAULTS[("model", "neighbour_queries")] is True
    cfg = _tiny()
    old = _ck(cfg)
    del old["config"]["model"]["neighbour_queries"]
    save_atomic(old, tmp_path / "old.pt")
    assert model_from_checkpoint(load_checkpoint(tmp_path / "old.pt"))[1].model.neighbour_queries is True
    save_atomic(_ck(cfg), tmp_path / "new.pt")
    assert model_from_checkpoint(load_checkpoint(tmp_path / "new.pt"))[1].model.neighbour_queries is False


def test_a_removed_option_loads_at_its_kept_value_and_is_refused_at_another(tmp_path: Path) -> None:
    """Checkpoints store every field their version had: a field removed since (mtm.config.REMOVED) is dropped when
    it holds the value the code now always does, or where it did not act; any other value is one line naming the
    field, the result that retired it and what to retrain with."""
    from mtm.config import REMOVED
    from mtm.inference.loading import model_from_checkpoint

    shipped = load_checkpoint("pretrained")  # written before issue 29: it names both removed fields
    assert {name for table, name in REMOVED} <= set(shipped["config"]["model"])
    cfg = _tiny()
    old = _ck(cfg)
    for (table, name), removed in REMOVED.items():
        old["config"][table][name] = removed.kept
    save_atomic(old, tmp_path / "kept.pt")
    assert model_from_checkpoint(load_checkpoint(tmp_path / "kept.pt"))[1].to_dict() == cfg.to_dict()
    old["config"]["model"]["pose_history_rates"] = False  # where it did not act (no history knots): taken too
    assert Config.from_dict(old["config"]).to_dict() == cfg.to_dict()
    old["config"]["model"]["anchor_time_scale"] = True
    save_atomic(old, tmp_path / "scaled.pt")
    with pytest.raises(ConfigError) as e:
        model_from_checkpoint(load_checkpoint(tmp_path / "scaled.pt"), tmp_path / "scaled.pt")
    line = str(e.value)
    assert "\n" not in line and line.startswith(f"{tmp_path / 'scaled.pt'} config: model.anchor_time_scale = true "
                                                "was removed in this version (the result that retired it: ")
    assert "run J" in line and "; retrain with " in line
    rates = Config().to_dict()
    rates["model"].update(pose_history_knots=10, pose_history_rates=False)  # history as offsets: what acted
    with pytest.raises(ConfigError, match=r"^h36m\.toml: model\.pose_history_rates = false was removed"):
        Config.from_dict(rates, where="h36m.toml")
    rates["model"]["pose_history_rates"] = 1  # not the kept true: a TOML integer is no boolean
    with pytest.raises(ConfigError, match="pose_history_rates = 1 was removed"):
        Config.from_dict(rates)


def test_rng_state_round_trips_exactly_through_a_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(3)
    np.random.seed(4)
    random.seed(5)
    np.random.normal()  # leaves a cached gaussian in numpy's state
    ck = _ck(_tiny())  # (building the model draws from torch's generator: capture the state after it)
    ck["rng"] = rng_state()
    save_atomic(ck, tmp_path / "r.pt")
    first = (torch.rand(5), np.random.normal(size=5), np.random.randint(0, 10**9, 5), [random.random() for _ in range(5)])
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    again = (torch.rand(5), np.random.normal(size=5), np.random.randint(0, 10**9, 5), [random.random() for _ in range(5)])
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    assert np.array_equal(first[2], again[2]) and first[3] == again[3]


def test_a_full_disk_while_saving_keeps_the_old_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _tiny()
    path = tmp_path / "last.pt"
    save_atomic(_ck(cfg), path)
    before = path.read_bytes()

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(outmod.os, "fsync", full)
    with pytest.raises(UnihumotionError, match="No space left on device") as e:
        save_atomic(_ck(cfg, step=2), path)
    assert str(path) in str(e.value)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


# ------------------------------------------------------------------------------------------ shapes
def test_shape_mismatches_are_one_line_naming_the_tensor(tmp_path: Path, trajnet_out: Path) -> None:
    cfg = _tiny()
    small = load_config("tiny")
    small.model.d_model, small.model.d_ff = 16, 32
    lying = tmp_path / "lying.pt"  # config says d_model 32, weights are d_model 16
    save_atomic(_ck(cfg, MultiTransmotion(small.model)), lying)
    line = one_error_line(_invoke("eval", "--checkpoint", lying, "--data", trajnet_out))
    assert str(lying) in line and re.search(r"tensor \S+ has shape \(\d+(, \d+)*\) in the checkpoint but \(", line)
    assert "(16" in line and "32" in line
    # --init: other output heads load the rest (test_mtm_train); another backbone shape is refused
    other = tmp_path / "other.pt"
    save_atomic(_ck(small), other)
    big = tmp_path / "big.toml"
    big.write_text("[model]\nd_model = 48\nn_heads = 2\nd_ff = 24\ncmt_layers = 1\nsocial_layers = 1\nk_modes = 5\n")
    line = one_error_line(_invoke("train", "--data", trajnet_out, "--config", big, "--init", other, "--out",
                                  tmp_path / "r"))
    assert str(other) in line and "tensor tokenizer.weight has shape (16, " in line and "(48, " in line
    assert not (tmp_path / "r").exists()
    # --resume is strict
    run = tmp_path / "run"
    run.mkdir()
    ck = _ck(cfg, MultiTransmotion(small.model), optimizer={}, step=1, epoch=0, pos=1, best_val=1.0, total_steps=3,
             rng=rng_state(), datasets=[], setting="")
    save_atomic(ck, run / "last.pt")
    line = one_error_line(_invoke("train", "--data", trajnet_out, "--resume", "--out", run))
    assert str(run / "last.pt") in line and "in the checkpoint but" in line


# ------------------------------------------------------------------------------------------ config types
BAD_CONFIGS = [
    ('[model]\nd_model = "32"\n', "model.d_model"),
    ("[train]\nbatch_size = 16.5\n", "train.batch_size"),
    ("[model]\nk_modes = 2.5\n", "model.k_modes"),
    ("[model]\nd_model = -32\n", "model.d_model"),
    ("[model]\nn_heads = 0\n", "model.n_heads"),
    ("[model]\nd_ff = -1\n", "model.d_ff"),
    ("[train]\nbatch_size = 0\n", "train.batch_size"),
    ("[train]\nepochs = -3\n", "train.epochs"),
    ("[train]\nneighbours = -1\n", "train.neighbours"),
    ("[model]\nd_model = true\n", "model.d_model"),
    ("[train]\nbatch_size = false\n", "train.batch_size"),
    ("[model]\npredict_pose = 1\n", "model.predict_pose"),
    ('[mask]\nenabled = "yes"\n', "mask.enabled"),
    ("[model]\nmodalities = \"traj\"\n", "model.modalities"),
    ("[model]\nmodalities = [1, 2]\n", "model.modalities[0]"),
    ("[model]\nmodalities = [\"traj\", \"smell\"]\n", "model.modalities"),
    ('[train]\nweights = ["a"]\ndatasets = ["nba"]\n', "train.weights[0]"),
    ('[train]\ndatasets = "nba"\n', "train.datasets"),
    ('[train]\ndatasets = ["../../etc"]\n', "train.datasets"),
    ('[train]\nsetting = "../x"\n', "train.setting"),
    ("[train]\nlr = nan\n", "train.lr"),
    ("[train]\nlr = inf\n", "train.lr"),
    ("[train]\nlr = -0.1\n", "train.lr"),
    ('[train]\nlr = "1e-3"\n', "train.lr"),
    ("[model]\ndropout = 1.5\n", "model.dropout"),
    ("[train]\nseed = -1\n", "train.seed"),
    ("[model]\nd_model = 100000000000000000000\n", "model.d_model"),
    ("[model]\nmax_fps = 1000000\n", "model.max_fps"),
    ("[model]\nnum_joints = 17\n", "model.num_joints"),
    ("[model]\nd_model = 30\nn_heads = 4\n", "n_heads"),
    ("[model]\nsize = 3\n", "model.size"),
    ("[optimiser]\nlr = 3\n", "[optimiser]"),
    ("model = 3\n", "[model]"),
    ("[model.extra]\na = 1\n", "model.extra"),
    ("[model]\nd_model = {a = 1}\n", "model.d_model"),
    ("[train]\nweights = [1.0]\ndatasets = [\"nba\", \"jta\"]\n", "train.weights"),
    ("[train]\nweights = [0.0]\ndatasets = [\"nba\"]\n", "train.weights"),
    ("[train]\nmax_minutes = -1\n", "train.max_minutes"),
    ("[train]\ngrad_clip = 0\n", "train.grad_clip"),
    ("[model]\nd_model = 32\nd_model = 64\n", "line 3"),  # not valid TOML: the line is named
]


@pytest.mark.parametrize(("text", "key"), BAD_CONFIGS, ids=[k for _, k in BAD_CONFIGS])
def test_bad_config_is_one_line_naming_file_and_key_before_any_data(tmp_path: Path, text: str, key: str) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    data = tmp_path / "data"  # an empty folder: had the data been read first, the error would be about it
    data.mkdir()
    line = one_error_line(_invoke("train", "--data", data, "--config", cfg, "--out", tmp_path / "run"))
    assert str(cfg) in line and key in line, line
    assert not (tmp_path / "run").exists()


def test_config_file_that_is_not_utf8_names_its_line(tmp_path: Path) -> None:
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes(b"[model]\nd_model = 32\n# caf\xe9\n")
    with pytest.raises(ConfigError, match=re.escape(f"{cfg}:3: not UTF-8")):
        load_config(cfg)


def test_config_types_checked_in_the_python_api_too(tmp_path: Path) -> None:
    from mtm.training import train

    cfg = Config()
    cfg.train.batch_size = "16"  # type: ignore[assignment]
    with pytest.raises(ConfigError, match="train.batch_size must be an integer"):
        train(tmp_path, cfg, tmp_path / "run")
    ok = Config.from_dict({"train": {"lr": 1, "max_minutes": 2}})  # an integer where a float is expected is fine
    assert isinstance(ok.train.lr, float) and ok.train.lr == 1.0


# ------------------------------------------------------------------------------------------ the error handler
def test_errors_keep_their_quotes_and_bugs_show_a_traceback(trajnet_out: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    line = one_error_line(_invoke("eval", "--model", "cv", "--data", trajnet_out, "--setting", "eth_ucy"))
    assert line.endswith("unknown frame setting 'eth_ucy'; valid: trajnetpp"), line
    import mtm.config

    def broken(*_a: object, **_k: object) -> None:
        raise KeyError("model")  # a bug, not a user error

    monkeypatch.setattr(mtm.config, "load_config", broken)
    r = _invoke("eval", "--model", "cv", "--data", trajnet_out)
    assert r.exit_code == 1 and "Traceback" in r.output and "KeyError: 'model'" in r.output
    assert r.output.strip().splitlines()[-1] == BUG_LINE


def test_bad_cli_values_are_usage_errors_naming_the_option(trajnet_out: Path) -> None:
    for args in (["--mpjpe-ms", "160,abc"], ["--inputs", "traj,smell"], ["--batch-size", "0"],
                 ["--pose-keep-ratio", "0"], ["--max-batches", "-1"]):
        r = _invoke("eval", "--model", "cv", "--data", trajnet_out, *args)
        assert r.exit_code == 2 and "Traceback" not in r.output, (args, r.output)
        assert re.search(f"Invalid value for '?{args[0]}'?:", r.output), (args, r.output)
    line = one_error_line(_invoke("eval", "--model", "cv", "--data", trajnet_out, "--datasets", "../x"))
    assert line.startswith("error: invalid dataset '../x'")  # one line naming it, before any data is read


def test_unwritable_outputs_are_one_line_naming_the_path(trajnet_out: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    target = blocker / "res.json"
    line = one_error_line(_invoke("eval", "--model", "cv", "--data", trajnet_out, "-o", target))
    assert str(target) in line and "cannot write" in line
    line = one_error_line(_invoke("train", "--data", trajnet_out, "--config", "tiny", "--max-steps", "1",
                                   "--out", blocker / "run", "--no-progress"))
    assert str(blocker / "run") in line and "cannot write" in line
    assert blocker.read_text() == "not a folder\n"


def test_json_result_is_written_atomically(trajnet_out: Path, tmp_path: Path) -> None:
    res = tmp_path / "res.json"
    res.write_text("old\n")
    r = _invoke("eval", "--model", "cv", "--data", trajnet_out, "-o", res, "--datasets", "nope")
    assert r.exit_code == 2 and res.read_text() == "old\n"  # a failed run leaves the old result
    r = _invoke("eval", "--model", "cv", "--data", trajnet_out, "-o", res)
    assert r.exit_code == 0 and res.read_text().startswith("{") and sorted(p.name for p in tmp_path.iterdir()) == ["res.json"]


# ------------------------------------------------------------------------------------------ verified reads
def test_eval_verifies_shards_by_default_and_no_verify_skips(trajnet_out: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    import unihumotion

    out = tmp_path / "out"
    shutil.copytree(trajnet_out, out)
    shard = next((out / "tracks").rglob("test/*.parquet"))
    data = bytearray(shard.read_bytes())
    data[8] ^= 0xFF  # inside the first column chunk: same size, same footer; only the sha256 sees it
    shard.write_bytes(bytes(data))
    line = one_error_line(_invoke("eval", "--model", "cv", "--data", out))
    assert "sha256 mismatch" in line and str(shard) in line
    seen = []
    real = unihumotion.open
    monkeypatch.setattr(unihumotion, "open", lambda p, verify=False: seen.append(verify) or real(p, verify=verify))
    r = _invoke("eval", "--model", "cv", "--data", out, "--no-verify")
    assert "sha256" not in r.output  # whatever the damaged bytes do to the read, no checksum was computed
    assert _invoke("eval", "--model", "cv", "--data", trajnet_out).exit_code == 0
    assert seen == [False, True]


# ------------------------------------------------------------------------------------------ bugs the suite missed
def test_pose_loss_counts_only_joints_valid_in_both_truth_and_prediction() -> None:
    """``mpjpe`` over ``y_pose_valid & pose_valid``: with ``|`` the hand-computed value below changes."""
    w = TrainConfig(w_traj=1.0, w_score=1.0, w_pose=2.0)
    b = SimpleNamespace(y_traj=torch.zeros(1, 1, 2), y_traj_valid=torch.ones(1, 1, dtype=torch.bool),
                        y_pose=torch.zeros(1, 1, 3, 3), y_pose_valid=torch.tensor([[[True, True, False]]]))
    pose = torch.tensor([[[[1.0, 0, 0], [0, 2.0, 0], [0, 0, 4.0]]]])  # joint errors 1, 2, 4
    out = {"traj": torch.zeros(1, 1, 1, 2), "scores": torch.zeros(1, 1), "pose": pose,
           "pose_valid": torch.tensor([[[True, False, True]]])}
    total, parts = compute_loss(out, b, w)
    assert parts["wta"] == 0.0 and parts["ce"] == 0.0
    assert parts["mpjpe"] == pytest.approx(1.0)  # only joint 0 is valid in both; `|` gives (1 + 2 + 4) / 3
    assert float(total) == pytest.approx(2.0)


def test_prepare_picks_neighbours_from_the_observed_frames_only() -> None:
    """Through ``prepare`` itself: agent 2 is far while observed and closest in the future; agent 3 the reverse."""
    obs, pred, A = 3, 4, 4
    T = obs + pred
    traj = np.zeros((1, A, T, 2), np.float32)
    traj[0, 0, :, 0] = np.arange(T) * 0.1  # the ego walks along x
    traj[0, 1, :, 1] = 9.0  # far, always
    traj[0, 2, :obs, 1], traj[0, 2, obs:, 1] = 6.0, 0.05  # far while observed, then right next to the ego
    traj[0, 3, :obs, 1], traj[0, 3, obs:, 1] = 1.0, 20.0  # near while observed, then gone far away
    traj[0, :, :, 0] += np.array([0.0, 0.01, 0.02, 0.03], np.float32)[:, None]  # distinct values per agent
    wb = WindowBatch("fake", "train", "default", 5.0, obs, pred, np.array(["s"], object), np.array([0]),
                     np.array([0]), np.arange(A)[None], np.full((1, A), "pedestrian", object), np.ones((1, A), bool),
                     {"traj": traj}, {"traj": np.ones((1, A, T), bool)})
    cfg = Config()
    cfg.train.neighbours = 1
    b = prepare(wb, cfg, modalities=["traj"])
    assert b.agent_mask.tolist() == [[True, True]]
    kept = b.x["traj"][0, 1].numpy() + b.origin[0].numpy()  # back to world coordinates
    assert np.allclose(kept, traj[0, 3, :obs], atol=1e-6), kept  # agent 3, not agent 2
    cfg.train.neighbours = 2
    b = prepare(wb, cfg, modalities=["traj"])
    kept = b.x["traj"][0, 1:].numpy() + b.origin[0].numpy()
    assert np.allclose(kept, traj[0, [3, 2], :obs], atol=1e-6)  # ranked by observed distance: 3 (1 m), 2 (6 m)
