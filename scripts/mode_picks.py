"""Which of a checkpoint's K trajectory modes its score head picks, and how each mode scores alone, on the
Trajnet++ scenes of one or more converted OUT folders (their train and test splits), written as one JSON object.

    .venv/bin/python scripts/mode_picks.py --checkpoint pretrained --out results/pretrain/mode-picks.json OUT...

Per OUT and split: windows scored, each mode's ADE (m), the best-scored mode's ADE and the share of windows on
which the score head picks each mode. It reads at most --max-windows windows per split (the first ones).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from mtm.checkpoint import load_checkpoint
from mtm.config import Config
from mtm.data import batches, open_sources
from mtm.inference.loading import model_from_checkpoint
from mtm.shipped import checkpoint_path


def mode_picks(model: torch.nn.Module, cfg: Config, out: Path, split: str, max_windows: int) -> dict:
    src = open_sources(out, split, ["trajnetpp"], "trajnetpp", scenes=True)[0]
    k = cfg.model.k_modes
    ade_sum, picks, scored, n = torch.zeros(k, dtype=torch.float64), torch.zeros(k), 0.0, 0
    with torch.no_grad():
        for _, b in batches(src, cfg, 256):
            o = model(b)
            err = torch.linalg.vector_norm(o["traj"] - b.y_traj[:, :, None], dim=-1).double()  # (B, Tp, K)
            ok = b.y_traj_valid[:, :, None].double()
            has = b.y_traj_valid.any(1)
            ade = ((err * ok).sum(1) / ok.sum(1).clamp(min=1))[has]  # (B', K)
            best = o["scores"][has].argmax(1)
            ade_sum += ade.sum(0)
            picks += torch.bincount(best, minlength=k)
            scored += float(ade.gather(1, best[:, None]).sum())
            n += int(has.sum())
            if n >= max_windows:
                break
    return {"windows": n, "mode_ade": [round(float(a) / n, 4) for a in ade_sum],
            "best_scored_ade": round(scored / n, 4), "picked": [round(float(p) / n, 4) for p in picks]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--max-windows", type=int, default=20000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, cfg = model_from_checkpoint(load_checkpoint(checkpoint_path(a.checkpoint)))
    model.eval()
    res = {"checkpoint": a.checkpoint, "k_modes": cfg.model.k_modes, "max_windows": a.max_windows, "outs": {}}
    for out in a.outs:
        res["outs"][out.name] = {s: mode_picks(model, cfg, out, s, a.max_windows) for s in ("train", "test")}
    a.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
