"""Model benchmark on CPU at the reference shapes, beside the public code's model; prints a markdown table
(docs/benchmarks_model.md). Not a test: run it by hand.

Shapes: batch 32, ego + 7 neighbours, 10 observed / 20 predicted trajectory frames at 5 fps, 39 joints with pose
tokens over 10 observed + 5 predicted frames; the paper's model size (the ``pretrain-paper`` config: d 128,
4 heads, 6 + 4 layers, FFN 512, K 20, dropout 0.1), not the CPU-scale defaults. The two Human3.6M cases are the
shipped ``h36m`` config (``--quick`` leaves it as is) at its shapes: batch 32, one person, 50 observed and 25
predicted frames at 25 fps; with and without the tokens of the trajectory, which is zero in ``--local`` data.

Every case runs in its own process (so its peak memory is its own), ``--reps`` times, the cases taking turns, so
that a change in the machine's load falls on all of them; a case's figure is the median over repetitions of each
process's median step. Ratios are always between cases of the same run. Wall time is the figure; process CPU
time is shown beside it, which is what to compare on a machine other jobs load.

With ``--public DIR`` (a checkout of vita-epfl/multi-transmotion; its code is imported from there, never copied
into this repository), the public code's model for trajectory-only fine-tuning (``ft_NBA/model.py``) runs the same
two trajectory-only cases: a training step as its ``ft_NBA/train.py`` takes one (its winner-takes-all loss, Adam,
gradient clip 1.0) and one-scene inference.

The every-agent cases time one scene of 8 agents: ``infer-every`` predicts all of them in one pass
(``model(b, every_agent=True)``), ``infer-peragent`` / ``infer-egoq-peragent`` take one ego-only pass per agent (the
paper's model / the ego-queries model); ratios between them are per predicted trajectory. ``--json FILE`` writes
the rows, every process's figures, the ratios and the command.

    .venv/bin/python bench/bench_model.py [--threads 2] [--steps 3] [--reps 3] [--public DIR] [--cases ...] [--json F]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

CASES = {  # key: (name, settings)
    "all": ("all modalities, pre-training masks, token dropping (ours)", dict(mods="all", drop=True, train=True)),
    "padded": ("all modalities, pre-training masks, zero-padded tokens (no dropping)",
               dict(mods="all", drop=False, train=True)),
    "traj": ("trajectory only, training step", dict(mods="traj", drop=True, train=True)),
    "infer": ("trajectory only, inference, one scene, 1 thread", dict(mods="traj", drop=True, train=False)),
    "traj-egoq": ("trajectory only, training step, ego queries only (neighbour_queries = false)",
                  dict(mods="traj", drop=True, train=True, ego_queries=True)),
    "infer-egoq": ("trajectory only, inference, one scene, 1 thread, ego queries only",
                   dict(mods="traj", drop=True, train=False, ego_queries=True)),
    "infer-every": ("every agent's trajectory in one pass (every_agent), one scene of 8, 1 thread",
                    dict(mods="traj", drop=True, train=False, every=True)),
    "infer-peragent": ("one ego-only pass per agent (8 one-scene passes), every agent's queries, 1 thread",
                       dict(mods="traj", drop=True, train=False, per_agent=True)),
    "infer-egoq-peragent": ("one ego-only pass per agent (8 one-scene passes), ego queries only, 1 thread",
                            dict(mods="traj", drop=True, train=False, ego_queries=True, per_agent=True)),
    "h36m": ("Human3.6M pose only (h36m.toml), training step", dict(mods="h36m", train=True)),
    "h36m-traj": ("the same with the zero trajectory's tokens (predict_traj = true), training step",
                  dict(mods="h36m-traj", train=True)),
    "public-traj": ("public code: trajectory only, training step", dict(mods="traj", train=True, public=True)),
    "public-infer": ("public code: trajectory only, inference, one scene, 1 thread",
                     dict(mods="traj", train=False, public=True)),
}


RATIOS = (  # (slower case, faster case, what the ratio says)
    ("padded", "all", "token dropping speed-up over zero-padded tokens"),
    ("public-traj", "traj", "trajectory-only training, samples/s against the public code"),
    ("public-infer", "infer", "one-scene inference, speed-up over the public code"),
    ("h36m-traj", "h36m", "Human3.6M training without the zero trajectory's tokens"),
    ("traj", "traj-egoq", "trajectory-only training with the ego's queries alone"),
    ("infer", "infer-egoq", "one-scene inference with the ego's queries alone"),
    ("public-traj", "traj-egoq", "trajectory-only training with the ego's queries alone, against the public code"),
    ("public-infer", "infer-egoq", "one-scene inference with the ego's queries alone, against the public code"),
    ("infer-peragent", "infer-every", "every agent in one pass, per predicted trajectory, against an ego-only pass "
     "per agent (the same model)"),
    ("infer-egoq-peragent", "infer-every", "every agent in one pass, per predicted trajectory, against an ego-only "
     "pass per agent of the ego-queries model"),
    ("public-infer", "infer-every", "every agent in one pass, per predicted trajectory, against the public code (one "
     "trajectory a pass)"),
)


def zero_padded_model(cfg: Any, mask: Any) -> Any:
    """Our model fed the reference's way, for comparison only: absent or masked tokens are zeros that still attend
    (every segment built, every agent padded to the longest)."""
    import torch

    from mtm.model import MultiTransmotion

    class ZeroPaddedTokens(MultiTransmotion):
        def agent_tokens(self, b, valid, pose_q, rows):  # type: ignore[no-untyped-def]
            x = {m: b.x[m] * valid[m][..., None] if m in valid else b.x[m] for m in b.x}
            every = {m: torch.ones_like(v) for m, v in valid.items()}
            return super().agent_tokens(dataclasses.replace(b, x=x), every, pose_q, rows)

        def _buckets(self, counts):  # type: ignore[no-untyped-def]
            return [torch.arange(counts.numel(), device=counts.device)]

    return ZeroPaddedTokens(cfg, mask)


def public_model(root: Path) -> tuple[Any, Any]:
    """The public code's fine-tuning model class and loss, imported from a checkout at ``root``."""
    mods = []
    for name, rel in (("public_mt_model", "ft_NBA/model.py"), ("public_mt_metrics", "ft_NBA/utils/metrics.py")):
        spec = importlib.util.spec_from_file_location(name, root / rel)
        if spec is None or spec.loader is None or not (root / rel).is_file():
            sys.exit(f"error: --public {root}: no {rel} (a checkout of vita-epfl/multi-transmotion is expected)")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        mods.append(mod)
    return mods[0].TransMotion, mods[1].FT_Traj_MSE_LOSS_MULTI_MODAL_UNIMOTION


