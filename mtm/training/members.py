"""Ensembles: ``train.members = N`` trains N models side by side, one process each (seeds seed x N .. seed x N +
N - 1, the machine's threads shared out), and writes one checkpoint whose prediction is the members' mean.

On a CPU, small models use a second thread poorly (Human3.6M's config: 1.39 x the steps on 2 threads), so two
members on one thread each see more samples between them than one model on both (2 x against 1.39 x), and their
mean predicted better (-1.4 mm on S9, docs/results.md).
An ensemble checkpoint is an ordinary one: its config says ``members = N`` and its weights are named
``members.<i>.<tensor>``, so eval, predict and plot load it as they load any other.
"""

from __future__ import annotations

import copy
import os
import queue as queue_mod
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from unihumotion.cliutil import dumps
from unihumotion.errors import UnihumotionError

from ..checkpoint import load_checkpoint, save_atomic
from ..config import Config, ConfigError
from ..outputs import write_text_atomic
from .loop import TrainData, train_one


def member_config(cfg: Config, i: int) -> Config:
    """Member ``i``'s own config: one model, seed ``train.seed x members + i`` (ensembles of other seeds share no
    member)."""
    c = copy.deepcopy(cfg)
    c.train.members, c.train.seed = 1, cfg.train.seed * cfg.train.members + i
    return c


