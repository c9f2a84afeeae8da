"""Where the main process of a conversion spends its wall time (results in docs/benchmarks.md). Not a test.

    OMP_NUM_THREADS=1 python bench/profile_convert.py [--repeats 3] [--wait-load 0.5]
                                                      [--json results/bench/convert-phases.json]

Converts the large synthetic Trajnet++ set of ``bench/bench_convert.py --workers-only trajnetpp`` with 1 and 2
workers, each in a fresh process as the ``convert`` command runs it (pandas hidden), and times the main process's
phases: imports, plan, the chunks (until the first and the last comes back), the window indexes, the manifest
entry; with the main process's and the workers' CPU seconds. Two costs the code before issue 29's last change paid
are measured beside: reading every track shard back for the normalisation statistics (``split_stats``), and
pyarrow's pandas import on its first numpy conversion. Figures are medians over the repeats.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "bench" / "results"
T0 = time.perf_counter()


def child(raw: str, out: str, workers: int) -> None:
    """One traced conversion; prints the phases as JSON."""
    import resource

    from unihumotion import convert
    from unihumotion import workers as w

    marks: dict[str, float] = {"imports": time.perf_counter() - T0}
    chunks: list[float] = []

    def timed(name: str, f):
        def g(*a, **k):
            got = f(*a, **k)
            marks[name] = time.perf_counter() - T0
            return got
        return g

    for name in ("plan_conversion", "_manifest_without", "_convert_sequences", "_write_indexes", "_dataset_entry"):
        setattr(convert, name, timed(name, getattr(convert, name)))
    add = convert._Collected.add

    def added(self, c):
        chunks.append(time.perf_counter() - T0)
        add(self, c)

    convert._Collected.add = added
    shutil.rmtree(out, ignore_errors=True)
    with w.pandas_hidden():
        convert.convert_dataset("trajnetpp", raw, out, workers=workers)
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({"marks": marks, "first_chunk": chunks[0], "last_chunk": chunks[-1], "chunks": len(chunks),
                      "total": time.perf_counter() - T0, "main_cpu_s": me.ru_utime + me.ru_stime,
                      "workers_cpu_s": kids.ru_utime + kids.ru_stime}))


def phases(run: dict) -> dict[str, float]:
    """Seconds of each phase of the main process, in order."""
    m = run["marks"]
    return {"imports": m["imports"], "plan": m["_manifest_without"] - m["imports"],
            "until_first_chunk": run["first_chunk"] - m["_manifest_without"],
            "first_to_last_chunk": run["last_chunk"] - run["first_chunk"],
            "after_last_chunk": m["_convert_sequences"] - run["last_chunk"],
            "window_indexes": m["_write_indexes"] - m["_convert_sequences"],
            "manifest_entry_and_swap": run["total"] - m["_write_indexes"], "total": run["total"],
            "main_cpu_s": run["main_cpu_s"], "workers_cpu_s": run["workers_cpu_s"]}


def pandas_import_s() -> float:
    """pyarrow's first numpy conversion in a fresh process with pandas at hand (it imports pandas)."""
    code = ("import time, numpy as np, pyarrow as pa; t = time.perf_counter(); pa.array(np.zeros(1)); "
            "print(time.perf_counter() - t)")
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--note", default="")
    ap.add_argument("--wait-load", type=float, default=None, metavar="L",
                    help="first wait until the 1-minute load average is below L (as bench_convert.py)")
    ap.add_argument("--child", nargs=3, metavar=("RAW", "OUT", "WORKERS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]))
        return
    sys.path.insert(0, str(REPO / "bench"))
    from bench_convert import CASES, busy_cpu_s, synth, wait_for_load

    raw = synth("trajnetpp", WORK / "raw-trajnetpp-large", **CASES["trajnetpp"][1])
    wait = wait_for_load(args.wait_load) if args.wait_load is not None else None
    busy, mine = busy_cpu_s(), time.process_time()
    out = WORK / "out-trajnetpp-phases"
    runs: dict[int, list[dict]] = {1: [], 2: []}
    for _ in range(args.repeats):
        for n in (2, 1):
            got = subprocess.run([sys.executable, __file__, "--child", str(raw), str(out), str(n)],
                                 capture_output=True, text=True, check=True, cwd=REPO)
            runs[n].append(phases(json.loads(got.stdout)))
    from unihumotion.normstats import split_stats

    shards = sorted((out / "tracks").rglob("*.parquet"))
    read_back = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        split_stats(shards)
        read_back.append(time.perf_counter() - t)
    shutil.rmtree(out, ignore_errors=True)
    kids = os.times()
    others = busy_cpu_s() - busy - (time.process_time() - mine) - kids.children_user - kids.children_system \
        if busy is not None else None
    result = {f"workers_{n}": {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
    result["stats_read_back_s"] = statistics.median(read_back)
    result["pandas_import_s"] = statistics.median(pandas_import_s() for _ in range(args.repeats))
    doc = {"command": "OMP_NUM_THREADS=1 bench/profile_convert.py --repeats N --json PATH",
           "date": datetime.datetime.now().isoformat(timespec="seconds"), "note": args.note,
           "machine": f"{os.cpu_count()} CPUs", "repeats": args.repeats, "wait_for_load": wait,
           "load_after": os.getloadavg()[0], "others_cpu_s": others, "medians": result}
    text = json.dumps(doc, indent=1) + "\n"
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
