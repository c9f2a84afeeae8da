"""Nothing lost: the staged swap and its recovery after a kill at each step, the lock on OUT (concurrent
conversions, waiting, timeout, killed holders), disk errors as one line, and symlinks in RAW."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import unihumotion
import unihumotion.convert as C
import unihumotion.staging as S
from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError
from unihumotion.locking import lock_output, lock_path
from unihumotion.merge import merge_outputs
from unihumotion.reformat import reformat_output
from unihumotion.rewindow import rebuild_windows
from unihumotion.validate import validate

from .conftest import REPO, run_cli, tree_bytes


def synth(tmp_path: Path, name: str, size: int = 1) -> Path:
    """A small synthetic Trajnet++ or ETH/UCY raw folder (made once per test)."""
    raw = tmp_path / f"raw-{name}"
    if not raw.exists():
        get_converter(name).synthesize(raw, seed=3, size=size, frames=120, agents=6)
    return raw


def files_of(tree: dict[str, bytes], dataset: str) -> dict[str, bytes]:
    """The shards and window files of one dataset (``tracks/<dataset>/...``, ``windows/<dataset>/...``)."""
    return {k: v for k, v in tree.items() if k.split("/")[1:2] == [dataset]}


def debris(out: Path) -> list[str]:
    """What sits next to OUT besides its lock file (staging, old copies, journals)."""
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*") if p.name != f".{out.name}.lock")


def exchange_offered(where: Path) -> bool:
    a, b = where / "xa", where / "xb"
    a.mkdir()
    b.mkdir()
    try:
        return S._exchange(a, b)
    finally:
        a.rmdir()
        b.rmdir()


@pytest.fixture
def out_with_trajnetpp(tmp_path) -> tuple[Path, dict[str, bytes]]:
    out = tmp_path / "out"
    C.convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)
    return out, tree_bytes(out)


# ---------------------------------------------------------------- the swap


def test_exchange_is_used_and_leaves_nothing_behind(tmp_path, out_with_trajnetpp, monkeypatch):
    out, before = out_with_trajnetpp
    if not exchange_offered(tmp_path):
        pytest.skip("this filesystem offers no RENAME_EXCHANGE (the fallback is tested below)")
    calls = []
    real = S._exchange
    monkeypatch.setattr(S, "_exchange", lambda a, b: calls.append(real(a, b)) or calls[-1])
    C.convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    assert calls == [True], "a second conversion into an existing OUT is swapped in by one exchange"
    assert debris(out) == []
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    assert files_of(tree_bytes(out), "trajnetpp") == files_of(before, "trajnetpp")


def test_fallback_swap_without_exchange(tmp_path, out_with_trajnetpp, monkeypatch):
    out, _ = out_with_trajnetpp
    monkeypatch.setattr(S, "_exchange", lambda a, b: False)
    C.convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    assert debris(out) == [] and validate(out).ok
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]


@pytest.mark.parametrize("code,offered", [(errno.EINVAL, False), (errno.ENOSYS, False), (errno.EACCES, True)])
def test_exchange_errors(tmp_path, monkeypatch, code, offered):
    """EINVAL or ENOSYS (no RENAME_EXCHANGE on this filesystem or kernel) mean 'not offered'; others are errors."""
    import ctypes

    def fail(*args):
        ctypes.set_errno(code)
        return -1

    monkeypatch.setattr(S, "_renameat2", lambda: fail)
    if offered:
        with pytest.raises(PermissionError):
            S._exchange(tmp_path / "a", tmp_path / "b")
    else:
        assert S._exchange(tmp_path / "a", tmp_path / "b") is False


KILLER = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    import unihumotion.convert as C
    import unihumotion.staging as S
    mode, raw, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    real_replace, real_exchange = os.replace, S._exchange

    def replace(src, dst, *a, **k):
        if mode == "before-first-rename" and Path(src) == out:
            os._exit(9)
        real_replace(src, dst, *a, **k)
        if (mode == "between-renames" and Path(src) == out) or (mode == "after-second-rename" and Path(dst) == out):
            os._exit(9)

    def exchange(a, b):
        if not real_exchange(a, b):
            sys.exit("no RENAME_EXCHANGE here")
        os._exit(9)

    os.replace = replace
    S._exchange = exchange if mode == "after-exchange" else (lambda a, b: False)
    C.convert_dataset("eth_ucy", raw, out, overwrite=True)
    print("not killed")
""")


