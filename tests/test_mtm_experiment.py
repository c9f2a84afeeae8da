"""The experiment runner and its report: every shipped recipe end to end with --quick (synthetic data), skipping
finished runs, resuming a killed training, budgets, recipe errors, few-shot subsets, the LSTM baseline, tables."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mtm.cli import main
from mtm.config import ConfigError, load_config
from mtm.data import Source, open_data, prepare, subset_sources
from mtm.experiments.plan import plan
from mtm.experiments.quick import make_quick_data
from mtm.experiments.recipe import load_recipe, shipped_recipes
from mtm.experiments.records import data_fingerprint
from mtm.experiments.report import write_report
from mtm.experiments.runner import Runner
from mtm.model.losses import compute_loss
from mtm.model.lstm import LSTMBaseline
from mtm.shipped import checkpoint_path
from mtm.synthetic import FakeWindowSet
from mtm.training import train
from unihumotion.shards import sha256_file

torch.set_num_threads(1)

RECIPES = ("few-shot", "h36m", "masking", "pose-for-trajectory", "pretrained-vs-specific")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    names = sorted({d for r in RECIPES for d in load_recipe(r).datasets()})
    return make_quick_data(tmp_path_factory.mktemp("experiment") / "data", names)


def _invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_line_error(r) -> str:
    """The one error line of a failed command (after what it printed of its plan, if anything), exit 2."""
    lines = r.output.strip().splitlines()
    errors = [x for x in lines if x.startswith("error: ")]
    assert r.exit_code == 2 and len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in r.output, r.output
    return errors[0]


def test_every_recipe_runs_quick_keeps_finished_runs_and_reports(quick_data: Path, tmp_path: Path) -> None:
    assert set(shipped_recipes()) == set(RECIPES)
    out = tmp_path / "runs"
    counts, outputs = {}, {}
    for name in RECIPES:
        r = _invoke("experiment", name, "--data", quick_data, "--out", out, "--quick")
        assert r.exit_code == 0, r.output
        outputs[name] = r.output
        counts[name] = len(re.findall(r"^\[\d+/\d+\] \S+: samples", r.output, re.M))
        assert counts[name] == len(list(out.glob(f"{name}.*/result.json")))
    for path in out.glob("*/result.json"):
        obj = json.loads(path.read_text())
        keys = {"experiment", "task", "variant", "model", "n", "seed", "recipe", "steps", "minutes", "spec_key",
                "samples", "test_split"}
        assert keys <= set(obj), (path, keys - set(obj))
        assert path.parent.name.startswith(obj["experiment"] + ".") and obj["samples"] > 0 and obj["quick"]
        assert obj["steps"] >= 1 if obj["model"] in ("mtm", "lstm") else obj["steps"] == 0
        assert obj["ade"] is not None or obj["action_mean"]["mpjpe_ms"]["1000"] is not None
        assert obj["recipe"]["tables"]["task"][obj["task"]]
        text = path.read_text()
        assert str(tmp_path) not in text and str(Path(__file__).resolve().parents[1]) not in text  # no machine paths
    few = [json.loads(p.read_text()) for p in out.glob("few-shot.*/result.json")]
    assert {r["variant"] for r in few} == {"pretrained", "scratch", "lstm", "cv"}
    assert {(r["n"], r["seed"]) for r in few if r["variant"] == "pretrained"} == {(4, 0), (4, 1), (8, 0), (8, 1)}
    assert all(r["pretrain"]["steps"] >= 1 for r in few if r["variant"] == "pretrained")
    # N scene records, not every window: of N = 4, one is held out to choose the checkpoint on (train.holdout)
    assert "trajnetpp/train/trajnetpp scenes (3)" in outputs["few-shot"]
    assert all(r["checkpoint"].endswith("/best.pt") and r["checkpoint_step"] is not None
               for r in few if r["variant"] != "cv")
    # few-shot and pretrained-vs-specific start from the shipped weights (under --quick, their [pretrain.dynamic]
    # table trained for two steps): each trained once and reused by all its runs
    pvs = [json.loads(p.read_text()) for p in out.glob("pretrained-vs-specific.*.pretrained.*/result.json")]
    assert pvs
    for runs in (few, pvs):
        keys = {r["pretrain"]["key"] for r in runs if r["variant"] == "pretrained"}
        assert len(keys) == 1 and len(list((out / "train").glob(f"pretrain-dynamic-{keys.pop()}"))) == 1
    assert (out / "train" / ".gitignore").read_text().strip().endswith("*")
    # robustness variants score the trained T + 3D P models, they train nothing
    noisy = json.loads((out / "pose-for-trajectory.h36m.t-pose3d-noise50.s0" / "result.json").read_text())
    clean = json.loads((out / "pose-for-trajectory.h36m.t-pose3d.s0" / "result.json").read_text())
    assert noisy["checkpoint"] == clean["checkpoint"] and noisy["pose_noise_std_mm"] == 50.0

    # started again: every finished run is kept, nothing trains or is rewritten
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/result.json")}
    r = _invoke("experiment", "few-shot", "--data", quick_data, "--out", out, "--quick")
    assert r.exit_code == 0, r.output
    assert r.output.count("done before, kept") == counts["few-shot"] and "  training " not in r.output
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())

    rep = tmp_path / "report"
    r = _invoke("report", out, "--out", rep)
    assert r.exit_code == 0, r.output
    md = (rep / "report.md").read_text()
    for name in RECIPES:
        assert f"## {name}: " in md
    assert "| cv (floor) |" in md and "| zero-velocity (floor) |" in md and "*HRI (Mao et al. 2020), published*" in md
    assert "--quick: synthetic data" in md and "Claims:" in md
    few_md = md.split("## few-shot: ")[1].split("\n## ")[0]  # the step each kept checkpoint was chosen at
    assert "| best.pt at step |" in few_md
    groups = {(j["experiment"], j["task"]) for j in (json.loads(p.read_text()) for p in out.glob("*/result.json"))}
    pngs = sorted(rep.glob("*.png"))
    assert {p.name for p in pngs} == {f"{e}.{t}.png" for e, t in groups}
    assert all(p.read_bytes()[:8] == PNG for p in pngs) and "![few-shot trajnetpp](few-shot.trajnetpp.png)" in md


def test_a_killed_training_resumes_from_its_last_checkpoint(quick_data: Path, tmp_path: Path) -> None:
    ds = open_data(quick_data)
    p = plan(load_recipe("few-shot"), quick=True, seeds=1, fingerprint=lambda names: data_fingerprint(ds, names))
    u = next(u for u in p.units if u.label == "pretrain-dynamic")
    folder = tmp_path / "train" / u.folder
    killed = train(ds, copy.deepcopy(u.cfg), folder, datasets=u.datasets, setting=u.setting, max_steps=u.max_steps,
                   stop_after=1, progress=False, log=lambda *_: None)  # what a kill after step 1 leaves
    assert killed["stopped"] and (folder / "last.pt").is_file() and not (folder / "done.json").exists()
    lines: list[str] = []
    done = Runner(p, ds, tmp_path, log=lines.append).train(u)
    assert any(line.strip().startswith(f"resuming {u.folder}") for line in lines), lines
    assert done["steps"] == u.max_steps == 2 and json.loads((folder / "done.json").read_text())["key"] == u.key
    steps = [json.loads(x).get("step") for x in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [s for s in steps if s is not None][:2] == [1, 2]  # the first segment's log is kept, then step 2
    again: list[str] = []
    assert Runner(p, ds, tmp_path, log=again.append).train(u) == done and not again  # done: reused as it is


HOLD = """
import pathlib, sys, time
from unihumotion.locking import lock_output
with lock_output(sys.argv[1]):
    print("held", flush=True)
    while not pathlib.Path(sys.argv[2]).exists():
        time.sleep(0.02)
