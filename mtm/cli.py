"""``mtm``: train, evaluate, predict and plot Multi-Transmotion on unihumotion data."""

from __future__ import annotations

import os
import sys
import time
import traceback

import click

from unihumotion import __version__
from unihumotion.cliutil import (
    CONTEXT_SETTINGS,
    JsonFileCompat,
    check_choice,
    dumps,
    echo_json,
    info,
    is_quiet,
    json_option,
    names_option,
    output_option,
    path_arg,
    plural,
    progress_option,
    quiet_option,
)
from unihumotion.errors import UnihumotionError

from .navigate.navigator import RobotParams

BUG_LINE = "error: this is a bug in mtm; please report it with the command above and this traceback"


def _process_start() -> float:
    """When this process started (Linux /proc; the interpreter and the torch import count), else now."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime, in clock ticks since boot
        with open("/proc/stat") as f:
            boot = next(int(line.split()[1]) for line in f if line.startswith("btime "))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return time.time()


_STARTED = [_process_start(), 0.0]  # when the command started, invocations so far: --max-minutes counts from it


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
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort, BrokenPipeError):
            raise  # click's own handling; a broken pipe (| head) ends quietly there, as in unihumotion
        except Exception:
            traceback.print_exc()
            click.echo(BUG_LINE, err=True)
            sys.exit(1)


_DIR, _OUT_DIR, _OUT_FILE = (path_arg(k, as_str=True) for k in ("dir", "out_dir", "out_file"))  # one-line errors
_verify = click.option("--verify/--no-verify", default=True, show_default=True,
                       help="check the sha256 of the data shards against the manifest before using them")
_datasets = names_option("--datasets", "--dataset", "datasets", what="dataset",
                         help="datasets to use (default: all in OUT, or the checkpoint's).")


def _check_split_setting(data: str, split: str | None, setting: str, datasets: list[str], scenes: bool = False) -> None:
    """An unknown split or frame setting of OUT is one line listing the valid ones (before any shard is read)."""
    import unihumotion

    ds = unihumotion.open(data)
    names = [d for d in datasets if d in ds.datasets] or list(ds.datasets)
    if split is not None:
        check_choice("split", split, {sp for d in names for sp in ds.splits(d)}, data)
    from unihumotion.loadtime import parse_setting_name

    if setting and not (not scenes and parse_setting_name(setting)):  # h3.2_f4.8_2.5fps: windows made when loading
        splits = [(d, sp) for d in names for sp in ds.splits(d) if split is None or sp == split]
        valid = {st for d, sp in splits for st in (ds.scene_settings(d, sp) if scenes else ds.settings(d, sp))}
        check_choice("frame setting" + (" with scenes" if scenes else ""), setting, valid, data)


def _note(line: str) -> None:
    """A line on stderr: a warning always, any other unless --quiet."""
    if line.startswith("warning") or not is_quiet():
        click.echo(line, err=True)


def _scope(sources, ck, setting: str, any_setting: bool, datasets: list[str], data: str, split: str, scenes: bool,
           ds):
    """The sources a checkpoint is scored on (:mod:`mtm.scope`): the skipped ones (and the datasets of ``ds``, the
    opened OUT, without ``split``) and any warning as lines on stderr (one line each); none left is the one-line
    error naming what the checkpoint was trained on."""
    from .scope import describe, scope_sources, trained_settings, without_split

    scope = scope_sources(sources, ck, setting=setting, any_setting=any_setting, datasets=datasets)
    scope.skipped.update(without_split(ds, split, datasets, ck))
    for line in (scope.warning, scope.skipped_line()):
        if line:
            _note(line)
    if not scope.sources:
        was = ", ".join(f"{n} ({describe(f)})" for n, f in sorted(trained_settings(ck).items()))
        _fail(f"no {split!r} {'scenes' if scenes else 'windows'} in {data} at the frame settings the checkpoint was "
              f"trained on ({was}); --setting NAME or --any-setting scores another")
    return scope


_every_agent = click.option(
    "--every-agent/--ego-only", "every_agent", default=None,
    help="predict each scene's agents from one pass of a model with every agent's queries (model.neighbour_queries "
         "= true), or one ego-only pass per window  [default: ego only; every agent is 7x faster per "
         "trajectory, and predicts well only for a model trained with train.every_agent_loss]")
_any_setting = click.option("--any-setting", is_flag=True,
                            help="score every frame setting present, also those the checkpoint was not trained on "
                            "(one warning line names those whose frames or fps differ)")


@click.group(cls=_Group, context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, "--version", "-V", prog_name="mtm")
def main() -> None:
    """Multi-Transmotion: pre-trained transformer for multimodal trajectory and pose prediction."""
    now = time.time()
    if _STARTED[1] or not 0 <= now - _STARTED[0] < 60:  # a second command in one process (tests): from now
        _STARTED[0] = now
    _STARTED[1] += 1


@main.command("train", epilog="Example: mtm train --data OUT --config tiny --max-steps 200 --out runs/tiny")
@click.option("--data", "data", required=True, type=_DIR, help="converted OUT folder")
@click.option("--config", "config", default=None, help="TOML file, or a shipped config name (tiny, trajnetpp, pretrain-paper, nba-paper, ...; default: the CPU-scale defaults, as trajnetpp.toml)")
@click.option("--init", "init", default=None, help="pre-trained checkpoint: a file, or the name of shipped weights "
              "(pretrained; mtm list-weights)  [default: none]")
@click.option("--setting", default="", help="frame setting (default: every setting present)")
@click.option("--history", type=click.FloatRange(min=0, min_open=True), default=None,
              help="windows made from the tracks when loading, instead of --setting: seconds observed (with "
                   "--future, --fps)  [default: none]")
@click.option("--future", type=click.FloatRange(min=0, min_open=True), default=None,
              help="seconds predicted (with --history)  [default: none]")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="window rate; must divide the tracks' rate (with --history)  [default: none]")
@_datasets
@click.option("--max-steps", default=0, type=click.IntRange(min=0), help="stop after N optimiser steps (0: the config's)")
@click.option("--max-minutes", default=0.0, type=click.FloatRange(min=0), help="stop after M minutes (0: the config's)")
@click.option("-o", "--output", "--out", "out", default="runs/mtm", type=_OUT_DIR,
              help="run folder")
@click.option("--resume", is_flag=True, help="continue from OUT/last.pt")
@click.option("--piece-minutes", default=0.0, type=click.FloatRange(min=0),
              help="end this process after M minutes, at a step boundary, with OUT/last.pt written and the schedule "
                   "untouched: one piece of a long run, which --resume continues exactly (0: no pieces)")
@click.option("--holdout", default=None, type=click.FloatRange(0, 1, max_open=True),
              help="fraction of the training windows kept out as the val set: best.pt is the best on them, the "
                   "starting weights included (fine-tuning on few scenes; default: the config's train.holdout)")
@click.option("--lr", default=None, type=click.FloatRange(min=0, min_open=True),
              help="learning rate (default: the config's train.lr; fine-tuning the shipped weights: 1e-4, as the "
                   "few-shot recipe, docs/results.md)")
@progress_option
@json_option
@quiet_option
@_verify
def train_cmd(data, config, init, setting, history, future, fps, datasets, max_steps, max_minutes, out, resume,
              piece_minutes, holdout, lr, progress, as_json, quiet, verify) -> None:
    """Pre-train or fine-tune (same command; --init loads pre-trained weights)."""
    from .config import load_config
    from .model.sizing import check_fits_memory
    from .training import train

    cfg = load_config(config)
    check_fits_memory(cfg, str(config or "the default config"))  # refused with its estimate, before any data is read
    if holdout is not None:
        cfg.train.holdout = holdout
    if lr is not None:
        cfg.train.lr = lr
    if (history, future, fps) != (None, None, None):  # the setting h{history}_f{future}_{fps}fps, made when loading
        from unihumotion.loadtime import setting_name

        if None in (history, future, fps) or setting:
            raise UnihumotionError("give --history, --future and --fps together, instead of --setting")
        setting = setting_name(history, future, fps)
    if setting:
        _check_split_setting(data, None, setting, datasets)
    summary = train(data, cfg, out, init=init, resume=resume, setting=setting, datasets=datasets,
                    max_steps=max_steps, max_minutes=max_minutes, progress=progress, verify=verify, log=info,
                    piece_minutes=piece_minutes, started=_STARTED[0])
    if summary.get("stopped"):  # one piece of a longer run
        if as_json:
            echo_json(summary)
        else:
            info(f"piece ended at step {summary['step']:,} of {summary['total_steps']:,}: continue with --resume -> {out}")
        return
    if not summary.get("out"):
        return  # not rank 0 of a distributed run
    if as_json:
        echo_json(summary)
        return
    best = summary["best_val"]
    stopped = " (stopped by the time limit)" if summary.get("stopped_by_time") else ""
    if "members" in summary:  # an ensemble: each member validated on its own
        each = ", ".join(f"{m['step']:,} steps, best validation score {m['best_val']:.4f}" if m["best_val"] is not None
                         else f"{m['step']:,} steps" for m in summary["members"])
        info(f"trained {plural(len(summary['members']), 'member')} ({each}) in {summary['minutes']:.1f} min{stopped} -> {out}")
        return
    score = f"best validation score {best:.4f}" if best is not None else "no validation score"
    if summary.get("final_validation", "full") != "full":
        score += f" (final validation {summary['final_validation']}, to end within --max-minutes)"
    steps = summary["step"]
    info(f"trained {steps:,} step{'s' * (steps != 1)} ({summary.get('epochs', summary['epoch']):.2f} epochs) in "
         f"{summary.get('wall_minutes', summary['minutes']):.2f} min{stopped}; {score} -> {out}")


@main.command("eval", cls=JsonFileCompat,
              epilog="Example: mtm eval --checkpoint runs/tiny/best.pt --data OUT --split test -o res.json\n\n"
              "Baseline: mtm eval --model cv --data OUT --setting trajnetpp --json")
@click.option("--checkpoint", default=None,
              help="model to evaluate (for --model mtm)  [default: none]")
@click.option("--model", "model_name", default="mtm", type=click.Choice(["mtm", "cv", "zero-velocity"]),
              help="mtm (needs --checkpoint), or a baseline: cv (constant velocity + zero-velocity pose), "
              "zero-velocity (the last observed position and pose held)")
@click.option("--config", default=None, help="data options for a baseline (neighbours, pose mode; default: the "
              "shipped defaults)")
@click.option("--data", required=True, type=_DIR, help="converted OUT folder")
@click.option("--split", default="test", help="the split scored")
@click.option("--setting", default="", help="frame setting (default: those the checkpoint was trained on; for a "
              "baseline every one present)")
@_any_setting
@_datasets
@names_option("--inputs", what="modality", help="modalities seen at inference, e.g. traj or traj,pose3d "
              "(default: all the model takes).")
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
@click.option("--test-mirror/--no-test-mirror", default=None, help="average the prediction with the mirrored-back "
              "prediction of the mirror image (model.test_mirror)  [default: the checkpoint's config]")
@_every_agent
@click.option("--batch-size", default=64, type=click.IntRange(min=1), help="windows per batch")
@click.option("--max-batches", default=0, type=click.IntRange(min=0), help="stop after N batches (0: every window)")
@json_option
@output_option("write the result as JSON to this file (--json FILE, its old spelling, still works for one release)  "
               "[default: none]",
               dir_okay=False)
@quiet_option
@progress_option
@_verify
def eval_cmd(checkpoint, model_name, config, data, split, setting, any_setting, datasets, inputs, pose_noise_std,
             pose_keep_ratio, mpjpe_ms, windows, nba, scenes, paired_cv, test_mirror, every_agent, batch_size,
             max_batches, as_json, output, quiet, progress, verify) -> None:
    """Evaluate a checkpoint or a baseline on one split.

    A checkpoint is scored on the frame settings it was trained on (the others are named on stderr as skipped;
    --setting or --any-setting scores them, with a warning); two settings holding the same windows are scored once.

    \b
    --json prints (-o writes) one object, the same for a checkpoint and a baseline:
      results   one entry per (dataset, split, setting): dataset, split, setting, model, samples, k,
                ade, fde (best-scored mode), min_ade, min_fde (best of k), fde_of_min_ade,
                mean_ade, mean_fde (the mean of the k modes), per_horizon; with pose mpjpe, mpjpe_ms,
                mpjpe_world, mpjpe_world_ms; by_tag (--scenes), vs_cv (--paired-cv), by_action;
                with k > 1 top3_ade, top3_fde (Trajnet++ Top-k); on Trajnet++ scenes col1, col2 (% of
                scenes colliding, threshold 0.2 m), col2_scenes, by_interaction, by_tag_collisions
      model     the checkpoint path, or cv / zero-velocity
      split     the split scored
      skipped   [{source, reason}]: sources present but not scored, and datasets without the split
    With one result its keys also sit at the top level, as in the last release (deprecated: read results[0]).
    """
    from .config import MODALITIES
    from .data import open_data, open_sources
    from .evaluation.evaluate import evaluate_source
    from .outputs import check_writable

    horizons = _ints(mpjpe_ms, "--mpjpe-ms")
    if output:
        check_writable(output)
    unknown = [m for m in inputs if m not in MODALITIES]
    if unknown:
        raise click.BadParameter(f"unknown modality {unknown[0]!r}; known: {', '.join(MODALITIES)}",
                                 param_hint="--inputs")
    model, cfg, ck = _eval_model(model_name, checkpoint, config, test_mirror)
    ds = open_data(data, verify)
    sources = open_sources(ds, split, datasets, setting, scenes=scenes, verify=verify)
    if not sources:
        _check_split_setting(data, split, setting, datasets, scenes)  # an unknown name: list the valid ones
        _fail(f"no {split!r} {'scenes' if scenes else 'windows'} in {data}"
              + (f" for setting {setting!r}" if setting else ""))
    scope = _scope(sources, ck, setting, any_setting, datasets, data, split, scenes, ds)
    if not as_json:
        info({"mtm": f"model {checkpoint} (step {ck.get('step')})" if ck else "model",
              "cv": "baseline: constant velocity (zero-velocity pose)",
              "zero-velocity": "baseline: zero velocity (the last observed position and pose)"}[model_name])
    results = []
    for src in scope.sources:
        r = evaluate_source(model, src, cfg, batch_size=batch_size, inputs=inputs or None, progress=progress,
                            pose_noise_std=pose_noise_std, pose_keep_ratio=pose_keep_ratio,
                            mpjpe_ms=horizons, nba_units=nba, max_batches=max_batches,
                            paired_cv=paired_cv, windows=windows, interactions=scenes, every_agent=every_agent)
        r["model"] = model_name if model_name != "mtm" else str(checkpoint)
        results.append(r)
        if not as_json:  # with --json, stdout is the JSON object only
            _print_eval_result(src.name, r)
    _eval_output(results, split, scope.skipped, output, as_json, quiet)


def _eval_output(results: list[dict], split: str, skipped: dict, output: str | None, as_json: bool,
                 quiet: bool) -> None:
    """``mtm eval``'s JSON object, written to ``output`` and / or printed (``--json``)."""
    from .outputs import write_text_atomic

    obj: dict = {"results": results, "model": results[0]["model"], "split": split,
                 "skipped": [{"source": k, "reason": v} for k, v in skipped.items()]}
    if len(results) == 1 and (output or as_json):  # the flat keys of the last release, for one more release
        flat = ("the flat metric keys at the top of the eval JSON (ade, fde, ...) are deprecated and go in the next "
                "release: read results[0]")
        obj = {**results[0], **obj, "deprecated": flat}
        if not quiet:
            click.echo(f"warning: {flat}", err=True)
    if output:
        write_text_atomic(output, dumps(obj) + "\n")
    if as_json:
        echo_json(obj)


