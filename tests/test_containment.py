"""Nothing escapes OUT: paths read from a manifest, names from data or arguments, and symlinks inside OUT.

A crafted manifest must never make ``validate`` say OK, the reader read outside OUT, or ``convert --overwrite``,
``merge`` or ``reformat`` read, write or delete outside it; names that would become path parts outside the one
pattern (``unihumotion.paths.NAME_PATTERN``) are refused with one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.manifest import Manifest
from unihumotion.merge import merge_outputs
from unihumotion.reformat import reformat_output
from unihumotion.rewindow import rebuild_windows
from unihumotion.validate import validate

from .conftest import one_error_line, run_cli, tree_bytes

TRACK = "tracks/trajnetpp/train/part-00000.parquet"
WINDOW = "windows/trajnetpp/train/trajnetpp.parquet"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> tuple[Path, Path]:
    """(raw, out): a small synthetic Trajnet++ and its conversion."""
    root = tmp_path_factory.mktemp("contain")
    raw = root / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=7, size=2, frames=100, agents=6)
    convert_dataset("trajnetpp", raw, root / "out")
    return raw, root / "out"


@pytest.fixture
def out(pristine, tmp_path) -> Path:
    dst = tmp_path / "box" / "out"  # OUT's parent is a folder of its own, so "outside OUT" is easy to survey
    shutil.copytree(pristine[1], dst)
    return dst


def edit_manifest(out: Path, fn) -> None:
    m = json.loads((out / "manifest.json").read_text())
    fn(m)
    (out / "manifest.json").write_text(json.dumps(m, indent=2))


def _escaping_paths(outside: Path) -> list[str]:
    return ["../outside/x.parquet", str(outside / "x.parquet"), "tracks/trajnetpp/train/../../../../outside/x.parquet",
            "tracks/trajnetpp/train/../../../tracks/trajnetpp/train/part-00000.parquet"]


@pytest.mark.parametrize("k", range(4))
def test_manifest_paths_that_escape_are_refused(out, k):
    """A shard path outside OUT, naming a valid copy of the real shard (checksum and all), is refused by
    loading, the reader and validate, with one line naming manifest.json."""
    outside = out.parent / "outside"
    outside.mkdir()
    shutil.copy2(out / TRACK, outside / "x.parquet")
    bad = _escaping_paths(outside)[k]
    edit_manifest(out, lambda m: next(s for s in m["shards"] if s["path"] == TRACK).update(path=bad))
    for call in (lambda: Manifest.load(out), lambda: unihumotion.open(out).tracks(), lambda: validate(out)):
        with pytest.raises(UnihumotionError, match="escapes OUT") as err:
            call()
        assert "manifest.json" in str(err.value) and "\n" not in str(err.value)
    assert "escapes OUT" in one_error_line(run_cli("validate", out, check=False))


@pytest.mark.parametrize("bad", ["tracks/trajnetpp/train/data.parquet", "tracks/trajnetpp/test/part-00000.parquet",
                                 "tracks/trajnetpp/train/part-00000.h5", "windows/trajnetpp/train/trajnetpp.parquet",
                                 "tracks/trajnetpp/train/part-000000.parquet", "tracks//trajnetpp/train/part-00000.parquet"])
def test_manifest_paths_must_be_the_projects_own(out, bad):
    """Only the path the project itself writes for a shard (shards.py's templates) is accepted."""
    edit_manifest(out, lambda m: next(s for s in m["shards"] if s["path"] == TRACK).update(path=bad))
    with pytest.raises(UnihumotionError, match="not where this tracks file belongs|listed twice") as err:
        Manifest.load(out)
    assert str(err.value).startswith(str(out / "manifest.json"))


@pytest.mark.parametrize("where, bad", [
    ("dataset", "../../x"), ("split", "../../../x"), ("setting", "../s"), ("split", "a/b"), ("dataset", ""),
    ("split", ".hidden"), ("setting", "x" * 200), ("split", 3),
])
def test_names_in_the_manifest_follow_the_pattern(out, where, bad):
    def fn(m):
        if where == "dataset":
            m["datasets"][bad if isinstance(bad, str) else str(bad)] = m["datasets"].pop("trajnetpp")
        elif where == "split":
            m["datasets"]["trajnetpp"]["splits"] = [bad]
        else:
            m["frame_settings"][bad] = m["frame_settings"]["trajnetpp"]

    edit_manifest(out, fn)
    with pytest.raises(UnihumotionError, match=f"invalid {where} name") as err:
        Manifest.load(out)
    assert "manifest.json" in str(err.value) and "\n" not in str(err.value)


def test_shard_names_follow_the_pattern(out):
    edit_manifest(out, lambda m: m["shards"][0].update(split="../../../x"))
    with pytest.raises(UnihumotionError, match="invalid split name"):
        Manifest.load(out)


def test_convert_overwrite_never_deletes_outside(pristine, out):
    """The attack of the review: a crafted manifest names a file outside OUT; --overwrite must not delete it."""
    raw = pristine[0]
    victim = out.parent / "victim.txt"
    victim.write_text("keep me")
    edit_manifest(out, lambda m: m["shards"][0].update(path="../victim.txt"))
    before = tree_bytes(out)
    line = one_error_line(run_cli("convert", "trajnetpp", raw, out, "--overwrite", check=False))
    assert "manifest.json" in line and "escapes OUT" in line
    assert victim.read_text() == "keep me" and tree_bytes(out) == before


def test_symlinks_inside_out_that_lead_outside_are_refused(out):
    """A folder or shard of OUT replaced by a symlink to a copy outside: the reader refuses it and validate
    reports it (the manifest itself is fine, so only the resolved path tells)."""
    outside = out.parent / "elsewhere"
    shutil.move(out / "tracks" / "trajnetpp", outside)
    (out / "tracks" / "trajnetpp").symlink_to(outside, target_is_directory=True)
    with pytest.raises(UnihumotionError, match="resolves outside"):
        unihumotion.open(out).tracks()
    with pytest.raises(UnihumotionError, match="resolves outside"):
        unihumotion.open(out).windows("trajnetpp", "train", "trajnetpp")
    rep = validate(out)
    assert rep.errors == [f"{TRACK}: shard path {TRACK!r} resolves outside {str(out)!r}"]
    # a single shard file as a symlink
    (out / "tracks" / "trajnetpp").unlink()
    shutil.move(outside, out / "tracks" / "trajnetpp")
    shutil.move(out / WINDOW, out.parent / "w.parquet")
    (out / WINDOW).symlink_to(out.parent / "w.parquet")
    with pytest.raises(UnihumotionError, match="resolves outside"):
        unihumotion.open(out, verify=True).windows("trajnetpp", "train", "trajnetpp")
    assert len(validate(out).errors) == 1


@pytest.mark.parametrize("name", ["../../..", "../../../../escaped", "a/b", ".x", "x y"])
def test_windows_name_cannot_leave_windows(out, name):
    before = tree_bytes(out.parent)
    line = one_error_line(run_cli("windows", out, "--obs", "3.6", "--pred", "4.8", "--fps", "2.5", "--name", name,
                                  check=False))
    assert "invalid setting name" in line
    after = tree_bytes(out.parent)
    assert {k: v for k, v in after.items() if not k.endswith(".lock")} == before  # the lock file may appear
    with pytest.raises(UnihumotionError, match="invalid setting name"):
        rebuild_windows(out, [], custom={"name": name, "obs": 3.6, "pred": 4.8, "fps": 2.5})


def test_windows_custom_name_that_fits_is_built(out):
    """The control: a name in the pattern goes through."""
    counts = rebuild_windows(out, [], custom={"name": "eth8_12.v2", "obs": 3.6, "pred": 4.8, "fps": 2.5})
    assert counts["trajnetpp/train/eth8_12.v2"] > 0
    assert (out / "windows/trajnetpp/train/eth8_12.v2.parquet").is_file() and validate(out).ok


def test_merge_of_a_split_named_to_escape_is_refused(out, tmp_path):
    """merge of an input whose manifest names a split ``../../../x`` (its paths rewritten to match)."""
    def fn(m):
        m["datasets"]["trajnetpp"]["splits"] = ["../../../x"]
        for key in ("sequences", "agents", "frames"):
            m["datasets"]["trajnetpp"][key] = {"../../../x": m["datasets"]["trajnetpp"][key]["train"]}
        for s in m["shards"]:
            s["split"] = "../../../x"
            s["path"] = s["path"].replace("/train/", "/../../../x/")

    other = tmp_path / "other"
    shutil.copytree(out, other)
    edit_manifest(other, fn)
    merged = tmp_path / "merged"
    before = tree_bytes(tmp_path)
    line = one_error_line(run_cli("merge", out, other, merged, check=False))
    assert str(other / "manifest.json") in line
    assert not merged.exists() or not any(merged.iterdir())
    assert not list(tmp_path.rglob("x")) and {k: v for k, v in tree_bytes(tmp_path).items()
                                              if not k.endswith(".lock")} == before
    with pytest.raises(UnihumotionError, match="escapes OUT|invalid split name"):
        merge_outputs([out, other], tmp_path / "merged2")
    with pytest.raises(UnihumotionError, match="escapes OUT|invalid split name"):
        reformat_output(other, tmp_path / "reformatted", "hdf5")


def test_split_override_cannot_write_outside(pristine, tmp_path):
    """``--split NAME=../../../escaped``: the split would become a path part; refused before anything is written."""
    raw = pristine[0]
    with pytest.raises(UnihumotionError, match="invalid split name"):
        convert_dataset("trajnetpp", raw, tmp_path / "out", split=("synth_crowd_0000=../../../escaped",))
    assert not list(tmp_path.rglob("escaped*")) and not (tmp_path / "out" / "manifest.json").exists()
