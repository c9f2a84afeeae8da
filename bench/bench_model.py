"""Model benchmark on CPU at the reference shapes; prints a markdown table (docs/benchmarks_model.md).

Shapes: batch 32, ego + 7 neighbours, 10 observed / 20 predicted trajectory frames at 5 fps, 39 joints with pose
tokens over 10 observed + 5 predicted frames, paper-size model (d 128, 6 + 4 layers, FFN 512, K 20).
Each case runs in its own process so that its peak memory (max RSS) is its own.

    .venv/bin/python bench/bench_model.py [--threads 2] [--steps 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

CASES = {
    "all modalities, pre-training masks, token dropping (ours)": dict(mods="all", drop=True, train=True),
    "all modalities, pre-training masks, zero-padded tokens (no dropping)": dict(mods="all", drop=False, train=True),
    "trajectory only, training step": dict(mods="traj", drop=True, train=True),
    "trajectory only, inference, one scene, 1 thread": dict(mods="traj", drop=True, train=False),
}


def run_case(mods: str, drop: bool, train: bool, threads: int, steps: int, quick: bool, batch_all: int) -> dict:
    import torch

    from mtm.config import Config
    from mtm.data import prepare
    from mtm.losses import compute_loss
    from mtm.model import MultiTransmotion
    from mtm.synthetic import FakeWindowSet

    torch.set_num_threads(1 if not train else threads)
    torch.manual_seed(0)
    cfg = Config()
    cfg.train.neighbours = 7
    cfg.model.pose_obs_seconds, cfg.model.pose_pred_seconds = 2.0, 1.0
    if quick:
        cfg.model.cmt_layers, cfg.model.social_layers = 1, 1
    modalities = ("traj", "bbox3d", "bbox2d", "pose3d", "pose2d") if mods == "all" else ("traj",)
    cfg.model.modalities = list(modalities)
    if mods == "traj":
        cfg.model.predict_pose = False
    batch = (batch_all if mods == "all" else 32) if train else 1
    ws = FakeWindowSet(n=batch, agents=8, obs=10, pred=20, fps=5.0, modalities=modalities)
    b = prepare(ws.batch(range(batch)), cfg)
    model = MultiTransmotion(cfg.model, cfg.mask)
    model.drop_tokens = drop
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def step() -> float:
        t = time.perf_counter()
        if train:
            model.train()
            loss, _ = compute_loss(model(b), b, cfg.train)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        else:
            model.eval()
            with torch.no_grad():
                model(b)
        return time.perf_counter() - t

    step()  # warm-up
    n = steps if train else max(30, steps)
    times = [step() for _ in range(n)]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"median_s": statistics.median(times), "min_s": min(times), "steps": n, "batch": batch,
            "peak_rss_mb": peak, "rss_before_mb": base, "params": model.num_params()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="1 + 1 layers, for a smoke test")
    ap.add_argument("--batch-all", type=int, default=32, help="batch of the all-modality cases (per-sample cost is "
                    "linear in the batch; a smaller one keeps the run short)")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case is not None:
        print(json.dumps(run_case(**CASES[a.case], threads=a.threads, steps=a.steps, quick=a.quick,
                                  batch_all=a.batch_all)))
        return
    res = {}
    for name in CASES:
        cmd = [sys.executable, __file__, "--case", name, "--threads", str(a.threads), "--steps", str(a.steps),
               "--batch-all", str(a.batch_all)]
        cmd += ["--quick"] if a.quick else []
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            sys.exit(p.stderr)
        res[name] = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"CPU, torch threads {a.threads} for training steps (1 for inference), {'QUICK 1+1 layers' if a.quick else 'd 128, 6 + 4 layers, K 20'}\n")
    print("| case | batch | time per step | per sample | peak RSS (MB) |")
    print("|---|---|---|---|---|")
    for name, r in res.items():
        per = r["median_s"] / r["batch"]
        print(f"| {name} | {r['batch']} | {r['median_s'] * 1000:.1f} ms | {per * 1000:.2f} ms | {r['peak_rss_mb']:.0f} |")
    d = res[list(CASES)[0]]["median_s"]
    z = res[list(CASES)[1]]["median_s"]
    print(f"\ntoken dropping speed-up over zero-padded tokens: {z / d:.2f}x "
          f"(peak RSS {res[list(CASES)[1]]['peak_rss_mb']:.0f} -> {res[list(CASES)[0]]['peak_rss_mb']:.0f} MB)")
    print(json.dumps(res), file=sys.stderr)


if __name__ == "__main__":
    main()
