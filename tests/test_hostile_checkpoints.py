"""Issue 27, hostile checkpoints and configs through the real ``mtm`` CLI: non-finite, sparse, complex or
wrongly typed tensors are refused in one line naming the tensor; a config asking for a huge model is refused
before anything is allocated (memory measured in a subprocess under ``resource.setrlimit``), as is a ``--config``
whose model would not fit the machine; a model that predicts NaN from finite input fails ``mtm eval``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mtm.checkpoint import check_tensors, save_atomic
from mtm.cli import main
from mtm.config import Config, ConfigError, load_config
from mtm.model import MultiTransmotion
from mtm.model.sizing import check_fits_memory, parameter_count, parameter_lower_bound
from unihumotion.schema import get_schema

from .conftest import REPO, one_error_line

torch.set_num_threads(1)
HUGE = {"d_model": 16384, "d_ff": 65536, "cmt_layers": 256, "social_layers": 256}  # about 1.6e12 parameters


def _invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def _tiny() -> Config:
    return load_config("tiny")


def _ck(cfg: Config, state: dict[str, torch.Tensor] | None = None) -> dict:
    torch.manual_seed(0)
    state = state if state is not None else MultiTransmotion(cfg.model, cfg.mask).state_dict()
    return {"model": state, "config": cfg.to_dict(), "schema_version": get_schema().version}


def _tampered(tmp_path: Path, name: str, change) -> tuple[Path, str]:
    """A tiny checkpoint (valid footer) whose first weight matrix ``change`` rewrote; (its path, the tensor)."""
    cfg = _tiny()
    ck = _ck(cfg)
    key = next(k for k, v in ck["model"].items() if v.ndim == 2)
    ck["model"][key] = change(ck["model"][key])
    path = tmp_path / f"{name}.pt"
    save_atomic(ck, path)
    return path, key


def _set(value: float):
    def change(v: torch.Tensor) -> torch.Tensor:
        v = v.clone()
        v[0, -1] = value
        return v
    return change


CASES = {
    "nan": (_set(float("nan")), "1 NaN or infinite values"),
    "inf": (_set(float("inf")), "1 NaN or infinite values"),
    "sparse": (lambda v: v.to_sparse(), "not a dense tensor (sparse_coo"),
    "sparse_csr": (lambda v: v.to_sparse_csr(), "not a dense tensor (sparse_csr"),  # (torch warns: beta)
    "complex": (lambda v: v.to(torch.complex64), "dtype complex64, not a real number type"),
    "float64": (lambda v: v.double(), "is float64 in the checkpoint, the model has float32"),
    "int": (lambda v: v.long(), "is int64 in the checkpoint, the model has float32"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_odd_tensors_are_refused_in_one_line_naming_the_tensor(case, tmp_path, trajnet_out):
    change, words = CASES[case]
    path, key = _tampered(tmp_path, case, change)
    before = path.read_bytes()
    line = one_error_line(_invoke("eval", "--checkpoint", path, "--data", trajnet_out))
    assert str(path) in line and f"tensor {key} " in line and words in line, line
    assert path.read_bytes() == before


def test_finite_weights_pass_the_tensor_check():
    state = _ck(_tiny())["model"]
    check_tensors(state, "x.pt")  # raises on the first odd tensor; the untouched model has none
    state["tokenizer.weight"][0, 0] = float("nan")
    with pytest.raises(ConfigError, match="tensor tokenizer.weight holds 1 NaN"):
        check_tensors(state, "x.pt")


def test_lower_bound_never_exceeds_the_real_count():
    for name in ("tiny", "trajnetpp", "pretrain-paper"):
        cfg = load_config(name)
        assert 0 < parameter_lower_bound(cfg) <= parameter_count(cfg)
    one, cfg = _tiny(), _tiny()
    one.model.k_modes = cfg.model.k_modes = 1
    cfg.train.members = 3
    assert parameter_lower_bound(cfg) <= parameter_count(cfg) == 3 * parameter_count(one)


_MEASURED = """
import resource, subprocess, sys
resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))  # a few GiB of address space: no terabyte model
r = subprocess.run(sys.argv[1:], capture_output=True, text=True)
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
print(r.returncode, peak, r.stderr.replace(chr(10), chr(30)), sep=chr(31))
"""


def _measured(*args: object) -> tuple[int, int, str]:
    """``python -m mtm.cli ARGS`` in a child under RLIMIT_AS: (exit code, its peak RSS in bytes, its stderr)."""
    proc = subprocess.run([sys.executable, "-c", _MEASURED, sys.executable, "-m", "mtm.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin"})
    code, peak, err = proc.stdout.strip().split(chr(31))
    return int(code), int(peak), err.replace(chr(30), "\n")


def test_hostile_config_in_a_checkpoint_is_refused_cheaply(tmp_path, trajnet_out):
    """A small checkpoint whose config asks for 1.6e12 parameters: refused by arithmetic, under 1 GB."""
    cfg = _tiny()
    ck = _ck(cfg)
    for k, v in HUGE.items():
        ck["config"]["model"][k] = v
    path = tmp_path / "hostile.pt"
    save_atomic(ck, path)
    code, peak, err = _measured("eval", "--checkpoint", path, "--data", trajnet_out)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], err
    assert "the config asks for at least" in lines[0] and "parameters" in lines[0]
    assert peak < 1 << 30, peak


def test_config_whose_shapes_differ_is_refused_before_building(tmp_path, trajnet_out, monkeypatch):
    """Within the arithmetic bound but of other shapes: the meta model's shapes refuse it, no model is built."""
    cfg = _tiny()
    ck = _ck(cfg)
    ck["config"]["model"]["d_ff"] = cfg.model.d_ff * 2
    path = tmp_path / "wider.pt"
    save_atomic(ck, path)
    built: list[str] = []
    orig = MultiTransmotion.__init__

    def spy(self, *args, **kwargs) -> None:
        built.append(torch.empty(0).device.type)  # the default device the model is made on
        orig(self, *args, **kwargs)

    monkeypatch.setattr(MultiTransmotion, "__init__", spy)
    line = one_error_line(_invoke("eval", "--checkpoint", path, "--data", trajnet_out))
    assert "has shape" in line and "in the model its config builds" in line and "values, the checkpoint holds" in line
    assert built and set(built) == {"meta"}, built  # only the shape-only model was made


