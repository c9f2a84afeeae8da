"""Real-data experiment (docs/results.md): convert the real Trajnet++ and ETH/UCY samples with crowds_zara01 held out
as the test split (in both, since it is the same scene), train for at most N minutes, evaluate against constant
velocity on the held-out file.

    .venv/bin/python scripts/mtm_realdata.py --work /tmp/mtm_real --minutes 14
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HELD_OUT = "crowds_zara01"


def sample_data() -> Path:
    env = os.environ.get("UNIHUMOTION_SAMPLE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def convert(work: Path) -> Path:
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    out = work / "out"
    if out.exists():
        return out
    for name in ("trajnetpp", "eth_ucy"):
        raw = sample_data() / name
        seqs = [r.name for r in get_converter(name)(raw).sequences()]
        held = [s for s in seqs if HELD_OUT in s]
        print(name, "sequences:", seqs, "held out:", held, flush=True)
        convert_dataset(name, raw, out, split=("train", *[f"{s}=test" for s in held]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="/tmp/mtm_real")
    ap.add_argument("--minutes", type=float, default=14.0)
    ap.add_argument("--config", default=str(Path(__file__).with_name("mtm_realdata.toml")))
    ap.add_argument("--max-steps", type=int, default=0)
    a = ap.parse_args()
    work = Path(a.work)
    out = convert(work)
    mtm = [sys.executable, "-m", "mtm.cli"]
    run = work / "run"
    cmd = mtm + ["train", "--data", str(out), "--config", a.config, "--out", str(run), "--max-minutes", str(a.minutes),
                 "--no-progress"]
    if a.max_steps:
        cmd += ["--max-steps", str(a.max_steps)]
    subprocess.run(cmd, check=True)
    results = {}
    # every window of the held-out file, then (Trajnet++) only its official scenes: primary pedestrian, per type
    for ds, setting, scenes in (("trajnetpp", "trajnetpp", False), ("trajnetpp", "trajnetpp", True),
                                ("eth_ucy", "eth_ucy", False), ("eth_ucy", "trajnetpp", False)):
        for model in ("mtm", "cv"):
            name = setting + (" scenes" if scenes else "")
            j = work / f"{ds}_{name.replace(' ', '_')}_{model}.json"
            args = ["eval", "--data", str(out), "--split", "test", "--datasets", ds, "--setting", setting, "-o", str(j)]
            args += (["--checkpoint", str(run / "best.pt"), "--paired-cv"] if model == "mtm"
                     else ["--model", "cv", "--config", a.config])
            subprocess.run(mtm + args + (["--scenes"] if scenes else []), check=True)
            results[f"{ds}/{name}/{model}"] = json.loads(j.read_text())
    (work / "summary.json").write_text(json.dumps(results, indent=2))
    print("| data / setting | model | samples | ADE | FDE | minADE@K | minFDE@K | ADE - CV (95% CI) | FDE - CV |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, r in results.items():
        ds, st, model = key.split("/")
        vs = r.get("vs_cv", {})
        paired = [f"{v['diff']:+.3f} ({v['diff_95ci'][0]:+.3f}, {v['diff_95ci'][1]:+.3f})" if (v := vs.get(m)) else ""
                  for m in ("ade", "fde")]
        print(f"| {ds} / {st} | {model} | {r['samples']} | {r['ade']:.3f} | {r['fde']:.3f} | {r['min_ade']:.3f} "
              f"| {r['min_fde']:.3f} | {paired[0]} | {paired[1]} |")


if __name__ == "__main__":
    main()