@pytest.mark.parametrize("mode,left,new_state", [
    ("before-first-rename", {"staging", "swap.json"}, False),
    ("between-renames", {"staging", "old", "swap.json"}, False),  # no OUT at all: the case that lost data
    ("after-second-rename", {"old", "swap.json"}, True),
    ("after-exchange", {"staging"}, True),  # the staging name holds the old tree
])
def test_kill_during_the_swap_loses_nothing(tmp_path, out_with_trajnetpp, mode, left, new_state):
    out, before = out_with_trajnetpp
    if mode == "after-exchange" and not exchange_offered(tmp_path):
        pytest.skip("this filesystem offers no RENAME_EXCHANGE")
    raw = synth(tmp_path, "eth_ucy")
    proc = subprocess.run([sys.executable, "-c", KILLER, mode, str(raw), str(out)], capture_output=True,
                          text=True, cwd=REPO)
    assert proc.returncode == 9, proc.stdout + proc.stderr
    kinds = {n.split(".")[-1].split("-")[0] if "-" in n else n.split(".", 2)[2] for n in debris(out)}
    assert kinds == left, debris(out)
    assert out.exists() == (mode != "between-renames")

    with C.locked_output(out):  # the recovery the next command runs first
        pass
    assert debris(out) == []
    if new_state:
        assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
        assert validate(out).ok
    else:
        assert tree_bytes(out) == before, "the old OUT is back exactly"

    C.convert_dataset("eth_ucy", raw, out, overwrite=True)  # and the next conversion keeps every dataset
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    assert files_of(tree_bytes(out), "trajnetpp") == files_of(before, "trajnetpp")
    assert validate(out).ok and debris(out) == []


def test_old_copy_without_out_is_restored_not_deleted(tmp_path, out_with_trajnetpp):
    """What the previous swap left after a kill between its renames (no journal): restored, never deleted."""
    out, before = out_with_trajnetpp
    os.replace(out, out.parent / ".out.old-999999")
    (out.parent / ".out.staging-999999" / "tracks").mkdir(parents=True)
    C.convert_dataset("eth_ucy", synth(tmp_path, "eth_ucy"), out)
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    assert files_of(tree_bytes(out), "trajnetpp") == files_of(before, "trajnetpp")
    assert debris(out) == []


def test_old_copy_next_to_a_complete_out_is_kept_with_a_warning(out_with_trajnetpp, capsys):
    out, before = out_with_trajnetpp
    stray = out.parent / ".out.old-999999"
    stray.mkdir()
    (stray / "manifest.json").write_text("{}")
    with C.locked_output(out):
        pass
    assert stray.exists() and tree_bytes(out) == before
    assert "older copy" in capsys.readouterr().err


def test_corrupt_journal_is_one_line_and_deletes_nothing(out_with_trajnetpp):
    out, before = out_with_trajnetpp
    journal = out.parent / ".out.swap.json"
    journal.write_text(json.dumps({"stage": "../../etc", "old": ".out.old-1"}))
    with pytest.raises(UnihumotionError, match="unreadable swap journal") as exc:
        with C.locked_output(out):
            pass
    assert "\n" not in str(exc.value) and journal.exists() and tree_bytes(out) == before


# ---------------------------------------------------------------- the lock


