"""``mtm``: train, evaluate, predict and plot Multi-Transmotion on unihumotion data."""

from __future__ import annotations

import json
import sys
import traceback

import click

from unihumotion.errors import UnihumotionError

BUG_LINE = "error: this is a bug in mtm; please report it with the command above and this traceback"


def _fail(msg: str) -> None:
    click.echo(f"error: {msg}", err=True)
    sys.exit(2)


def _csv(value: str | None) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()] if value else []


def _ints(value: str, option: str) -> list[int]:
    try:
        return [int(v) for v in _csv(value)]
    except ValueError:
        raise click.BadParameter(f"{value!r}: comma-separated integers expected", param_hint=option) from None


class _Group(click.Group):
    def invoke(self, ctx: click.Context):
        """The project's own errors are one line and exit 2; anything else is a bug: its traceback, then a line
        asking to report it, exit 1."""
        try:
            return super().invoke(ctx)
        except UnihumotionError as e:
            _fail(str(e))
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception:
            traceback.print_exc()
            click.echo(BUG_LINE, err=True)
            sys.exit(1)


_verify = click.option("--verify/--no-verify", default=True, show_default=True,
                       help="check the sha256 of the data shards against the manifest before using them")


@click.group(cls=_Group)
def main() -> None:
    """Multi-Transmotion: pre-trained transformer for multimodal trajectory and pose prediction."""


@main.command("train", epilog="Example: mtm train --data OUT --config tiny --max-steps 200 --out runs/tiny")
@click.option("--data", "data", required=True, type=click.Path(exists=True, file_okay=False), help="converted OUT folder")
@click.option("--config", "config", default=None, help="TOML file, or a shipped config name (tiny, pretrain, nba, ...)")
@click.option("--init", "init", default=None, type=click.Path(exists=True, dir_okay=False), help="pre-trained checkpoint")
@click.option("--setting", default="", help="frame setting (default: every setting present)")
@click.option("--datasets", default="", help="comma-separated datasets (default: all in OUT)")
@click.option("--max-steps", default=0, type=click.IntRange(min=0), help="stop after N optimiser steps")
@click.option("--max-minutes", default=0.0, type=click.FloatRange(min=0), help="stop after M minutes")
@click.option("--out", "out", default="runs/mtm", type=click.Path(file_okay=False), help="run folder")
@click.option("--resume", is_flag=True, help="continue from OUT/last.pt")
@click.option("--progress/--no-progress", default=None, help="progress bar (default: when stderr is a terminal)")
@_verify
def train_cmd(data, config, init, setting, datasets, max_steps, max_minutes, out, resume, progress, verify) -> None:
    """Pre-train or fine-tune (same command; --init loads pre-trained weights)."""
    from .config import load_config
    from .train import train

    cfg = load_config(config)
    summary = train(data, cfg, out, init=init, resume=resume, setting=setting, datasets=_csv(datasets),
                    max_steps=max_steps, max_minutes=max_minutes, progress=progress, verify=verify)
    if summary.get("out"):
        click.echo(json.dumps(summary))


@main.command("eval", epilog="Example: mtm eval --checkpoint runs/tiny/best.pt --data OUT --split test --json res.json\n\n"
              "Baseline: mtm eval --model cv --data OUT --setting trajnetpp")
@click.option("--checkpoint", default=None, type=click.Path(exists=True, dir_okay=False))
@click.option("--model", "model_name", default="mtm", type=click.Choice(["mtm", "cv", "zero-velocity"]),
              help="mtm (needs --checkpoint), or a baseline: cv (constant velocity + zero-velocity pose)")
@click.option("--config", default=None, help="data options for a baseline (neighbours, pose mode)")
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--split", default="test")
@click.option("--setting", default="")
@click.option("--datasets", default="")
@click.option("--inputs", default="", help="modalities seen at inference, e.g. traj or traj,pose3d")
@click.option("--pose-noise-std", default=0.0, type=click.FloatRange(min=0), help="Gaussian noise on observed 3D joints, mm")
@click.option("--pose-keep-ratio", default=1.0, type=click.FloatRange(0, 1, min_open=True),
              help="fraction of joints kept at inference")
@click.option("--mpjpe-ms", default="", help="MPJPE horizons in ms (default: the dataset protocol's; Human3.6M "
              "80,160,320,400,560,720,880,1000, otherwise 160,400,720,1000)")
@click.option("--windows", "windows", default="all", type=click.Choice(["all", "hri256"]),
              help="Human3.6M: every window, or HRI's 256 test windows per action (fixed-seed draws, 128 per "
              "sub-action)")
@click.option("--nba", is_flag=True, help="NBA protocol: report trajectory errors in LED units (ft x 28/94)")
@click.option("--scenes", is_flag=True, help="score only the benchmark scenes the source defines (Trajnet++ scene records: "
              "primary pedestrian, per-type results under by_tag) instead of every window")
@click.option("--paired-cv", is_flag=True, help="also report the paired difference from constant velocity on the same "
              "windows, with a 95% interval from a bootstrap over agents (vs_cv)")