"""


def test_two_runners_on_one_out_share_the_work(quick_data: Path, tmp_path: Path) -> None:
    """A run whose training another process holds is put off; the runner trains the next one, then comes back."""
    import subprocess
    import sys

    from unihumotion.locking import held_elsewhere, lock_output

    ds = open_data(quick_data)
    p = plan(load_recipe("h36m"), quick=True, seeds=2, fingerprint=lambda names: data_fingerprint(ds, names))
    s0, s1 = (next(r.unit for r in p.runs if r.seed == s and r.unit) for s in (0, 1))
    folder, release = tmp_path / "train" / s0.folder, tmp_path / "release"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), str(release)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n" and held_elsewhere(folder)
        lines: list[str] = []

        def log(line: str) -> None:
            lines.append(line)
            if "put off" in line:
                release.touch()  # the other process lets go; this one comes back to the run at the end

        results = Runner(p, ds, tmp_path, log=log).run()
    finally:
        release.touch()
        holder.wait(timeout=30)
    trained = [line.split()[1] for line in lines if line.strip().startswith("training mtm-")]
    assert trained == [s1.folder, s0.folder], lines  # s0 put off, s1 first
    assert any("put off (another process is training" in line for line in lines)
    assert [r["seed"] for r in results] == [r.seed for r in p.runs] and len(results) == len(p.runs)
    assert not held_elsewhere(folder)
    with lock_output(folder):
        assert not held_elsewhere(folder)  # this process's own lock is not another's


def test_a_changed_recipe_is_refused_and_its_results_are_kept(quick_data: Path, tmp_path: Path) -> None:
    recipe = tmp_path / "h36m.toml"
    text = (Path(__file__).resolve().parents[1] / "mtm" / "experiments" / "h36m.toml").read_text()
    recipe.write_text(text)
    out = tmp_path / "runs"
    assert _invoke("experiment", recipe, "--data", quick_data, "--out", out, "--quick").exit_code == 0
    before = {p: p.read_bytes() for p in out.glob("*/result.json")}
    assert text.count('windows = "hri256"') == 1
    recipe.write_text(text.replace('windows = "hri256"', 'windows = "all"'))  # another evaluation: another spec
    r = _invoke("experiment", recipe, "--data", quick_data, "--out", out, "--quick")
    assert "result.json: made by another recipe" in _one_line_error(r)
    assert "  training " not in r.output and "[1/4]" not in r.output  # refused before anything runs
    assert {p: p.read_bytes() for p in out.glob("*/result.json")} == before


def test_budgets_scale_with_minutes_and_the_suite_fits_two_hours() -> None:
    plans = {name: plan(load_recipe(name)) for name in RECIPES}
    few = plans["few-shot"]
    shipped = [u for u in few.units if u.weights]  # few-shot starts from the shipped weights: nothing pre-trained
    assert [(u.label, u.share, u.minutes) for u in shipped] == [("weights-pretrained", 0.0, 0.0)]
    assert shipped[0].spec["sha256"] == sha256_file(checkpoint_path("pretrained"))
    # pretrained-vs-specific and masking's dynamic arm start from the shipped weights too; every arm compared with
    # another trains the same steps with no time cap, the pre-trainings of masking's other arms the shipped piece's
    for name in ("pretrained-vs-specific", "masking"):
        units = plans[name].units
        assert [u.label for u in units if u.weights] == ["weights-pretrained"]
        assert not any(u.label == "pretrain-dynamic" for u in units)
        for task in ("trajnetpp", "h36m"):
            tuned = {(u.max_steps, u.minutes) for u in units if u.datasets == [task]}
            assert len(tuned) == 1 and tuned.pop()[1] == 0.0, (name, task)
    own = [u for u in plans["masking"].units if u.label.startswith("pretrain-")]
    assert sorted(u.label for u in own) == ["pretrain-fixed", "pretrain-modality", "pretrain-none"]
    assert {(u.max_steps, u.minutes, u.cfg.train.lr_drop_fraction) for u in own} == {(731, 0.0, 1.0)}
    assert [u.cfg.mask.enabled for u in own if u.label == "pretrain-none"] == [False]
    # a unit's datasets keep their weights in its base config (others 1): the shipped mix, or one dataset alone
    shipped_mix = load_config("pretrain").train
    assert all((u.cfg.train.datasets, u.cfg.train.weights) == (shipped_mix.datasets, shipped_mix.weights) for u in own)
    assert {tuple(u.cfg.train.weights) for u in plans["pretrained-vs-specific"].units if not u.weights} == {(1.0,)}
    # masking's dynamic arm on Trajnet++ is few-shot's pre-trained arm at N = 250: the same 3 trainings
    shared = {u.key for u in plans["masking"].units} & {u.key for u in few.units}
    assert sorted(u.label for u in few.units if u.key in shared) == ["mtm-trajnetpp"] * 3 + ["weights-pretrained"]
    distinct = {u.key: u.share for p in plans.values() for u in p.units}
    assert sum(distinct.values()) <= 360  # training minutes of the whole suite, on one thread (docs/results.md)
    h36m = plans["h36m"]
    assert len(h36m.units) == 1 and h36m.units[0].minutes == 30.0  # two tasks (256 windows, all) share one training
    scaled = plan(load_recipe("few-shot"), minutes=few.minutes / 2)
    assert len(scaled.units) == len(few.units)
    assert all(s.minutes == pytest.approx(d.minutes / 2) for s, d in zip(scaled.units, few.units))
    # fine-tunings have step budgets (paired variants train alike on a loaded machine): no time cap, steps scaled
    tuned = [u for u in few.units if not u.weights]
    assert {(u.model, u.max_steps, u.minutes) for u in tuned} == {("mtm", 120, 0.0), ("lstm", 500, 0.0)}
    assert {u.max_steps for u in scaled.units if not u.weights} == {60, 250}
    assert sum(u.share for u in scaled.units) == pytest.approx(few.minutes / 2)
    full = plan(load_recipe("few-shot"), minutes=0)
    assert all(u.minutes == 0 and u.max_steps == 0 for u in full.units)
    # at every scale the fine-tuned model has the shipped weights' backbone (only the head differs)
    backbone = ("d_model", "n_heads", "d_ff", "cmt_layers", "social_layers")
    for p in (few, full):
        pre = next(u for u in p.units if u.weights).cfg.model
        for u in p.units:
            if u.model == "mtm" and not u.weights:
                assert [getattr(u.cfg.model, k) for k in backbone] == [getattr(pre, k) for k in backbone]
    other = plan(load_recipe("few-shot"), fingerprint=lambda names: "other data")
    assert {u.key for u in other.units if not u.weights}.isdisjoint({u.key for u in few.units})


BASE = """[experiment]
seeds = 1

