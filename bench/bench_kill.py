"""Random-kill benchmark: is OUT intact after a conversion is SIGKILLed at a random moment? Not a test (not in CI).

    python bench/bench_kill.py [--trials 100] [--seed 0] [--workers 1] [--no-exchange] [--keep]

OUT holds a Trajnet++ dataset and a small ETH/UCY conversion. Each trial starts
``unihumotion convert eth_ucy BIG OUT --overwrite`` and SIGKILLs its whole process group at a time drawn
uniformly over the length of an unkilled run. Right after the kill (with no recovery run yet) OUT must be
intact: its manifest loads, ``validate`` passes, the Trajnet++ files are the same bytes as before, the ETH/UCY
shards are exactly those of the small or of the big conversion (never a mix), and OUT holds no file its manifest
does not list. Where the filesystem has no atomic exchange, a kill between the two renames leaves OUT absent
with a swap journal; then the check runs after the next command's recovery. A following conversion of the small
ETH/UCY data must then succeed and leave nothing next to OUT. Prints "N/N intact".
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from unihumotion.converters.registry import get_converter  # noqa: E402
from unihumotion.staging import locked_output  # noqa: E402
from unihumotion.validate import validate  # noqa: E402

NO_EXCHANGE = ("import sys, unihumotion.staging as S; S._exchange = lambda a, b: False; "
               "sys.argv[0] = 'unihumotion'; from unihumotion.cli import main; main()")


def cli(*args: object, exchange: bool = True) -> list[str]:
    """``unihumotion ARGS``; without ``exchange``, as on a filesystem that has no atomic exchange."""
    head = ["-m", "unihumotion.cli"] if exchange else ["-c", NO_EXCHANGE]
    return [sys.executable, *head, *map(str, args)]


def shards(out: Path, dataset: str) -> set[tuple[str, str, int]]:
    m = json.loads((out / "manifest.json").read_text())
    return {(s["path"], s["sha256"], s["rows"]) for s in m["shards"] if s["dataset"] == dataset}


def debris(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*") if p.name != f".{out.name}.lock")


def check(out: Path, trajnetpp: set, small: set, big: set) -> tuple[str | None, str]:
    """(problem or None, state) of OUT as a reader finds it."""
    if not (out / "manifest.json").exists():
        return "no manifest", "-"
    rep = validate(out, physics=False)
    if not rep.ok:
        return f"invalid: {rep.errors[:2]}", "-"
    if shards(out, "trajnetpp") != trajnetpp:
        return "trajnetpp shards changed", "-"
    eth = shards(out, "eth_ucy")
    state = "old" if eth == small else "new" if eth == big else None
    if state is None:
        return "eth_ucy shards are neither the old nor the new conversion", "-"
    listed = {p for p, _, _ in trajnetpp | eth} | {"manifest.json"}
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    if on_disk != listed:
        return f"files not in the manifest: {sorted(on_disk - listed)[:3]}", state
    return None, state


def run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{proc.stderr}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1, help="--workers of the killed conversion")
    ap.add_argument("--no-exchange", action="store_true",
                    help="killed conversions use the two-rename swap with its journal instead of RENAME_EXCHANGE")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per trial")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="bench-kill-"))
    try:
        raw_tp, raw_small, raw_big = work / "raw-trajnetpp", work / "raw-eth-small", work / "raw-eth-big"
        get_converter("trajnetpp").synthesize(raw_tp, seed=1, size=2, frames=300, agents=20)
        get_converter("eth_ucy").synthesize(raw_small, seed=2, size=1, frames=200, agents=10)
        get_converter("eth_ucy").synthesize(raw_big, seed=3, size=12, frames=1500, agents=80)
        out, ref = work / "out", work / "ref"
        run(cli("convert", "trajnetpp", raw_tp, out, "--quiet"))
        run(cli("convert", "eth_ucy", raw_small, out, "--quiet"))
        trajnetpp, small = shards(out, "trajnetpp"), shards(out, "eth_ucy")
        t0 = time.perf_counter()
        run(cli("convert", "eth_ucy", raw_big, ref, "--quiet", "--workers", args.workers))
        span = time.perf_counter() - t0
        big = shards(ref, "eth_ucy")
        print(f"an unkilled conversion takes {span:.2f} s; killing at uniform times in [0, {span * 1.05:.2f}] s")

        intact, states, finished = 0, {"old": 0, "new": 0}, 0
        recovered = 0
        for trial in range(args.trials):
            at = rng.uniform(0, span * 1.05)
            proc = subprocess.Popen(cli("convert", "eth_ucy", raw_big, out, "--overwrite", "--quiet", "--workers",
                                        args.workers, exchange=not args.no_exchange), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True, cwd=REPO, start_new_session=True)
            time.sleep(at)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            else:
                finished += 1
            proc.wait()
            problem, state = check(out, trajnetpp, small, big)
            if problem == "no manifest" and (out.parent / f".{out.name}.swap.json").exists():
                with locked_output(out):  # the recovery every command runs first (no-exchange filesystems)
                    recovered += 1
                problem, state = check(out, trajnetpp, small, big)
            follow = subprocess.run(cli("convert", "eth_ucy", raw_small, out, "--overwrite", "--quiet"),
                                    capture_output=True, text=True, cwd=REPO)
            if problem is None and follow.returncode != 0:
                problem = f"the following conversion failed: {follow.stderr.strip()}"
            if problem is None and (shards(out, "eth_ucy") != small or debris(out)):
                problem = f"after the following conversion: {debris(out) or 'wrong eth_ucy shards'}"
            if problem is None:
                intact += 1
                states[state] += 1
            if args.verbose or problem:
                print(f"trial {trial + 1}: kill at {at:.2f} s: {problem or 'intact'} ({state} state)")
        print(f"states found: old {states['old']}, new {states['new']}; {finished} run(s) finished before "
              f"the kill; {recovered} needed the journal recovery")
        print(f"{intact}/{args.trials} intact")
        return 0 if intact == args.trials else 1
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
