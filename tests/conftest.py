"""Shared fixtures: the real sample folder (skipped when absent) and a CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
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