def _eval_model(model_name: str, checkpoint: str | None, config: str | None, test_mirror: bool | None):
    """(model, config, checkpoint or None) that ``mtm eval`` scores: a checkpoint's model or a baseline."""
    from .checkpoint import load_checkpoint
    from .config import load_config
    from .inference.loading import model_from_checkpoint
    from .model.baselines import ConstantVelocity

    if model_name == "mtm":
        if checkpoint is None:
            _fail("--checkpoint is required for --model mtm (or use --model cv)")
        ck = load_checkpoint(checkpoint)
        model, cfg = model_from_checkpoint(ck, checkpoint, test_mirror=test_mirror)
        return model, cfg, ck  # without --datasets: every dataset, the checkpoint's scored and the others skipped
    if test_mirror:
        _fail("--test-mirror is for --model mtm: a baseline has no mirror to average")
    return ConstantVelocity(trajectory="zero" if model_name == "zero-velocity" else "cv"), load_config(config), None


def _print_eval_result(name: str, r: dict) -> None:
    """One source's result, as ``mtm eval`` prints it on stderr."""
    line = f"{name}: samples {r['samples']}  k {r.get('k')}"
    for key in ("ade", "fde", "min_ade", "min_fde") + (("mean_ade", "mean_fde") if (r.get("k") or 1) > 1 else ()):
        if r.get(key) is not None:
            line += f"  {key} {r[key]:.4f}"
    if r.get("mpjpe_ms"):
        line += "  mpjpe_ms " + " ".join(f"{k}:{v:.1f}" for k, v in r["mpjpe_ms"].items() if v is not None)
    if r.get("every_agent"):
        line += f"  (every agent: {r['passes']} passes)"
    info(line)
    for name, a in list(r.get("by_action", {}).items()) + [("mean over actions", r.get("action_mean", {}))]:
        if a.get("mpjpe_ms"):
            info(f"  {name}: " + " ".join(f"{k}:{v:.1f}" for k, v in a["mpjpe_ms"].items() if v is not None))
    for key, v in {k: v for k, v in r.get("vs_cv", {}).items() if k in ("ade", "fde")}.items():
        info(f"  {key} minus constant velocity: {v['diff']:+.4f} (95% interval over "
                   f"{r['vs_cv']['clusters']} agents {v['diff_95ci'][0]:+.4f} to {v['diff_95ci'][1]:+.4f}; "
                   f"closer on {100 * v['share_better']:.0f}% of windows)")
    for tag, t in r.get("by_tag", {}).items():
        info(f"  tag {tag}: samples {t['samples']}  ade {t['ade']:.4f}  fde {t['fde']:.4f}  "
                   f"min_ade {t['min_ade']:.4f}  min_fde {t['min_fde']:.4f}")
    if r.get("col1") is not None:  # Trajnet++ scenes: collisions and interaction sub-categories
        col2 = "-" if r.get("col2") is None else f"{r['col2']:.2f}"
        top = f"  top3_ade {r['top3_ade']:.4f}  top3_fde {r['top3_fde']:.4f}" if r.get("top3_ade") is not None else ""
        info(f"  col1 {r['col1']:.2f}%  col2 {col2}% (of {r['col2_scenes']} scenes){top}")
        for name, t in r.get("by_interaction", {}).items():
            info(f"  sub-category {name}: samples {t['samples']}  ade {t.get('ade') or 0:.4f}  "
                 f"fde {t.get('fde') or 0:.4f}  col1 {t.get('col1') or 0:.2f}%")