def test_train_config_too_big_for_the_machine_is_refused_with_the_estimate(tmp_path, trajnet_out):
    toml = tmp_path / "huge.toml"
    toml.write_text("[model]\n" + "".join(f"{k} = {v}\n" for k, v in HUGE.items()))
    run = tmp_path / "run"
    code, peak, err = _measured("train", "--data", trajnet_out, "--config", toml, "--out", run, "--max-steps", "1")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and str(toml) in lines[0], err
    assert "parameters, about" in lines[0] and "GiB to train" in lines[0] and "of memory here" in lines[0]
    assert peak < 1 << 30 and not (run / "last.pt").exists()


def test_memory_check_passes_shipped_configs_and_refuses_small_machines():
    cfg = load_config("tiny")
    need = check_fits_memory(cfg)
    assert need == 16 * parameter_count(cfg)
    with pytest.raises(ConfigError, match=r"has [\d,]+ parameters, about .* GiB to train"):
        check_fits_memory(cfg, "tiny", available=need - 1)


def test_model_predicting_nan_from_finite_input_fails_eval(tmp_path, trajnet_out):
    """Finite but huge head weights overflow to inf / NaN on the (finite) windows: one line, no nulls."""
    cfg = _tiny()
    ck = _ck(cfg)
    for k in ("traj_head.weight", "score_head.weight"):
        ck["model"][k] = torch.full_like(ck["model"][k], 3e38)
    path = tmp_path / "overflow.pt"
    save_atomic(ck, path)
    out = tmp_path / "result.json"
    line = one_error_line(_invoke("eval", "--checkpoint", path, "--data", trajnet_out, "-o", out, "-q"))
    assert "non-finite" in line and "window" in line, line
    assert not out.exists()  # no result file of nulls
