"""The ``unihumotion`` command line. User errors print one line and exit non-zero, never a traceback."""

from __future__ import annotations

import dataclasses
import errno
import os
import sys
from pathlib import Path
from typing import Any

import click

from . import __version__
from .cliutil import (
    CONTEXT_SETTINGS,
    echo_json,
    info,
    json_option,
    names_option,
    path_arg,
    plural,
    progress_bar,
    progress_option,
    quiet_option,
    unknown_choice,
)
from .errors import UnihumotionError

_KINDS = {"path": path_arg("file"), "str": str, "float": float, "int": int}


def _common_convert_options(f):
    opts = [
        click.option("--fps", type=float, default=None, help="Track fps (default: the dataset's, from the schema)."),
        names_option("--setting", "settings", what="frame setting",
                     help="Frame setting(s) to build windows for (default: the dataset's, from the schema)."),
        click.option("--format", "fmt", type=click.Choice(["parquet", "hdf5"]), default="parquet", show_default=True,
                     help="File format of the track shards."),
        click.option("--split", multiple=True, help="Split for every sequence (test) or per sequence (NAME=test)."),
        click.option("--workers", type=int, default=1, show_default=True, help="Processes reading sequences."),
        click.option("--overwrite", is_flag=True, help="Replace this dataset if OUT already holds it."),
        click.option("--stride", type=int, default=1, show_default=True, help="Window start stride (track frames)."),
        click.option("--max-gap", type=int, default=2, show_default=True,
                     help="Longest run of missing source samples to interpolate across."),
        click.option("--num-shards", type=int, default=1, show_default=True,
                     help="Split the sequence list into K slices (one per machine)."),
        click.option("--shard-index", type=int, default=0, show_default=True, help="Which slice to convert (0..K-1)."),
        quiet_option,
        json_option,
        progress_option,
        click.option("--follow-symlinks", is_flag=True,
                     help="Read symlinks under RAW that lead outside it (refused by default)."),
        click.option("--lock-timeout", type=float, default=None,
                     help="Seconds to wait while another process writes OUT (default: wait as long as it takes)."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


class ConvertGroup(click.Group):
    """``unihumotion convert DATASET RAW OUT``: one subcommand per registered converter."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        from .converters.registry import available

        return available()

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        from .converters.registry import get_converter

        try:
            cls = get_converter(name)
        except UnihumotionError as err:
            if name in self.list_commands(ctx):
                raise click.ClickException(str(err)) from None
            raise unknown_choice("converter", name, self.list_commands(ctx)) from None

        @click.command(name=name, help=f"Convert {cls.title} (source fps {cls.source_fps}).\n\n"
                       f"Example: unihumotion convert {name} ./raw/{name} ./out",
                       epilog="Expected raw layout:\n\n\b\n" + cls.raw_layout)
        @click.argument("raw", type=path_arg("any"))
        @click.argument("out", type=path_arg("out_dir"))
        @_common_convert_options
        @click.pass_context
        def run(ctx: click.Context, raw: Path, out: Path, quiet: bool, as_json: bool, progress: bool | None,
                **kw: Any) -> None:
            from .convert import convert_dataset
            from .workers import pandas_hidden

            options = {o.name: kw.pop(o.name) for o in cls.options}
            with pandas_hidden():  # pyarrow would import it (0.25 s); this process ends after the conversion
                entry = convert_dataset(name, raw, out, fps=kw["fps"], settings=kw["settings"] or None,
                                        fmt=kw["fmt"], split=kw["split"] or None, workers=kw["workers"],
                                        overwrite=kw["overwrite"], stride=kw["stride"], max_gap=kw["max_gap"],
                                        num_shards=kw["num_shards"], shard_index=kw["shard_index"], options=options,
                                        progress=progress, follow_symlinks=kw["follow_symlinks"],
                                        lock_timeout=kw["lock_timeout"])
            rows = sum(entry.frames.values())
            if as_json:
                echo_json({"dataset": name, "out": str(out), "sequences": entry.sequences, "agents": entry.agents,
                           "track_rows": entry.frames, "target_fps": entry.target_fps, "splits": entry.splits,
                           "settings": entry.settings, "format": entry.format})
                return
            info(f"{name}: {plural(sum(entry.sequences.values()), 'sequence')}, {plural(rows, 'track row')} at "
                 f"{entry.target_fps:g} fps, splits {', '.join(entry.splits)} -> {out}")

        for o in cls.options:
            flag = "--" + o.name.replace("_", "-")
            if o.kind != "flag" and o.default is None and o.help and "default" not in o.help.lower():
                o = dataclasses.replace(o, help=o.help + "  [default: none]")
            if o.kind == "flag":
                run = click.option(flag, o.name, is_flag=True, help=o.help or f"{cls.title} option.")(run)
            elif o.kind == "choice":
                run = click.option(flag, o.name, type=click.Choice(o.choices), default=o.default,
                                   help=o.help or f"{cls.title} option.")(run)
            else:
                run = click.option(flag, o.name, type=_KINDS[o.kind], default=o.default,
                                   help=o.help or f"{cls.title} option.")(run)
        return run


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, "--version", "-V", prog_name="unihumotion")
def cli() -> None:
    """Convert, inspect and validate human motion datasets in one versioned format.

    \b
    Example:
      unihumotion synth trajnetpp ./raw/trajnetpp
      unihumotion convert trajnetpp ./raw/trajnetpp ./out
      unihumotion stats ./out && unihumotion validate ./out
    """


cli.add_command(ConvertGroup(name="convert", help="Convert a raw dataset into OUT (merging with what OUT holds).\n\n"
                             "Example: unihumotion convert eth_ucy ./raw/eth_ucy ./out --setting eth_ucy"))


@cli.command()
@click.argument("out", type=path_arg("dir"))
@json_option
@click.option("--split", default="train", show_default=True, help="Split shown in the Table 1 layout.")
def stats(out: Path, as_json: bool, split: str) -> None:
    """Per dataset and split: windows with each modality (the paper's Table 1), sequences, agents, hours.

    Example: unihumotion stats ./out --json
    """
    from . import open as open_dataset
    from .stats import compute_stats, render_stats

    ds = open_dataset(out)
    splits = {sp for d in ds.datasets for sp in ds.splits(d)}
    given = click.get_current_context().get_parameter_source("split") != click.core.ParameterSource.DEFAULT
    if given and split not in splits:
        raise unknown_choice("split", split, splits, out)
    result = compute_stats(ds)
    if as_json:
        echo_json(result)
    else:
        click.echo(render_stats(result, split))


@cli.command()
@click.argument("out", type=path_arg("dir"))
@click.option("--no-physics", is_flag=True, help="Skip the speed and bone-length checks.")
@json_option
@quiet_option
@progress_option
def validate(out: Path, no_physics: bool, as_json: bool, quiet: bool, progress: bool | None) -> None:
    """Check schema, dtypes, shapes, checksums, key order, windows and physical plausibility.

    Example: unihumotion validate ./out
    """
    from .validate import validate as run_validate

    with progress_bar(None, "validating", progress, unit="shard") as bar:
        def step(i: int, n: int) -> None:
            if i == 0:
                bar.set_total(n)
            bar.update(1)

        rep = run_validate(out, physics=not no_physics, progress=step)
    if as_json:
        echo_json({"ok": rep.ok, "errors": rep.errors, "warnings": rep.warnings, "checked": rep.checked})
        if not rep.ok:
            sys.exit(1)
        return
    if not quiet:
        for w in rep.warnings:
            click.echo(f"warning: {w}")
    for e in rep.errors:
        click.echo(f"error: {e}")
    checked = ", ".join(f"{v:,} {k}" for k, v in rep.checked.items())
    if not rep.ok:
        click.echo(f"INVALID: {plural(len(rep.errors), 'error')} ({checked})")
        sys.exit(1)
    info(f"OK: {checked}; {plural(len(rep.warnings), 'warning')}")


@cli.command()
@click.argument("out", type=path_arg("dir"))
@names_option("--setting", "settings", what="frame setting", help="Named frame setting(s) from the schema.")
@click.option("--obs", type=float, help="Custom observation seconds (with --pred, --fps, --name)  [default: none]")
@click.option("--pred", type=float, help="Custom prediction seconds  [default: none]")
@click.option("--fps", type=float, help="Custom window fps  [default: none]")
@click.option("--name", default=None, help="Name of the custom setting (default obsS_predS_fps).")
@click.option("--stride", type=int, default=None, help="Window start stride (default: the conversion's).")
@names_option("--datasets", "--dataset", "datasets", what="dataset", help="Only these datasets (default: all).")
@json_option
@quiet_option
def windows(out: Path, settings: list[str], obs: float | None, pred: float | None, fps: float | None,
            name: str | None, stride: int | None, datasets: list[str], as_json: bool, quiet: bool) -> None:
    """Rebuild window files for another frame setting without converting again.

    Example: unihumotion windows ./out --obs 3.2 --pred 4.8 --fps 2.5 --name eth8_12
    """
    from .rewindow import rebuild_windows

    custom = None
    if any(v is not None for v in (obs, pred, fps)):
        if None in (obs, pred, fps):
            raise UnihumotionError("a custom setting needs all of --obs, --pred and --fps")
        custom = {"name": name or f"obs{obs:g}_pred{pred:g}_fps{fps:g}", "obs": obs, "pred": pred, "fps": fps}
    if not settings and custom is None:
        raise UnihumotionError("name a --setting or give --obs/--pred/--fps")
    counts = rebuild_windows(out, list(settings), stride=stride, datasets=list(datasets) or None, custom=custom)
    if as_json:
        echo_json({"out": str(out), "windows": counts})
        return
    for k, v in counts.items():
        info(f"{k}: {plural(v, 'window')}")


@cli.command()
@click.argument("dataset")
@click.argument("raw", type=path_arg("out_dir"))
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (the same seed, the same files).")
@click.option("--size", type=int, default=2, show_default=True, help="Roughly the number of sequences.")
@quiet_option
def synth(dataset: str, raw: Path, seed: int, size: int, quiet: bool) -> None:
    """Write a synthetic raw dataset in DATASET's official layout (seeded).

    Example: unihumotion synth jta ./raw/jta --size 4
    """
    from .convert import write_synth_marker
    from .converters.registry import available, get_converter

    if dataset not in available():
        raise unknown_choice("converter", dataset, available())
    cls = get_converter(dataset)
    if raw.exists() and any(raw.iterdir()):
        raise UnihumotionError("exists and is not empty; choose a new folder", raw)
    cls.synthesize(raw, seed=seed, size=size)
    write_synth_marker(raw, dataset, seed, size)
    info(f"wrote synthetic {dataset} raw data to {raw}")


@cli.command(name="list")
@json_option
def list_cmd(as_json: bool) -> None:
    """List converters and frame settings.

    Example: unihumotion list
    """
    from .converters.registry import available, get_converter
    from .schema import get_schema

    schema = get_schema()
    if as_json:
        convs: dict[str, Any] = {}
        for name in available():
            try:
                cls = get_converter(name)
                spec = schema.dataset(name)
                convs[name] = {"title": cls.title, "source_fps": str(cls.source_fps),
                               "default_fps": float(spec.default_fps) if spec else None}
            except UnihumotionError as err:
                convs[name] = {"unavailable": str(err)}
        echo_json({"schema": schema.version, "converters": convs, "frame_settings": {
            fs.name: {"obs_seconds": fs.obs_seconds, "pred_seconds": fs.pred_seconds, "fps": float(fs.fps),
                      "obs_frames": fs.obs_frames, "pred_frames": fs.pred_frames, "description": fs.description}
            for fs in schema.frame_settings.values()}})
        return
    click.echo(f"schema {schema.version}\n\nconverters:")
    for name in available():
        try:
            cls = get_converter(name)
            spec = schema.dataset(name)
            fps = f"{float(spec.default_fps):g}" if spec else "?"
            click.echo(f"  {name:10s} {cls.title} (source {cls.source_fps}; default track fps {fps})")
        except UnihumotionError as err:
            click.echo(f"  {name:10s} unavailable: {err}")
    click.echo("\nframe settings (obs s / pred s @ fps -> frames):")
    for fs in schema.frame_settings.values():
        click.echo(f"  {fs.name:10s} {fs.obs_seconds:g} / {fs.pred_seconds:g} @ {float(fs.fps):g} -> "
                   f"{fs.obs_frames} + {fs.pred_frames}  {fs.description}")


@cli.command()
@click.argument("inputs", nargs=-1, required=True, type=path_arg("out_dir"))
@json_option
@quiet_option
def merge(inputs: tuple[Path, ...], as_json: bool, quiet: bool) -> None:
    """Join OUT_1 ... OUT_K (e.g. --num-shards slices) into a new OUT without re-encoding track shards.

    Example: unihumotion merge ./out-0 ./out-1 ./out
    """
    from .merge import merge_outputs

    if len(inputs) < 2:
        raise UnihumotionError("merge needs at least one input and the output: OUT_1 ... OUT_K OUT")
    m = merge_outputs(list(inputs[:-1]), inputs[-1])
    if as_json:
        echo_json({"inputs": [str(p) for p in inputs[:-1]], "out": str(inputs[-1]), "datasets": list(m.datasets)})
        return
    info(f"merged {plural(len(inputs) - 1, 'directory', 'directories')}: {', '.join(m.datasets)} -> {inputs[-1]}")


@cli.command()
@click.argument("out", type=path_arg("dir"))
@click.option("--to", "fmt", type=click.Choice(["parquet", "hdf5"]), required=True,
              help="Format of DEST's track shards.")
@click.argument("dest", type=path_arg("out_dir"))
@json_option
@quiet_option
def reformat(out: Path, fmt: str, dest: Path, as_json: bool, quiet: bool) -> None:
    """Copy OUT into DEST with its track shards in another format (round-trips exactly).

    Example: unihumotion reformat ./out --to hdf5 ./out-h5
    """
    from .reformat import reformat_output

    reformat_output(out, dest, fmt)
    if as_json:
        echo_json({"out": str(out), "dest": str(dest), "format": fmt})
        return
    info(f"wrote {dest} ({fmt})")


@cli.group(context_settings=CONTEXT_SETTINGS)
def export() -> None:
    """Write OUT's data in another tool's format.

    Example: unihumotion export trajnetpp ./out --dataset trajnetpp --split test ./trajnetpp-tree
    """


@export.command(name="trajnetpp")
@click.argument("out", type=path_arg("dir"))
@click.argument("dest", type=path_arg("out_dir"))
@click.option("--dataset", default=None, help="Dataset to export (default: the only one in OUT, else the only one "
              "converted with `convert trajnetpp`).")
@names_option("--split", "splits", what="split", help="Split(s) to export (default: all).")
@click.option("--setting", default="trajnetpp", show_default=True,
              help="Frame setting whose scenes (or windows) become the scene records.")
@click.option("--scenes", type=click.Choice(["auto", "source", "windows", "none"]), default="auto",
              show_default=True, help="Scene records from the source's own scenes, one per window of --setting, "
              "or none; auto: the first of these that OUT has.")
@click.option("--frame-step", type=click.IntRange(min=1), default=None,
              help="Written frame number = OUT's frame number x this (Trajnet++'s ETH/UCY files use 10)  "
              "[default: none: the source's own frame numbers, which OUT records since schema 1.4.0; 1 before]")
@click.option("--overwrite", is_flag=True, help="Replace files that already exist in DEST.")
@json_option
@quiet_option
def export_trajnetpp_cmd(out: Path, dest: Path, dataset: str | None, splits: list[str], setting: str,
                         scenes: str, frame_step: int | None, overwrite: bool, as_json: bool, quiet: bool) -> None:
    """Write Trajnet++ ndjson (scene and track records): DEST/<split>/<sequence>.ndjson, one file per sequence.

    The files read with trajnetplusplustools' Reader and convert back with `unihumotion convert trajnetpp DEST`
    to the same tracks and scenes.

    Example: unihumotion export trajnetpp ./out --dataset trajnetpp --split test ./trajnetpp-tree
    """
    from .export import export_trajnetpp

    rep = export_trajnetpp(out, dest, dataset, tuple(splits), setting=setting, scenes=scenes, frame_step=frame_step,
                           overwrite=overwrite)
    if as_json:
        echo_json({"dest": str(dest), "files": len(rep.files), "tracks": rep.tracks, "scenes": rep.scenes,
                   "scene_source": rep.scene_source})
        return
    where = "; ".join(f"{sp}: scenes from {src}" for sp, src in rep.scene_source.items())
    info(f"wrote {plural(len(rep.files), 'file')}, {rep.tracks:,} track and {plural(rep.scenes, 'scene record')} ({where}) "
               f"-> {dest}")


@cli.command()
@click.argument("out", type=path_arg("dir"))
@click.option("--dataset", required=True, help="Dataset of the sequence.")
@click.option("--split", default=None, help="Split of the sequence (default: the dataset's only split).")
@click.option("--sequence", default=None, help="Sequence to show (default: the split's only sequence).")
@click.option("--predictions", type=path_arg("file"), default=None,
              help="Parquet file of `mtm predict` to overlay (default: none).")
@click.option("-o", "--out", "--output", "dest", type=path_arg("out_file"), required=True,
              help="HTML file to write.")
@click.option("--start", type=float, default=None, help="First second to show (default: the sequence's start).")
@click.option("--end", type=float, default=None, help="Last second to show (default: the sequence's end).")
@click.option("--ego", type=int, default=None,
              help="Agent in the side panel (default: the one with the most predictions, else the most pose).")
@json_option
@quiet_option
def view(out: Path, dataset: str, split: str | None, sequence: str | None, predictions: Path | None, dest: Path,
         start: float | None, end: float | None, ego: int | None, as_json: bool, quiet: bool) -> None:
    """Write one sequence as a self-contained HTML page: tracks, boxes, skeletons, predictions, a scrubber.

    Open it in any browser (no network needed); add #t=SECONDS to its URL to open it at that time.

    Example: unihumotion view ./out --dataset h36m --split train --sequence S1/walking_1 --out scene.html
    """
    from .view import write_view

    r = write_view(out, dataset, split, sequence, dest, predictions=predictions, start=start, end=end, ego=ego)
    if as_json:
        echo_json({"out": str(dest), "bytes": r.bytes, "agents": r.agents, "frames": r.frames, "fps": r.fps / r.step,
                   "predictions": r.predictions, "notes": list(r.notes)})
        return
    for note in r.notes:
        info(f"note: {note}")
    preds = f", {plural(r.predictions, 'prediction')}" if r.predictions else ""
    info(f"wrote {dest} ({r.bytes / 1e6:.1f} MB: {r.agents} agent{'s' * (r.agents != 1)}, {r.frames:,} frames at "
               f"{r.fps / r.step:g} fps{preds}); open it in a browser, #t=SECONDS opens it at a time")


@cli.command()
@click.option("--check", is_flag=True, help="Fail if docs/schema.md or docs/datasets.md is out of date.")
@click.option("--docs-dir", type=path_arg("out_dir"), default=Path("docs"), show_default=True,
              help="Folder of the rendered files.")
@quiet_option
def docs(check: bool, docs_dir: Path, quiet: bool) -> None:
    """Render docs/schema.md and docs/datasets.md from the schema file and the converters.

    Example: unihumotion docs --check
    """
    from .docs import render_all

    stale = render_all(docs_dir, check=check)
    if check and stale:
        raise UnihumotionError(f"out of date: {', '.join(stale)}; run `unihumotion docs`")
    info("docs up to date" if check else f"wrote {docs_dir}/schema.md and {docs_dir}/datasets.md")


_OS_HINTS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
             errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
             errno.EPERM: "operation not permitted"}


def os_error_line(err: OSError) -> str:
    """One line for an ``OSError``: the path(s) it names, then what went wrong."""
    what = _OS_HINTS.get(err.errno) or (err.strerror or str(err)).strip()
    paths = [p for p in (err.filename, err.filename2) if p is not None]
    where = " -> ".join(os.fsdecode(p) if isinstance(p, (bytes, os.PathLike)) else str(p) for p in paths)
    line = f"{where}: {what}" if where else what
    return " ".join(line.split())  # one line, whatever the message held


def main() -> None:
    try:
        cli.main(standalone_mode=False)
    except UnihumotionError as err:
        click.echo(f"error: {err}", err=True)
        sys.exit(2)
    except OSError as err:  # disk full, read-only target, permission denied: one line with the path
        click.echo(f"error: {os_error_line(err)}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