@main.command("predict", epilog="Example: mtm predict --checkpoint runs/tiny/best.pt --data OUT -o pred.parquet")
@click.option("--checkpoint", required=True, help="model to run: a checkpoint file, or the name of shipped weights")
@click.option("--data", required=True, type=_DIR, help="converted OUT folder")
@click.option("--split", default="test", help="the split whose windows are predicted")
@click.option("--setting", default="", help="frame setting (default: those the checkpoint was trained on)")
@_any_setting
@_datasets
@click.option("--batch-size", default=64, type=click.IntRange(min=1), help="windows per batch")
@click.option("--scenes", is_flag=True, help="predict the source's own benchmark scenes (adds a scene_id column)")
@click.option("-o", "--output", "--out", "out", required=True, type=click.Path(),
              help="Parquet file; with --format trajnetpp a folder of OUT/<sequence>.ndjson files")
@click.option("--format", "fmt", type=click.Choice(["parquet", "trajnetpp"]), default="parquet", show_default=True,
              help="trajnetpp: the Trajnet++ submission layout (per scene a scene record and the primary "
              "pedestrian's tracks with prediction_number, 0 the best-scored mode, and scene_id; without --scenes "
              "every window is a scene, numbered by its position)")
@click.option("--frame-step", type=click.IntRange(min=1), default=None,
              help="trajnetpp: written frame = OUT's frame x this (as `unihumotion export trajnetpp --frame-step`)  "
              "[default: none: the source's own frame numbers, which OUT records since schema 1.4.0]")
