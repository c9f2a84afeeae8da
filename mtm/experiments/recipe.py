"""The recipe format of ``mtm experiment``, read and checked before anything runs.

A recipe is a TOML file (the shipped ones are ``mtm/experiments/NAME.toml``) with four kinds of table:

``[experiment]``
    ``description``, ``data`` (what OUT must hold, printed before the runs) and ``seeds`` (how many, 0..S-1).
``[pretrain.NAME]``
    a pre-training: ``config`` (a shipped config name or a path), ``datasets``, ``setting`` (empty: every setting),
    ``minutes`` (its training time at the recipe's default budget), ``steps`` (its optimiser steps at the default
    budget, as a run's: then exactly that many, its minutes only its share of ``--minutes``; 0: the minutes cap
    it), ``seed``, and config overrides ``set`` (always) and ``capped`` (only when time-capped). With
    ``weights`` (a name of shipped weights, ``mtm list-weights``) nothing is trained: the runs start from those
    weights (``config`` and ``datasets`` then say how they were made, and ``--quick`` trains that for two steps).
``[task.NAME]``
    what the runs train on and are scored on: one ``dataset`` and ``setting``, the training ``config`` with ``set``
    and ``capped``, the training sizes ``sizes`` (N windows, or with ``scenes`` N of the source's own benchmark
    scenes, drawn by seed; empty: all), the evaluation (``eval_scenes``, ``windows``: all or hri256), and for the
    report: ``metrics`` (dotted keys of the ``mtm eval --json`` object), ``labels``, ``headline`` (the metric set
    against the floor, default the first), ``ylabel``, ``floor`` (the variant that is the floor), ``plot`` (n, horizon or bar), ``[[task.NAME.reference]]`` (the
    paper's or the literature's numbers: ``name``, ``source``, ``values``) and ``[[task.NAME.claim]]`` (``text``,
    ``variant`` beats ``than`` on ``metric``: mean at most ``factor`` x theirs, at the sizes ``n_min``..``n_max``).
``[[variant]]``
    ``name`` and ``model`` (mtm, lstm, cv or zero-velocity), the ``tasks`` it runs on (empty: all), ``init`` (a
    pre-training, or empty: from scratch), ``config``/``set``/``capped`` over the task's, ``minutes`` (one run's
    training time at the default budget: its weight in the budget), ``steps`` (over the task's ``steps``: one run's
    optimiser steps at the default budget; with it the run trains exactly that many steps, its minutes giving only
    its share of ``--minutes`` and no time cap, so that variants compared with each other get equal training on a
    loaded machine), ``checkpoint`` (best or last), ``seeds`` (0: the
    experiment's), and evaluation inputs ``inputs``, ``pose_noise_std``, ``pose_keep_ratio``, ``windows``. A
    variant with ``model_of = "OTHER"`` trains nothing: it scores OTHER's models under its own evaluation options.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from unihumotion.paths import check_name

from ..config import MODALITIES, ConfigError, dataclass_from_table, read_toml

MODELS = ("mtm", "lstm", "cv", "zero-velocity")
BASELINE_MODELS = ("cv", "zero-velocity")
PLOTS = ("n", "horizon", "bar")
CHECKPOINTS = ("best", "last")
WINDOWS = ("all", "hri256")

@dataclass
class Reference:
    name: str = ""
    source: str = ""
    values: dict[str, float] = field(default_factory=dict)  # metric key -> published value
    plot: bool = True  # drawn in the figure (false for a number on another dataset, shown in the table only)


@dataclass
class Claim:
    text: str = ""
    variant: str = ""
    than: str = ""
    metric: str = ""
    factor: float = 1.0  # holds where mean(variant) < factor x mean(than) (at most, for factor != 1)
    n_min: int = 0  # 0 = no bound
    n_max: int = 0


@dataclass
class Pretrain:
    config: str = ""
    datasets: list[str] = field(default_factory=list)
    setting: str = ""
    minutes: float = 0.0
    steps: int = 0
    seed: int = 0
    set: dict[str, Any] = field(default_factory=dict)
    capped: dict[str, Any] = field(default_factory=dict)
    weights: str = ""  # shipped weights to start from instead of training (mtm/weights/NAME.pt)


@dataclass
class Task:
    dataset: str = ""
    setting: str = ""
    config: str = ""
    set: dict[str, Any] = field(default_factory=dict)
    capped: dict[str, Any] = field(default_factory=dict)
    sizes: list[int] = field(default_factory=list)
    scenes: bool = False
    minutes: float = 1.0  # one run's training minutes at the default budget, unless its variant says
    steps: int = 0  # one run's optimiser steps at the default budget, unless its variant says (0: minutes cap it)
    seeds: int = 0  # 0 = the experiment's, unless its variant says
    optional: bool = False  # skipped (with a line saying so) when OUT lacks its dataset, setting or test split
    eval_scenes: bool = False
    windows: str = "all"
    batch_size: int = 64
    metrics: list[str] = field(default_factory=lambda: ["ade", "fde"])
    labels: list[str] = field(default_factory=list)
    headline: str = ""  # the metric compared with the floor (default: the first)
    ylabel: str = ""
    floor: str = ""
    plot: str = "bar"
    reference: list[Reference] = field(default_factory=list)
    claim: list[Claim] = field(default_factory=list)


@dataclass
class Variant:
    name: str = ""
    model: str = "mtm"
    tasks: list[str] = field(default_factory=list)
    init: str = ""
    config: str = ""
    set: dict[str, Any] = field(default_factory=dict)
    capped: dict[str, Any] = field(default_factory=dict)
    minutes: float = 0.0  # 0 = the task's
    steps: int = 0  # 0 = the task's
    checkpoint: str = "best"
    seeds: int = 0
    model_of: str = ""
    inputs: list[str] = field(default_factory=list)
    pose_noise_std: float = 0.0
    pose_keep_ratio: float = 1.0
    windows: str = ""


@dataclass
class ExperimentInfo:
    description: str = ""
    data: str = ""
    seeds: int = 3


@dataclass
class Recipe:
    name: str
    where: str  # how errors name the file
    experiment: ExperimentInfo
    pretrain: dict[str, Pretrain]
    task: dict[str, Task]
    variant: list[Variant]
    raw: dict[str, Any]

    def variants_of(self, task: str) -> list[Variant]:
        return [v for v in self.variant if not v.tasks or task in v.tasks]

    def datasets(self) -> list[str]:
        names = [d for p in self.pretrain.values() for d in p.datasets] + [t.dataset for t in self.task.values()]
        return list(dict.fromkeys(names))


def recipe_from_dict(raw: dict[str, Any], name: str, where: str) -> Recipe:
    """Parse and check a recipe (types, names, references between tables); configs are checked by :func:`plan`."""
    known = ("experiment", "pretrain", "task", "variant")
    for key in raw:
        if key not in known:
            raise ConfigError(f"{where}: unknown table [{key}]; known: {', '.join(known)}")
    info = dataclass_from_table(ExperimentInfo, raw.get("experiment", {}), "experiment", where)
    for key, kind in (("pretrain", "pre-training"), ("task", "task")):
        if not isinstance(raw.get(key, {}), dict):
            raise ConfigError(f"{where}: [{key}] must hold tables [{key}.NAME], one per {kind}")
    pre = {check_name(k, "pre-training name", where): dataclass_from_table(Pretrain, v, f"pretrain.{k}", where)
           for k, v in raw.get("pretrain", {}).items()}
    tasks = {check_name(k, "task name", where): dataclass_from_table(Task, v, f"task.{k}", where)
             for k, v in raw.get("task", {}).items()}
    if not isinstance(raw.get("variant", []), list):
        raise ConfigError(f"{where}: variant must be an array of tables ([[variant]])")
    variants = [dataclass_from_table(Variant, v, f"variant[{i}]", where) for i, v in enumerate(raw.get("variant", []))]
    r = Recipe(name, where, info, pre, tasks, variants, raw)
    _check_recipe(r)
    return r


def _check_recipe(r: Recipe) -> None:
    """Every table of ``r`` checked; the first problem is one line naming the recipe file and the key."""
    need = _needing(r.where)
    need(r.experiment.seeds >= 1, "experiment.seeds must be >= 1")
    need(bool(r.task), "no [task.NAME] table: a recipe needs at least one task")
    need(bool(r.variant), "no [[variant]]: a recipe needs at least one variant")
    _check_pretrainings(r)
    _check_tasks(r)
    _check_variants(r)


def _needing(where: str) -> Callable[[bool, str], None]:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(f"{where}: {msg}")
    return need


def _check_pretrainings(r: Recipe) -> None:
    where, need = r.where, _needing(r.where)
    for name, p in r.pretrain.items():
        pre = f"pretrain.{name}"
        need(bool(p.config), f"{pre}.config is required (a shipped config name or a TOML path)")
        need(bool(p.datasets), f"{pre}.datasets must name at least one dataset")
        for d in p.datasets:
            check_name(d, f"{pre}.datasets entry", where)
        if p.setting:
            check_name(p.setting, f"{pre}.setting", where)
        need(p.minutes > 0 or bool(p.weights),
             f"{pre}.minutes must be > 0 (its training minutes at the default budget), or name shipped weights")
        need(p.steps >= 0 and p.seed >= 0, f"{pre}.steps and {pre}.seed must be >= 0")


def _check_tasks(r: Recipe) -> None:
    where, need = r.where, _needing(r.where)
    for name, t in r.task.items():
        pre = f"task.{name}"
        check_name(t.dataset, f"{pre}.dataset", where)
        check_name(t.setting, f"{pre}.setting", where)
        need(all(n >= 1 for n in t.sizes), f"{pre}.sizes must be >= 1")
        need(len(set(t.sizes)) == len(t.sizes), f"{pre}.sizes must not repeat")
        need(t.windows in WINDOWS, f"{pre}.windows must be one of {', '.join(WINDOWS)}")
        need(t.windows != "hri256" or t.dataset == "h36m", f"{pre}.windows = 'hri256' is Human3.6M's protocol")
        need(t.batch_size >= 1, f"{pre}.batch_size must be >= 1")
        need(t.minutes >= 0 and t.seeds >= 0 and t.steps >= 0, f"{pre}.minutes, .steps and .seeds must be >= 0")
        need(t.plot in PLOTS, f"{pre}.plot must be one of {', '.join(PLOTS)}")
        need(bool(t.metrics), f"{pre}.metrics must name at least one result key")
        need(not t.labels or len(t.labels) == len(t.metrics), f"{pre}.labels needs one label per metric")
        need(not t.headline or t.headline in t.metrics, f"{pre}.headline must be one of {pre}.metrics")
        names = [v.name for v in r.variants_of(name)]
        need(bool(names), f"no variant runs on task {name!r}")
        need(not t.floor or t.floor in names, f"{pre}.floor {t.floor!r} is not a variant of this task")
        for i, c in enumerate(t.claim):
            need(c.variant in names and c.than in names, f"{pre}.claim[{i}]: variant and than must be variants "
                 f"of this task ({', '.join(names)})")
            need(bool(c.metric) and c.factor > 0 and c.n_min >= 0 and c.n_max >= 0,
                 f"{pre}.claim[{i}]: metric is required, factor must be > 0, n_min and n_max >= 0")


def _check_variants(r: Recipe) -> None:
    where, need = r.where, _needing(r.where)
    seen: dict[tuple[str, str], int] = {}
    for i, v in enumerate(r.variant):
        pre = f"variant[{i}] ({v.name})"
        check_name(v.name, f"variant[{i}].name", where)
        need(v.model in MODELS, f"{pre}: model must be one of {', '.join(MODELS)}")
        for t in v.tasks:
            need(t in r.task, f"{pre}: unknown task {t!r}; tasks: {', '.join(r.task)}")
        for t in v.tasks or list(r.task):
            need((t, v.name) not in seen, f"{pre}: a second variant named {v.name!r} on task {t!r}")
            seen[(t, v.name)] = i
        need(v.checkpoint in CHECKPOINTS, f"{pre}: checkpoint must be one of {', '.join(CHECKPOINTS)}")
        need(v.windows in ("", *WINDOWS), f"{pre}: windows must be one of {', '.join(WINDOWS)}")
        need(all(m in MODALITIES for m in v.inputs), f"{pre}: inputs must be among {', '.join(MODALITIES)}")
        need(v.pose_noise_std >= 0 and 0 < v.pose_keep_ratio <= 1,
             f"{pre}: pose_noise_std must be >= 0 and pose_keep_ratio in (0, 1]")
        need(v.seeds >= 0 and v.steps >= 0, f"{pre}: seeds and steps must be >= 0")
        need(not v.init or v.init in r.pretrain, f"{pre}: init {v.init!r} is not a [pretrain.NAME] of this recipe")
        trains = v.model in ("mtm", "lstm") and not v.model_of
        if v.model_of:
            src = [w for w in r.variant[:i] if w.name == v.model_of]
            need(bool(src), f"{pre}: model_of {v.model_of!r} must name an earlier variant")
            need(src[0].model in ("mtm", "lstm") and not src[0].model_of,
                 f"{pre}: model_of {v.model_of!r} must name a variant that trains (mtm or lstm)")
            need(not v.init and v.model == src[0].model, f"{pre}: a model_of variant takes its model from "
                 f"{v.model_of!r}: give the same model and no init")
        if v.model in BASELINE_MODELS:
            need(not v.init, f"{pre}: a baseline has no init")
        if v.model == "lstm":
            need(not v.init, f"{pre}: the lstm baseline trains from scratch (no init)")
        need(v.minutes >= 0, f"{pre}: minutes must be >= 0 (0: the task's)")
        if trains:
            for t in v.tasks or list(r.task):
                need(v.minutes > 0 or r.task[t].minutes > 0, f"{pre}: no minutes for task {t!r} (the variant's "
                     "or the task's: one run's training minutes at the default budget)")
                need(bool(v.config or r.task[t].config), f"{pre}: no config for task {t!r} (task.{t}.config or "
                     "the variant's config)")


def load_recipe(name: str | Path) -> Recipe:
    """A shipped recipe by name (``few-shot``) or a TOML file; every problem is one line naming the file and key."""
    p = Path(name)
    if p.suffix != ".toml" and not p.exists():
        check_name(str(name), "experiment name")
        shipped = resources.files("mtm") / "experiments" / f"{name}.toml"
        if not shipped.is_file():
            raise ConfigError(f"no experiment {str(name)!r}; shipped: {', '.join(shipped_recipes())} "
                              "(or give a recipe's .toml path)")
        where, rname = f"mtm/experiments/{name}.toml", str(name)
        try:
            raw = tomllib.loads(shipped.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: not valid TOML: {e}") from None
    else:
        if not p.is_file():
            raise ConfigError(f"recipe file not found: {p}")
        raw = read_toml(p)
        where, rname = str(p), p.stem
        check_name(rname, "experiment name (the recipe file's stem)", where)
    return recipe_from_dict(raw, rname, where)


PRETRAINING = "pretrain"  # mtm/experiments/pretrain.toml: the shipped pre-training, run by mtm/experiments/pretraining.py


def shipped_recipes() -> list[str]:
    """Names of the runner's recipes in ``mtm/experiments/`` (the pre-training's has a runner of its own)."""
    folder = resources.files("mtm") / "experiments"
    return sorted(f.name[:-5] for f in folder.iterdir() if f.name.endswith(".toml") and f.name[:-5] != PRETRAINING)
