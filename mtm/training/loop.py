"""Training (pre-training and fine-tuning are the same loop), single process or under torchrun.

Determinism: the batch order is a function of (seed, epoch); every step re-seeds torch and numpy from
(seed, step, rank), so masks, dropout and rotations do not depend on history, and a resumed run reproduces the
uninterrupted one exactly (checkpoint = weights, optimiser, step, epoch, position in the epoch, best score).
"""

from __future__ import annotations

import copy
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from unihumotion.cliutil import dumps, progress_bar
from unihumotion.schema import get_schema

from ..checkpoint import check_state, load_checkpoint, rng_state, save_atomic, set_rng_state
from ..config import Config, ConfigError
from ..data import BatchPlan, Source, load_batch, open_data, open_sources, subset_sources
from ..evaluation.evaluate import evaluate_source, val_score
from ..model import MultiTransmotion
from ..model.losses import compute_loss
from ..model.sizing import check_fits_memory
from ..outputs import check_writable_folder, writing
from .init import load_init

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
    w = dict(zip(t.datasets, t.weights, strict=True))  # --datasets outside train.datasets: weight 1 each
    per = {d: sum(1 for s in sources if s.dataset == d) for d in {s.dataset for s in sources}}
    return [w.get(s.dataset, 1.0) / per[s.dataset] for s in sources]


def train_one(data: str | Path, cfg: Config, out_dir: str | Path, *, init: str | Path | None = None, resume: bool = False,
          setting: str = "", datasets: Sequence[str] = (), max_steps: int = 0, max_minutes: float = 0.0,
          progress: bool | None = None, stop_after: int = 0, log: Any = print, verify: bool = True,
          build: Callable[[Config], torch.nn.Module] | None = None, piece_minutes: float = 0.0,
          started: float | None = None) -> dict[str, Any]:
    """Train and return a summary. ``stop_after`` ends the process-level loop early without changing the schedule
    (a simulated kill, for tests); ``piece_minutes`` does the same after that many minutes, at a step boundary: one
    piece of a long run, which ``resume`` continues exactly as if it had not stopped. ``verify`` checks the data shards' sha256 before training. The config and any
    --init/--resume checkpoint are checked before any data is read. ``build`` makes another model from the config
    (a baseline trained in the same loop, e.g. :class:`mtm.model.lstm.LSTMBaseline`); default Multi-Transmotion.

    ``max_minutes`` bounds the whole call, from ``started`` (a ``time.time()``, e.g. the command's start; default
    now): data opening, steps, the final validation and the saves. Training stops early enough to leave time for
    the final validation (its measured time, else a fifth of the budget, at most 0.3 of it), and a validation still
    running at the deadline is cut short (``cut_short`` in its log line). Runs capped by steps are unchanged."""
    started = time.time() if started is None else started
    cfg.validate()
    torch.set_num_threads(torch.get_num_threads())  # the same count, with MKL's dynamic mode off (README: Determinism)
    out = Path(out_dir)
    check_writable_folder(out)
    t = cfg.train
    datasets, setting = list(datasets) or t.datasets, setting or t.setting
    max_steps, max_minutes = max_steps or t.max_steps, max_minutes or t.max_minutes
    ck = _resume_checkpoint(out / "last.pt") if resume else None
    if ck is not None:  # the run goes on with its own config, datasets and setting
        cfg = Config.from_dict(ck["config"], where=f"{out / 'last.pt'} config")
        datasets, setting = ck["datasets"], ck["setting"]
    init_ck = load_checkpoint(init) if init is not None and ck is None else None
    rank, world, device = _dist_setup()
    model = _build_model(cfg, device, build, ck, out / "last.pt")
    if init_ck is not None:
        missing, unexpected = load_init(model, init_ck, where=init, heads=cfg.train.init_heads)
        if rank == 0:
            pre_k = init_ck["config"]["model"]["k_modes"]  # a traj head of another K that loaded was averaged
            averaged = hasattr(model, "traj_head") and pre_k != cfg.model.k_modes and "traj_head.weight" not in missing
            log(f"init from {init}: {len(missing)} missing keys{': ' + ', '.join(missing) if missing else ''}; "
                f"{len(unexpected)} unexpected keys{': ' + ', '.join(unexpected) if unexpected else ''}"
                + (f"; traj_head: the mean of the checkpoint's {pre_k} modes" if averaged else ""))
    run = _Run(cfg, model, TrainData.open(data, cfg, datasets, setting, verify), out, (rank, world, device),
               max_steps, ck, datasets, setting)
    run.started = started
    if rank == 0:
        run.start(fresh=ck is None, log=log)
    # the loop's deadline leaves a few seconds (at most 5 % of the budget) for the summary and the process's exit
    deadline = started + 60 * max_minutes - min(3.0, 3.0 * max_minutes) if max_minutes else None
    if not run.loop(max_minutes, stop_after, progress, piece_minutes, deadline=deadline):  # ended early: a simulated kill or a piece
        return {"step": run.step, "total_steps": run.total, "stopped": True}
    return run.finish()


