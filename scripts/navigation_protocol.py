"""The navigation protocol of issue 25: compact `mtm navigate run --json` files into results/navigation/, and make
the table (per seed and pooled, with exact McNemar tests on the paired collisions) into
results/navigation/summary.json.

    # one run's JSON (written with --out RAW.json) -> results/navigation/NAME.json, per-episode lists compacted
    python scripts/navigation_protocol.py compact RAW.json results/navigation/fresh_mtm_g4_s20.json
    # every results/navigation/*.json -> results/navigation/summary.json (and the table on stdout)
    python scripts/navigation_protocol.py summary

File names: PHASE_PREDICTOR[_KIND_hHUMANS][_gGAIN]_sSEED.json, PHASE one of scenario, tune, fresh (`none` has no gain: its robot
has no predictions). The compact file keeps every summary number of the run, its `vs_none` block, and per
episode the outcome as one letter (`outcomes`: s success, c collision, t timeout) and the end time (`times`, s),
so that two runs on the same seed can be paired afterwards (mtm against cv).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from mtm.evaluation.metrics import cluster_bootstrap
from mtm.navigate.evaluate import paired_collisions, wilson

RESULTS = Path(__file__).resolve().parents[1] / "results" / "navigation"
NAME = re.compile(r"^(?P<phase>scenario|tune|fresh)_(?P<pred>[a-z]+)(?:_(?:circle|square)_h\d+)?(?:_g(?P<gain>[0-9.]+))?"
                  r"_s(?P<seed>\d+)$")
PAIRS = (("mtm", "none"), ("cv", "none"), ("mtm", "cv"))
ABSOLUTE = re.compile(r'"(/(?:tmp|work|home|root|Users|mnt|var)/[^"]*)"')


def compact(raw: Path, out: Path) -> None:
    """Write ``raw``'s run with its per-episode records as two short lists; refuse machine-absolute paths."""
    if not NAME.match(out.stem):
        sys.exit(f"error: {out.name} does not follow PHASE_PREDICTOR[_gGAIN]_sSEED.json")
    run = json.loads(raw.read_text())
    episodes = run.pop("per_episode")
    if [e["index"] for e in episodes] != list(range(len(episodes))):
        sys.exit(f"error: {raw} does not hold episodes 0 .. n-1")
    run["outcomes"] = "".join(e["outcome"][0] for e in episodes)
    run["times"] = [round(e["time"], 2) for e in episodes]
    text = json.dumps(run, indent=1) + "\n"
    found = ABSOLUTE.findall(text)
    if found:
        sys.exit(f"error: {raw} holds machine-absolute paths: {found}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out} ({len(text)} bytes)")


def load_runs(folder: Path) -> list[dict]:
    runs = []
    for path in sorted(folder.glob("*.json")):
        m = NAME.match(path.stem)
        if m is None:
            continue
        run = json.loads(path.read_text())
        run.update({"file": path.name, "phase": m["phase"], "gain": float(m["gain"]) if m["gain"] else None})
        runs.append(run)
    return runs


def row(runs: list[dict]) -> dict:
    """One predictor's numbers over one or more seeds (pooled: episodes added up)."""
    out = np.concatenate([np.array(list(r["outcomes"])) for r in runs])
    times = np.concatenate([np.asarray(r["times"], float) for r in runs])
    n, col, suc = len(out), int((out == "c").sum()), int((out == "s").sum())
    ok = times[out == "s"]
    return {"episodes": n, "collisions": col, "collision_rate": col / n, "collision_rate_95ci": wilson(col, n),
            "success_rate": suc / n, "success_rate_95ci": wilson(suc, n), "timeout_rate": float((out == "t").mean()),
            "time_mean": float(ok.mean()) if ok.size else None,
            "predictor_ms_mean": float(np.mean([r["predictor_ms_mean"] for r in runs])),
            "seeds": [r["seed"] for r in runs], "files": [r["file"] for r in runs]}


def compare(a: list[dict], b: list[dict]) -> dict:
    """A against B on the same episodes (seeds in the same order; on a seed where one run has more episodes, the
    first ones both have): collisions (McNemar) and completion time over
    the episodes both completed, each difference with a 95 % bootstrap interval over episodes."""
    if [r["seed"] for r in a] != [r["seed"] for r in b]:
        raise ValueError("compare runs on the same seeds")
    n = [min(x["episodes"], y["episodes"]) for x, y in zip(a, b)]  # episode i of a seed is the same in both
    oa = np.concatenate([np.array(list(r["outcomes"][:k])) for r, k in zip(a, n)])
    ob = np.concatenate([np.array(list(r["outcomes"][:k])) for r, k in zip(b, n)])
    idx = np.concatenate([np.arange(k) + 10**6 * r["seed"] for r, k in zip(a, n)])
    out = paired_collisions(oa == "c", ob == "c", idx)
    out["episodes_per_seed"] = n
    ds = (oa == "s").astype(float) - (ob == "s").astype(float)
    out.update({"success_rate_diff": float(ds.mean()), "success_rate_diff_95ci": list(cluster_bootstrap(ds, idx))})
    ta = np.concatenate([np.asarray(r["times"][:k], float) for r, k in zip(a, n)])
    tb = np.concatenate([np.asarray(r["times"][:k], float) for r, k in zip(b, n)])
    both = (oa == "s") & (ob == "s")
    if both.any():
        d = ta[both] - tb[both]
        out.update({"time_both_success": int(both.sum()), "time_diff": float(d.mean()),
                    "time_diff_95ci": list(cluster_bootstrap(d, idx[both])),
                    "time_diff_pct": 100 * float(d.mean()) / float(tb[both].mean())})
    return out