[task.t]
dataset = "trajnetpp"
setting = "trajnetpp"
config = "tiny"
floor = "cv"

[[variant]]
name = "m"

[[variant]]
name = "cv"
model = "cv"
"""


@pytest.mark.parametrize("text, needle", [
    ('[experiment]\nseeds = "3"\n', "experiment.seeds must be an integer"),
    (BASE + '\n[[variant]]\nname = "x"\nmodle = "mtm"\n', "unknown key variant[2].modle"),
    (BASE.replace('floor = "cv"', 'floor = "nope"'), "task.t.floor 'nope' is not a variant"),
    (BASE.replace('name = "m"', 'name = "m"\ninit = "pre"'), "init 'pre' is not a [pretrain.NAME]"),
    (BASE.replace('name = "m"', 'name = "../m"'), "invalid variant[0].name '../m'"),
    (BASE + '\n[task.t.set]\n"model.dmodel" = 3\n', "unknown key model.dmodel"),
    (BASE + '\n[task.t.set]\n"d_model" = 3\n', "task.t.set: 'd_model' is not TABLE.KEY"),
    (BASE + '\n[task.t.set]\n"model.d_model" = "64"\n', "model.d_model must be an integer"),
    (BASE.replace('config = "tiny"', 'config = "nosuch"'), "config 'nosuch'"),
    (BASE.replace("[[variant]]\nname = \"cv\"", "[[variant]]\nname = \"cv\"\nmodel_of = \"zz\""), "model_of 'zz'"),
    ("[[variant]\n", "not valid TOML"),
])
def test_bad_recipes_are_one_line_naming_the_file_and_key(quick_data: Path, tmp_path: Path, text: str,
                                                          needle: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    line = _one_line_error(_invoke("experiment", f, "--data", quick_data, "--out", tmp_path / "o", "--plan"))
    assert str(f) in line and needle in line, line
    assert not (tmp_path / "o").exists()


def test_unknown_experiment_and_missing_data_are_one_line(quick_data: Path, tmp_path: Path) -> None:
    line = _one_line_error(_invoke("experiment", "no-such", "--data", quick_data, "--out", tmp_path / "o"))
    assert "no experiment 'no-such'; shipped: few-shot, h36m" in line
    assert "--data OUT is required" in _one_line_error(_invoke("experiment", "h36m", "--out", tmp_path / "o"))
    empty = tmp_path / "out"
    make_quick_data(tmp_path, ["trajnetpp"])
    line = _one_line_error(_invoke("experiment", "h36m", "--data", empty, "--out", tmp_path / "o", "--plan"))
    assert "needs dataset(s) h36m" in line and "--local" in line  # what OUT must hold, from the recipe


def test_subsets_are_seeded_nested_and_checked() -> None:
    srcs = [Source("a", "train", "s", FakeWindowSet(n=30)), Source("b", "train", "s", FakeWindowSet(n=20, seed=1))]
    small, large, other = subset_sources(srcs, 10, 3), subset_sources(srcs, 25, 3), subset_sources(srcs, 10, 4)

    def kept(ss: list[Source]) -> set[tuple[str, int]]:
        return {(s.dataset, int(k)) for s in ss for k in s.windows.keep}

    assert sum(map(len, small)) == 10 and sum(map(len, large)) == 25
    assert kept(small) < kept(large) and kept(small) != kept(other) and kept(subset_sources(srcs, 10, 3)) == kept(small)
    s = small[0]
    got, want = s.windows.batch([0, 1]), s.windows.base.batch(s.windows.keep[[0, 1]])
    assert np.array_equal(got.ego, want.ego) and np.array_equal(got.data["traj"], want.data["traj"])
    assert subset_sources(srcs, 0, 0) == srcs
    with pytest.raises(ConfigError, match="train.subset = 51, but only 50 training windows"):
        subset_sources(srcs, 51, 0)
    # a held-out part: the two parts are disjoint and make up the subset; the training part is nested across N
    fit, held = subset_sources(srcs, 25, 3, slice(0, 20)), subset_sources(srcs, 25, 3, slice(20, 25))
    assert sum(map(len, fit)) == 20 and sum(map(len, held)) == 5
    assert kept(fit) | kept(held) == kept(large) and not kept(fit) & kept(held)
    assert kept(subset_sources(srcs, 10, 3, slice(0, 8))) < kept(fit)


def test_lstm_baseline_learns_and_reads_its_neighbours() -> None:
    cfg = load_config("tiny")
    cfg.model.modalities, cfg.model.k_modes, cfg.model.predict_pose = ["traj"], 1, False
    ws = FakeWindowSet(n=16, agents=3, obs=8, pred=12, fps=2.5, modalities=("traj",))
    b = prepare(ws.batch(range(16)), cfg)
    torch.manual_seed(0)
    m = LSTMBaseline.from_config(cfg)
    out = m(b)
    assert out["traj"].shape == (16, 12, 1, 2) and out["scores"].shape == (16, 1)
    b2 = prepare(ws.batch(range(16)), cfg)
    b2.x["traj"][:, 1] += 3.0  # a neighbour elsewhere: another prediction
    assert not torch.allclose(m(b2)["traj"], out["traj"])
    b2.agent_mask[:, 1:] = False  # absent neighbours: their values do not count
    b3 = prepare(ws.batch(range(16)), cfg)
    b3.agent_mask[:, 1:] = False
    assert torch.allclose(m(b2)["traj"], m(b3)["traj"])
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    first = float(compute_loss(m(b), b, cfg.train)[0].detach())
    for _ in range(80):
        loss, _ = compute_loss(m(b), b, cfg.train)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first


def _recipe_tables() -> dict:
    return {"experiment": {"description": "a hand-made experiment"},
            "task": {"t": {"dataset": "trajnetpp", "setting": "trajnetpp", "config": "tiny", "sizes": [10, 20],
                           "metrics": ["ade", "fde"], "floor": "cv", "plot": "n",
                           "reference": [{"name": "paper", "source": "somewhere", "values": {"ade": 0.5}}],
                           "claim": [{"text": "a beats cv", "variant": "a", "than": "cv", "metric": "ade"},
                                     {"text": "a beats cv from 20", "variant": "a", "than": "cv", "metric": "ade",
                                      "n_min": 20},
                                     {"text": "b beats cv", "variant": "b", "than": "cv", "metric": "ade"}]}},
            "variant": [{"name": "a"}, {"name": "b"}, {"name": "cv", "model": "cv"}]}


def test_claim_values_that_round_alike_get_the_digits_that_tell_them_apart() -> None:
    from mtm.experiments.report import _apart

    assert _apart(0.05712, 0.05731) == ("0.0571", "0.0573")
    assert _apart(124.41, 124.44) == ("124.41", "124.44")
    assert _apart(0.5, 0.7) == ("0.500", "0.700") and _apart(0.5, 0.5) == ("0.500", "0.500")


def test_report_tables_spread_floor_references_and_claims(tmp_path: Path) -> None:
    runs = tmp_path / "runs"

    def put(variant: str, n: int | None, seed: int | None, ade: float, fde: float, model: str = "mtm") -> None:
        name = ".".join(["e", "t", variant] + ([f"n{n}"] if n else []) + ([f"s{seed}"] if seed is not None else []))
        (runs / name).mkdir(parents=True)
        (runs / name / "result.json").write_text(json.dumps({
            "experiment": "e", "task": "t", "variant": variant, "model": model, "n": n, "seed": seed, "ade": ade,
            "fde": fde, "steps": 10 if model == "mtm" else 0, "minutes": 0.5, "samples": 7, "dataset": "trajnetpp",
            "setting": "trajnetpp", "test_split": "test", "recipe": {"tables": _recipe_tables()}}))

    put("a", 10, 0, 1.0, 2.0)
    put("a", 10, 1, 1.2, 2.2)
    put("a", 20, 0, 0.7, 1.4)
    put("a", 20, 1, 0.9, 1.6)
    put("b", 10, 0, 0.5, 1.0)  # one seed, against a floor without seeds: far ahead, but no spread to judge by
    put("cv", None, None, 0.9, 1.8, model="cv")
    report, png = write_report([runs], tmp_path / "rep")
    md = report.read_text()
    assert "| a | 10 | 0, 1 | 1.100 ± 0.141 | 2.100 ± 0.141 | 1.222 | 10 | 0.50 |" in md
    assert "| a | 20 | 0, 1 | 0.800 ± 0.141 | 1.500 ± 0.141 | 0.889 | 10 | 0.50 |" in md
    assert "| cv (floor) | - | - | 0.900 | 1.800 | 1.000 | - | - |" in md
    assert "| *paper* |  |  | 0.500 | - |" in md and "*paper*: somewhere" in md
    # N = 20: 0.1 ahead, with a sample standard deviation of 0.141 over the seeds: a difference that decides nothing
    assert "- a beats cv (ade, a vs cv): **does not hold; inconclusive in part**; not met at N = 10: 1.100 vs " \
           "0.900; N = 20: 0.800 vs 0.900 (inconclusive: within the seeds' spread)." in md
    assert "- a beats cv from 20 (ade, a vs cv): **inconclusive**; N = 20: 0.800 vs 0.900 " \
           "(inconclusive: within the seeds' spread)." in md
    assert "- b beats cv (ade, b vs cv): **inconclusive**; N = 10: 0.500 vs 0.900 (inconclusive: one seed, no " \
           "spread)." in md
    assert png.name == "e.t.png" and png.read_bytes()[:8] == PNG
    (runs / "e.t.a.n10.s0" / "result.json").write_text("{not json")
    line = _one_line_error(_invoke("report", runs, "--out", tmp_path / "rep2"))
    assert "e.t.a.n10.s0/result.json: cannot read a run result" in line


def test_report_names_the_weights_a_task_started_from(tmp_path: Path) -> None:
    """Shipped weights by name with their model card; a checkpoint file by its path, with no card."""
    for i, weights in enumerate(["pretrained", "results/pretrain/last.pt"]):
        run = tmp_path / f"runs{i}" / "e.t.a.n10.s0"
        run.mkdir(parents=True)
        run.joinpath("result.json").write_text(json.dumps({
            "experiment": "e", "task": "t", "variant": "a", "model": "mtm", "n": 10, "seed": 0, "ade": 1.0,
            "fde": 2.0, "steps": 10, "minutes": 0.5, "samples": 7, "dataset": "trajnetpp", "setting": "trajnetpp",
            "test_split": "test", "recipe": {"tables": _recipe_tables()},
            "pretrain": {"weights": weights, "steps": 3500}}))
        md = write_report([run.parent], tmp_path / f"rep{i}")[0].read_text()
        assert ("Starts from the shipped weights `pretrained` (3,500 pre-training steps; mtm/weights/pretrained.md)."
                if i == 0 else "Starts from the checkpoint `results/pretrain/last.pt` (3,500 pre-training steps).") in md


def test_a_config_field_added_later_keeps_the_keys_of_earlier_results() -> None:
    """Fields in LATER_FIELDS are keyed only when not at the value the recorded results had, so adding an option
    (or changing a default) does not orphan those results; INFERENCE_FIELDS are never keyed."""
    from mtm.config import Config
    from mtm.experiments.plan import INFERENCE_FIELDS, LATER_FIELDS, _key, _keyed

    cfg = Config()
    for (table, name), recorded in LATER_FIELDS.items():  # the value the recorded results had
        setattr(getattr(cfg, table), name, recorded)
        assert name not in _keyed(cfg)[table]
    old = cfg.to_dict()
    for table, name in [*LATER_FIELDS, *INFERENCE_FIELDS]:
        del old[table][name]
    old["model"]["anchor_time_scale"] = False  # a field removed since (mtm.config.REMOVED), as those results had it
    assert _key({"config": _keyed(cfg)}) == _key({"config": old})  # the key a result had before the field existed
    cfg.model.pose_history_knots = 10
    assert _keyed(cfg)["model"]["pose_history_knots"] == 10 and _key({"config": _keyed(cfg)}) != _key({"config": old})


@pytest.mark.parametrize("result", ["experiments/h36m.h36m.zero-velocity",  # pose history as mean velocities
                                    "few-shot-pretrained/few-shot.trajnetpp.scratch.n100.s0",
                                    "few-shot-pretrained/few-shot.trajnetpp.pretrained.n100.s0"])
def test_the_removed_options_keep_the_keys_of_the_results_recorded_with_them(result: str) -> None:
    """A committed result, planned again from the recipe it records at its budget and data: the same key, though
    its config was keyed with model.anchor_time_scale and model.pose_history_rates (mtm.config.REMOVED), which this
    version no longer has."""
    from mtm.experiments.recipe import recipe_from_dict

    d = json.loads((Path(__file__).resolve().parents[1] / "results" / result / "result.json").read_text())
    rec = d["recipe"]
    p = plan(recipe_from_dict(rec["tables"], rec["name"], rec["file"]), minutes=rec["budget_minutes"],
             fingerprint=lambda names: d["spec"]["data"])
    run = next(r for r in p.runs if (r.task, r.variant.name, r.n, r.seed) == (d["task"], d["variant"], d["n"], d["seed"]))
    assert run.key == d["spec_key"]


def test_train_init_heads_is_keyed_only_where_it_can_act() -> None:
    """train.init_heads decides how a one-mode trajectory head starts from an init checkpoint: a training without an
    init, or without such a head, keeps its key whatever it says; a fine-tuning with one is keyed by it."""
    from mtm.config import Config
    from mtm.experiments.plan import _key, _keyed

    def key(init_heads: str, init: bool, k_modes: int = 1, predict_traj: bool = True) -> str:
        cfg = Config()
        cfg.train.init_heads, cfg.model.k_modes, cfg.model.predict_traj = init_heads, k_modes, predict_traj
        return _key({"config": _keyed(cfg, init)})

    assert key("mode_mean", False) == key("random", False)
    assert key("mode_mean", True, k_modes=6) == key("random", True, k_modes=6)
    assert key("mode_mean", True, predict_traj=False) == key("random", True, predict_traj=False)
    assert key("mode_mean", True) != key("random", True)
    assert key("random", True) == key("random", False)  # "random" is what the recorded fine-tunings did


def test_an_inference_field_reuses_the_training_and_rekeys_the_evaluation() -> None:
    """model.test_mirror changes how a trained model predicts, not its training: the recipe's trainings keep their
    keys (their checkpoints are reused), and its runs are scored again."""
    base = plan(load_recipe("h36m"), quick=True)
    recipe = load_recipe("h36m")
    for t in recipe.task.values():
        t.set["model.test_mirror"] = not load_config("h36m").model.test_mirror
    flipped = plan(recipe, quick=True)
    assert [u.key for u in flipped.units] == [u.key for u in base.units]
    trained = [(a, b) for a, b in zip(base.runs, flipped.runs) if a.unit is not None]
    assert trained and all(a.key != b.key for a, b in trained)
    assert all(a.key == b.key for a, b in zip(base.runs, flipped.runs) if a.unit is None)  # the floor stays