def run_case(mods: str, train: bool, threads: int, steps: int, quick: bool, batch_all: int, drop: bool = True,
             public: bool = False, public_root: str = "", ego_queries: bool = False, every: bool = False,
             per_agent: bool = False) -> dict:
    import torch

    from mtm.config import load_config
    from mtm.data import prepare
    from mtm.model import MultiTransmotion
    from mtm.model.losses import compute_loss
    from mtm.synthetic import FakeWindowSet

    torch.set_num_threads(1 if not train else threads)
    torch.manual_seed(0)
    if mods.startswith("h36m"):  # the shipped Human3.6M config at its shapes: 50 + 25 frames at 25 fps, one person
        cfg = load_config("h36m")
        cfg.model.predict_traj = mods == "h36m-traj"
        b = prepare(FakeWindowSet(n=32, agents=1, obs=50, pred=25, fps=25.0, modalities=("traj", "pose3d"))
                    .batch(range(32)), cfg)
        model = MultiTransmotion(cfg.model, cfg.mask)
        return time_steps(model, lambda: compute_loss(model(b), b, cfg.train)[0], lambda: model(b), cfg, train,
                          steps, 32)
    cfg = load_config("pretrain-paper")  # the paper's size (the shapes the public code runs at), not the CPU defaults
    cfg.train.neighbours = 7
    cfg.model.neighbour_queries = not ego_queries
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
    if public:
        TransMotion, public_loss = public_model(Path(public_root))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its encoder layers warn that they are not batch-first
            model = TransMotion(nhid=cfg.model.d_model, nhead=cfg.model.n_heads, dim_feedfwd=cfg.model.d_ff,
                                nlayers_local=cfg.model.cmt_layers, nlayers_global=cfg.model.social_layers,
                                output_scale=1, obs_and_pred=30, num_tokens=81, device="cpu").float()
        N, To = b.agent_mask.shape[1], b.obs_frames
        tgt = torch.zeros(batch, To, N * 81, 4)  # its input layout: 81 token columns per agent, trajectory first
        tgt.view(batch, To, N, 81, 4)[..., 0, :2] = b.x["traj"].transpose(1, 2)
        target = torch.zeros(batch, b.pred_frames, 81, 4)
        target[:, :, 0, :2] = b.y_traj
        padding = (~b.agent_mask).float()

        def forward_loss() -> Any:
            pred = model(tgt, padding, metamask=train)[0]  # (20, B, 30, 2)
            return public_loss("cpu", pred[:, :, To:], target)

        def infer() -> Any:
            return model(tgt, padding)
    else:
        model = MultiTransmotion(cfg.model, cfg.mask) if drop else zero_padded_model(cfg.model, cfg.mask)

        def forward_loss() -> Any:
            return compute_loss(model(b), b, cfg.train)[0]

        def infer() -> Any:
            if per_agent:  # an ego-only pass for each of the scene's agents (the same work as its own window)
                return [model(b) for _ in range(int(b.agent_mask[0].sum()))]
            return model(b, every_agent=every)
    res = time_steps(model, forward_loss, infer, cfg, train, steps, batch)
    res["trajectories"] = int(b.agent_mask[0].sum()) if (every or per_agent) else batch
    return res