def ensemble_checkpoint(cfg: Config, member_cks: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One checkpoint from the members' (their weights as ``members.<i>.*``; datasets, setting and frame settings
    from the first member; each member's step count under ``member_steps``)."""
    first = member_cks[0]
    weights = {f"members.{i}.{k}": v for i, ck in enumerate(member_cks) for k, v in ck["model"].items()}
    keep = ("datasets", "setting", "sources", "frame_settings", "schema_version")
    return {"model": weights, "config": cfg.to_dict(), **{k: first[k] for k in keep if k in first},
            "member_steps": [int(ck.get("step", 0)) for ck in member_cks]}


def combine_checkpoints(paths: Sequence[str | Path]) -> dict[str, Any]:
    """One ensemble checkpoint from separately trained ones (e.g. seeds run on several machines). They must share
    the model config, frame setting and datasets; an ensemble among them is taken apart into its members."""
    cks: list[dict[str, Any]] = []
    base: Config | None = None  # the first member's config: the ensemble's, with members = len(cks)
    first: dict[str, Any] = {}
    for path in paths:
        ck = load_checkpoint(path)
        cfg = Config.from_dict(ck["config"], where=f"{path} config")
        same = {"model config": cfg.to_dict()["model"], "frame setting": ck.get("setting"),
                "datasets": ck.get("datasets")}
        first = first or same
        differs = next((what for what in same if same[what] != first[what]), None)
        if differs:
            raise ConfigError(f"its {differs} differs from {paths[0]}'s: an ensemble's members must be the same "
                              "model on the same data", path)
        if cfg.train.members > 1:  # its members, one by one
            steps = ck.get("member_steps") or [0] * cfg.train.members
            for i in range(cfg.train.members):
                pre = f"members.{i}."
                cks.append({**ck, "step": steps[i],
                            "model": {k[len(pre):]: v for k, v in ck["model"].items() if k.startswith(pre)}})
        else:
            cks.append(ck)
        base = base or (member_config(cfg, 0) if cfg.train.members > 1 else cfg)
    if len(cks) < 2:
        raise ConfigError("an ensemble needs at least 2 members", paths[0] if paths else None)
    cfg = copy.deepcopy(base)
    cfg.train.members = len(cks)
    cfg.validate(f"{paths[0]} config, as an ensemble")
    return ensemble_checkpoint(cfg, cks)


def _watch_parent(parent: int) -> None:
    """End this member process when the process that started it is gone (killed): nothing is left running."""
    while True:
        if os.getppid() != parent:
            os._exit(1)
        time.sleep(1.0)


class _QueueLog:
    """A member's log: its lines go to the parent process, which prints them (a lambda cannot cross a spawn)."""

    def __init__(self, queue: Any, i: int):
        self.queue, self.i = queue, i

    def __call__(self, message: str) -> None:
        self.queue.put((self.i, "log", message))


def _member(i: int, threads: int, parent: int, queue: Any, args: dict[str, Any]) -> None:
    """One member's training, in its own process; reports ("ok", summary) or ("error", the one-line message)."""
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    torch.set_num_threads(threads)
    try:
        queue.put((i, "ok", train_one(**args, log=_QueueLog(queue, i))))
    except UnihumotionError as e:
        queue.put((i, "error", str(e)))
        sys.exit(1)


def _run_members(procs: list[Any], queue: Any, log: Callable[[int, str], None]) -> dict[int, tuple[str, Any]]:
    """Start the member processes, pass their log lines on, and collect each one's report until all have
    reported or none is left alive (a member killed, or crashed with its traceback printed, reports nothing)."""
    for p in procs:
        p.start()
    reports: dict[int, tuple[str, Any]] = {}
    while len(reports) < len(procs):
        if not any(p.is_alive() for p in procs) and queue.empty():
            break
        try:
            i, status, payload = queue.get(timeout=1.0)
        except queue_mod.Empty:
            continue
        if status == "log":
            log(i, payload)
        else:
            reports[i] = (status, payload)
    for p in procs:
        p.join()
    return reports


def train_members(data: str | Path, cfg: Config, out: Path, *, init: str | Path | None, resume: bool, setting: str,
                  datasets: Sequence[str], max_steps: int, max_minutes: float, progress: bool | None,
                  stop_after: int, log: Any, verify: bool,
                  build: Callable[[Config], nn.Module] | None) -> dict[str, Any]:
    """Train ``cfg.train.members`` members in parallel processes into ``out/member-<i>`` (each resumable on its
    own), then write ``out/last.pt`` and ``out/best.pt`` as ensemble checkpoints of the members' last and best."""
    import torch.multiprocessing as mp

    n = cfg.train.members
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError("train.members > 1 trains its members as processes on one machine; under torchrun set "
                          "train.members = 1")
    if resume and not any((out / f"member-{i}" / "last.pt").is_file() for i in range(n)):
        raise ConfigError(f"--resume: no {out / 'member-0' / 'last.pt'} (or another member's) to resume from")
    TrainData.open(data, cfg, list(datasets) or cfg.train.datasets, setting or cfg.train.setting, verify)
    verify = False  # the shards are checked once, here: bad data is one line before any member starts
    threads = max(1, torch.get_num_threads() // n)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = []
    for i in range(n):
        folder = out / f"member-{i}"
        args = {"data": data, "cfg": member_config(cfg, i), "out_dir": folder, "init": init,
                "resume": resume and (folder / "last.pt").is_file(), "setting": setting, "datasets": list(datasets),
                "max_steps": max_steps, "max_minutes": max_minutes, "progress": progress if i == 0 else False,
                "stop_after": stop_after, "verify": verify, "build": build}
        procs.append(ctx.Process(target=_member, args=(i, threads, os.getpid(), queue, args)))
    reports = _run_members(procs, queue, lambda i, m: log(
        f"member {i} of {n} ({threads} thread{'s' if threads > 1 else ''}, {out / f'member-{i}'}): {m}"))
    for i in range(n):
        status, payload = reports.get(i, ("error", f"exited with code {procs[i].exitcode} without a result"))
        if status == "error":
            raise ConfigError(f"member {i} ({out / f'member-{i}'}): {payload}")
    summaries = [reports[i][1] for i in range(n)]
    if any(s.get("stopped") for s in summaries):  # ended early by stop_after (a simulated kill)
        return {"step": min(s["step"] for s in summaries), "stopped": True}
    for name in ("last.pt", "best.pt"):
        cks = [load_checkpoint(out / f"member-{i}" / name) for i in range(n)]
        save_atomic(ensemble_checkpoint(cfg, cks), out / name)
    summary = {"step": min(s["step"] for s in summaries), "epoch": min(s["epoch"] for s in summaries),
               "best_val": None, "minutes": max(s["minutes"] for s in summaries),
               "stopped_by_time": any(s["stopped_by_time"] for s in summaries), "out": str(out),
               "members": summaries}
    write_text_atomic(out / "metrics.jsonl", dumps({"summary": summary}, indent=None) + "\n")
    return summary
