"""Mean and spread of each arm's `mtm eval -o` results in a folder (files ARM.sSEED.json, and ARM.json for a
baseline), written to FOLDER/summary.json; a margin between two arms inside their seeds' spread is inconclusive.

    .venv/bin/python scripts/arm_summary.py results/pretrained-vs-specific-shipped/trajnetpp ade fde

With --pool, the runs of one task of `mtm experiment` are pooled over several of its --out folders (one value per
folder and variant: e.g. one pre-training seed a folder), written to OUT:

    .venv/bin/python scripts/arm_summary.py --pool OUT.json TASK DIR... --metrics METRIC...
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def summary(folder: Path, metrics: list[str]) -> dict:
    arms: dict[str, dict[str, list[float]]] = {}
    for path in sorted(folder.glob("*.json")):
        if path.name == "summary.json":
            continue
        arm = path.stem.split(".s")[0]
        result = json.loads(path.read_text(encoding="utf-8"))["results"][0]
        for m in metrics:
            arms.setdefault(arm, {}).setdefault(m, []).append(float(result[m]))
    return _stats(arms)


def _stats(arms: dict[str, dict[str, list[float]]]) -> dict:
    return {arm: {m: {"values": v, "mean": statistics.fmean(v), "sd": statistics.stdev(v) if len(v) > 1 else None,
                      "seeds": len(v)} for m, v in values.items()} for arm, values in arms.items()}


def pooled(dirs: list[Path], task: str, metrics: list[str]) -> dict:
    """Each variant's value of each metric in every DIR/<run>/result.json of ``task``, over the folders in order;
    a variant with several seeds in one folder is refused (pool one seed a folder)."""
    arms: dict[str, dict[str, list[float]]] = {}
    for folder in dirs:
        seen: set[str] = set()
        for path in sorted(folder.glob("*/result.json")):
            r = json.loads(path.read_text(encoding="utf-8"))
            if r.get("task") != task:
                continue
            if r["variant"] in seen:
                raise SystemExit(f"error: {folder}: more than one {r['variant']} run of {task}")
            seen.add(r["variant"])
            for m in metrics:
                value = r
                for part in m.split("."):
                    value = value[part]
                arms.setdefault(r["variant"], {}).setdefault(m, []).append(float(value))
    return _stats(arms)


def main() -> None:
    args = sys.argv[1:]
    if args and args[0] == "--pool":
        if len(args) < 4 or "--metrics" not in args[3:]:
            raise SystemExit("usage: arm_summary.py --pool OUT.json TASK DIR... --metrics METRIC...")
        out, task, rest = Path(args[1]), args[2], args[3:]
        cut = rest.index("--metrics")
        res = pooled([Path(d) for d in rest[:cut]], task, rest[cut + 1:])
    else:
        folder, metrics = Path(args[0]), args[1:]
        res = summary(folder, metrics)
        out = folder / "summary.json"
    out.write_text(json.dumps({"command": " ".join(["scripts/arm_summary.py", *args]), "arms": res}, indent=2)
                   + "\n", encoding="utf-8")
    for arm, ms in res.items():
        print(arm, ", ".join(f"{m} {s['mean']:.4f}" + (f" ± {s['sd']:.4f}" if s["sd"] else "") for m, s in ms.items()))


if __name__ == "__main__":
    main()