@click.option("--batch-size", default=64, type=click.IntRange(min=1))
@click.option("--max-batches", default=0, type=click.IntRange(min=0))
@click.option("--json", "json_out", default=None, type=click.Path(dir_okay=False), help="write the result here")
@_verify
def eval_cmd(checkpoint, model_name, config, data, split, setting, datasets, inputs, pose_noise_std, pose_keep_ratio,
             mpjpe_ms, windows, nba, scenes, paired_cv, batch_size, max_batches, json_out, verify) -> None:
    """Evaluate a checkpoint or a baseline on one split."""
    from .baselines import ConstantVelocity
    from .checkpoint import load_checkpoint, model_from_checkpoint
    from .config import MODALITIES, load_config
    from .data import open_sources
    from .evaluate import evaluate_source
    from .outputs import check_writable, write_text_atomic

    horizons = _ints(mpjpe_ms, "--mpjpe-ms")
    if json_out:
        check_writable(json_out)
    unknown = [m for m in _csv(inputs) if m not in MODALITIES]
    if unknown:
        raise click.BadParameter(f"unknown modality {unknown[0]!r}; known: {', '.join(MODALITIES)}",
                                 param_hint="--inputs")
    if model_name == "mtm":
        if checkpoint is None:
            _fail("--checkpoint is required for --model mtm (or use --model cv)")
        ck = load_checkpoint(checkpoint)
        model, cfg = model_from_checkpoint(ck, checkpoint)
        setting = setting or ck.get("setting", "")
        names = _csv(datasets) or ck.get("datasets", [])
    else:
        cfg = load_config(config)
        model = ConstantVelocity()
        names = _csv(datasets)
    sources = open_sources(data, split, names, setting, scenes=scenes, verify=verify)
    if not sources:
        _fail(f"no {split!r} {'scenes' if scenes else 'windows'} in {data}"
              + (f" for setting {setting!r}" if setting else ""))
    results = []
    for src in sources:
        r = evaluate_source(model, src, cfg, batch_size=batch_size, inputs=_csv(inputs) or None,
                            pose_noise_std=pose_noise_std, pose_keep_ratio=pose_keep_ratio,
                            mpjpe_ms=horizons, nba_units=nba, max_batches=max_batches,
                            paired_cv=paired_cv, windows=windows)
        r["model"] = model_name if model_name != "mtm" else str(checkpoint)
        results.append(r)
        line = f"{src.name}: samples {r['samples']}  k {r.get('k')}"
        for key in ("ade", "fde", "min_ade", "min_fde"):
            if r.get(key) is not None:
                line += f"  {key} {r[key]:.4f}"
        if r.get("mpjpe_ms"):
            line += "  mpjpe_ms " + " ".join(f"{k}:{v:.1f}" for k, v in r["mpjpe_ms"].items() if v is not None)
        click.echo(line)
        for name, a in list(r.get("by_action", {}).items()) + [("mean over actions", r.get("action_mean", {}))]:
            if a.get("mpjpe_ms"):
                click.echo(f"  {name}: " + " ".join(f"{k}:{v:.1f}" for k, v in a["mpjpe_ms"].items() if v is not None))
        for key, v in {k: v for k, v in r.get("vs_cv", {}).items() if k in ("ade", "fde")}.items():
            click.echo(f"  {key} minus constant velocity: {v['diff']:+.4f} (95% interval over "
                       f"{r['vs_cv']['clusters']} agents {v['diff_95ci'][0]:+.4f} to {v['diff_95ci'][1]:+.4f}; "
                       f"closer on {100 * v['share_better']:.0f}% of windows)")
        for tag, t in r.get("by_tag", {}).items():
            click.echo(f"  tag {tag}: samples {t['samples']}  ade {t['ade']:.4f}  fde {t['fde']:.4f}  "
                       f"min_ade {t['min_ade']:.4f}  min_fde {t['min_fde']:.4f}")
    if json_out:
        obj = results[0] if len(results) == 1 else {"results": results}
        write_text_atomic(json_out, json.dumps(obj, indent=2) + "\n")


@main.command("predict", epilog="Example: mtm predict --checkpoint runs/tiny/best.pt --data OUT --out pred.parquet")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--split", default="test")
@click.option("--setting", default="")
@click.option("--datasets", default="")
@click.option("--batch-size", default=64, type=click.IntRange(min=1))
@click.option("--scenes", is_flag=True, help="predict the source's own benchmark scenes (adds a scene_id column)")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False))
@_verify
def predict_cmd(checkpoint, data, split, setting, datasets, batch_size, scenes, out, verify) -> None:
    """Write predictions (world coordinates) per window, with the window ids, to a Parquet file."""
    from .predict import predict

    n = predict(checkpoint, data, out, split=split, setting=setting, datasets=_csv(datasets), batch_size=batch_size,
                scenes=scenes, verify=verify)
    click.echo(f"wrote {n} predictions to {out}")


@main.command("plot", epilog="Example: mtm plot --checkpoint runs/tiny/best.pt --data OUT --window 0 --out fig.png")
@click.option("--checkpoint", default=None, type=click.Path(exists=True, dir_okay=False))
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--split", default="test")
@click.option("--setting", default="")
@click.option("--dataset", default="")
@click.option("--window", "windows", default="0", help="comma-separated window indices")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False))
@_verify
def plot_cmd(checkpoint, data, split, setting, dataset, windows, out, verify) -> None:
    """PNG of observed, predicted and true trajectories (and skeletons when pose is present)."""
    from .plot import plot_windows

    plot_windows(data, out, checkpoint=checkpoint, split=split, setting=setting, dataset=dataset,
                 windows=_ints(windows, "--window"), verify=verify)
    click.echo(f"wrote {out}")


if __name__ == "__main__":
    main()