@_every_agent
@json_option
@quiet_option
@progress_option
@_verify
def predict_cmd(checkpoint, data, split, setting, any_setting, datasets, batch_size, scenes, out, fmt, frame_step,
                every_agent, as_json, quiet, progress, verify) -> None:
    """Write predictions (world coordinates) per window, with the window ids, to a Parquet file (or Trajnet++
    ndjson files)."""
    from .inference.predict import predict

    _check_split_setting(data, split, setting, datasets, scenes)
    n = predict(checkpoint, data, out, split=split, setting=setting, datasets=datasets, batch_size=batch_size,
                scenes=scenes, verify=verify, fmt=fmt, frame_step=frame_step, progress=progress,
                any_setting=any_setting, every_agent=every_agent, log=_note)
    if as_json:
        echo_json({"predictions": n, "out": str(out), "format": fmt})
        return
    info(f"wrote {plural(n, 'prediction')} to {out}")


@main.command("plot", epilog="Example: mtm plot --checkpoint runs/tiny/best.pt --data OUT --window 0 --baseline cv "
              "--out fig.png\n\nWhole scene and animation: mtm plot --checkpoint CK --data OUT --window 0 --scene "
              "--out scene.png --gif scene.gif")
@click.option("--checkpoint", default=None,
              help="model to draw the modes of (without it: the baselines only, constant velocity by default)")
