"""Shared fixtures and helpers: the real sample folder (skipped when absent), CLI runners and their one-line
errors, synthetic raw trees, folder snapshots, and session-wide synthetic OUTs and tiny models (read-only)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def sample_data_root() -> Path:
    return Path(os.environ.get("UNIHUMOTION_SAMPLE_DATA", REPO.parent / "shared" / "data"))


def real_sample(*parts: str) -> Path:
    """A file of the real sample folder, or skip the test with the reason when it is absent."""
    path = sample_data_root().joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real sample {path} not present (set UNIHUMOTION_SAMPLE_DATA to the shared data folder)")
    return path


@pytest.fixture
def sample_data() -> Path:
    root = sample_data_root()
    if not root.is_dir():
        pytest.skip(f"real sample data not found at {root} (set UNIHUMOTION_SAMPLE_DATA)")
    return root


def run_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``unihumotion ARGS`` in a subprocess (so exit codes and stderr are real)."""
    proc = subprocess.run([sys.executable, "-m", "unihumotion.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO)
    if check and proc.returncode != 0:
        raise AssertionError(f"unihumotion {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture
def cli():
    return run_cli


def run_inprocess(monkeypatch, capsys, *args: object) -> tuple[int, str, str, list[str]]:
    """``unihumotion ARGS`` through the real entry point, in this process: (exit code, stdout, stderr, warnings)."""
    from unihumotion.cli import main as cli_main

    monkeypatch.setattr(sys, "argv", ["unihumotion", *map(str, args)])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            cli_main()
            code = 0
        except SystemExit as err:
            code = err.code if isinstance(err.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err, [str(w.message) for w in caught if not issubclass(w.category, DeprecationWarning)]


def one_error_line(r, code: int = 2) -> str:
    """The one line of a failed command: exit ``code``, exactly one line of output, ``error: ...``, no traceback.
    ``r`` is a click ``CliRunner`` result (its output) or a :func:`run_cli` process (its stderr)."""
    text, exit_code = (r.stderr, r.returncode) if isinstance(r, subprocess.CompletedProcess) else (r.output, r.exit_code)
    lines = text.strip().splitlines()
    assert exit_code == code and len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in text, text
    return lines[0]


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (its path relative to ``root``) and its bytes: a folder before and after."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def synthesize_each(root: Path, synth: dict[str, dict], seed: int) -> dict[str, Path]:
    """Each converter's synthetic raw tree (``Converter.synthesize(root / name, seed=seed, **synth[name])``)."""
    from unihumotion.converters.registry import get_converter

    for name, kw in synth.items():
        get_converter(name).synthesize(root / name, seed=seed, **kw)
    return {name: root / name for name in synth}


# ------------------------------------------------------------ session-wide synthetic OUTs and tiny models
# Shared by several modules: tests only read them (a test that changes an OUT works on its own copy).


@pytest.fixture(scope="session")
def trajnet_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``mtm.synthetic.make_synthetic_out`` Trajnet++: 3 sequences (train, val, test), 120 frames, 6 agents."""
    from mtm.synthetic import make_synthetic_out

    return make_synthetic_out(tmp_path_factory.mktemp("trajnet") / "out", size=3, frames=120, agents=6)


@pytest.fixture(scope="session")
def jta_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Synthetic JTA converted: every modality, pose included."""
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    root = tmp_path_factory.mktemp("jta")
    get_converter("jta").synthesize(root / "raw", seed=1, size=1, frames=240, people=3)
    convert_dataset("jta", root / "raw", root / "out")
    return root / "out"


def train_tiny(data: Path, run: Path, setting: str, **model: object) -> Path:
    """Two steps of the ``tiny`` config on ``setting`` (``model`` overrides ``cfg.model``); returns ``last.pt``."""
    from mtm.config import load_config
    from mtm.training import train

    cfg = load_config("tiny")
    cfg.train.save_every, cfg.train.batch_size, cfg.train.setting = 0, 8, setting
    for k, v in model.items():
        setattr(cfg.model, k, v)
    train(data, cfg, run, max_steps=2, progress=False, log=lambda *_: None)
    return run / "last.pt"


@pytest.fixture(scope="session")
def trajnet_model(trajnet_out: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(OUT, checkpoint): ``trajnet_out`` and a tiny model (6 modes) trained on it in the ego's heading frame."""
    return trajnet_out, train_tiny(trajnet_out, tmp_path_factory.mktemp("trajnet_run") / "run", "trajnetpp",
                                   heading_frame=True)


@pytest.fixture(scope="session")
def jta_model(jta_out: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(OUT, checkpoint): ``jta_out`` and a tiny model trained on it, predicting pose."""
    return jta_out, train_tiny(jta_out, tmp_path_factory.mktemp("jta_run") / "run", "default")



_REAL = {"real_sample", "sample_data_root", "sample_data"}


def _code_names(code: object) -> set[str]:
    """Every global name a function's code (and the code nested in it) refers to."""
    names = set(code.co_names)
    for c in code.co_consts:
        if hasattr(c, "co_names"):
            names |= _code_names(c)
    return names


def _real_globals(module: object, cache: dict[object, set[str]]) -> set[str]:
    """The module-level names of ``module`` bound to the real sample folder (``SAMPLES = sample_data_root()``,
    ``REAL = SAMPLES / "h36m"``, ...) or to a function that reads it."""
    import ast
    import inspect

    if module not in cache:
        try:
            tree = ast.parse(inspect.getsource(module))
        except (OSError, TypeError, SyntaxError):
            tree = ast.Module(body=[], type_ignores=[])
        real, changed = set(_REAL), True
        while changed:  # to a fixpoint: a name defined from a real name is real
            changed = False
            for node in tree.body:
                if isinstance(node, (ast.Assign, ast.AnnAssign, ast.FunctionDef)):
                    targets = ([node.name] if isinstance(node, ast.FunctionDef) else
                               [t.id for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
                                if isinstance(t, ast.Name)])
                    used = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} - set(targets)
                    if used & real and not set(targets) <= real:
                        real |= set(targets)
                        changed = True
        cache[module] = real
    return cache[module]


def _reads_real_data(func: object, cache: dict[object, set[str]]) -> bool:
    """Whether a test or fixture function refers to the real sample folder, directly or through its module."""
    import sys as _sys

    code = getattr(func, "__code__", None)
    module = _sys.modules.get(getattr(func, "__module__", ""))
    if code is None or module is None:
        return False
    return bool(_code_names(code) & _real_globals(module, cache))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The ``realdata`` marker on every test that reads ../shared/data (through ``real_sample``,
    ``sample_data_root``, the ``sample_data`` fixture, or a name or fixture built on them):
    ``pytest -m realdata`` runs only those, ``-m "not realdata"`` the rest."""
    cache: dict[object, set[str]] = {}
    for item in items:
        fixtures = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
        funcs = [getattr(item, "function", None)] + [d.func for defs in fixtures.values() for d in defs]
        if "sample_data" in getattr(item, "fixturenames", ()) or any(_reads_real_data(f, cache) for f in funcs):
            item.add_marker(pytest.mark.realdata)
