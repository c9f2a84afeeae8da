"""Baselines the conversion benchmark compares against, run as whole processes.

- ``parse-write trajnetpp RAW OUT``: read every ndjson line with json.loads and write the same keys and traj
  column with pyarrow (no validation, resampling, windows or manifest): the floor of issues 2 and 12.
- ``parse-write eth_ucy RAW OUT``: the same for ETH/UCY txt files, each line split and its values read with
  float() (the stdlib parse of a whitespace-separated text).
- ``parse DATASET RAW [--option k=v]``: only the converter's own parsing (list + read every sequence), no
  resampling or writing: the floor of each converter's benchmark.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def parse_write_trajnetpp(raw: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for f in sorted(raw.rglob("*.ndjson")):
        fr, p, xy = [], [], []
        for line in f.open():
            rec = json.loads(line)
            t = rec.get("track")
            if t is not None:
                fr.append(t["f"])
                p.append(t["p"])
                xy.append((t["x"], t["y"]))
        _write("trajnetpp", f.stem, fr, p, xy, out)


def parse_write_eth_ucy(raw: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for f in sorted(raw.rglob("*.txt")):
        fr, p, xy = [], [], []
        for line in f.open():
            parts = line.split()
            if parts:
                frame, ped, x, y = (float(v) for v in parts)
                fr.append(int(frame))
                p.append(int(ped))
                xy.append((x, y))
        _write("eth_ucy", f.stem, fr, p, xy, out)


def _write(dataset: str, name: str, fr: list[int], p: list[int], xy: list[tuple[float, float]], out: Path) -> None:
    n = len(fr)
    table = pa.table({
        "dataset": pa.array([dataset] * n), "split": pa.array(["train"] * n),
        "sequence": pa.array([name] * n), "agent": pa.array(p, pa.int64()), "frame": pa.array(fr, pa.int64()),
        "traj": pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(xy, np.float32).reshape(-1)), 2),
    }).sort_by([("agent", "ascending"), ("frame", "ascending")])
    pq.write_table(table, out / f"{name}.parquet", compression="zstd")


def parse_only(dataset: str, raw: Path, options: dict[str, str]) -> None:
    from unihumotion.converters.registry import get_converter

    conv = get_converter(dataset)(raw, **options)
    rows = 0
    for ref in conv.sequences():
        seq = conv.read(ref)
        rows += sum(len(a.frames) for a in seq.agents)
    print(rows)


if __name__ == "__main__":
    if sys.argv[1] == "parse-write":
        {"trajnetpp": parse_write_trajnetpp, "eth_ucy": parse_write_eth_ucy}[sys.argv[2]](Path(sys.argv[3]),
                                                                                      Path(sys.argv[4]))
    else:
        opts = dict(a.split("=", 1) for a in sys.argv[4:])
        parse_only(sys.argv[2], Path(sys.argv[3]), opts)