@click.option("--data", required=True, type=_DIR, help="converted OUT folder")
@click.option("--split", default="test", show_default=True, help="the split whose windows are drawn")
@click.option("--setting", default="", help="frame setting (default: the checkpoint's, else the first there is)")
@click.option("--dataset", default="", help="dataset (default: the checkpoint's first, else the first with windows)")
@click.option("--window", "windows", default="0", show_default=True,
              help="comma-separated window indices, one figure row each (positions in the window table)")
@click.option("--baseline", "baselines", multiple=True, type=click.Choice(["cv"]),
              help="overlay a baseline, labelled as such (cv: constant velocity); repeatable")
@click.option("--scene", is_flag=True,
              help="draw every agent with a window at the same start frame as ego, with its predictions")
@click.option("--dpi", default=100, show_default=True, type=click.IntRange(10, 1200), help="pixels per inch")
@click.option("-o", "--output", "--out", "out", default=None, type=_OUT_FILE,
              help="figure file; its suffix picks the format (png, pdf, svg, ...)  [default: none]")
@click.option("--gif", "gif", default=None, type=_OUT_FILE,
              help="animate the window (one --window; with --scene its scene) into this .gif, at the window's rate  "
              "[default: none]")
@json_option
@quiet_option
@_verify
def plot_cmd(checkpoint, data, split, setting, dataset, windows, baselines, scene, dpi, out, gif, as_json, quiet,
             verify) -> None:
    """Figures in world coordinates: every mode with its score, baselines, the ego's skeleton beside its track
    where pose exists, times in seconds; --scene for all agents, --gif for an animation."""
    from .evaluation.plot import plot_windows

    _check_split_setting(data, split, setting, [dataset] if dataset else [])
    written = plot_windows(data, out, checkpoint=checkpoint, split=split, setting=setting, dataset=dataset,
                           windows=_ints(windows, "--window"), verify=verify, baselines=baselines, dpi=dpi,
                           scene=scene, gif=gif)
    if as_json:
        echo_json({"written": [str(p) for p in written]})
        return
    for path in written:
        info(f"wrote {path}")


@main.command("experiment", epilog="Example: mtm experiment few-shot --data OUT --out results/experiments\n\n"
              "Smoke run on synthetic data: mtm experiment few-shot --quick --out /tmp/exp. Recipes: "
              "mtm/experiments/*.toml (h36m, few-shot, masking, pretrained-vs-specific, pose-for-trajectory).")
@click.argument("name")
@click.option("--data", default=None, type=_DIR,
              help="converted OUT folder (with --quick: default synthetic data made under DIR/quick-data)")
