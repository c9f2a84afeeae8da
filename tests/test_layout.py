"""The package layout: three import layers (core -> converters -> pipeline), converters and schemas installed
inside the ``unihumotion`` namespace, one schema file per major version, the modality list taken from the schema,
and manifests that record converter names (old ones with module paths still load)."""

from __future__ import annotations

import ast
import functools
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import BUILTIN, get_converter
from unihumotion.manifest import Manifest
from unihumotion.merge import merge_outputs
from unihumotion.schema import SCHEMA_FILE, get_schema, model_modalities
from unihumotion.validate import validate

from .conftest import REPO

PIPELINE = {  # unihumotion modules above the converters; every other unihumotion module is core
    "convert", "staging", "workers", "merge", "reformat", "rewindow", "outfiles", "cli", "cliutil", "docs",
    "stats", "validate", "export", "view", "torch",
}
SHARED_CONVERTER_LAYER = {"unihumotion.converters", "unihumotion.converters.base", "unihumotion.converters.registry"}


@functools.cache
def _nodes(path: Path) -> list[ast.AST]:
    """Every AST node of a source file (parsed once per test session)."""
    return list(ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))))


def _module_files() -> dict[str, Path]:
    """Installed module name -> source file, for unihumotion/ and converters/ (installed as unihumotion.converters)."""
    out = {}
    for folder, package in (("unihumotion", "unihumotion"), ("converters", "unihumotion.converters")):
        for path in sorted((REPO / folder).glob("*.py")):
            out[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Every module that ``path`` imports (at any depth, lazily or not), as absolute installed names."""
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    found = set()
    for node in _nodes(path):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[:len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known}
    return found


def _layer(module: str) -> str:
    if module in SHARED_CONVERTER_LAYER:
        return "converter base"
    if module.startswith("unihumotion.converters."):
        return "converter"
    if module.rpartition(".")[2] in PIPELINE and module.startswith("unihumotion."):
        return "pipeline"
    return "core"


def test_imports_never_go_back_up():
    files = _module_files()
    known = set(files)
    wrong = []
    for name, path in files.items():
        layer = _layer(name)
        for imported in sorted(_imports(name, path, known) & known):
            target = _layer(imported)
            if layer == "core" and target != "core":
                wrong.append(f"core {name} imports {target} {imported}")
            elif layer.startswith("converter") and target == "pipeline":
                wrong.append(f"{layer} {name} imports pipeline {imported}")
            elif layer.startswith("converter") and target == "converter" and imported != name:
                wrong.append(f"{layer} {name} imports another converter, {imported}")
    assert not wrong, "\n".join(wrong)
    # the layers are not empty: the test would pass vacuously if the names above went stale
    layers = {_layer(n) for n in files}
    assert layers == {"core", "converter base", "converter", "pipeline"}
    assert {f"unihumotion.{m}" for m in PIPELINE} <= known


# mtm's layers, bottom up: a module imports only modules of its own layer or below (experiments and navigate are
# two columns of one layer and import neither each other); the package's own __init__ is its front door, at the top
MTM_LAYERS = (
    ("foundation", ("mtm.config", "mtm.data", "mtm.outputs", "mtm.shipped", "mtm.checkpoint", "mtm.scope",
                    "mtm.synthetic")),
    ("model", ("mtm.model",)),
    ("inference", ("mtm.inference",)),
    ("evaluation", ("mtm.evaluation",)),
    ("training", ("mtm.training",)),
    ("experiments", ("mtm.experiments",)),
    ("navigate", ("mtm.navigate",)),
    ("front", ("mtm.cli", "mtm")),
)
SIDE_BY_SIDE = {"experiments": 5, "navigate": 5}


def _mtm_files() -> dict[str, Path]:
    out = {}
    for path in sorted((REPO / "mtm").rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _mtm_layer(module: str) -> tuple[str, int]:
    for rank, (name, prefixes) in enumerate(MTM_LAYERS):
        if any(module == p or (module.startswith(p + ".") and p != "mtm") for p in prefixes):
            return name, SIDE_BY_SIDE.get(name, rank)
    raise AssertionError(f"{module} is in no layer of MTM_LAYERS: place it")


def _mtm_graph() -> dict[str, set[str]]:
    files = _mtm_files()
    known = set(files)
    graph = {}
    for name, path in files.items():
        found = set()
        for imported in _imports(name, path, known):
            while imported and imported not in known:  # a name inside a module: the module
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                found.add(imported)
        graph[name] = found
    return graph


def test_mtm_imports_only_downward():
    """Every import in mtm/ (lazy ones too) goes to the module's own layer or below, never up, and experiments and
    navigate never import each other."""
    wrong = []
    for name, imported in sorted(_mtm_graph().items()):
        if name == "mtm":  # the front door re-exports (mtm.load)
            continue
        layer, rank = _mtm_layer(name)
        for other in sorted(imported):
            if other == "mtm":
                wrong.append(f"{name} imports the package front door mtm")
                continue
            other_layer, other_rank = _mtm_layer(other)
            if other_rank > rank or (other_rank == rank and other_layer != layer):
                wrong.append(f"{layer} {name} imports {other_layer} {other}")
    assert not wrong, "\n".join(wrong)
    assert {_mtm_layer(n)[0] for n in _mtm_files()} == {name for name, _ in MTM_LAYERS}  # none went stale


def test_mtm_has_no_import_circle():
    """No chain of imports in mtm/ (at any depth, lazy ones too) comes back to where it started."""
    graph = _mtm_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    circles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if nxt == "mtm" or nxt.startswith("mtm.__"):
                continue
            if state.get(nxt) == 1:
                circles.append(" -> ".join(path[path.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node != "mtm" and node not in state:
            visit(node, [node])
    assert not circles, "\n".join(circles)


def test_the_layer_check_catches_an_import_that_goes_up(tmp_path: Path):
    """The check itself: a foundation module importing the training layer is flagged."""
    path = tmp_path / "config.py"
    path.write_text("from .training import train\n", encoding="utf-8")
    found = _imports("mtm.config", path, set(_mtm_files()))
    assert "mtm.training" in found and _mtm_layer("mtm.training")[1] > _mtm_layer("mtm.config")[1]


MAX_FUNCTION_LINES = 60


def test_no_mtm_function_is_longer_than_about_60_lines():
    long = []
    for path in sorted((REPO / "mtm").rglob("*.py")):
        for node in _nodes(path):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} is {n} lines")
    assert not long, "\n".join(long)


def test_unihumotion_init_stays_light():
    """``import unihumotion`` loads no converter, no pipeline module and no heavy dependency."""
    code = ("import sys, unihumotion; heavy = [m for m in sys.modules if m.startswith(('unihumotion.converters', "
            "'unihumotion.convert', 'unihumotion.reader', 'pyarrow', 'torch', 'pandas'))]; print(heavy)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert p.stdout.strip() == "[]"


def test_nothing_imports_the_old_top_level_packages():
    """``converters`` and ``schemas`` are no top-level packages any more, neither installed nor imported."""
    offenders = []
    for folder in ("unihumotion", "converters", "mtm", "tests", "bench", "scripts"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in _nodes(path):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                offenders += [f"{path.relative_to(REPO)}: {n}" for n in names if n.split(".")[0] in ("converters", "schemas")]
    assert not offenders, offenders
    code = "import importlib.util as u; print(u.find_spec('converters'), u.find_spec('schemas'))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO.parent)
    assert p.stdout.strip() == "None None"


def test_the_checkout_imports_its_own_converters_and_schema():
    """Run from the repository (``python -m pytest``, editable install), ``unihumotion`` comes from the checkout,
    and so must ``unihumotion.converters`` and the schema file: never a stale copy installed elsewhere."""
    from importlib import resources

    import unihumotion.converters

    if Path(unihumotion.__file__).resolve().parent != REPO / "unihumotion":
        pytest.skip(f"unihumotion is imported from {unihumotion.__file__}, not from this checkout")
    assert Path(unihumotion.converters.__file__).resolve().parent == REPO / "converters"
    schema_file = resources.files("unihumotion.schemas").joinpath(SCHEMA_FILE)
    assert Path(str(schema_file)).resolve() == REPO / "schemas" / SCHEMA_FILE


def test_mtm_uses_only_public_unihumotion_names():
    private = []
    for path in sorted((REPO / "mtm").rglob("*.py")):
        for node in _nodes(path):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("unihumotion"):
                private += [f"{path.relative_to(REPO)}: {node.module}.{a.name}" for a in node.names
                            if (a.name.startswith("_") and not a.name.endswith("__")) or "._" in f".{node.module}"]
    assert not private, private


def test_pyproject_installs_every_package_in_the_namespace():
    conf = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    assert conf["package-dir"] == {"unihumotion.converters": "converters", "unihumotion.schemas": "schemas"}
    folders = {"unihumotion": "unihumotion", "mtm": "mtm", "converters": "unihumotion.converters",
               "schemas": "unihumotion.schemas"}
    expected = set()
    for folder, package in folders.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder).parts
            expected.add(".".join((package, *rel)))
    expected |= {"mtm.configs", "mtm.weights"}  # data folders (TOML, shipped weights)
    assert set(conf["packages"]) == expected
    assert conf["package-data"]["unihumotion.schemas"] == ["*.json"]


@pytest.mark.slow
def test_built_wheel_has_no_generic_top_level_names(tmp_path: Path):
    """The wheel itself: only ``unihumotion`` and ``mtm`` at the top, the converters and the schema file inside
    ``unihumotion`` (built from a copy of the sources, without build isolation, so no network is needed)."""
    pytest.importorskip("pip")
    src = tmp_path / "src"
    for name in ("unihumotion", "converters", "schemas", "mtm"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path / "whl"), str(src)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    (wheel,) = (tmp_path / "whl").glob("unihumotion-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if ".dist-info/" not in n} == {"unihumotion", "mtm"}
    assert f"unihumotion/schemas/{SCHEMA_FILE}" in names
    assert {f"unihumotion/converters/{t.split(':')[0]}.py" for t in BUILTIN.values()} <= set(names)
    assert "mtm/configs/tiny.toml" in names and "unihumotion/view_template.html" in names


# ---------------------------------------------------------------- one source, one copy


def test_schema_files_are_named_by_major_version():
    files = sorted(p.name for p in (REPO / "schemas").glob("*.json"))
    assert files == [SCHEMA_FILE]
    for name in files:
        version = json.loads((REPO / "schemas" / name).read_text(encoding="utf-8"))["schema_version"]
        assert name == f"unihumotion-{version.split('.')[0]}.json"
    assert get_schema().version.split(".")[0] == SCHEMA_FILE.split("-")[1].split(".")[0]


def test_the_modality_list_comes_from_the_schema():
    import mtm.config
    import mtm.data
    from unihumotion import reader, stats, view

    schema = get_schema()
    expected = tuple(m for m, spec in schema.modalities.items() if not spec.auxiliary)
    assert model_modalities() == expected == ("traj", "bbox3d", "bbox2d", "pose3d", "pose2d")
    for value in (reader.MODEL_MODALITIES, stats.TABLE1_MODALITIES, view.MODALITIES, mtm.config.MODALITIES,
                  mtm.data.OBS_MODALITIES):
        assert tuple(value) == expected
    # and nowhere is it written out again
    literal = set(expected)
    copies = []
    for folder in ("unihumotion", "converters", "mtm"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in _nodes(path):
                if isinstance(node, (ast.Tuple, ast.List)) and all(isinstance(e, ast.Constant) for e in node.elts) \
                        and {e.value for e in node.elts} == literal:
                    copies.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not copies, copies


# ---------------------------------------------------------------- converter names


def test_manifest_records_the_converter_name_and_old_module_paths_still_load(tmp_path: Path):
    raw = tmp_path / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=2, size=2, frames=80, agents=4)
    out = tmp_path / "out"
    convert_dataset("trajnetpp", raw, out)
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["datasets"]["trajnetpp"]["converter"] == "trajnetpp"
    # as written by earlier versions: the module path of the class
    manifest["datasets"]["trajnetpp"]["converter"] = "converters.trajnetpp.TrajnetppConverter"
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    assert Manifest.load(out).datasets["trajnetpp"].converter == "trajnetpp"
    assert unihumotion.open(out).datasets == ["trajnetpp"] and validate(out).ok
    merged = merge_outputs([out], tmp_path / "merged")  # rewriting it records the name
    assert merged.datasets["trajnetpp"].converter == "trajnetpp"
    on_disk = json.loads((tmp_path / "merged" / "manifest.json").read_text(encoding="utf-8"))
    assert on_disk["datasets"]["trajnetpp"]["converter"] == "trajnetpp"


def test_a_name_that_only_looks_like_a_path_is_kept(tmp_path: Path):
    from unihumotion.manifest import _converter_name

    assert _converter_name("trajnetpp", "converters.trajnetpp.TrajnetppConverter") == "trajnetpp"
    assert _converter_name("mine", "mypkg.conv.MyConverter") == "mine"
    assert _converter_name("my.data", "my.data") == "my.data"  # a dotted registry name is a name
    assert _converter_name("jta", "jta") == "jta"


def test_third_party_converter_installed_through_its_entry_point(tmp_path: Path):
    """A distribution on the path that declares ``[unihumotion.converters] mycrowd = ...``: the CLI lists it,
    converts with it, and the manifest names it."""
    site = tmp_path / "site"
    (site / "mycrowd-0.1.dist-info").mkdir(parents=True)
    (site / "mycrowd-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: mycrowd\nVersion: 0.1\n")
    (site / "mycrowd-0.1.dist-info" / "entry_points.txt").write_text(
        "[unihumotion.converters]\nmycrowd = mycrowd_conv:MyCrowd\n")
    (site / "mycrowd_conv.py").write_text(
        "from unihumotion.converters.trajnetpp import TrajnetppConverter\n\n\n"
        "class MyCrowd(TrajnetppConverter):\n    name = 'mycrowd'\n    title = 'My crowd'\n")
    get_converter("trajnetpp").synthesize(tmp_path / "raw", seed=1, size=1, frames=60, agents=3)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])])}

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "unihumotion.cli", *args], capture_output=True, text=True,
                              env=env, cwd=tmp_path)

    listed = cli("list", "--json")
    assert listed.returncode == 0, listed.stderr
    assert "mycrowd" in json.loads(listed.stdout)["converters"]
    done = cli("convert", "mycrowd", str(tmp_path / "raw"), str(tmp_path / "out"), "--fps", "2.5", "--setting",
               "trajnetpp", "--quiet")
    assert done.returncode == 0, done.stderr
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["datasets"]["mycrowd"]["converter"] == "mycrowd"
    assert cli("validate", str(tmp_path / "out")).returncode == 0
