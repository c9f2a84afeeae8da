"""docs/scale.md's SLURM job array, run in plain bash: K array tasks (simulated SLURM_ARRAY_TASK_ID) convert one
slice each, the merge step joins them, and the result validates and holds the rows of a one-process conversion."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import unihumotion
from unihumotion.convert import convert_dataset
from unihumotion.converters.registry import get_converter
from unihumotion.validate import validate

from .conftest import REPO

SCRIPT = REPO / "scripts" / "slurm_convert.sh"
K = 3


def _run(*args: str, **env: str) -> subprocess.CompletedProcess:
    command = Path(sys.executable).with_name("unihumotion")
    uh = str(command) if command.exists() else f"{sys.executable} -m unihumotion.cli"
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "UNIHUMOTION": uh, "OMP_NUM_THREADS": "1", **env})


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_job_array_then_merge_equals_one_conversion(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    get_converter("trajnetpp").synthesize(raw, seed=4, size=5, frames=80, agents=4)
    out = tmp_path / "out"
    for i in range(K):
        p = _run("convert", "trajnetpp", str(raw), str(out), "--split", "synth_crowd_0004=test",
                 SLURM_ARRAY_TASK_ID=str(i), SLURM_ARRAY_TASK_COUNT=str(K))
        assert p.returncode == 0, p.stderr
    assert sorted(d.name for d in (tmp_path / "out.parts").iterdir() if not d.name.startswith(".")) == \
        [f"shard-{i}" for i in range(K)]
    p = _run("merge", str(out))
    assert p.returncode == 0, p.stderr
    assert not (tmp_path / "out.parts").exists()  # removed once the merged OUT validated
    assert validate(out).ok

    convert_dataset("trajnetpp", raw, tmp_path / "whole", split=("synth_crowd_0004=test",))
    merged, whole = unihumotion.open(out), unihumotion.open(tmp_path / "whole")
    assert merged.datasets == whole.datasets == ["trajnetpp"]
    assert merged.splits("trajnetpp") == whole.splits("trajnetpp") == ["test", "train"]
    for split in whole.splits("trajnetpp"):
        assert merged.tracks("trajnetpp", split).equals(whole.tracks("trajnetpp", split))
        for setting in whole.settings("trajnetpp", split):
            assert merged.windows("trajnetpp", split, setting).index.equals(
                whole.windows("trajnetpp", split, setting).index)
        assert merged.scene_settings("trajnetpp", split) == whole.scene_settings("trajnetpp", split) != []
        for setting in whole.scene_settings("trajnetpp", split):
            assert merged.windows("trajnetpp", split, setting, scenes=True).index.equals(
                whole.windows("trajnetpp", split, setting, scenes=True).index)
    a, b = merged.manifest.datasets["trajnetpp"], whole.manifest.datasets["trajnetpp"]
    assert (a.sequences, a.frames, a.agents) == (b.sequences, b.frames, b.agents)
    assert "num_shards" not in a.info


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_merge_refuses_a_missing_slice(tmp_path: Path) -> None:
    (tmp_path / "out.parts" / "shard-1").mkdir(parents=True)
    p = _run("merge", str(tmp_path / "out"), NUM_SHARDS="2")
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'out.parts'}/shard-0: missing (did array task 0 fail?)"]
    p = _run("convert", "trajnetpp", str(tmp_path), str(tmp_path / "out"))
    assert p.returncode != 0 and "SLURM_ARRAY_TASK_ID" in p.stderr
