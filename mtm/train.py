"""Training (pre-training and fine-tuning are the same loop), single process or under torchrun.

Determinism: the batch order is a function of (seed, epoch); every step re-seeds torch and numpy from
(seed, step, rank), so masks, dropout and rotations do not depend on history, and a resumed run reproduces the
uninterrupted one exactly (checkpoint = weights, optimiser, step, epoch, position in the epoch, best score).
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from unihumotion.cliutil import dumps, progress_bar
from unihumotion.schema import get_schema

from .checkpoint import check_state, load_checkpoint, load_init, rng_state, save_atomic, set_rng_state
from .config import Config, ConfigError
from .data import BatchPlan, Source, load_batch, open_data, open_sources, subset_sources
from .evaluate import evaluate_source, val_score
from .losses import compute_loss
from .model import MultiTransmotion
from .outputs import check_writable_folder, writing

RESUME_KEYS = ("optimizer", "step", "epoch", "pos", "best_val", "total_steps", "rng", "datasets", "setting")


def _dist_setup() -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def _seed_step(seed: int, step: int, rank: int) -> np.random.Generator:
    s = (seed * 1_000_003 + step * 9_973 + rank) % (2**63)
    torch.manual_seed(s)
    random.seed(s)
    np.random.seed(s % (2**32))
    return np.random.default_rng([seed, step, rank])


def _source_weights(sources: Sequence[Source], cfg: Config) -> list[float]:
    t = cfg.train
    if not t.weights:
        return [float(len(s)) for s in sources]
    w = dict(zip(t.datasets, t.weights, strict=True))
    per = {d: sum(1 for s in sources if s.dataset == d) for d in w}
    return [w.get(s.dataset, 0.0) / max(per.get(s.dataset, 1), 1) for s in sources]


def train(data: str | Path, cfg: Config, out_dir: str | Path, *, init: str | Path | None = None, resume: bool = False,
          setting: str = "", datasets: Sequence[str] = (), max_steps: int = 0, max_minutes: float = 0.0,
          progress: bool | None = None, stop_after: int = 0, log: Any = print, verify: bool = True,
          build: Callable[[Config], torch.nn.Module] | None = None) -> dict[str, Any]:
    """Train and return a summary. ``stop_after`` ends the process-level loop early without changing the schedule
    (a simulated kill, for tests). ``verify`` checks the data shards' sha256 before training. The config and any
    --init/--resume checkpoint are checked before any data is read. ``build`` makes another model from the config
    (a baseline trained in the same loop, e.g. :class:`mtm.lstm.LSTMBaseline`); default Multi-Transmotion."""
    cfg.validate()
    out = Path(out_dir)
    check_writable_folder(out)
    t = cfg.train
    datasets = list(datasets) or t.datasets
    setting = setting or t.setting
    max_steps = max_steps or t.max_steps
    max_minutes = max_minutes or t.max_minutes
    if t.weights and list(datasets) != list(t.datasets):
        raise ConfigError("train.weights are given per train.datasets; --datasets must then match them")
    last_path = out / "last.pt"
    ck = None
    if resume:
        if not last_path.is_file():
            raise ConfigError(f"--resume: no {last_path} to resume from")
        ck = load_checkpoint(last_path)
        gone = [k for k in RESUME_KEYS if k not in ck]
        if gone:
            raise ConfigError(f"not a training checkpoint to resume from: no {gone[0]!r}", last_path)
        counts_ok = all(type(ck[k]) is int and ck[k] >= 0 for k in ("step", "epoch", "pos", "total_steps"))
        if not (counts_ok and isinstance(ck["best_val"], (int, float)) and isinstance(ck["setting"], str)
                and isinstance(ck["datasets"], list) and all(isinstance(d, str) for d in ck["datasets"])):
            raise ConfigError("not a training checkpoint to resume from: step, epoch, pos, total_steps, best_val, "
                              "setting or datasets of the wrong type", last_path)
        cfg = Config.from_dict(ck["config"], where=f"{last_path} config")
        t = cfg.train
        datasets, setting = ck["datasets"], ck["setting"]
    init_ck = load_checkpoint(init) if init is not None and ck is None else None
    rank, world, device = _dist_setup()
    torch.manual_seed(t.seed)  # the same initial weights on every rank and every run
    model = (build(cfg) if build is not None else MultiTransmotion(cfg.model, cfg.mask)).to(device)
    if ck is not None:
        check_state(model, ck["model"], last_path)  # strict, and before any data is read
    if init_ck is not None:
        missing, unexpected = load_init(model, init_ck, where=init)
        if rank == 0:
            log(f"init from {init}: {len(missing)} missing keys{': ' + ', '.join(missing) if missing else ''}; "
                f"{len(unexpected)} unexpected keys{': ' + ', '.join(unexpected) if unexpected else ''}")

    ds = open_data(data, verify)
    sources = subset_sources(open_sources(ds, t.train_split, datasets, setting, scenes=t.subset_scenes), t.subset,
                             t.subset_seed)
    if not sources:
        raise ConfigError(f"no {t.train_split!r} windows in {data}" + (f" for setting {setting!r}" if setting else "")
                          + (f" of {', '.join(datasets)}" if datasets else ""))
    val_sources = open_sources(ds, t.val_split, [s.dataset for s in sources], setting)
    val_sources = [v for v in val_sources if any(v.setting == s.setting and v.dataset == s.dataset for s in sources)]
    frame_settings = {s.setting: {**s.windows.setting.to_dict()} if hasattr(s.windows, "setting") and
                      hasattr(s.windows.setting, "to_dict") else {} for s in sources}

    opt = torch.optim.Adam(model.parameters(), lr=t.lr)
    weights = _source_weights(sources, cfg)
    if sum(weights) <= 0:
        raise ConfigError(f"train.weights give 0 to every dataset with {t.train_split!r} windows: "
                          f"{', '.join(s.name for s in sources)}")
    plan = BatchPlan([len(s) for s in sources], t.batch_size, t.seed, weights, rank, world)
    steps_per_epoch = len(plan)
    total = t.epochs * steps_per_epoch
    if max_steps:
        total = min(total, max_steps)
    step, epoch, pos, best = 0, 0, 0, math.inf
    if ck is not None:
        model.load_state_dict(ck["model"])
        try:
            opt.load_state_dict(ck["optimizer"])
            set_rng_state(ck["rng"])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:  # a hand-edited or foreign checkpoint
            raise ConfigError(f"optimiser or RNG state does not fit the model: {type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}", last_path) from None
        step, epoch, pos, best, total = ck["step"], ck["epoch"], ck["pos"], ck["best_val"], ck["total_steps"]
    drop_at = int(t.lr_drop_fraction * total)
    if ck is not None and ck.get("lr_drop_step") is not None:
        drop_at = min(drop_at, int(ck["lr_drop_step"]))
    ddp = world > 1
    net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True) if ddp else model
    meta = {"datasets": [s.dataset for s in sources], "setting": setting, "sources": [s.name for s in sources],
            "frame_settings": frame_settings, "schema_version": get_schema().version}
    datasets_arg = list(datasets)

    def checkpoint(path: Path) -> None:
        if rank == 0:
            save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "config": cfg.to_dict(),
                         "step": step, "epoch": epoch, "pos": pos, "best_val": best, "total_steps": total,
                         "rng": rng_state(), "world_size": world, **meta, "datasets": datasets_arg,
                         "lr_drop_step": drop_at}, path)

    def logline(rec: dict[str, Any]) -> None:
        if rank == 0:
            with writing(out / "metrics.jsonl"), open(out / "metrics.jsonl", "a") as f:
                f.write(dumps(rec, indent=None) + "\n")  # strict JSON: a non-finite value is null

    if rank == 0:
        with writing(out):
            out.mkdir(parents=True, exist_ok=True)
        if ck is None:
            with writing(out / "metrics.jsonl"):
                (out / "metrics.jsonl").write_text("")
            log(f"training {model.num_params():,} parameters on {', '.join(s.name + f' ({len(s)})' for s in sources)}; "
                f"{steps_per_epoch} steps/epoch, {total} steps, world {world}, device {device}")
    bar = progress_bar(total, "training", progress if rank == 0 else False, unit="step", initial=step)
    t0 = time.time()
    stopped = False
    while step < total and not stopped:
        plan.set_epoch(epoch)
        todo = plan.batches()
        model.train()
        while pos < len(todo) and step < total:
            rng = _seed_step(t.seed, step, rank)
            if max_minutes and world == 1 and step < drop_at and time.time() - t0 > 60 * max_minutes * t.lr_drop_fraction:
                drop_at = step  # the time cap binds first: drop the lr at the same fraction of the minutes
            lr = t.lr * (t.lr_drop_factor if step >= drop_at else 1.0)
            for g in opt.param_groups:
                g["lr"] = lr
            si, idx = todo[pos]
            b = load_batch(sources[si], idx, cfg, train=True, rng=rng).to(device)
            outp = net(b)
            loss, parts = compute_loss(outp, b, t)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
            opt.step()
            step, pos = step + 1, pos + 1
            if step % t.log_every == 0 or step == total:
                logline({"step": step, "epoch": epoch, "lr": lr, "source": sources[si].name, **parts,
                         "grad_norm": float(gnorm), "time": round(time.time() - t0, 3)})
            bar.update(1, f"loss {parts['loss']:.4f}")
            time_up = bool(max_minutes) and (time.time() - t0) > 60 * max_minutes
            if ddp and max_minutes:
                flag = torch.tensor([1.0 if time_up else 0.0], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                time_up = bool(flag.item() > 0)
            if time_up:
                stopped = True
                break
            if stop_after and step >= stop_after:
                bar.close()
                checkpoint(last_path)
                return {"step": step, "stopped": True}
            if t.save_every and step % t.save_every == 0:
                checkpoint(last_path)
        end_of_epoch = pos >= len(todo)
        if end_of_epoch:
            epoch, pos = epoch + 1, 0
        if (end_of_epoch and epoch % t.val_every == 0) or step >= total or stopped:
            if val_sources and rank == 0:
                res = [evaluate_source(model, v, cfg, batch_size=t.batch_size, max_batches=t.val_batches, device=device)
                       for v in val_sources]
                score = val_score(res)
                logline({"step": step, "epoch": epoch, "split": t.val_split, "val_score": score,
                         "results": [{k: r.get(k) for k in ("dataset", "setting", "samples", "ade", "fde", "min_ade",
                                                            "min_fde", "mpjpe")} for r in res]})
                if score < best:
                    best = score
                    checkpoint(out / "best.pt")
            elif not val_sources:
                checkpoint(out / "best.pt")  # no val split: the latest weights are the ones to use
            if ddp:
                dist.barrier()
        checkpoint(last_path)
    bar.close()
    summary = {"step": step, "epoch": epoch, "best_val": best if math.isfinite(best) else None,
               "minutes": (time.time() - t0) / 60,
               "stopped_by_time": stopped, "out": str(out)}
    if rank == 0:
        logline({"summary": summary})
    if ddp:
        dist.barrier()
        dist.destroy_process_group()
    return summary
