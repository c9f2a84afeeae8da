"""A new user's first hour (issue 28): the README's quick start runs as written, in its order; `mtm eval --json` has
one shape; a checkpoint is scored on its own frame settings; `--max-minutes` bounds the whole command; every path
argument is checked by our code (one line); the wording; the demo's table; the set-up's PyTorch index."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from mtm.cli import main as mtm_main

from .conftest import REPO, one_error_line, run_inprocess


def quickstart_commands() -> list[list[str]]:
    """The argv of every line of the README's quick-start block (comments dropped), in order."""
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Quick start\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README: no ```bash block under ## Quick start"
    return [shlex.split(line, comments=True) for line in block.group(1).splitlines() if line.strip()]


def _run(argv: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> tuple[str, str]:
    """One README line through the tool's real entry point, in this process: (stdout, stderr); it must succeed."""
    tool, args = argv[0], argv[1:]
    assert tool in ("unihumotion", "mtm"), f"README quick start: {shlex.join(argv)} is not one of our commands"
    if tool == "unihumotion":
        code, out, err, _ = run_inprocess(monkeypatch, capsys, *args)
        assert code == 0, f"{shlex.join(argv)}\n{out}\n{err}"
        return out, err
    r = CliRunner().invoke(mtm_main, args)
    assert r.exit_code == 0, f"{shlex.join(argv)}\n{r.output}"
    return r.stdout, r.stderr


def test_readme_quickstart_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    outputs = {}
    for argv in quickstart_commands():
        outputs[shlex.join(argv)] = _run(argv, monkeypatch, capsys)
    ck_eval = next(v for k, v in outputs.items() if k.startswith("mtm eval --checkpoint"))
    cv_eval = next(v for k, v in outputs.items() if k.startswith("mtm eval --model cv"))
    ck, cv = json.loads(ck_eval[0]), json.loads(cv_eval[0])
    assert {r["dataset"] for r in ck["results"]} == {"trajnetpp"}  # the checkpoint's dataset only ...
    assert any(s["source"].startswith("jta/test/") for s in ck["skipped"]) and "skipped jta/test/" in ck_eval[1]
    assert {r["dataset"] for r in cv["results"]} == {"trajnetpp", "jta"}  # ... a baseline scores every one
    assert (tmp_path / "tp" / "test" / "synth_crowd_0001.ndjson").is_file()
    assert (tmp_path / "scene.html").stat().st_size > 0 and (tmp_path / "predictions.parquet").is_file()
    convert = next(v for k, v in outputs.items() if k.startswith("unihumotion convert trajnetpp"))
    assert "trajnetpp: 2 sequences," in convert[0]


# --- one JSON shape, settings checked against the checkpoint ---------------------------------------------------------

@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(OUT, checkpoint): Trajnet++ (one file held out as test) and NBA (windows of both its settings, the same
    frames) in one OUT, and a tiny model trained two steps on Trajnet++ alone (no --datasets)."""
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter
    from unihumotion.rewindow import rebuild_windows

    from .conftest import train_tiny

    root = tmp_path_factory.mktemp("mixed")
    get_converter("trajnetpp").synthesize(root / "raw_tp", seed=0, size=2, frames=200, agents=8)
    get_converter("nba").synthesize(root / "raw_nba", seed=0, size=1)
    convert_dataset("trajnetpp", root / "raw_tp", root / "tp_only", split=["synth_crowd_0001=test"])
    ck = train_tiny(root / "tp_only", root / "run", "trajnetpp")
    convert_dataset("trajnetpp", root / "raw_tp", root / "out", split=["synth_crowd_0001=test"])
    convert_dataset("nba", root / "raw_nba", root / "out")
    rebuild_windows(root / "out", ["default"], datasets=["nba"])  # nba/test/default: the same windows as nba/test/nba
    return root / "out", ck


def _eval(*args: object) -> tuple[dict, str]:
    r = CliRunner().invoke(mtm_main, ["eval", *map(str, args), "--json", "--batch-size", "16"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout), r.stderr


def test_eval_json_has_one_shape_for_checkpoints_and_baselines(mixed: tuple[Path, Path]) -> None:
    out, ck = mixed
    model, model_err = _eval("--checkpoint", ck, "--data", out)
    base, _ = _eval("--model", "cv", "--data", out)
    for obj in (model, base):
        assert {"results", "model", "split", "skipped"} <= set(obj)
        for r in obj["results"]:
            assert {"dataset", "split", "setting", "model", "samples", "k", "ade", "fde", "min_ade"} <= set(r)
    names = [f"{r['dataset']}/{r['split']}/{r['setting']}" for r in base["results"]]
    assert len(names) == len(set(names)) and "nba/test/default" not in names  # no duplicate rows
    assert {"source": "nba/test/default", "reason": "the same windows as nba/test/nba"} in base["skipped"]
    # one result: the flat keys of the last release are still there, with one deprecation line on stderr
    assert [r["dataset"] for r in model["results"]] == ["trajnetpp"] and model["ade"] == model["results"][0]["ade"]
    assert sum("deprecated" in line for line in model_err.splitlines()) == 1


def test_a_trajnetpp_checkpoint_scores_trajnetpp_only_and_names_what_it_skips(mixed: tuple[Path, Path],
                                                                              tmp_path: Path) -> None:
    out, ck = mixed
    obj, err = _eval("--checkpoint", ck, "--data", out)
    assert [r["source"] if "source" in r else r["dataset"] for r in obj["results"]] == ["trajnetpp"]
    assert {s["source"] for s in obj["skipped"]} == {"nba/test/nba", "nba/test/default"}
    line = next(x for x in err.splitlines() if x.startswith("skipped "))
    assert "nba/test/nba" in line and "10 + 20 frames at 5 fps" in line and "--any-setting" in line
    assert "warning" not in err.replace("warning: the flat", "")
    # opted in: scored, one warning line naming the setting unlike training's, still no duplicate row
    obj, err = _eval("--checkpoint", ck, "--data", out, "--any-setting")
    assert sorted(f"{r['dataset']}/{r['setting']}" for r in obj["results"]) == ["nba/nba", "trajnetpp/trajnetpp"]
    assert len([x for x in err.splitlines() if x.startswith("warning: scoring frame setting")]) == 1
    obj, err = _eval("--checkpoint", ck, "--data", out, "--setting", "nba")
    assert [r["setting"] for r in obj["results"]] == ["nba"] and "not trained on" in err
    # mtm predict: the same choice
    r = CliRunner().invoke(mtm_main, ["predict", "--checkpoint", str(ck), "--data", str(out), "-o",
                                      str(tmp_path / "p.parquet"), "--json"])
    assert r.exit_code == 0 and "skipped nba/test/" in r.stderr, r.output
    import pyarrow.parquet as pq

    assert set(pq.read_table(tmp_path / "p.parquet").column("dataset").to_pylist()) == {"trajnetpp"}


def test_a_dataset_without_the_split_is_named_with_the_reason(mixed: tuple[Path, Path], tmp_path: Path) -> None:
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    for name in ("nba", "eth_ucy"):  # synthetic ETH/UCY of one file: a train split only
        get_converter(name).synthesize(tmp_path / name, seed=0, size=1)
        convert_dataset(name, tmp_path / name, tmp_path / "out")
    obj, err = _eval("--model", "cv", "--data", tmp_path / "out")
    assert [r["dataset"] for r in obj["results"]] == ["nba"]
    assert {"source": "eth_ucy/test", "reason": "no 'test' split; eth_ucy has train"} in obj["skipped"]
    assert "skipped eth_ucy/test (no 'test' split; eth_ucy has train)" in err
    r = CliRunner().invoke(mtm_main, ["predict", "--checkpoint", str(mixed[1]), "--data", str(tmp_path / "out"),
                                      "--any-setting", "-o", str(tmp_path / "p.parquet")])
    assert r.exit_code == 0 and "eth_ucy/test (no 'test' split; eth_ucy has train)" in r.stderr, r.output


@pytest.mark.parametrize("val_cost", [0.5, 4.0])  # a final validation that fits its reserve, and one cut short
def test_max_minutes_bounds_the_whole_command(mixed: tuple[Path, Path], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch, val_cost: float) -> None:
    """`--max-minutes 1` on a clock of our own (no wall time measured): each training batch moves it on by 2 s, each
    validation batch by ``val_cost`` s, each save by 1 s, data opening by 5 s. The call ends within the minute,
    its final validation and saves included, and the summary says what ran."""
    from types import SimpleNamespace

    import mtm.data
    import mtm.evaluation.evaluate
    import mtm.training.loop
    from mtm.config import load_config
    from mtm.training import train

    now = [1e9]

    def costs(fn, seconds: float):
        def wrapped(*a, **k):
            now[0] += seconds
            return fn(*a, **k)
        return wrapped

    clock = SimpleNamespace(time=lambda: now[0])
    loop = mtm.training.loop
    monkeypatch.setattr(loop, "time", clock)
    monkeypatch.setattr(mtm.evaluation.evaluate, "time", clock)
    monkeypatch.setattr(loop, "load_batch", costs(loop.load_batch, 2.0))
    monkeypatch.setattr(mtm.data, "load_batch", costs(mtm.data.load_batch, val_cost))  # the validation's batches
    monkeypatch.setattr(loop, "save_atomic", costs(loop.save_atomic, 1.0))
    monkeypatch.setattr(loop.TrainData, "open", costs(loop.TrainData.open, 5.0))
    cfg = load_config("tiny")
    cfg.train.batch_size, cfg.train.val_split, cfg.train.save_every = 8, "test", 0  # validate on the test split
    started = now[0]
    s = train(mixed[0], cfg, tmp_path / "run", datasets=["trajnetpp"], max_minutes=1, progress=False,
              log=lambda *_: None, started=started)
    assert now[0] - started <= 60 and s["wall_minutes"] == (now[0] - started) / 60  # the whole call, in the minute
    assert s["stopped_by_time"] and s["step"] > 5 and 0 < s["epochs"] < s["epoch"] + 1  # epochs: a fraction
    assert (s["final_validation"] == "full") == (val_cost < 1) and (tmp_path / "run" / "best.pt").is_file()


def test_train_summary_line_says_what_ran(mixed: tuple[Path, Path], tmp_path: Path) -> None:
    r = CliRunner().invoke(mtm_main, ["train", "--data", str(mixed[0]), "--config", "tiny", "--max-steps", "3",
                                      "--datasets", "trajnetpp", "--out", str(tmp_path / "run"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert re.search(r"trained 3 steps \(\d+\.\d\d epochs\) in \d+\.\d\d min;", r.stdout), r.stdout


# --- one error style for every path argument ------------------------------------------------------------------------

def test_every_path_argument_is_one_line(mixed: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture) -> None:
    missing, afile, adir, data = tmp_path / "missing", tmp_path / "a_file", tmp_path / "a_dir", mixed[0]
    afile.write_text("x\n")
    adir.mkdir()
    uh = [  # (argv, the path named): a missing or a wrong-kind path, one per path argument
        (["convert", "trajnetpp", missing, adir / "out"], missing), (["convert", "trajnetpp", adir, afile], afile),
        (["convert", "amass", adir, adir / "o", "--skeleton", missing], missing),
        (["convert", "amass", adir, adir / "o", "--body-model", adir], adir),
        (["stats", missing], missing), (["stats", afile], afile), (["validate", afile], afile),
        (["windows", missing, "--setting", "default"], missing), (["synth", "jta", afile], afile),
        (["merge", afile, adir, adir / "o"], afile), (["reformat", missing, "--to", "hdf5", adir / "d"], missing),
        (["reformat", adir, "--to", "hdf5", afile], afile), (["export", "trajnetpp", afile, adir / "d"], afile),
        (["export", "trajnetpp", adir, afile], afile), (["view", missing, "--dataset", "a", "-o", adir / "v.html"], missing),
        (["view", adir, "--dataset", "a", "-o", adir], adir),
        (["view", adir, "--dataset", "a", "--predictions", missing, "-o", adir / "v.html"], missing),
        (["docs", "--docs-dir", afile], afile),
    ]
    for argv, path in uh:
        code, out, err, _ = run_inprocess(monkeypatch, capsys, *argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], (argv, err)
    mt = [
        (["train", "--data", missing], missing), (["train", "--data", afile], afile),
        (["train", "--data", adir, "-o", afile], afile), (["eval", "--model", "cv", "--data", afile], afile),
        (["eval", "--checkpoint", missing, "--data", data], missing), (["eval", "--checkpoint", adir, "--data", data], adir),
        (["eval", "--model", "cv", "--config", missing, "--data", data], missing),
        (["train", "--data", data, "--init", missing, "-o", adir / "r"], missing),
        (["train", "--data", data, "--config", missing, "-o", adir / "r"], missing),
        (["predict", "--checkpoint", missing, "--data", data, "-o", adir / "p.parquet"], missing),
        (["predict", "--checkpoint", afile, "--data", missing, "-o", adir / "p.parquet"], missing),
        (["plot", "--data", missing], missing), (["plot", "--data", adir, "-o", adir], adir),
        (["plot", "--data", adir, "--gif", adir], adir), (["experiment", "few-shot", "--data", afile, "-o", adir], afile),
        (["experiment", "few-shot", "-o", afile], afile), (["ensemble", missing, "-o", adir / "e.pt"], missing),
        (["ensemble", afile, "-o", adir], adir), (["report", missing], missing), (["report", adir, "-o", afile], afile),
        (["navigate", "simulate", "--episodes", "1", "-o", afile], afile),
        (["navigate", "run", "--gif", adir], adir), (["navigate", "run", "-o", adir], adir),
    ]
    for argv, path in mt:
        line = one_error_line(CliRunner().invoke(mtm_main, [str(a) for a in argv]))
        assert str(path) in line, (argv, line)


# --- wording --------------------------------------------------------------------------------------------------------

def test_windows_error_names_the_dataset_and_suggests_datasets(mixed: tuple[Path, Path], tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch,
                                                               capsys: pytest.CaptureFixture) -> None:
    import shutil

    out = tmp_path / "out"
    shutil.copytree(mixed[0], out)
    code, _, err, _ = run_inprocess(monkeypatch, capsys, "windows", out, "--setting", "default")
    assert code == 2 and "trajnetpp (2.5 fps)" in err and "--datasets nba" in err and len(err.splitlines()) == 1
    # export: OUT holds one dataset a Trajnet++ converter wrote, so it needs no --dataset
    code, stdout, err, _ = run_inprocess(monkeypatch, capsys, "export", "trajnetpp", out, tmp_path / "tp", "--split",
                                         "test")
    assert code == 0 and "wrote 1 file," in stdout, err


def test_plural() -> None:
    from unihumotion.cliutil import plural

    assert [plural(1, "sequence"), plural(2, "file"), plural(1200, "window"), plural(1, "directory", "directories"),
            plural(0, "directory", "directories")] == ["1 sequence", "2 files", "1,200 windows", "1 directory",
                                                       "0 directories"]


def test_realdata_marker_is_on_the_tests_that_read_real_data() -> None:
    from . import test_nba
    from .conftest import _reads_real_data

    cache: dict = {}
    assert _reads_real_data(test_nba.test_real_play, cache) and _reads_real_data(test_nba._real, cache)
    assert not _reads_real_data(test_nba.test_synthetic_layout, cache)


def test_zero_velocity_holds_the_last_position() -> None:
    import torch

    from mtm.config import Config
    from mtm.data import prepare
    from mtm.model.baselines import ConstantVelocity
    from mtm.synthetic import FakeWindowSet

    wb = FakeWindowSet(n=3, agents=2, modalities=("traj",)).batch([0, 1, 2])
    t = torch.arange(30, dtype=torch.float32)
    for w in range(3):
        wb.data["traj"][w, 0] = (torch.stack([0.3 * t + w, -0.2 * t], -1)).numpy()
    b = prepare(wb, Config())
    zero = ConstantVelocity(trajectory="zero")(b)["traj"][:, :, 0]
    last = b.x["traj"][:, 0, -1]
    assert torch.allclose(zero, last[:, None].expand_as(zero))
    assert not torch.allclose(zero, ConstantVelocity()(b)["traj"][:, :, 0])


# --- the demo's summary and the set-up ------------------------------------------------------------------------------

def test_demo_summary_table_and_next_steps(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import demo_summary
    finally:
        sys.path.pop(0)
    row = {"dataset": "jta", "split": "test", "setting": "default", "samples": 48}
    for name, ade in (("eval.json", 0.3), ("eval_cv.json", 0.4), ("eval_zero.json", 0.6)):
        (tmp_path / name).write_text(json.dumps({"results": [{**row, "ade": ade, "fde": 2 * ade}]}))
    lines = demo_summary.table(tmp_path)
    assert "model" in lines[0] and "cv" in lines[0] and "zero" in lines[0] and "ratio" in lines[0]
    assert lines[2].split()[:6] == ["jta/test/default", "48", "0.300", "0.400", "0.600", "0.75"]
    steps = demo_summary.next_steps(tmp_path, ".venv/bin")
    assert "source .venv/bin/activate" in steps[0] and len(steps) == 5
    assert [s.split(":")[0].strip() for s in steps[2:]] == ["real data", "look at it", "options"]


@pytest.mark.parametrize("value, expect", [
    ("TORCH_INDEX=", None),
    ("TORCH_INDEX=https://download.pytorch.org/whl/cpu", "--extra-index-url https://download.pytorch.org/whl/cpu"),
])
def test_make_setup_torch_index(value: str, expect: str | None, tmp_path: Path) -> None:
    proc = subprocess.run(["make", "-n", "-B", "setup", f"VENV={tmp_path / 'venv'}", value], capture_output=True,
                          text=True, cwd=REPO)
    pip = [line for line in proc.stdout.splitlines() if "pip install -q -c constraints.txt" in line]
    assert proc.returncode == 0 and len(pip) == 1, proc.stdout + proc.stderr
    assert ("--extra-index-url" not in pip[0]) if expect is None else (expect in pip[0]), pip[0]
