"""`mtm train` then `mtm eval` (and the cv baseline) on every converter's synthetic data, tiny model, a few steps.

    .venv/bin/python scripts/mtm_smoke_all.py [--work /tmp/mtm_smoke]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from mtm.synthetic import make_synthetic_out
from unihumotion.converters.registry import available


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="/tmp/mtm_smoke")
    ap.add_argument("--steps", type=int, default=3)
    a = ap.parse_args()
    work = Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    mtm = [sys.executable, "-m", "mtm.cli"]
    rows = []
    for name in available():
        out = work / name / "out"
        try:
            make_synthetic_out(out, dataset=name, size=3)
        except Exception as e:  # report and go on: one converter's synthetic data must not hide the others
            rows.append((name, f"synthetic data failed: {type(e).__name__}: {e}"))
            continue
        run = work / name / "run"
        p = subprocess.run(mtm + ["train", "--data", str(out), "--config", "tiny", "--max-steps", str(a.steps), "--out",
                                  str(run), "--no-progress"], capture_output=True, text=True)
        if p.returncode:
            rows.append((name, "train failed: " + p.stderr.strip().splitlines()[-1]))
            continue
        res = {}
        for model in ("mtm", "cv"):
            j = work / name / f"{model}.json"
            args = ["eval", "--data", str(out), "--split", "test", "-o", str(j)]
            args += ["--checkpoint", str(run / "best.pt")] if model == "mtm" else ["--model", "cv"]
            p = subprocess.run(mtm + args, capture_output=True, text=True)
            if p.returncode:
                res[model] = "eval failed: " + p.stderr.strip().splitlines()[-1]
            else:
                r = json.loads(j.read_text())
                r = r if "results" not in r else r["results"][0]
                res[model] = {k: r.get(k) for k in ("setting", "samples", "ade", "fde", "min_ade", "mpjpe_ms")}
        rows.append((name, res))
    for name, r in rows:
        print(name, json.dumps(r))


if __name__ == "__main__":
    main()