@click.option("-o", "--output", "--out", "out", required=True, type=_OUT_DIR,
              help="DIR: DIR/<run>/result.json per run, checkpoints under DIR/train (give every experiment the same "
              "DIR to share their pre-training)")
@click.option("--minutes", default=None, type=click.FloatRange(min=0),
              help="total training minutes, shared out by the recipe's weights (default: the recipe's; 0 = full "
              "scale: the configs' epochs, no time cap)")
@click.option("--seeds", default=None, type=click.IntRange(min=1), help="seeds 0..S-1 (default: the recipe's)")
@click.option("--quick", is_flag=True, help="every training two steps of a tiny model (synthetic data unless --data)")
@click.option("--test-split", default="test", show_default=True, help="the split the runs are scored on")
@click.option("--plan", "dry_run", is_flag=True, help="print the trainings and runs with their budgets; run nothing")
@click.option("--val", "val", multiple=True, type=_DIR,
              help="pretrain: an OUT whose test split scores each piece zero-shot (repeatable)")
@click.option("--ship", is_flag=True, help="pretrain: write the chosen piece's weights and card to mtm/weights")
@quiet_option
@_verify
def experiment_cmd(name, data, out, minutes, seeds, quick, test_split, dry_run, val, ship, quiet, verify) -> None:
    """Run a recipe (a shipped NAME or a TOML path) run by run; finished runs are kept when started again.

    pretrain is the shipped pre-training (mtm/experiments/pretraining.py): each call trains one piece of --minutes (default
    the recipe's) into the state folder --out, resumed from its last.pt, and scores it zero-shot on every --val
    OUT; --ship writes the best-scored piece's weights as mtm/weights/pretrained.pt with its model card."""
    from .experiments.recipe import PRETRAINING
    from .experiments.runner import run_experiment

    if name == PRETRAINING:
        _pretrain(data, out, minutes, val, ship, verify)
        return
    if val or ship:
        _fail(f"--val and --ship are options of `mtm experiment {PRETRAINING}` only")

    results = run_experiment(name, data, out, minutes=minutes, seeds=seeds, quick=quick, test_split=test_split,
                             verify=verify, dry_run=dry_run, log=click.echo if dry_run else info)
    if not dry_run:
        info(f"{plural(len(results), 'run')} in {out}; tables and plots: mtm report {out}")


def _pretrain(data: str | None, state: str, minutes: float | None, val: tuple[str, ...], ship: bool,
              verify: bool) -> None:
    from .experiments.pretraining import run_piece
    from .experiments.pretraining import ship as ship_weights

    if ship:
        info(f"shipped {ship_weights(state)} (and its model card)")
        return
    if data is None:
        _fail("--data is required: the OUT of scripts/pretrain_data.sh")
    rec = run_piece(data, state, minutes=minutes or None, val=list(val), verify=verify, log=info)
    score = f"; zero-shot ADE / CV {rec['zero_shot_ratio']}" if rec.get("zero_shot_ratio") is not None else ""
    info(f"piece {rec['piece']}: steps {rec['start_step']:,} -> {rec['end_step']:,} of {rec['total_steps']:,} in "
         f"{rec['minutes']} min{score}{' (chosen)' if rec.get('chosen') else ''}"
         f"{'; the schedule is done' if rec['done'] else '; run it again to continue'} -> {state}")


@main.command("list-weights", epilog="Example: mtm list-weights; then mtm.load(\"pretrained\") or --init pretrained")
@json_option
def list_weights_cmd(as_json) -> None:
    """The weights that ship with mtm (mtm/weights/NAME.pt): load them by name wherever a checkpoint is asked for
    (mtm.load("NAME"), --checkpoint NAME, --init NAME), offline. Each has a model card (NAME.md) beside it."""
    from .checkpoint import load_checkpoint
    from .shipped import model_card, shipped_weights

    rows = []
    for name, path in shipped_weights().items():
        ck = load_checkpoint(path)
        m = ck["config"]["model"]
        card = model_card(name)
        rows.append({"name": name, "file": str(path), "bytes": path.stat().st_size, "step": ck.get("step"),
                     "datasets": list(ck.get("datasets") or []), "frame_settings": sorted(ck.get("frame_settings") or {}),
                     "model": {k: m.get(k) for k in ("d_model", "cmt_layers", "social_layers", "k_modes")},
                     "card": next((ln.lstrip("# ").strip() for ln in card.splitlines() if ln.strip()), "")})
    if as_json:
        echo_json({"weights": rows})
        return
    if not rows:
        info("no weights ship with this installation")
        return
    for r in rows:
        m = r["model"]
        click.echo(f"{r['name']}: {r['card'] or 'no model card'}\n  {r['bytes'] / 1e6:.1f} MB, step {r['step']:,}, "
                   f"d {m['d_model']}, {m['cmt_layers']} + {m['social_layers']} layers, K = {m['k_modes']}; "
                   f"trained on {', '.join(r['datasets']) or 'every dataset of its OUT'} at "
                   f"{', '.join(r['frame_settings'])}\n  {r['file']} (card: {r['file'][:-3]}.md)")