def _resume_checkpoint(last_path: Path) -> dict[str, Any]:
    """The run's last.pt, checked to be a training checkpoint (every resume key, of the right type)."""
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
    return ck


def _build_model(cfg: Config, device: torch.device, build: Callable[[Config], torch.nn.Module] | None,
                 ck: dict[str, Any] | None, last_path: Path) -> torch.nn.Module:
    """The model, with the same initial weights on every rank and every run; a resumed run's weights are checked
    to fit it (strict) before any data is read, and loaded later with the optimiser state."""
    torch.manual_seed(cfg.train.seed)
    if build is None:
        check_fits_memory(cfg, "config")  # built on the CPU first, whatever the device
    model = (build(cfg) if build is not None else MultiTransmotion(cfg.model, cfg.mask)).to(device)
    if ck is not None:
        check_state(model, ck["model"], last_path)
    return model


@dataclass
class TrainData:
    """The training sources (one per dataset and frame setting), their sampling weights and the matching val sources."""

    sources: list[Source]
    weights: list[float]
    val_sources: list[Source]
    frame_settings: dict[str, dict[str, Any]]

    @classmethod
    def open(cls, data: str | Path, cfg: Config, datasets: Sequence[str], setting: str, verify: bool) -> TrainData:
        t = cfg.train
        ds = open_data(data, verify)
        every = open_sources(ds, t.train_split, datasets, setting, scenes=t.subset_scenes)
        n = t.subset or sum(map(len, every))
        h = round(n * t.holdout)
        if t.holdout and not 1 <= h < n:
            kind = "scenes" if t.subset_scenes else "windows"
            raise ConfigError(f"train.holdout = {t.holdout} of {n} training {kind} leaves none to "
                              f"{'validate on' if h < 1 else 'train on'}")
        if h:  # the last h of the n train nothing: they are the val set
            sources = subset_sources(every, n, t.subset_seed, slice(0, n - h))
            val_sources = subset_sources(every, n, t.subset_seed, slice(n - h, n))
        else:
            sources = subset_sources(every, t.subset, t.subset_seed)
            val_sources = [v for v in open_sources(ds, t.val_split, [s.dataset for s in sources], setting)
                           if any(v.setting == s.setting and v.dataset == s.dataset for s in sources)]
        if not sources:
            raise ConfigError(f"no {t.train_split!r} windows in {data}" + (f" for setting {setting!r}" if setting else "")
                              + (f" of {', '.join(datasets)}" if datasets else ""))
        frame_settings = {s.setting: {**s.windows.setting.to_dict()} if hasattr(s.windows, "setting") and
                          hasattr(s.windows.setting, "to_dict") else {} for s in sources}
        weights = _source_weights(sources, cfg)
        if sum(weights) <= 0:
            raise ConfigError(f"train.weights give 0 to every dataset with {t.train_split!r} windows: "
                              f"{', '.join(s.name for s in sources)}")
        return cls(sources, weights, val_sources, frame_settings)


