"""Issue 27, determinism: at a fixed number of threads, two identical CPU training runs give the same weights bit
for bit. (Across thread counts they do not: MKL's GEMM and ATen's layer-norm backward sum in an order that depends
on the team size; see the README's "Determinism".)"""

from __future__ import annotations

from pathlib import Path

import torch

from mtm.checkpoint import load_checkpoint
from mtm.config import load_config
from mtm.training import train


def _weights_bytes(state: dict[str, torch.Tensor]) -> dict[str, bytes]:
    return {k: v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes() for k, v in sorted(state.items())}


def test_two_identical_30_step_runs_give_identical_weights(trajnet_out: Path, tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = load_config("tiny")
        cfg.train.save_every, cfg.train.epochs = 0, 10  # 30 steps of 9 a epoch, crossing three validations
        cfg.model.dropout, cfg.mask.enabled = 0.1, True  # dropout and random masks: both runs draw the same numbers
        runs = []
        for name in ("a", "b"):
            train(trajnet_out, cfg, tmp_path / name, max_steps=30, progress=False, log=lambda *_: None)
            runs.append(load_checkpoint(tmp_path / name / "last.pt"))
    finally:
        torch.set_num_threads(threads)
    a, b = runs
    assert a["step"] == b["step"] == 30
    first = load_config("tiny")
    torch.manual_seed(first.train.seed)
    assert any(not torch.equal(v, a["model"][k]) for k, v in _initial(first).items())  # the runs did train
    assert _weights_bytes(a["model"]) == _weights_bytes(b["model"])  # bit for bit, NaN payloads and -0.0 included
    assert _weights_bytes(a["optimizer"]["state"][0]) == _weights_bytes(b["optimizer"]["state"][0])


def _initial(cfg) -> dict[str, torch.Tensor]:
    from mtm.model import MultiTransmotion

    return MultiTransmotion(cfg.model, cfg.mask).state_dict()
