"""One writer at a time per output directory: an ``fcntl.flock`` on a lock file next to OUT.

The lock file is ``OUT.parent/.OUT.lock`` (never inside OUT, which is swapped as a whole). It is kept after
use: deleting it would let two processes lock two different files of the same name. The kernel releases the
lock when its holder dies, SIGKILL included. Locks are re-entrant within a process, and a forked child (a
conversion worker) closes its inherited copy of the descriptor, so an orphaned worker never holds the lock.

A process that finds the lock taken says so once on stderr and waits, up to ``timeout`` seconds (or
``$UNIHUMOTION_LOCK_TIMEOUT``), then fails with one line; no timeout means it waits as long as it takes.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from .errors import UnihumotionError

TIMEOUT_ENV = "UNIHUMOTION_LOCK_TIMEOUT"

# resolved lock path -> [fd, depth, shared]; one entry per lock this process holds
_HELD: dict[str, list] = {}


def _forget_in_child() -> None:
    """After a fork, the child closes its copies of the parent's lock descriptors (without unlocking them:
    ``LOCK_UN`` on a shared open file description would release the parent's lock)."""
    for fd, _depth, _shared in _HELD.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


os.register_at_fork(after_in_child=_forget_in_child)


def lock_path(out: str | Path) -> Path:
    """The lock file of output directory ``out``: ``.NAME.lock`` in its (resolved) parent."""
    out = Path(os.path.abspath(out))
    return out.parent.resolve() / f".{out.name}.lock"


def _timeout(timeout: float | None) -> float | None:
    if timeout is not None:
        return timeout
    text = os.environ.get(TIMEOUT_ENV, "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise UnihumotionError(f"${TIMEOUT_ENV} must be a number of seconds, got {text!r}") from None
    if not value >= 0:
        raise UnihumotionError(f"${TIMEOUT_ENV} must be >= 0 seconds, got {text!r}")
    return value


@contextlib.contextmanager
def lock_output(out: str | Path, *, shared: bool = False, timeout: float | None = None) -> Iterator[Path]:
    """Hold the lock on output directory ``out`` (exclusive, or ``shared`` for readers) and yield the lock file.

    Waits for another holder, with one line on stderr; raises ``UnihumotionError`` after ``timeout`` seconds.
    """
    path = lock_path(out)
    key = str(path)
    held = _HELD.get(key)
    if held is not None:  # re-entrant: an exclusive lock covers a nested shared request
        if held[2] and not shared:
            raise UnihumotionError("cannot take the exclusive lock while this process holds it shared", path)
        held[1] += 1
        try:
            yield path
        finally:
            held[1] -= 1
        return
    fd = _open(path, shared)
    if fd is None:  # a reader of a directory it cannot write to: nobody can take its lock through us either
        yield path
        return
    try:
        _acquire(fd, path, Path(out), fcntl.LOCK_SH if shared else fcntl.LOCK_EX, _timeout(timeout))
        if not shared:  # who holds it, for the waiting message of others (informative only)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[key] = [fd, 1, shared]
        try:
            yield path
        finally:
            del _HELD[key]
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def held_elsewhere(out: str | Path) -> bool:
    """Whether another process holds the lock on ``out`` now (a snapshot: it may be taken or let go right after)."""
    path = lock_path(out)
    if str(path) in _HELD or not path.exists():
        return False
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if _try_lock(fd, fcntl.LOCK_SH):  # shared: taken unless someone holds it exclusively
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        return True
    finally:
        os.close(fd)


def _open(path: Path, shared: bool) -> int | None:
    """The lock file's descriptor (created when missing). A shared lock also works through a read-only
    descriptor, and is skipped (None) where the lock file can be neither created nor opened."""
    if not shared:
        if path.parent.exists() and not path.parent.is_dir():
            raise UnihumotionError("is not a directory", path.parent)
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError:
        if not shared:
            raise
    try:
        return os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None


def _try_lock(fd: int, mode: int) -> bool:
    """One non-blocking ``flock`` attempt: True when taken, False when another process holds it."""
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
        return True
    except OSError as err:
        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        return False


def _acquire(fd: int, path: Path, out: Path, mode: int, timeout: float | None) -> None:
    if _try_lock(fd, mode):
        return
    holder = _holder(fd)
    wait = "" if timeout is None else f" (up to {timeout:g} s)"
    print(f"waiting for the lock on {out} held by another unihumotion process{holder}{wait}",
          file=sys.stderr, flush=True)
    if timeout is None:
        fcntl.flock(fd, mode)
        return
    deadline = time.monotonic() + timeout
    delay = 0.01
    while not _try_lock(fd, mode):
        left = deadline - time.monotonic()
        if left <= 0:
            raise UnihumotionError(f"timed out after {timeout:g} s waiting for the lock on {out} held by "
                                   f"another unihumotion process{holder}", path)
        time.sleep(min(delay, left))
        delay = min(delay * 2, 0.25)


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return ""
    return f" (pid {text})" if text.isdigit() else ""


@contextlib.contextmanager
def lock_outputs(exclusive: Iterable[str | Path], shared: Iterable[str | Path] = (), *,
                 timeout: float | None = None) -> Iterator[None]:
    """Hold several locks at once, taken in one global order (by lock file) so two processes never deadlock."""
    wanted: dict[str, tuple[Path, bool]] = {}
    for p in shared:
        wanted[str(lock_path(p))] = (Path(p), True)
    for p in exclusive:  # exclusive wins when a path is named both ways
        wanted[str(lock_path(p))] = (Path(p), False)
    with contextlib.ExitStack() as stack:
        for key in sorted(wanted):
            p, is_shared = wanted[key]
            stack.enter_context(lock_output(p, shared=is_shared, timeout=timeout))
        yield