@main.command("ensemble", epilog="Example: mtm ensemble runs/s0/last.pt runs/s1/last.pt -o runs/ensemble.pt")
@click.argument("checkpoints", nargs=-1, required=True, type=path_arg("file", as_str=True))
@click.option("-o", "--output", "--out", "out", required=True, type=_OUT_FILE,
              help="the ensemble checkpoint to write")
@json_option
@quiet_option
def ensemble_cmd(checkpoints, out, as_json, quiet) -> None:
    """One checkpoint predicting the mean of several (the same model and data, e.g. other seeds); eval, predict
    and plot take it as any checkpoint. train.members = N trains such an ensemble side by side."""
    from .checkpoint import save_atomic
    from .outputs import check_writable
    from .training.members import combine_checkpoints

    check_writable(out)
    ck = combine_checkpoints(checkpoints)
    save_atomic(ck, out)
    if as_json:
        echo_json({"out": str(out), "members": len(ck["member_steps"]), "member_steps": ck["member_steps"]})
        return
    info(f"wrote an ensemble of {plural(len(ck['member_steps']), 'member')} ({', '.join(map(str, ck['member_steps']))} "
         f"steps) -> {out}")


@main.command("report", epilog="Example: mtm report results/experiments --out docs/experiments")
@click.argument("dirs", nargs=-1, required=True, type=_DIR)
@click.option("-o", "--output", "--out", "out", default="report", show_default=True, type=_OUT_DIR,
              help="REPORT_DIR: report.md and one PNG per experiment and task")
@json_option
@quiet_option
def report_cmd(dirs, out, as_json, quiet) -> None:
    """Markdown tables (mean and spread over seeds, the floor, published numbers, claims) and PNG plots."""
    from .experiments.report import write_report

    written = write_report(dirs, out)
    if as_json:
        echo_json({"written": [str(p) for p in written]})
        return
    for path in written:
        info(f"wrote {path}")


@main.group("navigate")
def navigate_group() -> None:
    """Robot navigation in a simulated crowd (CrowdNav scenarios, JuPedSim humans, social-force robot)."""


_scenario = [
    click.option("--scenario", "kind", default="circle", show_default=True, type=click.Choice(["circle", "square"]),
                 help="circle crossing (radius 4 m) or square crossing (10 m)"),
    click.option("--humans", default=5, show_default=True, type=click.IntRange(5, 20), help="number of humans"),
    click.option("--human-model", default="cfsm", show_default=True, type=click.Choice(["cfsm", "sfm"]),
                 help="JuPedSim model of the humans: collision-free speed model or social force model"),
]


def _with_scenario(f):
    for opt in reversed(_scenario):
        f = opt(f)
    return f


@navigate_group.command("simulate", epilog="Example: mtm navigate simulate --episodes 1000 --out raw/crowdnav\n\n"
                        "then: unihumotion convert trajnetpp raw/crowdnav out/crowdnav")
@click.option("--episodes", required=True, type=click.IntRange(1, 1_000_000), help="number of episodes to simulate")
@output_option("new folder for the Trajnet++ tree", required=True, dest="out", file_okay=False, extra=("--out",))
@click.option("--seed", default=1, show_default=True, type=click.IntRange(0, 2**31 - 1),
              help="episode i uses the generator of (seed, i); keep it apart from the seed of `navigate run`")
@_with_scenario
def navigate_simulate_cmd(episodes, out, seed, kind, humans, human_model) -> None:
    """Simulate episodes and write the humans as Trajnet++ ndjson (RAW/train/ 80 %, RAW/test/ 20 %)."""
    from .navigate.scenario import Scenario
    from .navigate.trajnet import simulate_tree

    counts = simulate_tree(out, episodes, seed, Scenario(kind, humans, human_model))
    click.echo(f"wrote {counts['train']} train and {counts['test']} test episodes ({counts['scenes']} scene "
               f"records) to {out}")


@navigate_group.command("run", epilog="Example: mtm navigate run --predictor mtm --checkpoint runs/nav/best.pt "
                        "--episodes 500 --seed 0 --gif episode.gif")
@click.option("--predictor", default="none", show_default=True, type=click.Choice(["none", "cv", "oracle", "mtm"]),
              help="none, constant velocity, the true future (oracle) or a checkpoint (mtm)")
@click.option("--checkpoint", default=None, help="for --predictor mtm: a file or shipped weights  [default: none]")
@click.option("--episodes", default=500, show_default=True, type=click.IntRange(1, 1_000_000),
              help="paired episodes (the same for every predictor at one seed)")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**31 - 1), help="episode seed")
@_with_scenario
@click.option("--baseline/--no-baseline", default=True, show_default=True,
              help="also run the same episodes without a predictor and report the paired difference")
@json_option
@output_option("also write the JSON here  [default: not written]", dest="out", dir_okay=False, extra=("--out",))
@click.option("--gif", "gif", default=None, type=_OUT_FILE, help="animation of one episode  [default: none]")
@click.option("--gif-episode", default=0, show_default=True, type=click.IntRange(min=0),
              help="which episode --gif animates")