def table(runs: list[dict], phase: str) -> dict:
    """Per (predictor, gain): each seed and all seeds pooled; for the fresh phase the pairs of PAIRS too."""
    mine = [r for r in runs if r["phase"] == phase]
    groups: dict[str, list[dict]] = {}
    for r in sorted(mine, key=lambda r: (r["predictor"], r["gain"] or 0, r["scenario"], r["humans"], r["seed"])):
        key = r["predictor"] if r["gain"] is None else f"{r['predictor']} g{r['gain']:g}"
        if phase == "scenario":
            key = f"{r['predictor']} {r['scenario']} {r['humans']}"
        groups.setdefault(key, []).append(r)
    out: dict = {}
    for key, rs in groups.items():
        out[key] = {f"seed {r['seed']}": row([r]) for r in rs}
        if len(rs) > 1:
            out[key]["pooled"] = row(rs)
    if phase == "tune":  # every gain against none on its tuning seeds
        pairs = [(k, "none") for k in groups if k != "none" and "none" in groups]
    elif phase == "fresh":  # one gain per predictor here
        names = {k.split()[0]: k for k in groups}
        pairs = [(names[a], names[b]) for a, b in PAIRS if a in names and b in names]
    else:
        pairs = []
    for a, b in pairs:
        seeds = {r["seed"] for r in groups[a]} & {r["seed"] for r in groups[b]}
        ra = [r for r in groups[a] if r["seed"] in seeds]
        rb = [r for r in groups[b] if r["seed"] in seeds]
        out[f"{a} vs {b}"] = {f"seed {x['seed']}": compare([x], [y]) for x, y in zip(ra, rb)}
        if len(ra) > 1:
            out[f"{a} vs {b}"]["pooled"] = compare(ra, rb)
    return out


def pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def print_table(summary: dict) -> None:
    for phase, groups in summary["phases"].items():
        print(f"\n## {phase}\n")
        print("| run | episodes | collision rate | success | timeout | time (s) | ms / step |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for key, parts in groups.items():
            if " vs " in key:
                continue
            for part, r in parts.items():
                lo, hi = r["collision_rate_95ci"]
                t = f"{r['time_mean']:.2f}" if r["time_mean"] is not None else "-"
                print(f"| {key} ({part}) | {r['episodes']} | {pct(r['collision_rate'])} [{100 * lo:.1f}, "
                      f"{100 * hi:.1f}] | {pct(r['success_rate'])} | {pct(r['timeout_rate'])} | {t} | "
                      f"{r['predictor_ms_mean']:.1f} |")
        pairs = [(k, v) for k, v in groups.items() if " vs " in k]
        if pairs:
            print("\n| pair | collisions: only A / only B / both | difference (pp) | McNemar p | success (pp) | "
                  "time difference |")
            print("| --- | --- | --- | --- | --- | --- |")
            for key, parts in pairs:
                for part, c in parts.items():
                    lo, hi = c["collision_rate_diff_95ci"]
                    t = (f"{c['time_diff_pct']:+.1f} % [{c['time_diff_95ci'][0]:+.2f}, {c['time_diff_95ci'][1]:+.2f} s]"
                         if "time_diff" in c else "-")
                    print(f"| {key} ({part}) | {c['collision_only_this']} / {c['collision_only_baseline']} / "
                          f"{c['collision_both']} | {100 * c['collision_rate_diff']:+.1f} [{100 * lo:+.1f}, "
                          f"{100 * hi:+.1f}] | {c['collision_mcnemar_p']:.3g} | {100 * c['success_rate_diff']:+.1f} "
                          f"[{100 * c['success_rate_diff_95ci'][0]:+.1f}, {100 * c['success_rate_diff_95ci'][1]:+.1f}] | {t} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compact", help="RAW.json -> results/navigation/NAME.json")
    c.add_argument("raw", type=Path)
    c.add_argument("out", type=Path)
    s = sub.add_parser("summary", help="results/navigation/*.json -> results/navigation/summary.json")
    s.add_argument("--folder", type=Path, default=RESULTS)
    args = ap.parse_args()
    if args.cmd == "compact":
        compact(args.raw, args.out)
        return
    runs = load_runs(args.folder)
    summary = {"command": "python scripts/navigation_protocol.py summary",
               "phases": {p: table(runs, p) for p in ("scenario", "tune", "fresh") if any(r["phase"] == p for r in runs)}}
    (args.folder / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print_table(summary)


if __name__ == "__main__":
    main()
