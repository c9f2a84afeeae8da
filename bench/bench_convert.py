"""Conversion and loading benchmarks (results in docs/benchmarks.md). Not a test: run it by hand.

    python bench/bench_convert.py [--quick] [--repeats 3] [--only trajnetpp,jta,...]

Every figure is a whole process (wall time and peak RSS) measured in the same run as its baseline, runs
alternating A B A B; ratios are taken pair by pair and their median reported, because these machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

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
    return {"a_wall_s": statistics.median(x["wall_s"] for x in ra), "b_wall_s": statistics.median(y["wall_s"] for y in rb),
            "a_peak_mib": max(x["peak_mib"] for x in ra), "b_peak_mib": max(y["peak_mib"] for y in rb),
            "ratio": statistics.median(ratios)}


def cli(*args: str) -> list[str]:
    return [PY, "-m", "unihumotion.cli", *args]


def rows_of(out: Path, dataset: str) -> int:
    m = json.loads((out / "manifest.json").read_text())
    return sum(m["datasets"][dataset]["frames"].values())


def synth(dataset: str, raw: Path, **kw) -> Path:
    if raw.exists():
        return raw
    from converters.registry import get_converter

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


def bench_trajnetpp_floor(repeats: int) -> dict:
    raw = synth("trajnetpp", WORK / "raw-trajnetpp-large", **CASES["trajnetpp"][1])
    out, floor_out = WORK / "out-tp-floor", WORK / "floor-tp"

    def clean():
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(floor_out, ignore_errors=True)

    r = paired(cli("convert", "trajnetpp", str(raw), str(out), "--quiet"),
               [PY, str(REPO / "bench" / "floors.py"), "parse-write", "trajnetpp", str(raw), str(floor_out)], repeats,
               before=clean)
    clean()
    subprocess.run(cli("convert", "trajnetpp", str(raw), str(out), "--quiet"), check=True, cwd=REPO)
    return {"vs_parse_write": r, "rows": rows_of(out, "trajnetpp")}


def bench_workers(names: list[str], repeats: int) -> dict:
    """--workers 2 against --workers 1 on the large synthetic sets."""
    res = {}
    for name in names:
        raw = synth(name, WORK / f"raw-{name}-large", **CASES[name][1])
        out = WORK / f"out-{name}-workers"
        opts = options_for(name, raw)
        res[name] = paired(cli("convert", name, str(raw), str(out), "--quiet", "--workers", "2", *opts),
                           cli("convert", name, str(raw), str(out), "--quiet", *opts), repeats,
                           before=lambda out=out: shutil.rmtree(out, ignore_errors=True))
        shutil.rmtree(out, ignore_errors=True)
    return res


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
    args = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    results = {"datasets": {}}
    for name in args.only.split(","):
        print(f"benchmarking {name} ...", file=sys.stderr)
        results["datasets"][name] = bench_dataset(name, args.repeats, args.quick)
        (WORK / "convert.json").write_text(json.dumps(results, indent=2))
    if not args.quick and "trajnetpp" in args.only:
        print("trajnetpp floor and workers ...", file=sys.stderr)
        results["trajnetpp_floor"] = bench_trajnetpp_floor(args.repeats)
    if not args.quick:
        print("workers ...", file=sys.stderr)
        results["workers"] = bench_workers([n for n in ("trajnetpp", "jta") if n in args.only], args.repeats)
    results["windows"] = bench_windows(args.repeats)
    (WORK / "convert.json").write_text(json.dumps(results, indent=2))
    print(report(results))


def report(r: dict) -> str:
    lines = ["| dataset | scale | raw MiB | track rows | convert s | rows/s | peak MiB | parse-only s | convert / parse |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, d in r["datasets"].items():
        for label, x in d.items():
            lines.append(f"| {name} | {label} | {x['raw_mib']:.1f} | {x['rows']:,} | {x['a_wall_s']:.2f} | "
                         f"{x['rows_per_s']:,.0f} | {x['a_peak_mib']:.0f} | {x['b_wall_s']:.2f} | {x['ratio']:.2f} |")
    if "trajnetpp_floor" in r:
        f = r["trajnetpp_floor"]
        v = f["vs_parse_write"]
        lines += ["", f"Trajnet++ {f['rows']:,} rows: convert {v['a_wall_s']:.2f} s vs json.loads + pyarrow write "
                  f"{v['b_wall_s']:.2f} s: ratio {v['ratio']:.2f}; peak {v['a_peak_mib']:.0f} MiB vs {v['b_peak_mib']:.0f} MiB."]
    for name, w in r.get("workers", {}).items():
        lines.append(f"{name} --workers 2 vs 1: {w['a_wall_s']:.2f} s vs {w['b_wall_s']:.2f} s "
                     f"(ratio {w['ratio']:.2f}, speed-up {1 / w['ratio']:.2f}x).")
    lines += ["", "| windows | count | windows/s (one core) |", "|---|---|---|"]
    lines += [f"| {k} | {v['windows']:,} | {v['windows_per_s']:,.0f} |" for k, v in r["windows"].items()]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