@click.option("--threads", default=1, show_default=True, type=click.IntRange(1, 256), help="torch threads (mtm)")
@click.option("--modes", default=None, type=click.Choice(["best", "all"]),
              help="mtm: every mode weighted by its probability, or the best-scored one  [default: all]")
@click.option("--pred-gain", default=RobotParams.pred_gain, show_default=True, type=click.FloatRange(min=0),
              help="weight of the predicted positions together, relative to the current ones")
@click.option("--pred-tau", default=RobotParams.pred_tau, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="seconds: how fast the weight of a prediction falls with its time ahead")
def navigate_run_cmd(predictor, checkpoint, episodes, seed, kind, humans, human_model, baseline, as_json, out, gif,
                     gif_episode, threads, modes, pred_gain, pred_tau) -> None:
    """Run the social-force robot through paired episodes with a predictor; rates with 95 % intervals."""
    import torch

    from .navigate.evaluate import run_benchmark, run_episode
    from .navigate.predictors import make_predictor
    from .navigate.scenario import Scenario, make_episode, require_jupedsim
    from .outputs import check_writable, write_text_atomic

    for path in (out, gif):
        if path:
            check_writable(path)
    if gif and gif_episode >= episodes:
        raise click.BadParameter(f"{gif_episode} is not below --episodes {episodes}", param_hint="--gif-episode")
    if predictor != "mtm" and checkpoint:
        _fail("--checkpoint is only for --predictor mtm")
    torch.set_num_threads(threads)
    scenario = Scenario(kind, humans, human_model)
    if predictor != "mtm" and modes:
        _fail("--modes is only for --predictor mtm")
    modes = modes or "all"
    pred = make_predictor(predictor, checkpoint, modes=modes)
    require_jupedsim()
    params = RobotParams(pred_gain=pred_gain, pred_tau=pred_tau)
    summary, _ = run_benchmark(scenario, pred, episodes, seed, params=params, baseline=baseline)
    summary["robot"] = {"pred_gain": pred_gain, "pred_tau": pred_tau}
    if checkpoint:
        summary["checkpoint"] = str(checkpoint)
        summary["modes"] = modes
    if gif:
        from .navigate.animate import write_gif

        ep = make_episode(seed, gif_episode, scenario, pred.horizon + 2 * scenario.dt)
        write_gif(gif, ep, run_episode(ep, pred, params, keep=True), predictor)
    text = dumps(summary) + "\n"
    if out:
        write_text_atomic(out, text)
    if as_json:
        click.echo(text, nl=False)
        return
    _echo_navigation(summary, predictor, seed, kind, humans, human_model)
    if gif:
        click.echo(f"wrote {gif}")


def _echo_navigation(s: dict, predictor: str, seed: int, kind: str, humans: int, human_model: str) -> None:
    """``mtm navigate run``'s summary as text: the rates with their 95 % intervals, then the paired difference."""

    def ci(key: str, scale: float = 1.0, fmt: str = ".3f") -> str:
        lo, hi = s[key] if s.get(key) else (float("nan"), float("nan"))
        return f"[{lo * scale:{fmt}}, {hi * scale:{fmt}}]"

    click.echo(f"predictor {predictor}: {s['episodes']} episodes, seed {seed}, {kind} crossing, {humans} humans "
               f"({human_model})")
    for o in ("success", "collision", "timeout"):
        click.echo(f"  {o + ' rate':15s} {s[o + '_rate']:.3f} {ci(o + '_rate_95ci')}")
    if s["time_mean"] is not None:
        click.echo(f"  {'time':15s} {s['time_mean']:.2f} s {ci('time_95ci', fmt='.2f')} (successful episodes)")
    click.echo(f"  {'min distance':15s} {s['min_gap_mean']:.3f} m {ci('min_gap_95ci')} (mean over episodes of the "
               "smallest gap)")
    click.echo(f"  {'discomfort':15s} {s['discomfort_frequency']:.3f} (share of steps closer than 0.2 m)")
    if predictor != "none":
        click.echo(f"  {'predictor':15s} {s['predictor_ms_mean']:.2f} ms per control step (p95 "
                   f"{s['predictor_ms_p95']:.2f}, max {s['predictor_ms_max']:.2f}; the step is 250 ms)")
    v = s.get("vs_none")
    if v:
        line = (f"  minus none (paired): collision {v['collision_rate_diff']:+.3f} "
                f"[{v['collision_rate_diff_95ci'][0]:+.3f}, {v['collision_rate_diff_95ci'][1]:+.3f}]")
        if "time_diff" in v:
            line += (f", time {v['time_diff']:+.2f} s ({v['time_diff_pct']:+.1f} %) [{v['time_diff_95ci'][0]:+.2f}, "
                     f"{v['time_diff_95ci'][1]:+.2f}] over {v['time_both_success']} episodes both completed")
        click.echo(line)


if __name__ == "__main__":
    main()
