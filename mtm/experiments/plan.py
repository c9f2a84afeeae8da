"""The plan of a recipe: every training (a :class:`Unit`) and every scored run (a :class:`Run`), each keyed by
everything that decides it, with the budget shared out.

Budget: the default budget is the sum of the pre-trainings' minutes and of every run's minutes; ``--minutes M``
scales all of them by M / default, ``--minutes 0`` is full scale (no time cap: the configs' epochs, and no
``capped`` overrides). A ``steps`` budget (a pre-training's, a task's or a variant's) trains exactly that many
optimiser steps, scaled by M / default like the minutes, with no time cap: its minutes only weigh it in the
budget. ``--quick`` trains every unit for two steps with a tiny
model on synthetic data, to prove the recipe end to end.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from unihumotion.paths import check_name
from unihumotion.shards import sha256_file

from ..checkpoint import load_checkpoint
from ..config import REMOVED, Config, ConfigError, load_config
from ..shipped import checkpoint_path
from .recipe import BASELINE_MODELS, PRETRAINING, Recipe, Task, Variant

# --quick: every trained unit gets this tiny model and these steps, every evaluation these batches
QUICK_SET = {"model.d_model": 16, "model.n_heads": 2, "model.d_ff": 32, "model.cmt_layers": 1,
             "model.social_layers": 1, "train.batch_size": 8, "train.epochs": 1, "train.val_batches": 1,
             "train.log_every": 1, "train.save_every": 0}
QUICK_STEPS = 2
QUICK_EVAL_BATCHES = 1
QUICK_EVAL_BATCH = 16
QUICK_SEEDS = 2
QUICK_SIZES = (4, 8)

# config fields added after results were recorded, with the value those results had: left out of the keys while
# at that value, so a new option (or a new default: neighbour_queries) does not orphan the results made without it
LATER_FIELDS = {("model", "pose_history_knots"): 0, ("train", "mirror"): False,
                ("model", "pose_retrieval"): False, ("model", "predict_traj"): True,
                ("train", "ema_decay"): 0.0, ("train", "members"): 1,
                ("model", "neighbour_queries"): True, ("train", "holdout"): 0.0,
                ("train", "init_heads"): "random", ("train", "every_agent_loss"): 0.0}


# config fields that change only how a trained model predicts: left out of a training's key (its checkpoint is
# reused as it is) and, where set, part of the evaluation's
INFERENCE_FIELDS = (("model", "test_mirror"),)

# config fields that only say how a training's output heads start from its init checkpoint
INIT_FIELDS = (("train", "init_heads"),)


def _key(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _keyed(cfg: Config, init: bool = False) -> dict[str, Any]:
    """The config as the keys see it: the removed fields (:data:`mtm.config.REMOVED`) put back at their kept
    value where they acted, as the results recorded before their removal had them; :data:`LATER_FIELDS` at their
    recorded value, :data:`INFERENCE_FIELDS`, and :data:`INIT_FIELDS` where they cannot act (no init checkpoint, or
    no one-mode trajectory head), left out."""
    d = cfg.to_dict()
    for (table, name), removed in REMOVED.items():  # (pose_history_rates where it did not act: its False, left out)
        if removed.acts(d):
            d[table][name] = removed.kept
    for (table, name), recorded in LATER_FIELDS.items():
        if d[table].get(name) == recorded:
            del d[table][name]
    heads_start = init and cfg.model.predict_traj and cfg.model.k_modes == 1
    for table, name in INFERENCE_FIELDS + (() if heads_start else INIT_FIELDS):
        d[table].pop(name, None)
    return d


@dataclass
class Unit:
    """One training (a pre-training or a run's own), keyed by everything that decides its outcome."""

    label: str
    model: str  # mtm | lstm
    cfg: Config
    datasets: list[str]
    setting: str
    init: Unit | None
    minutes: float  # time cap, 0 = none
    max_steps: int  # 0 = the config's epochs decide
    spec: dict[str, Any]
    key: str
    share: float = 0.0  # its minutes in the budget (its time cap, or a step budget's estimated minutes)
    weights: str = ""  # shipped weights that stand for this pre-training (nothing is trained)

    @property
    def folder(self) -> str:
        return f"{self.label}-{self.key}"


@dataclass
class Run:
    """One result.json: a trained unit's checkpoint (or a baseline) scored on the test split."""

    name: str
    task: str
    variant: Variant
    n: int | None
    seed: int | None
    unit: Unit | None
    cfg: Config  # the data options of the evaluation
    eval: dict[str, Any]
    spec: dict[str, Any]
    key: str


@dataclass
class Plan:
    recipe: Recipe
    runs: list[Run]
    units: list[Unit]  # every training, pre-trainings first, each once
    minutes: float  # the total training budget (0 = full scale)
    default_minutes: float
    quick: bool


def _config(base: str, overlays: Sequence[tuple[str, dict[str, Any]]], where: str,
            datasets: Sequence[str] | None = None, setting: str = "") -> Config:
    """A shipped or file config with ``TABLE.KEY = value`` overrides (on top of the unit's ``datasets`` and
    ``setting``); errors name the recipe and the override."""
    try:
        cfg = load_config(base)
    except ConfigError as e:
        raise ConfigError(f"{where}: config {base!r}: {e}") from None
    d = cfg.to_dict()
    if datasets is not None:  # the unit's datasets, each keeping its weight in the base config (others 1)
        t = d["train"]
        weight = dict(zip(t["datasets"], t["weights"], strict=True)) if t["weights"] else {}
        t["datasets"], t["setting"] = list(datasets), setting
        t["weights"] = [weight.get(name, 1.0) for name in datasets] if weight else []
    for label, over in overlays:
        for key, value in over.items():
            table, _, name = key.partition(".")
            if table not in d or not name or "." in name:
                raise ConfigError(f"{where}: {label}: {key!r} is not TABLE.KEY with TABLE one of model, mask, train")
            d[table][name] = copy.deepcopy(value)
    labels = " + ".join(label for label, over in overlays if over)
    return Config.from_dict(d, where=f"{where}" + (f" ({labels})" if labels else ""))


def plan(recipe: Recipe, *, minutes: float | None = None, seeds: int | None = None, quick: bool = False,
         test_split: str = "test", fingerprint: Callable[[Sequence[str]], str] | None = None,
         skip_tasks: Sequence[str] = ()) -> Plan:
    """Every run and training of ``recipe`` with its budget and key; checks every config before anything runs.

    ``minutes`` None: the recipe's default budget (the sum of the minutes of its distinct trainings); 0: full
    scale. ``seeds`` None: the recipe's (per variant, task or experiment); else every trained variant's. ``fingerprint`` gives a checksum of the named datasets' shards (keys then
    change when the data do). ``skip_tasks``: optional tasks the data cannot serve."""
    check_name(test_split, "--test-split")
    args = (recipe, seeds, test_split, fingerprint or (lambda names: ""), set(skip_tasks))
    _, units = _build(*args, scale=1.0, quick=False, capped=True, shipped=not quick)  # the default budget
    default = sum(u.share for u in units)
    total = default if minutes is None else minutes
    scale = total / default if default > 0 else 0.0
    runs, units = _build(*args, scale=scale, quick=quick, capped=total > 0 or quick, shipped=not quick)
    return Plan(recipe, runs, units, 0.0 if quick else total, default, quick)


def _build(r: Recipe, seeds: int | None, test_split: str, fp: Callable[[Sequence[str]], str], skip: set[str], *,
           scale: float, quick: bool, capped: bool, shipped: bool = True) -> tuple[list[Run], list[Unit]]:
    b = _Builder(r, seeds, test_split, fp, scale=scale, quick=quick, capped=capped, shipped=shipped)
    for tn, t in r.task.items():
        if tn not in skip:
            for v in r.variants_of(tn):
                b.add_variant(tn, t, v)
    return b.runs, sorted(b.units.values(), key=lambda u: u.init is not None)


class _Builder:
    """What :func:`_build` accumulates: the units (each once, by key), the pre-trainings by name, and the runs."""

    def __init__(self, r: Recipe, seeds: int | None, test_split: str, fp: Callable[[Sequence[str]], str], *,
                 scale: float, quick: bool, capped: bool, shipped: bool):
        self.r, self.seeds, self.test_split, self.fp = r, seeds, test_split, fp
        self.scale, self.quick, self.capped, self.shipped = scale, quick, capped, shipped
        self.where = r.where
        self.units: dict[str, Unit] = {}
        self.pre_units: dict[str, Unit] = {}
        self.runs: list[Run] = []
        self.by_variant: dict[tuple[str, str], list[Run]] = {}

    def sizes_of(self, t: Task) -> list[int | None]:
        if not t.sizes:
            return [None]
        return list(QUICK_SIZES[:len(t.sizes)]) if self.quick else list(t.sizes)

    def seeds_of(self, v: Variant, t: Task) -> list[int]:
        n = self.seeds or v.seeds or t.seeds or self.r.experiment.seeds  # --seeds, else the variant's, task's, recipe's
        return list(range(min(n, QUICK_SEEDS) if self.quick else n))

    def overlays(self, *parts: tuple[str, dict[str, Any], dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
        out = []
        for label, always, when_capped in parts:
            out.append((f"{label}.set", always))
            if self.capped:
                out.append((f"{label}.capped", when_capped))
        if self.quick:
            out.append(("--quick", QUICK_SET))
        return out

    def unit(self, label: str, model: str, cfg: Config, datasets: list[str], setting: str, init: Unit | None,
             mins: float, steps: int, share: float | None = None) -> Unit:
        cfg.validate(f"{self.where}: {label}")
        if self.quick:
            mins, steps = 0.0, QUICK_STEPS
        spec = {"model": model, "config": _keyed(cfg, init is not None), "datasets": list(datasets), "setting": setting,
                "init": init.key if init else None, "minutes": round(mins, 4), "max_steps": steps,
                "data": self.fp(datasets)}
        u = Unit(label, model, cfg, list(datasets), setting, init, mins, steps, spec, _key(spec),
                 mins if share is None else share)
        return self.units.setdefault(u.key, u)

    def budget(self, minutes: float, steps: int) -> tuple[float, int, float]:
        """(time cap, step budget, share of the budget) of a training with these default minutes and steps: a
        step budget trains exactly that many steps (scaled like the minutes), with no time cap, however loaded the
        machine; its minutes then only weigh it in the budget."""
        share = minutes * self.scale
        n = max(1, round(steps * self.scale)) if steps and self.scale else 0
        return (0.0 if n else share), n, share

    def pretrain(self, name: str) -> Unit:
        if name not in self.pre_units:
            p, label = self.r.pretrain[name], f"pretrain.{name}"
            if p.weights and self.shipped:  # shipped weights (under --quick: the table trained for two steps)
                try:
                    self.pre_units[name] = self.shipped_unit(p.weights)
                except ConfigError as e:
                    raise ConfigError(f"{self.where}: {label}.weights: {e} (mtm experiment {PRETRAINING} makes "
                                      "them)") from None
                return self.pre_units[name]
            cfg = _config(p.config, self.overlays((label, p.set, p.capped)), self.where, p.datasets, p.setting)
            cfg.train.seed = p.seed
            self.pre_units[name] = self.unit(f"pretrain-{name}", "mtm", cfg, p.datasets, p.setting, None,
                                             *self.budget(p.minutes, p.steps))
        return self.pre_units[name]

    def shipped_unit(self, name: str) -> Unit:
        """The shipped weights NAME as a finished pre-training, keyed by the file's sha256."""
        path = checkpoint_path(name)
        ck = load_checkpoint(path)
        spec = {"weights": name, "sha256": sha256_file(path), "step": ck.get("step")}
        u = Unit(f"weights-{name}", "mtm", Config.from_dict(ck["config"]), list(ck.get("datasets") or []),
                 ck.get("setting") or "", None, 0.0, 0, spec, _key(spec), 0.0, weights=name)
        return self.units.setdefault(u.key, u)

    def eval_options(self, t: Task, v: Variant) -> dict[str, Any]:
        """How a run of variant ``v`` on task ``t`` is scored (``mtm eval``'s options)."""
        return {"split": self.test_split, "dataset": t.dataset, "setting": t.setting, "scenes": t.eval_scenes,
                "windows": v.windows or t.windows, "inputs": list(v.inputs) or None,
                "pose_noise_std": v.pose_noise_std, "pose_keep_ratio": v.pose_keep_ratio,
                "checkpoint": v.checkpoint, "batch_size": QUICK_EVAL_BATCH if self.quick else t.batch_size,
                "max_batches": QUICK_EVAL_BATCHES if self.quick else 0}

    def trained(self, tn: str, t: Task, v: Variant) -> list[tuple[int | None, int | None, Unit | None, Config]]:
        """(N, seed, unit, config) of every training of a learned variant, one per size and seed."""
        parts = [(f"task.{tn}", t.set, t.capped), (f"variant {v.name}", v.set, v.capped)]
        todo: list[tuple[int | None, int | None, Unit | None, Config]] = []
        for n in self.sizes_of(t):
            for s in self.seeds_of(v, t):
                cfg = _config(v.config or t.config, self.overlays(*parts), self.where, [t.dataset], t.setting)
                tc = cfg.train
                tc.seed, tc.subset, tc.subset_seed, tc.subset_scenes = s, n or 0, s, t.scenes
                if v.model == "lstm":  # trajectory only, one deterministic output
                    cfg.model.modalities, cfg.model.predict_pose, cfg.model.k_modes = ["traj"], False, 1
                u = self.unit(f"{v.model}-{t.dataset}", v.model, cfg, [t.dataset], t.setting,
                              self.pretrain(v.init) if v.init else None,
                              *self.budget(v.minutes or t.minutes, v.steps or t.steps))
                todo.append((n, s, u, cfg))
        return todo

    def add_variant(self, tn: str, t: Task, v: Variant) -> None:
        """The runs of variant ``v`` on task ``tn``: a baseline's one, another variant's models re-scored
        (``model_of``), or one per trained size and seed."""
        ev = self.eval_options(t, v)
        if v.model in BASELINE_MODELS:
            base = v.config or t.config
            parts = [(f"task.{tn}", t.set, t.capped), (f"variant {v.name}", v.set, v.capped)]
            cfg = _config(base, self.overlays(*parts), self.where, [t.dataset], t.setting) if base else Config()
            todo: list[tuple[int | None, int | None, Unit | None, Config]] = [(None, None, None, cfg)]
        elif v.model_of:
            todo = [(src.n, src.seed, src.unit, src.cfg) for src in self.by_variant[(tn, v.model_of)]]
        else:
            todo = self.trained(tn, t, v)
        for n, s, u, cfg in todo:
            run_ev = {**ev, "test_mirror": True} if u is not None and cfg.model.test_mirror else ev
            name = ".".join([self.r.name, tn, v.name] + ([f"n{n}"] if n is not None else [])
                            + ([f"s{s}"] if s is not None else []))
            check_name(name, "run name", self.where)
            spec = {"experiment": self.r.name, "task": tn, "variant": v.name, "model": v.model, "n": n, "seed": s,
                    "train": u.key if u else None, "eval": run_ev, "quick": self.quick, "data": self.fp([t.dataset]),
                    "config": _keyed(cfg) if u is None else None}
            run = Run(name, tn, v, n, s, u, cfg, run_ev, spec, _key(spec))
            self.runs.append(run)
            self.by_variant.setdefault((tn, v.name), []).append(run)


def describe(p: Plan) -> list[str]:
    """The plan as lines: trainings with their budgets, then the runs."""
    desc = p.recipe.experiment.description
    budget = (f"{p.minutes:.1f} training minutes" if p.minutes else
              f"--quick ({QUICK_STEPS} steps per training)" if p.quick else "full scale (no time cap)")
    lines = [f"experiment {p.recipe.name}" + (f": {desc}" if desc else ""),
             f"budget: {budget} (the recipe's default: {p.default_minutes:.1f} training minutes)"]
    if p.recipe.experiment.data:
        lines.append(f"data: {p.recipe.experiment.data}")
    for u in p.units:
        if u.weights:
            lines.append(f"  start from the shipped weights {u.weights} (step {u.spec['step']:,}, sha256 "
                         f"{u.spec['sha256'][:12]}; nothing to train)")
            continue
        cap = f"{u.minutes:.2f} min" if u.minutes else f"{u.max_steps} steps" if u.max_steps else "config epochs"
        lines.append(f"  train {u.folder}: {u.model} on {', '.join(u.datasets)} ({cap})"
                     + (f", from {u.init.folder}" if u.init else ""))
    for run in p.runs:
        lines.append(f"  run {run.name}" + (f" <- {run.unit.folder}" if run.unit else " (baseline)"))
    return lines
