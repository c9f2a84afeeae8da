"""The experiment runner: ``mtm experiment NAME --data OUT --out DIR`` runs one recipe, run by run, resumably.

Layout of DIR: ``DIR/<run>/result.json`` per run (the ``mtm eval --json`` object plus ``experiment``, ``task``,
``variant``, ``n``, ``seed``, ``steps``, ``minutes``, the recipe and the run's spec), written atomically when the
run is done; ``DIR/train/<label>-<key>/`` per training (checkpoints and ``metrics.jsonl``; ``done.json`` once
finished), keyed by a hash of everything that decides it (config, data checksums, budget, the pre-training it
starts from), so that one pre-training (or one identical run) is shared by every experiment given the same DIR.
``DIR/train`` holds a ``.gitignore`` so that committing DIR commits the results and never the checkpoints.
Started again, a run whose result.json matches its spec is skipped, a training with ``done.json`` is reused, and a
training killed midway resumes from its ``last.pt`` with the minutes it has left.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from unihumotion.cliutil import dumps
from unihumotion.locking import lock_output
from unihumotion.paths import inside

from ..checkpoint import load_checkpoint
from ..config import ConfigError
from ..shipped import checkpoint_path
from .plan import Plan, Run, Unit, describe, plan
from .quick import make_quick_data
from .recipe import Task, load_recipe
from .records import data_fingerprint, portable


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot read ({type(e).__name__}); move it away to run it again", path) from None
    if not isinstance(obj, dict):
        raise ConfigError("not a JSON object; move it away to run it again", path)
    return obj


def _log_minutes(folder: Path) -> tuple[float, dict[str, Any] | None]:
    """Minutes trained so far from ``metrics.jsonl`` (a resumed run restarts its clock: segments are summed), and
    the summary when its last record is one (the training finished)."""
    path = folder / "metrics.jsonl"
    if not path.is_file():
        return 0.0, None
    total, seg, last = 0.0, 0.0, None
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill
            continue
        last = rec
        if "time" in rec:
            t = float(rec["time"])
            if t < seg:
                total, seg = total + seg, t
            seg = t
        elif "summary" in rec:
            total, seg = total + max(seg, 60 * float(rec["summary"].get("minutes", 0.0))), 0.0
    total += seg
    return total / 60, (last.get("summary") if isinstance(last, dict) and "summary" in last else None)


class Runner:
    """Runs a :class:`Plan` into an output folder (see the module docstring for the layout)."""

    def __init__(self, plan: Plan, ds: Any, out: str | Path, *, verify: bool = True, log: Callable[[str], None] = print):
        self.plan, self.ds, self.out, self.verify, self.log = plan, ds, Path(out), verify, log
        self.done: dict[str, dict[str, Any]] = {}

    def train(self, u: Unit) -> dict[str, Any]:
        """Train ``u`` (its pre-training first) unless done; resume it if it was killed; returns its done.json."""
        from ..model.lstm import LSTMBaseline
        from ..outputs import write_text_atomic, writing
        from ..training import train

        if u.key in self.done:
            return self.done[u.key]
        if u.weights:  # shipped weights: nothing to train (the plan read their step)
            self.done[u.key] = {"key": u.key, "label": u.label, "steps": int(u.spec["step"] or 0), "minutes": 0.0,
                                "weights": u.weights, "spec": u.spec}
            return self.done[u.key]
        init = self.train(u.init) if u.init else None
        root = self.out / "train"
        folder = inside(root, u.folder)
        with writing(root):
            root.mkdir(parents=True, exist_ok=True)
            if not (root / ".gitignore").exists():
                write_text_atomic(root / ".gitignore", "# checkpoints stay out of git; DIR/<run>/result.json go in\n*\n")
        with lock_output(folder):
            done = _read_json(folder / "done.json")
            if done is None or done.get("key") != u.key:
                # an ensemble (train.members > 1) trains in member-<i>/ and writes its own files at the end
                member0 = folder / "member-0" if u.cfg.train.members > 1 else folder
                trained, finished = _log_minutes(folder if (folder / "metrics.jsonl").is_file() else member0)
                if finished is None or not (folder / "last.pt").is_file():
                    resume = (folder / "last.pt").is_file() or (member0 / "last.pt").is_file()
                    left = (max(u.minutes - trained, 0.02) if resume else u.minutes) if u.minutes else 0.0
                    self.log(f"  {'resuming' if resume else 'training'} {u.folder} "
                             + (f"({left:.1f} of {u.minutes:.1f} min left)" if resume and u.minutes else
                                f"({u.minutes:.1f} min)" if u.minutes else f"(steps {u.max_steps or 'by epochs'})"))
                    write_text_atomic(folder / "train.json", dumps(u.spec) + "\n")
                    init_ck = (None if not u.init else checkpoint_path(u.init.weights) if u.init.weights
                               else self.out / "train" / u.init.folder / "best.pt")
                    train(self.ds, copy.deepcopy(u.cfg), folder, init=init_ck if not resume else None, resume=resume,
                          datasets=u.datasets, setting=u.setting, max_steps=u.max_steps, max_minutes=left,
                          progress=False, log=lambda m: self.log(f"    {m}"), verify=self.verify,
                          build=LSTMBaseline.from_config if u.model == "lstm" else None)
                    trained, finished = _log_minutes(folder)
                finished = finished or {}
                done = {"key": u.key, "label": u.label, "steps": int(finished.get("step", 0)),
                        "epoch": finished.get("epoch"), "minutes": round(trained, 3),
                        "stopped_by_time": finished.get("stopped_by_time"), "best_val": finished.get("best_val"),
                        "init": init["key"] if init else None, "spec": u.spec}
                write_text_atomic(folder / "done.json", dumps(done) + "\n")
        self.done[u.key] = done
        return done

    def evaluate(self, run: Run) -> dict[str, Any]:
        """Score ``run`` on its test split (the same harness as ``mtm eval``)."""
        from ..data import open_sources
        from ..evaluation.evaluate import evaluate_source
        from ..inference.loading import model_from_checkpoint
        from ..model.baselines import ConstantVelocity
        from ..model.lstm import LSTMBaseline

        ev = run.eval
        if run.unit is None:
            model, cfg, ck_rel, ck_step = ConstantVelocity(), run.cfg, None, None
        else:
            ck_rel = f"train/{run.unit.folder}/{ev['checkpoint']}.pt"
            ck = load_checkpoint(self.out / ck_rel)
            ck_step = ck.get("step")  # best.pt: the step it was chosen at (0: the starting weights)
            model, cfg = model_from_checkpoint(ck, self.out / ck_rel,
                                               build=LSTMBaseline.from_config if run.unit.model == "lstm" else None,
                                               test_mirror=bool(ev.get("test_mirror")))
        sources = open_sources(self.ds, ev["split"], [ev["dataset"]], ev["setting"], scenes=ev["scenes"],
                               verify=self.verify)
        if not sources:
            raise ConfigError(f"no {ev['split']!r} {'scenes' if ev['scenes'] else 'windows'} of {ev['dataset']} "
                              f"for setting {ev['setting']!r} in {self.ds.path} (convert the held-out files as "
                              f"{ev['split']!r}, or give --test-split)")
        res = evaluate_source(model, sources[0], cfg, batch_size=ev["batch_size"], inputs=ev["inputs"],
                              pose_noise_std=ev["pose_noise_std"], pose_keep_ratio=ev["pose_keep_ratio"],
                              max_batches=ev["max_batches"], windows=ev["windows"])  # ConfigError: HRI's windows do not fit
        res["checkpoint"], res["checkpoint_step"] = ck_rel, ck_step
        return res

    def run(self) -> list[dict[str, Any]]:
        """Every run of the plan, skipping those whose result.json matches; returns the results in plan order.
        Several processes can share one OUT: a run whose training another one holds is put off until the others
        are done, then waited for (its result is then usually there)."""
        p = self.plan
        for run in p.runs:  # refuse a result of another spec before anything runs (nothing is overwritten)
            path = inside(self.out, run.name) / "result.json"
            old = _read_json(path)
            if old is not None and old.get("spec_key") != run.key:
                raise ConfigError("made by another recipe, budget or data than this run's (spec_key "
                                  f"{old.get('spec_key')!r}, now {run.key!r}); use another --out, or move the "
                                  "run folder away to run it again", path)
        results: dict[int, dict[str, Any]] = {}
        todo = list(enumerate(p.runs))
        for first in (True, False):  # first pass: put off the runs whose training another process holds
            later = []
            for i, run in todo:
                head = f"[{i + 1}/{len(p.runs)}] {run.name}"
                old = _read_json(inside(self.out, run.name) / "result.json")
                if old is not None:
                    self.log(f"{head}: done before, kept")
                    results[i] = old
                elif first and self._held_elsewhere(run.unit):
                    self.log(f"{head}: put off (another process is training {run.unit.folder})")
                    later.append((i, run))
                else:
                    results[i] = self._run_one(run, head)
            todo = later
        return [results[i] for i in sorted(results)]

    def _held_elsewhere(self, u: Unit | None) -> bool:
        """Whether another ``mtm experiment`` on this OUT holds the training of ``u`` or of its pre-training."""
        from unihumotion.locking import held_elsewhere

        while u is not None:
            if u.key not in self.done and held_elsewhere(inside(self.out / "train", u.folder)):
                return True
            u = u.init
        return False

    def _run_one(self, run: Run, head: str) -> dict[str, Any]:
        """Train (unless done) and score ``run``, and write its result.json."""
        from ..outputs import write_text_atomic

        p = self.plan
        self.log(f"{head}:")
        done = self.train(run.unit) if run.unit else None
        res = self.evaluate(run)
        pre = self.done.get(run.unit.init.key) if run.unit and run.unit.init else None
        obj = {**res, "experiment": p.recipe.name, "task": run.task, "variant": run.variant.name,
               "model": run.variant.model, "n": run.n, "seed": run.seed,
               "steps": done["steps"] if done else 0, "minutes": done["minutes"] if done else 0.0,
               "pretrain": {"name": run.unit.init.label.removeprefix("pretrain-"), "key": pre["key"],
                            **({"weights": pre["weights"]} if pre.get("weights") else {}),
                            "steps": pre["steps"], "minutes": pre["minutes"]} if pre and run.unit else None,
               "test_split": run.eval["split"], "quick": p.quick, "spec_key": run.key, "spec": run.spec,
               "recipe": {"name": p.recipe.name, "file": portable(p.recipe.where), "budget_minutes": p.minutes,
                          "default_minutes": p.default_minutes, "tables": p.recipe.raw}}
        write_text_atomic(inside(self.out, run.name) / "result.json", dumps(obj) + "\n")
        self.log(f"{head}: " + _summary_line(obj, p.recipe.task[run.task].metrics))
        return obj


def _summary_line(r: dict[str, Any], metrics: Sequence[str]) -> str:
    from .report import lookup

    vals = [f"{m} {v:.4g}" for m in metrics if isinstance(v := lookup(r, m), (int, float))]
    return f"samples {r.get('samples')}, " + ", ".join(vals) + f"; trained {r['steps']} steps, {r['minutes']:.2f} min"


def _cannot_serve(ds: Any, t: Task, split: str) -> str:
    """Why OUT cannot train and score task ``t`` (empty when it can)."""
    if t.dataset not in ds.datasets:
        return f"no dataset {t.dataset!r}"
    for sp, scenes in (("train", t.scenes), (split, t.eval_scenes)):
        if sp not in ds.splits(t.dataset):
            return f"{t.dataset} has no {sp!r} split"
        have = ds.scene_settings(t.dataset, sp) if scenes else ds.settings(t.dataset, sp)
        if t.setting not in have:
            return f"{t.dataset}/{sp} has no {t.setting!r} {'scenes' if scenes else 'windows'}"
    return ""


def run_experiment(name: str | Path, data: str | Path | None, out: str | Path, *, minutes: float | None = None,
                   seeds: int | None = None, quick: bool = False, test_split: str = "test", verify: bool = True,
                   dry_run: bool = False, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """``mtm experiment``: load the recipe, plan it (checking every config), then run what is not done yet."""
    from ..data import open_data
    from ..outputs import check_writable_folder

    recipe = load_recipe(name)
    out = Path(out)
    check_writable_folder(out)
    if data is None:
        if not quick:
            raise ConfigError("--data OUT is required (only --quick makes its own synthetic data)")
        data = make_quick_data(out / "quick-data", recipe.datasets())
    ds = open_data(data, verify)
    skip = []
    for tn, t in recipe.task.items():
        why = _cannot_serve(ds, t, test_split)
        if why and t.optional:
            log(f"task {tn} skipped: {why}")
            skip.append(tn)
    needed = [t.dataset for tn, t in recipe.task.items() if tn not in skip]
    needed += [d for p in recipe.pretrain.values() if quick or not p.weights for d in p.datasets]
    missing = list(dict.fromkeys(d for d in needed if d not in ds.datasets))
    if missing:
        raise ConfigError(f"{recipe.where} needs dataset(s) {', '.join(missing)}, not in {data} (it has "
                          f"{', '.join(ds.datasets) or 'none'})" + (f"; {recipe.experiment.data}"
                                                                    if recipe.experiment.data else ""))
    p = plan(recipe, minutes=minutes, seeds=seeds, quick=quick, test_split=test_split,
             fingerprint=lambda names: data_fingerprint(ds, names), skip_tasks=skip)
    for line in describe(p):
        log(line)
    if dry_run:
        return []
    return Runner(p, ds, out, verify=verify, log=log).run()
