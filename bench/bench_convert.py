"""Conversion and loading benchmarks (results in docs/benchmarks.md). Not a test: run it by hand.

    python bench/bench_convert.py [--quick] [--repeats 3] [--only trajnetpp,jta,...] [--floors]
                                  [--workers-only trajnetpp,jta [--json results/bench/convert-workers.json]
                                   [--wait-load 0.5] [--note TEXT]]

Every figure is a whole process (wall time, CPU time and peak RSS) measured in the same run as its baseline, runs
alternating A B A B; ratios are taken pair by pair and their median reported, because these machines are noisy.
``--floors`` runs only the floors of issue 12: Trajnet++ and ETH/UCY at 1 M rows in two shapes against a stdlib
parse plus a pyarrow write of the same rows (``bench/floors.py parse-write``), and NBA against its parse.

``--workers-only`` with ``--json`` appends one run to the JSON's ``runs`` (each run: its pairs, the 1-minute load
average before each command and the CPU seconds the rest of the machine used during it, the medians, min and max,
the date and ``--note``), so several separate runs of the same command stay side by side. ``--wait-load L`` waits, before the run, until the 1-minute load average is below
L (polled every 20 s, at most 15 minutes; the wait is recorded).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "bench" / "results"
PY = sys.executable


def measure(cmd: list[str]) -> dict[str, float]:
    out = subprocess.run([PY, str(REPO / "bench" / "_run.py"), *cmd], capture_output=True, text=True, cwd=REPO)
    if out.returncode != 0:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout)


def paired(a: list[str], b: list[str], repeats: int, before=None) -> dict[str, float]:
    """Run A and B alternately; medians of each and of the pairwise ratio A/B."""
    ra, rb = [], []
    for _ in range(repeats):
        for cmd, acc in ((a, ra), (b, rb)):
            if before:
                before()
            acc.append(measure(cmd))
    ratios = [x["wall_s"] / y["wall_s"] for x, y in zip(ra, rb)]
    cpu_ratios = [x["cpu_s"] / y["cpu_s"] for x, y in zip(ra, rb)]
    return {"a_wall_s": statistics.median(x["wall_s"] for x in ra), "b_wall_s": statistics.median(y["wall_s"] for y in rb),
            "a_cpu_s": statistics.median(x["cpu_s"] for x in ra), "b_cpu_s": statistics.median(y["cpu_s"] for y in rb),
            "a_peak_mib": max(x["peak_mib"] for x in ra), "b_peak_mib": max(y["peak_mib"] for y in rb),
            "ratio": statistics.median(ratios), "cpu_ratio": statistics.median(cpu_ratios), "repeats": repeats}


def cli(*args: str) -> list[str]:
    return [PY, "-m", "unihumotion.cli", *args]


def rows_of(out: Path, dataset: str) -> int:
    m = json.loads((out / "manifest.json").read_text())
    return sum(m["datasets"][dataset]["frames"].values())


def synth(dataset: str, raw: Path, **kw) -> Path:
    if raw.exists():
        return raw
    from unihumotion.converters.registry import get_converter

    get_converter(dataset).synthesize(raw, seed=0, **kw)
    return raw


CASES = {
    # dataset: (synthesize kwargs at small and large scale, extra convert args)
    "trajnetpp": ({"size": 10, "frames": 1500, "agents": 220}, {"size": 100, "frames": 1500, "agents": 220}),
    "jta": ({"size": 2, "frames": 900, "people": 30}, {"size": 8, "frames": 900, "people": 30}),
    "nba": ({"size": 25}, {"size": 100}),
    # pose datasets at realistic lengths: H36M ~40 s at 50 fps, AMASS ~20 s at 120 fps, 3DPW ~30 s at 30 fps
    "h36m": ({"size": 7, "frames": 2000}, {"size": 28, "frames": 2000}),
    "amass": ({"size": 6, "frames": 2400}, {"size": 24, "frames": 2400}),
    "3dpw": ({"size": 4, "frames": 900}, {"size": 16, "frames": 900}),
    "jrdb_pose": ({"size": 2, "frames": 450}, {"size": 8, "frames": 450}),
    "eth_ucy": ({"size": 10, "frames": 1500, "agents": 220}, {"size": 100, "frames": 1500, "agents": 220}),
}


def options_for(dataset: str, raw: Path) -> list[str]:
    if dataset == "amass":
        return ["--skeleton", str(raw / "smpl_skeleton.npz")]
    return []


def bench_dataset(name: str, repeats: int, quick: bool) -> dict:
    small_kw, large_kw = CASES[name]
    result = {}
    for label, kw in (("small", small_kw), ("large", large_kw)):
        if quick and label == "large":
            continue
        raw = synth(name, WORK / f"raw-{name}-{label}", **kw)
        out = WORK / f"out-{name}-{label}"
        opts = options_for(name, raw)
        clean = lambda out=out: shutil.rmtree(out, ignore_errors=True)  # noqa: E731
        convert = cli("convert", name, str(raw), str(out), "--quiet", *opts)
        floor = [PY, str(REPO / "bench" / "floors.py"), "parse", name, str(raw)] + \
            [f"{k.lstrip('-').replace('-', '_')}={v}" for k, v in zip(opts[::2], opts[1::2])]
        r = paired(convert, floor, repeats, before=clean)
        clean()
        subprocess.run(convert, check=True, cwd=REPO)
        rows = rows_of(out, name)
        r |= {"rows": rows, "rows_per_s": rows / r["a_wall_s"], "raw_mib": sum(f.stat().st_size for f in raw.rglob("*")
                                                                              if f.is_file()) / 2**20}
        result[label] = r
    return result


FLOOR_SHAPES = {"wide": (10, 1000), "real-like": (46, 220)}  # files, walkers per file (every one on 100 frames)
FLOOR_FRAMES = 100


def floor_raw(dataset: str, shape: str) -> Path:
    """About 1 M rows of Trajnet++ ndjson or ETH/UCY SGAN txt in one of issue 12's shapes: 10 files of 1,000
    walkers, or 46 files of 220 (the real files' crowd size), each walker on all 100 frames (frame step 10).
    Positions are rounded to 0.01 m as in the real files; Trajnet++ files hold a scene record (21 samples) every 4
    samples of every walker, one per 5 track rows as in the real training files."""
    files, walkers = FLOOR_SHAPES[shape]
    raw = WORK / f"raw-{dataset}-{shape}"
    if raw.exists():
        return raw
    tmp = raw.with_name(raw.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    t = 0.4 * np.arange(FLOOR_FRAMES)[:, None, None]
    for i in range(files):
        rng = np.random.default_rng(1000 * files + i)
        xy = rng.uniform(-10, 10, (walkers, 2)) + rng.normal(0, 0.5, (walkers, 2)) * t
        xy = np.round(xy + rng.normal(0, 0.02, (FLOOR_FRAMES, walkers, 2)).cumsum(axis=0), 2)
        if dataset == "trajnetpp":
            scenes = [{"scene": {"id": k, "p": p, "s": 10 * s, "e": 10 * (s + 20), "fps": 2.5,
                                 "tag": [1 + k % 4, [] if k % 4 != 2 else [1]]}}
                      for k, (p, s) in enumerate((p, s) for p in range(walkers) for s in range(0, FLOOR_FRAMES - 20, 4))]
            tracks = [{"track": {"f": 10 * f, "p": p, "x": float(xy[f, p, 0]), "y": float(xy[f, p, 1])}}
                      for f in range(FLOOR_FRAMES) for p in range(walkers)]
            (tmp / f"scene_{i:04d}.ndjson").write_text("".join(json.dumps(r) + "\n" for r in scenes + tracks))
        else:
            (tmp / f"scene_{i:04d}.txt").write_text("".join(f"{10 * f}\t{float(p)}\t{xy[f, p, 0]:.2f}\t{xy[f, p, 1]:.2f}\n"
                                                        for f in range(FLOOR_FRAMES) for p in range(walkers)))
    tmp.rename(raw)
    return raw


def bench_floors(repeats: int) -> dict:
    """Trajnet++ and ETH/UCY conversions against the stdlib parse + pyarrow write floor, in both shapes."""
    res = {}
    for dataset in ("trajnetpp", "eth_ucy"):
        for shape in FLOOR_SHAPES:
            raw = floor_raw(dataset, shape)
            out, floor_out = WORK / f"out-floor-{dataset}", WORK / f"floor-{dataset}"

            def clean(out=out, floor_out=floor_out):
                shutil.rmtree(out, ignore_errors=True)
                shutil.rmtree(floor_out, ignore_errors=True)

            print(f"floor: {dataset} {shape} ...", file=sys.stderr)
            r = paired(cli("convert", dataset, str(raw), str(out), "--quiet"),
                       [PY, str(REPO / "bench" / "floors.py"), "parse-write", dataset, str(raw), str(floor_out)],
                       repeats, before=clean)
            clean()
            subprocess.run(cli("convert", dataset, str(raw), str(out), "--quiet"), check=True, cwd=REPO)
            res[f"{dataset}/{shape}"] = r | {"rows": rows_of(out, dataset), "files": FLOOR_SHAPES[shape][0]}
            clean()
    return res


def load1() -> float:
    """The 1-minute load average."""
    return os.getloadavg()[0]


def busy_cpu_s() -> float | None:
    """CPU seconds the whole machine has been busy (all cores, from /proc/stat); None where there is none."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(v) for v in fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def wait_for_load(limit: float, poll_s: float = 20, most_s: float = 900) -> dict:
    """Wait until the 1-minute load average is below ``limit`` (polled every ``poll_s``, at most ``most_s``)."""
    t0 = time.monotonic()
    while load1() >= limit and time.monotonic() - t0 < most_s:
        print(f"load {load1():.2f} >= {limit}: waiting ...", file=sys.stderr)
        time.sleep(poll_s)
    return {"limit": limit, "waited_s": round(time.monotonic() - t0, 1), "load_at_start": load1(),
            "reached": load1() < limit}


def bench_workers(names: list[str], repeats: int) -> dict:
    """--workers 2 against --workers 1 on the large synthetic sets, pair by pair (``pairs``: each command's
    wall and CPU seconds, the load before it, and the pair's speed-up, --workers 1 wall / --workers 2 wall)."""
    res = {}
    for name in names:
        raw = synth(name, WORK / f"raw-{name}-large", **CASES[name][1])
        out = WORK / f"out-{name}-workers"
        opts = options_for(name, raw)
        pairs: list[dict] = []
        loads: list[float] = []
        two = cli("convert", name, str(raw), str(out), "--quiet", "--workers", "2", *opts)
        one = cli("convert", name, str(raw), str(out), "--quiet", *opts)
        ra, rb = [], []
        for _ in range(repeats):  # as paired(), keeping every pair
            for cmd, acc in ((two, ra), (one, rb)):
                shutil.rmtree(out, ignore_errors=True)
                loads.append(load1())
                busy = busy_cpu_s()
                got = measure(cmd)
                if busy is not None:  # what else ran meanwhile: other jobs, and bench/_run.py itself (about 0.05 s)
                    got["others_cpu_s"] = busy_cpu_s() - busy - got["cpu_s"]
                acc.append(got)
        shutil.rmtree(out, ignore_errors=True)
        for i, (a, b) in enumerate(zip(ra, rb)):
            pairs.append({"workers2_wall_s": a["wall_s"], "workers1_wall_s": b["wall_s"],
                          "workers2_cpu_s": a["cpu_s"], "workers1_cpu_s": b["cpu_s"],
                          "load_before": [loads[2 * i], loads[2 * i + 1]],
                          "others_cpu_s": [a.get("others_cpu_s"), b.get("others_cpu_s")],
                          "speedup": b["wall_s"] / a["wall_s"]})
        speedups = [p["speedup"] for p in pairs]
        res[name] = {
            "a_wall_s": statistics.median(x["wall_s"] for x in ra), "b_wall_s": statistics.median(y["wall_s"] for y in rb),
            "a_cpu_s": statistics.median(x["cpu_s"] for x in ra), "b_cpu_s": statistics.median(y["cpu_s"] for y in rb),
            "ratio": statistics.median(x["wall_s"] / y["wall_s"] for x, y in zip(ra, rb)),
            "cpu_ratio": statistics.median(x["cpu_s"] / y["cpu_s"] for x, y in zip(ra, rb)), "repeats": repeats,
            "speedup_median": statistics.median(speedups), "speedup_min": min(speedups),
            "speedup_max": max(speedups), "load_max": max(loads),
            "others_cpu_s_max": max((c for p in pairs for c in p["others_cpu_s"] if c is not None), default=None),
            "pairs": pairs}
    return res


def record_run(path: Path, workers: dict, wait: dict | None, note: str, repeats: int) -> None:
    """Append this run to the JSON at ``path`` (its ``runs``)."""
    doc = json.loads(path.read_text()) if path.exists() else {
        "command": "OMP_NUM_THREADS=1 bench/bench_convert.py --workers-only NAME --json PATH", "runs": []}
    doc["runs"].append({"date": datetime.datetime.now().isoformat(timespec="seconds"), "note": note,
                        "machine": f"{os.cpu_count()} CPUs, {platform.machine()}, {platform.system()}",
                        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "repeats": repeats,
                        "wait_for_load": wait, "datasets": workers})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def bench_windows(repeats: int) -> dict:
    """Windows per second into dense arrays, one core, traj only and (JTA) every modality."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import unihumotion

    res = {}
    for name, setting, mods in (("trajnetpp", "trajnetpp", ("traj",)), ("jta", "default", None)):
        out = next((o for o in (WORK / f"out-{name}-large", WORK / f"out-{name}-small") if o.exists()), None)
        if out is None:
            continue
        ws = unihumotion.open(out).windows(name, "train", setting)
        kw = {} if mods is None else {"modalities": mods}
        ws.batch(range(min(256, len(ws))), **kw)  # builds the per-sequence dense cache once
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for s in range(0, len(ws), 256):
                ws.batch(range(s, min(s + 256, len(ws))), **kw)
            rates.append(len(ws) / (time.perf_counter() - t0))
        res[f"{name}/{setting}/{'traj' if mods else 'all'}"] = {"windows": len(ws), "windows_per_s": statistics.median(rates)}
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", default=",".join(CASES))
    ap.add_argument("--floors", action="store_true", help="only the floors of issue 12 (and NBA against its parse)")
    ap.add_argument("--workers-only", default="", metavar="NAME,...", help="only --workers 2 against 1 on these")
    ap.add_argument("--json", type=Path, default=None, help="with --workers-only: append this run to this JSON")
    ap.add_argument("--wait-load", type=float, default=None, metavar="L",
                    help="with --workers-only: first wait until the 1-minute load average is below L")
    ap.add_argument("--note", default="", help="with --json: a note on the machine's state, kept with the run")
    args = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    if args.workers_only:
        names = args.workers_only.split(",")
        for name in names:  # synthesized before the wait, not inside the run
            synth(name, WORK / f"raw-{name}-large", **CASES[name][1])
        wait = wait_for_load(args.wait_load) if args.wait_load is not None else None
        results = {"datasets": {}, "workers": bench_workers(names, args.repeats)}
        (WORK / "workers.json").write_text(json.dumps(results, indent=2))
        if args.json:
            record_run(args.json, results["workers"], wait, args.note, args.repeats)
        print(report(results))
        return
    if args.floors:
        results = {"floors": bench_floors(args.repeats), "datasets": {"nba": bench_dataset("nba", args.repeats, False)}}
        (WORK / "floors.json").write_text(json.dumps(results, indent=2))
        print(report(results))
        return
    results = {"datasets": {}}
    for name in args.only.split(","):
        print(f"benchmarking {name} ...", file=sys.stderr)
        results["datasets"][name] = bench_dataset(name, args.repeats, args.quick)
        (WORK / "convert.json").write_text(json.dumps(results, indent=2))
    if not args.quick and {"trajnetpp", "eth_ucy"} & set(args.only.split(",")):
        results["floors"] = bench_floors(args.repeats)
    if not args.quick:
        print("workers ...", file=sys.stderr)
        results["workers"] = bench_workers([n for n in ("trajnetpp", "jta") if n in args.only], args.repeats)
    results["windows"] = bench_windows(args.repeats)
    (WORK / "convert.json").write_text(json.dumps(results, indent=2))
    print(report(results))


def report(r: dict) -> str:
    lines = ["| dataset | scale | raw MiB | track rows | convert s | rows/s | peak MiB | parse-only s | convert / parse "
             "| CPU ratio |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, d in r["datasets"].items():
        for label, x in d.items():
            lines.append(f"| {name} | {label} | {x['raw_mib']:.1f} | {x['rows']:,} | {x['a_wall_s']:.2f} | "
                         f"{x['rows_per_s']:,.0f} | {x['a_peak_mib']:.0f} | {x['b_wall_s']:.2f} | {x['ratio']:.2f} | "
                         f"{x['cpu_ratio']:.2f} |")
    if "floors" in r:
        lines += ["", "| dataset | shape | files | rows | convert wall s | floor wall s | wall ratio | convert CPU s | "
                  "floor CPU s | CPU ratio | convert peak MiB | floor peak MiB |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, v in r["floors"].items():
            dataset, shape = key.split("/")
            lines.append(f"| {dataset} | {shape} | {v['files']} | {v['rows']:,} | {v['a_wall_s']:.2f} | {v['b_wall_s']:.2f} | "
                         f"**{v['ratio']:.2f}** | {v['a_cpu_s']:.2f} | {v['b_cpu_s']:.2f} | **{v['cpu_ratio']:.2f}** | "
                         f"{v['a_peak_mib']:.0f} | {v['b_peak_mib']:.0f} |")
    for name, w in r.get("workers", {}).items():
        lines.append(f"{name} --workers 2 vs 1: {w['a_wall_s']:.2f} s vs {w['b_wall_s']:.2f} s "
                     f"(ratio {w['ratio']:.2f}, speed-up {1 / w['ratio']:.2f}x).")
        if "speedup_median" in w:
            lines.append(f"  pairs: speed-up median {w['speedup_median']:.2f}x, min {w['speedup_min']:.2f}x, max "
                         f"{w['speedup_max']:.2f}x; load before each command at most {w['load_max']:.2f}; other "
                         f"CPU during a command at most {w['others_cpu_s_max'] or 0:.2f} s.")
    if "windows" in r:
        lines += ["", "| windows | count | windows/s (one core) |", "|---|---|---|"]
        lines += [f"| {k} | {v['windows']:,} | {v['windows_per_s']:,.0f} |" for k, v in r["windows"].items()]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