class _Run:
    """One training run: model, optimiser, batch plan and position in the schedule (step, epoch, position in the
    epoch, best val score, lr drop step), and the steps that move them. A checkpoint is exactly this state."""

    def __init__(self, cfg: Config, model: torch.nn.Module, data: TrainData, out: Path,
                 dist_: tuple[int, int, torch.device], max_steps: int, ck: dict[str, Any] | None,
                 datasets: Sequence[str], setting: str):
        self.cfg, self.t, self.model, self.data, self.out = cfg, cfg.train, model, data, out
        self.rank, self.world, self.device = dist_
        t = self.t
        self.opt = torch.optim.Adam(model.parameters(), lr=t.lr)
        # the weight average that checkpoints and validation use (train.ema_decay > 0); None without one
        self.ema = copy.deepcopy(model).requires_grad_(False) if t.ema_decay > 0 else None
        self.plan = BatchPlan([len(s) for s in data.sources], t.batch_size, t.seed, data.weights, self.rank, self.world)
        self.total = t.epochs * len(self.plan)
        if max_steps:
            self.total = min(self.total, max_steps)
        self.step, self.epoch, self.pos, self.best = 0, 0, 0, math.inf
        if ck is not None:
            self._restore(ck)
        self.drop_at = int(t.lr_drop_fraction * self.total)
        if ck is not None and ck.get("lr_drop_step") is not None:
            self.drop_at = min(self.drop_at, int(ck["lr_drop_step"]))
        self.ddp = self.world > 1  # wrapped once the weights are final: DDP broadcasts rank 0's at construction
        self.net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True) if self.ddp else model
        self.meta = {"datasets": [s.dataset for s in data.sources], "setting": setting,
                     "sources": [s.name for s in data.sources], "frame_settings": data.frame_settings,
                     "schema_version": get_schema().version}
        self.datasets_arg = list(datasets)  # as asked (empty = every dataset): what a resumed run asks again

    def _restore(self, ck: dict[str, Any]) -> None:
        if self.ema is not None:  # "model" holds the average; the weights being trained are "train_model"
            if not isinstance(ck.get("train_model"), dict):
                raise ConfigError("train.ema_decay is set but the checkpoint has no train_model weights",
                                  self.out / "last.pt")
            check_state(self.model, ck["train_model"], self.out / "last.pt")
            self.ema.load_state_dict(ck["model"])
            self.model.load_state_dict(ck["train_model"])
        else:
            self.model.load_state_dict(ck["model"])
        try:
            self.opt.load_state_dict(ck["optimizer"])
            set_rng_state(ck["rng"])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:  # a hand-edited or foreign checkpoint
            raise ConfigError(f"optimiser or RNG state does not fit the model: {type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}", self.out / "last.pt") from None
        self.step, self.epoch, self.pos, self.best = ck["step"], ck["epoch"], ck["pos"], ck["best_val"]
        self.total = ck["total_steps"]

    # ---------------------------------------------------------------- files (rank 0 only)
    save_seconds = 0.0  # the slowest checkpoint save so far (the time cap reserves two)
    started = 0.0  # time.time() when the command started (train's ``started``): what ``wall_minutes`` counts from

    def checkpoint(self, path: Path) -> None:
        if self.rank == 0:
            t_save = time.time()
            weights = ({"model": self.ema.state_dict(), "train_model": self.model.state_dict()} if self.ema is not None
                       else {"model": self.model.state_dict()})
            save_atomic({**weights, "optimizer": self.opt.state_dict(),
                         "config": self.cfg.to_dict(), "step": self.step, "epoch": self.epoch, "pos": self.pos,
                         "best_val": self.best, "total_steps": self.total, "rng": rng_state(),
                         "world_size": self.world, **self.meta, "datasets": self.datasets_arg,
                         "lr_drop_step": self.drop_at}, path)
            self.save_seconds = max(self.save_seconds, time.time() - t_save)

    def logline(self, rec: dict[str, Any]) -> None:
        if self.rank == 0:
            with writing(self.out / "metrics.jsonl"), open(self.out / "metrics.jsonl", "a") as f:
                f.write(dumps(rec, indent=None) + "\n")  # strict JSON: a non-finite value is null

    def start(self, fresh: bool, log: Any) -> None:
        """The output folder; a fresh run also empties metrics.jsonl and says what it trains on."""
        with writing(self.out):
            self.out.mkdir(parents=True, exist_ok=True)
        if fresh:
            with writing(self.out / "metrics.jsonl"):
                (self.out / "metrics.jsonl").write_text("")
            log(f"training {self.model.num_params():,} parameters on "
                f"{', '.join(s.name + f' ({len(s)})' for s in self.data.sources)}; {len(self.plan)} steps/epoch, "
                f"{self.total} steps, world {self.world}, device {self.device}")

    # ---------------------------------------------------------------- the schedule
    def loop(self, max_minutes: float, stop_after: int, progress: bool | None, piece_minutes: float = 0.0,
             deadline: float | None = None) -> bool:
        """Epochs of steps until the schedule or the time cap ends; validation at the end of each val_every-th
        epoch and at the end; last.pt after each. False when ``stop_after`` or ``piece_minutes`` ended it early
        (last.pt written; the schedule, lr drop included, is untouched). With ``max_minutes``, ``deadline``
        (default: now + max_minutes) ends the whole loop, the final validation and save included
        (:meth:`_train_until`)."""
        t = self.t
        bar = progress_bar(self.total, "training", progress if self.rank == 0 else False, unit="step",
                           initial=self.step)
        t0 = time.time()
        self.t0, self.first_step = t0, self.step
        self.deadline = (deadline if deadline is not None else t0 + 60 * max_minutes) if max_minutes else None
        self.val_seconds: float | None = None  # the last full validation's duration (the reserve for the final one)
        self.cut_short: list[str] = []  # "N of M windows" when the last validation was cut short by the deadline
        self.stopped = False  # by the time cap
        if self.step == 0 and t.holdout:
            self.validate()  # the starting weights (a pre-training) may already be the best on the held-out part
        while self.step < self.total and not self.stopped:
            self.plan.set_epoch(self.epoch)
            todo = self.plan.batches()
            self.model.train()
            while self.pos < len(todo) and self.step < self.total:
                if (max_minutes and self.world == 1 and self.step < self.drop_at
                        and time.time() - t0 > (self._train_until() - t0) * t.lr_drop_fraction):
                    self.drop_at = self.step  # the time cap binds first: drop the lr at the same fraction of the minutes
                si, idx = todo[self.pos]
                parts = self.train_step(si, idx)
                self.step, self.pos = self.step + 1, self.pos + 1
                if self.step % t.log_every == 0 or self.step == self.total:
                    self.logline({"step": self.step, "epoch": self.epoch, **parts, "time": round(time.time() - t0, 3)})
                bar.update(1, f"loss {parts['loss']:.4f}")
                if self._time_up(t0, max_minutes):
                    self.stopped = True
                    break
                piece_over = piece_minutes and self.step < self.total and time.time() - t0 > 60 * piece_minutes
                if (stop_after and self.step >= stop_after) or piece_over:
                    bar.close()
                    self.checkpoint(self.out / "last.pt")
                    return False
                if t.save_every and self.step % t.save_every == 0:
                    self.checkpoint(self.out / "last.pt")
            end_of_epoch = self.pos >= len(todo)
            if end_of_epoch:
                self.epoch, self.pos = self.epoch + 1, 0
            if (end_of_epoch and self.epoch % t.val_every == 0) or self.step >= self.total or self.stopped:
                self.validate()
                if max_minutes and not self.stopped and self.step < self.total and self._time_up(t0, max_minutes):
                    self.stopped = True  # the time ran out in an epoch's validation: it was the final one
            self.checkpoint(self.out / "last.pt")
        bar.close()
        self.minutes = (time.time() - t0) / 60
        return True

    def train_step(self, si: int, idx: Any) -> dict[str, Any]:
        """One optimiser step on batch ``idx`` of source ``si``; masks, dropout and rotations are seeded from
        (seed, step, rank), so a resumed run repeats the uninterrupted one. Returns the log record's fields."""
        t = self.t
        rng = _seed_step(t.seed, self.step, self.rank)
        lr = t.lr * (t.lr_drop_factor if self.step >= self.drop_at else 1.0)
        for g in self.opt.param_groups:
            g["lr"] = lr
        b = load_batch(self.data.sources[si], idx, self.cfg, train=True, rng=rng).to(self.device)
        out = self.net(b, every_agent=True) if t.every_agent_loss > 0 else self.net(b)
        loss, parts = compute_loss(out, b, t)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
        self.opt.step()
        if self.ema is not None:
            self._average()
        return {"lr": lr, "source": self.data.sources[si].name, **parts, "grad_norm": float(gnorm)}

    @torch.no_grad()
    def _average(self) -> None:
        """ema <- decay * ema + (1 - decay) * weights; the decay warms up as min(decay, (1 + step) / (10 + step)),
        so the first steps' random weights fade out quickly. Buffers are copied."""
        d = min(self.t.ema_decay, (1 + self.step) / (10 + self.step))
        for p_avg, p in zip(self.ema.parameters(), self.model.parameters(), strict=True):
            p_avg.lerp_(p.detach(), 1.0 - d)
        for b_avg, b in zip(self.ema.buffers(), self.model.buffers(), strict=True):
            b_avg.copy_(b)

    def _train_until(self) -> float:
        """When training steps must stop under the time cap: the deadline less a reserve for the final validation
        (the last full one's measured time, else a fifth of the budget; at most 0.3 of the budget: a longer one is
        cut short at the deadline) and two saves."""
        budget = max(self.deadline - self.t0, 0.0)
        val = (0.2 * budget if self.val_seconds is None else self.val_seconds) if self.data.val_sources else 0.0
        step = (time.time() - self.t0) / max(self.step - self.first_step, 1)  # a batch of the final validation
        return self.deadline - min(val, 0.3 * budget) - 2 * self.save_seconds - 2 * step

    def _time_up(self, t0: float, max_minutes: float) -> bool:
        """Past the time cap (:meth:`_train_until`); under DDP every rank stops at the same step (the first rank
        past it decides)."""
        up = bool(max_minutes) and time.time() > self._train_until()
        if self.ddp and max_minutes:
            flag = torch.tensor([1.0 if up else 0.0], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            up = bool(flag.item() > 0)
        return up

    def validate(self) -> None:
        """Score the val sources (rank 0) and keep best.pt; without a val split the latest weights are best.pt."""
        if self.data.val_sources and self.rank == 0:
            t = self.t
            scored = self.ema if self.ema is not None else self.model
            deadline = getattr(self, "deadline", None)
            t_val = time.time()
            until = None if deadline is None else deadline - 2 * self.save_seconds
            res = []
            for v in self.data.val_sources:
                if until is not None and time.time() >= until:
                    break  # past the deadline: the sources left are not scored
                res.append(evaluate_source(scored, v, self.cfg, batch_size=t.batch_size, max_batches=t.val_batches,
                                           device=self.device, deadline=until, refuse_non_finite=False))
            cut = len(res) < len(self.data.val_sources) or any(r.get("cut_short") for r in res)
            if cut:
                every = sum(min(len(v), t.val_batches * t.batch_size) if t.val_batches else len(v)
                            for v in self.data.val_sources)
                self.cut_short = [f"{sum(r.get('samples') or 0 for r in res)} of {every} windows"]
            else:
                self.cut_short, self.val_seconds = [], time.time() - t_val
            score = val_score(res)
            self.logline({"step": self.step, "epoch": self.epoch, "split": t.val_split, "val_score": score,
                          **({"cut_short": True} if cut else {}),
                          "results": [{k: r.get(k) for k in ("dataset", "setting", "samples", "ade", "fde", "min_ade",
                                                             "min_fde", "mpjpe")} for r in res]})
            if cut and math.isfinite(self.best):
                pass  # a score on part of the val windows does not replace one on all of them
            elif score < self.best or (cut and not (self.out / "best.pt").exists()):
                self.best = score  # cut short before any window was scored: the latest weights, unscored
                self.checkpoint(self.out / "best.pt")
        elif not self.data.val_sources:
            self.checkpoint(self.out / "best.pt")
        if self.ddp:
            dist.barrier()

    def finish(self) -> dict[str, Any]:
        """The summary (also the last line of metrics.jsonl); under DDP, the process group is closed."""
        summary = {"step": self.step, "epoch": self.epoch, "best_val": self.best if math.isfinite(self.best) else None,
                   "minutes": self.minutes, "stopped_by_time": self.stopped, "out": str(self.out),
                   "epochs": self.epoch + self.pos / max(len(self.plan), 1),
                   "wall_minutes": (time.time() - self.started) / 60,
                   "final_validation": f"cut short: {self.cut_short[0]}" if getattr(self, "cut_short", None)
                   else "full"}
        self.logline({"summary": summary})
        if self.ddp:
            dist.barrier()
            dist.destroy_process_group()
        return summary
