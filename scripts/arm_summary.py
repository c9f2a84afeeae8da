"""Mean and spread of each arm's `mtm eval -o` results in a folder (files ARM.sSEED.json, and ARM.json for a
baseline), written to FOLDER/summary.json; a margin between two arms inside their seeds' spread is inconclusive.

    .venv/bin/python scripts/arm_summary.py results/pretrained-vs-specific-shipped/trajnetpp ade fde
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
    out = {}
    for arm, values in arms.items():
        out[arm] = {m: {"values": v, "mean": statistics.fmean(v), "sd": statistics.stdev(v) if len(v) > 1 else None,
                        "seeds": len(v)} for m, v in values.items()}
    return out


def main() -> None:
    folder, metrics = Path(sys.argv[1]), sys.argv[2:]
    res = summary(folder, metrics)
    (folder / "summary.json").write_text(json.dumps({"command": " ".join(["scripts/arm_summary.py", *sys.argv[1:]]),
                                                     "arms": res}, indent=2) + "\n", encoding="utf-8")
    for arm, ms in res.items():
        print(arm, ", ".join(f"{m} {s['mean']:.4f}" + (f" ± {s['sd']:.4f}" if s["sd"] else "") for m, s in ms.items()))


if __name__ == "__main__":
    main()