def time_steps(model: Any, forward_loss: Any, infer: Any, cfg: Any, train: bool, steps: int, batch: int) -> dict:
    """Median wall and CPU time of ``steps`` training steps (or 30 or more inferences) after one warm-up."""
    import torch

    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def step() -> tuple[float, float]:  # as mtm.training takes one (less the data loading)
        t, c = time.perf_counter(), time.process_time()
        if train:
            model.train()
            loss = forward_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            opt.step()
        else:
            model.eval()
            with torch.no_grad():
                infer()
        return time.perf_counter() - t, time.process_time() - c

    step()  # warm-up
    n = steps if train else max(30, steps)
    times = [step() for _ in range(n)]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"median_s": statistics.median(w for w, _ in times), "min_s": min(w for w, _ in times),
            "cpu_s": statistics.median(c for _, c in times), "steps": n, "batch": batch, "peak_rss_mb": peak,
            "rss_before_mb": base, "params": sum(p.numel() for p in model.parameters())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the training cases (inference: 1)")
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per process (inference: 30 or more)")
    ap.add_argument("--reps", type=int, default=3, help="processes per case, the cases taking turns")
    ap.add_argument("--quick", action="store_true", help="1 + 1 layers, for a smoke test")
    ap.add_argument("--batch-all", type=int, default=32, help="batch of the all-modality cases (per-sample cost is "
                    "linear in the batch; a smaller one keeps the run short)")
    ap.add_argument("--public", default="", help="checkout of vita-epfl/multi-transmotion: time its model too")
    ap.add_argument("--cases", default="", help=f"comma-separated subset of {', '.join(CASES)} (default: all; the "
                    "public ones only with --public)")
    ap.add_argument("--json", default="", help="also write the rows, the ratios and the command to this JSON file")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case is not None:
        settings = CASES[a.case][1]
        print(json.dumps(run_case(**settings, threads=a.threads, steps=a.steps, quick=a.quick, batch_all=a.batch_all,
                                  public_root=a.public)))
        return
    keys = [k for k in (a.cases.split(",") if a.cases else CASES) if a.cases or a.public or "public" not in k]
    unknown = [k for k in keys if k not in CASES]
    if unknown or ("public" in ",".join(keys) and not a.public):
        sys.exit(f"error: unknown case {unknown[0]!r}; valid: {', '.join(CASES)}" if unknown
                 else "error: the public cases need --public DIR")
    runs: dict[str, list[dict]] = {k: [] for k in keys}
    for rep in range(a.reps):
        for k in keys[rep % len(keys):] + keys[:rep % len(keys)]:  # a different case first each repetition
            cmd = [sys.executable, __file__, "--case", k, "--threads", str(a.threads), "--steps", str(a.steps),
                   "--batch-all", str(a.batch_all), "--public", str(Path(a.public).resolve()) if a.public else ""]
            cmd += ["--quick"] if a.quick else []
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
            if p.returncode != 0:
                sys.exit(p.stderr)
            runs[k].append(json.loads(p.stdout.strip().splitlines()[-1]))
    res = {k: {**rs[0], **{f: statistics.median(r[f] for r in rs) for f in ("median_s", "cpu_s", "peak_rss_mb")}}
           for k, rs in runs.items()}
    size = "QUICK 1+1 layers" if a.quick else "d 128, 6 + 4 layers, FFN 512, K 20, dropout 0.1"
    print(f"CPU, torch threads {a.threads} for training steps (1 for inference), {size}; median of {a.reps} "
          f"processes per case\n")
    print("| case | batch | time per step | per sample | samples/s | per predicted trajectory | CPU time per step "
          "| peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|")
    for k, r in res.items():
        per = r["median_s"] / r["batch"]
        traj = r["median_s"] / r.get("trajectories", r["batch"])
        print(f"| {CASES[k][0]} | {r['batch']} | {r['median_s'] * 1000:.1f} ms | {per * 1000:.2f} ms | "
              f"{1 / per:.1f} | {traj * 1000:.2f} ms | {r['cpu_s'] * 1000:.1f} ms | {r['peak_rss_mb']:.0f} |")
    print()
    ratios = []
    for slow, fast, label in RATIOS:
        if slow in res and fast in res:
            n = res[fast].get("trajectories", res[fast]["batch"]) / res[slow].get("trajectories", res[slow]["batch"])
            w = res[slow]["median_s"] / res[fast]["median_s"] * n  # per predicted trajectory (per sample)
            c = res[slow]["cpu_s"] / res[fast]["cpu_s"] * n
            ratios.append({"slow": slow, "fast": fast, "label": label, "wall": w, "cpu": c})
            print(f"- {label}: {w:.2f}x (CPU time {c:.2f}x)")
    if a.json:
        out = Path(a.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        argv = [x if x != a.public else "PATH/TO/multi-transmotion" for x in sys.argv[1:]]
        doc = {"command": "bench/bench_model.py " + " ".join(argv), "threads": a.threads, "reps": a.reps,
               "steps": a.steps, "quick": a.quick, "torch": __import__("torch").__version__,
               "cases": {k: {"name": CASES[k][0], **r, "processes": runs[k]} for k, r in res.items()},
               "ratios": ratios}
        out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(runs), file=sys.stderr)


if __name__ == "__main__":
    main()