def test_two_conversions_at_once_keep_both_datasets(tmp_path):
    out = tmp_path / "out"
    raws = {"trajnetpp": synth(tmp_path, "trajnetpp", size=2), "eth_ucy": synth(tmp_path, "eth_ucy", size=2)}
    procs = [subprocess.Popen([sys.executable, "-m", "unihumotion.cli", "convert", name, str(raw), str(out),
                               "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
             for name, raw in raws.items()]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    rep = validate(out)
    assert rep.ok, rep.errors


def test_second_writer_waits_then_reads_the_manifest(tmp_path):
    """The waiting conversion says so once, and reads OUT's manifest only once it holds the lock: a dataset
    written meanwhile by the holder survives."""
    out = tmp_path / "out"
    raw = synth(tmp_path, "eth_ucy")
    with lock_output(out):
        proc = subprocess.Popen([sys.executable, "-m", "unihumotion.cli", "convert", "eth_ucy", str(raw),
                                 str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=REPO)
        line = proc.stderr.readline()
        assert "waiting for the lock on" in line and f"(pid {os.getpid()})" in line, line
        C.convert_dataset("trajnetpp", synth(tmp_path, "trajnetpp"), out)  # the holder writes OUT meanwhile
        time.sleep(0.2)
        assert proc.poll() is None, "it waits while the lock is held"
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert "waiting" not in stderr, "the message is printed once"
    assert unihumotion.open(out).datasets == ["eth_ucy", "trajnetpp"]
    assert validate(out).ok


def test_lock_timeout_is_one_line_and_out_untouched(tmp_path, out_with_trajnetpp):
    out, before = out_with_trajnetpp
    with lock_output(out):
        proc = run_cli("convert", "eth_ucy", synth(tmp_path, "eth_ucy"), out, "--lock-timeout", "0.3", check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("waiting for the lock")
    assert lines[1].startswith("error: ") and "timed out after 0.3 s" in lines[1]
    assert tree_bytes(out) == before and debris(out) == []


HOLDER = textwrap.dedent("""
    import multiprocessing as mp, sys, time
    from unihumotion.locking import lock_outputs
    with lock_outputs(sys.argv[2:]):
        if sys.argv[1] == "fork":  # a forked worker inherits the descriptor; it must not keep the lock
            child = mp.get_context("fork").Process(target=time.sleep, args=(60,), daemon=False)
            child.start()
            print(child.pid, flush=True)
        print("locked", flush=True)
        time.sleep(60)
""")


def _holder(how: str, *paths: Path) -> tuple[subprocess.Popen, int | None]:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, how, *map(str, paths)], stdout=subprocess.PIPE,
                            text=True, cwd=REPO)
    child = int(proc.stdout.readline()) if how == "fork" else None
    assert proc.stdout.readline().strip() == "locked"
    return proc, child


@pytest.mark.parametrize("how", ["plain", "fork"])
def test_killed_holder_releases_the_lock(tmp_path, how):
    out = tmp_path / "out"
    proc, child = _holder(how, out)
    try:
        with pytest.raises(UnihumotionError, match="timed out"):
            with lock_output(out, timeout=0.1):
                pass
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        with lock_output(out, timeout=10):  # released although a forked child may still run
            assert lock_path(out) == tmp_path / ".out.lock"
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        if child is not None:
            os.kill(child, signal.SIGKILL)


def test_merge_windows_and_reformat_take_the_lock(tmp_path, out_with_trajnetpp, monkeypatch):
    out, before = out_with_trajnetpp
    merged, dest = tmp_path / "merged", tmp_path / "dest"
    monkeypatch.setenv("UNIHUMOTION_LOCK_TIMEOUT", "0.1")
    proc, _ = _holder("plain", out, merged, dest)
    try:
        with pytest.raises(UnihumotionError, match="timed out"):
            rebuild_windows(out, ["default"])
        with pytest.raises(UnihumotionError, match="timed out"):
            merge_outputs([out], merged)
        with pytest.raises(UnihumotionError, match="timed out"):
            reformat_output(out, dest, "hdf5")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert tree_bytes(out) == before and not merged.exists() and not dest.exists()
    reformat_output(out, dest, "hdf5")  # free again
    assert validate(dest).ok


# ---------------------------------------------------------------- disk errors


def test_out_under_a_regular_file_is_one_line(tmp_path):
    """A target that really cannot be written, even as root."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run_cli("convert", "trajnetpp", synth(tmp_path, "trajnetpp"), blocker / "out", check=False)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ") and str(blocker) in proc.stderr
    assert "Traceback" not in proc.stderr and blocker.read_text() == "x"


@pytest.mark.parametrize("code,words", [(errno.ENOSPC, "no space left on device"),
                                        (errno.EROFS, "read-only file system"),
                                        (errno.EACCES, "permission denied"),
                                        (errno.EDQUOT, "disk quota exceeded")])
def test_disk_errors_are_one_line_and_out_untouched(tmp_path, out_with_trajnetpp, monkeypatch, capsys, code, words):
    from unihumotion import cli
    from unihumotion.shards import TrackShardWriter

    out, before = out_with_trajnetpp
    raw = synth(tmp_path, "eth_ucy")
    target = out.parent / ".out.staging-0" / "tracks" / "part-00000.parquet"

    def fail(self, table):
        raise OSError(code, os.strerror(code), str(target))

    monkeypatch.setattr(TrackShardWriter, "write", fail)
    monkeypatch.setattr(sys, "argv", ["unihumotion", "convert", "eth_ucy", str(raw), str(out), "--quiet"])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err == f"error: {target}: {words}\n"
    assert tree_bytes(out) == before and debris(out) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod; the regular-file case covers it")
def test_read_only_parent_is_one_line(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        proc = run_cli("convert", "trajnetpp", synth(tmp_path, "trajnetpp"), parent / "out", check=False)
    finally:
        parent.chmod(0o755)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "permission denied" in proc.stderr


# ---------------------------------------------------------------- symlinks in RAW


def test_symlink_leading_outside_raw_is_refused_unless_followed(tmp_path, capsys):
    raw = synth(tmp_path, "trajnetpp", size=2)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    victim = sorted(raw.glob("*.ndjson"))[0]
    os.replace(victim, elsewhere / victim.name)
    victim.symlink_to(elsewhere / victim.name)
    (raw / "inside-link.txt").symlink_to(raw / "inside-target.txt")  # stays inside RAW: fine
    (raw / "inside-target.txt").write_text("x")

    proc = run_cli("convert", "trajnetpp", raw, tmp_path / "out", check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith(f"error: {victim}: symlink leads outside") and "--follow-symlinks" in proc.stderr
    assert not (tmp_path / "out").exists()

    capsys.readouterr()
    C.convert_dataset("trajnetpp", raw, tmp_path / "out", follow_symlinks=True)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("warning: following 1 symlink(s)") and str(victim) in err
    assert unihumotion.open(tmp_path / "out").tracks("trajnetpp").num_rows > 0


def test_directory_symlink_outside_raw_is_refused(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "real.txt").write_text("x")
    (raw / "sub").symlink_to(tmp_path, target_is_directory=True)
    with pytest.raises(UnihumotionError, match="symlink leads outside"):
        C.check_raw_symlinks(raw)
    assert C.check_raw_symlinks(raw, follow=True) == 1
