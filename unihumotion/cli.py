"""The ``unihumotion`` command line. User errors print one line and exit non-zero, never a traceback."""

from __future__ import annotations

import errno
import json
import os
import sys
from pathlib import Path
from typing import Any

import click

from . import __version__
from .errors import UnihumotionError

_KINDS = {"path": click.Path(path_type=Path), "str": str, "float": float, "int": int}


def _common_convert_options(f):
    opts = [
        click.option("--fps", type=float, default=None, help="Track fps (default: the dataset's, from the schema)."),
        click.option("--setting", "settings", multiple=True, help="Frame setting(s) to build windows for (repeatable)."),
        click.option("--format", "fmt", type=click.Choice(["parquet", "hdf5"]), default="parquet", show_default=True),
        click.option("--split", multiple=True, help="Split for every sequence (test) or per sequence (NAME=test)."),
        click.option("--workers", type=int, default=1, show_default=True, help="Processes reading sequences."),
        click.option("--overwrite", is_flag=True, help="Replace this dataset if OUT already holds it."),
        click.option("--stride", type=int, default=1, show_default=True, help="Window start stride (track frames)."),
        click.option("--max-gap", type=int, default=2, show_default=True,
                     help="Longest run of missing source samples to interpolate across."),
        click.option("--num-shards", type=int, default=1, show_default=True,
                     help="Split the sequence list into K slices (one per machine)."),
        click.option("--shard-index", type=int, default=0, show_default=True, help="Which slice to convert (0..K-1)."),
        click.option("--quiet", is_flag=True, help="No progress bar."),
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
        from converters.registry import available

        return available()

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        from converters.registry import get_converter

        try:
            cls = get_converter(name)
        except UnihumotionError as err:
            if name in self.list_commands(ctx):
                raise click.ClickException(str(err)) from None
            return None

        @click.command(name=name, help=f"Convert {cls.title} (source fps {cls.source_fps}).\n\n"
                       f"Example: unihumotion convert {name} ./raw/{name} ./out",
                       epilog="Expected raw layout:\n\n\b\n" + cls.raw_layout)
        @click.argument("raw", type=click.Path(path_type=Path))
        @click.argument("out", type=click.Path(path_type=Path))
        @_common_convert_options
        @click.pass_context
        def run(ctx: click.Context, raw: Path, out: Path, quiet: bool, **kw: Any) -> None:
            from .convert import convert_dataset

            options = {o.name: kw.pop(o.name) for o in cls.options}
            entry = convert_dataset(name, raw, out, fps=kw["fps"], settings=kw["settings"] or None, fmt=kw["fmt"],
                                    split=kw["split"] or None, workers=kw["workers"], overwrite=kw["overwrite"],
                                    stride=kw["stride"], max_gap=kw["max_gap"], num_shards=kw["num_shards"],
                                    shard_index=kw["shard_index"], options=options, progress=not quiet,
                                    follow_symlinks=kw["follow_symlinks"], lock_timeout=kw["lock_timeout"])
            rows = sum(entry.frames.values())
            click.echo(f"{name}: {sum(entry.sequences.values())} sequences, {rows:,} track rows at "
                       f"{entry.target_fps:g} fps, splits {', '.join(entry.splits)} -> {out}")

        for o in cls.options:
            flag = "--" + o.name.replace("_", "-")
            if o.kind == "flag":
                run = click.option(flag, o.name, is_flag=True, help=o.help)(run)
            elif o.kind == "choice":
                run = click.option(flag, o.name, type=click.Choice(o.choices), default=o.default, help=o.help)(run)
            else:
                run = click.option(flag, o.name, type=_KINDS[o.kind], default=o.default, help=o.help)(run)
        return run


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="unihumotion")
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
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option("--split", default="train", show_default=True, help="Split shown in the Table 1 layout.")
def stats(out: Path, as_json: bool, split: str) -> None:
    """Per dataset and split: windows with each modality (the paper's Table 1), sequences, agents, hours.

    Example: unihumotion stats ./out --json
    """
    from . import open as open_dataset
    from .stats import compute_stats, render_stats

    result = compute_stats(open_dataset(out))
    click.echo(json.dumps(result, indent=2) if as_json else render_stats(result, split))


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--no-physics", is_flag=True, help="Skip the speed and bone-length checks.")
def validate(out: Path, no_physics: bool) -> None:
    """Check schema, dtypes, shapes, checksums, key order, windows and physical plausibility.

    Example: unihumotion validate ./out
    """
    from .validate import validate as run_validate

    if sys.stderr.isatty():
        with click.progressbar(length=1, label="validating", file=click.get_text_stream("stderr")) as bar:
            def progress(i: int, n: int) -> None:
                bar.length = n
                bar.update(1)

            rep = run_validate(out, physics=not no_physics, progress=progress)
    else:
        rep = run_validate(out, physics=not no_physics)
    for w in rep.warnings:
        click.echo(f"warning: {w}")
    for e in rep.errors:
        click.echo(f"error: {e}")
    checked = ", ".join(f"{v:,} {k}" for k, v in rep.checked.items())
    if not rep.ok:
        click.echo(f"INVALID: {len(rep.errors)} error(s) ({checked})")
        sys.exit(1)
    click.echo(f"OK: {checked}; {len(rep.warnings)} warning(s)")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--setting", "settings", multiple=True, help="Named frame setting(s) from the schema.")
@click.option("--obs", type=float, help="Custom observation seconds (with --pred, --fps, --name).")
@click.option("--pred", type=float, help="Custom prediction seconds.")
@click.option("--fps", type=float, help="Custom window fps.")
@click.option("--name", default=None, help="Name of the custom setting (default obsS_predS_fps).")
@click.option("--stride", type=int, default=None, help="Window start stride (default: the conversion's).")
@click.option("--dataset", "datasets", multiple=True, help="Only these datasets.")
def windows(out: Path, settings: tuple[str, ...], obs: float | None, pred: float | None, fps: float | None,
            name: str | None, stride: int | None, datasets: tuple[str, ...]) -> None:
    """Rebuild window files for another frame setting without converting again.

    Example: unihumotion windows ./out --obs 3.2 --pred 4.8 --fps 2.5 --name eth8_12
    """
    from .convert import rebuild_windows

    custom = None
    if any(v is not None for v in (obs, pred, fps)):
        if None in (obs, pred, fps):
            raise UnihumotionError("a custom setting needs all of --obs, --pred and --fps")
        custom = {"name": name or f"obs{obs:g}_pred{pred:g}_fps{fps:g}", "obs": obs, "pred": pred, "fps": fps}
    if not settings and custom is None:
        raise UnihumotionError("name a --setting or give --obs/--pred/--fps")
    counts = rebuild_windows(out, list(settings), stride=stride, datasets=list(datasets) or None, custom=custom)
    for k, v in counts.items():
        click.echo(f"{k}: {v:,} windows")


@cli.command()
@click.argument("dataset")
@click.argument("raw", type=click.Path(path_type=Path))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--size", type=int, default=2, show_default=True, help="Roughly the number of sequences.")
def synth(dataset: str, raw: Path, seed: int, size: int) -> None:
    """Write a synthetic raw dataset in DATASET's official layout (seeded).

    Example: unihumotion synth jta ./raw/jta --size 4
    """
    from converters.registry import get_converter

    from .convert import write_synth_marker

    cls = get_converter(dataset)
    if raw.exists() and any(raw.iterdir()):
        raise UnihumotionError("exists and is not empty; choose a new folder", raw)
    cls.synthesize(raw, seed=seed, size=size)
    write_synth_marker(raw, dataset, seed, size)
    click.echo(f"wrote synthetic {dataset} raw data to {raw}")


@cli.command(name="list")
def list_cmd() -> None:
    """List converters and frame settings.

    Example: unihumotion list
    """
    from converters.registry import available, get_converter

    from .schema import get_schema

    schema = get_schema()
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
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
def merge(inputs: tuple[Path, ...]) -> None:
    """Join OUT_1 ... OUT_K (e.g. --num-shards slices) into a new OUT without re-encoding track shards.

    Example: unihumotion merge ./out-0 ./out-1 ./out
    """
    from .convert import merge_outputs

    if len(inputs) < 2:
        raise UnihumotionError("merge needs at least one input and the output: OUT_1 ... OUT_K OUT")
    m = merge_outputs(list(inputs[:-1]), inputs[-1])
    click.echo(f"merged {len(inputs) - 1} directories: {', '.join(m.datasets)} -> {inputs[-1]}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--to", "fmt", type=click.Choice(["parquet", "hdf5"]), required=True)
@click.argument("dest", type=click.Path(path_type=Path))
def reformat(out: Path, fmt: str, dest: Path) -> None:
    """Copy OUT into DEST with its track shards in another format (round-trips exactly).

    Example: unihumotion reformat ./out --to hdf5 ./out-h5
    """
    from .convert import reformat_output

    reformat_output(out, dest, fmt)
    click.echo(f"wrote {dest} ({fmt})")


@cli.group()
def export() -> None:
    """Write OUT's data in another tool's format.

    Example: unihumotion export trajnetpp ./out --dataset trajnetpp --split test ./trajnetpp-tree
    """


@export.command(name="trajnetpp")
@click.argument("out", type=click.Path(path_type=Path))
@click.argument("dest", type=click.Path(path_type=Path))
@click.option("--dataset", default=None, help="Dataset to export (default: the only one in OUT).")
@click.option("--split", "splits", multiple=True, help="Split(s) to export (repeatable; default: all).")
@click.option("--setting", default="trajnetpp", show_default=True,
              help="Frame setting whose scenes (or windows) become the scene records.")
@click.option("--scenes", type=click.Choice(["auto", "source", "windows", "none"]), default="auto",
              show_default=True, help="Scene records from the source's own scenes, one per window of --setting, "
              "or none; auto: the first of these that OUT has.")
@click.option("--frame-step", type=click.IntRange(min=1), default=1, show_default=True,
              help="Written frame number = OUT's frame number x this (Trajnet++'s ETH/UCY files use 10).")
@click.option("--overwrite", is_flag=True, help="Replace files that already exist in DEST.")
def export_trajnetpp_cmd(out: Path, dest: Path, dataset: str | None, splits: tuple[str, ...], setting: str,
                         scenes: str, frame_step: int, overwrite: bool) -> None:
    """Write Trajnet++ ndjson (scene and track records): DEST/<split>/<sequence>.ndjson, one file per sequence.

    The files read with trajnetplusplustools' Reader and convert back with `unihumotion convert trajnetpp DEST`
    to the same tracks and scenes.

    Example: unihumotion export trajnetpp ./out --dataset trajnetpp --split test ./trajnetpp-tree
    """
    from .export import export_trajnetpp

    rep = export_trajnetpp(out, dest, dataset, splits, setting=setting, scenes=scenes, frame_step=frame_step,
                           overwrite=overwrite)
    where = "; ".join(f"{sp}: scenes from {src}" for sp, src in rep.scene_source.items())
    click.echo(f"wrote {len(rep.files)} files, {rep.tracks:,} track and {rep.scenes:,} scene records ({where}) "
               f"-> {dest}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--dataset", required=True, help="Dataset of the sequence.")
@click.option("--split", default=None, help="Split of the sequence (default: the dataset's only split).")
@click.option("--sequence", default=None, help="Sequence to show (default: the split's only sequence).")
@click.option("--predictions", type=click.Path(path_type=Path), default=None,
              help="Parquet file of `mtm predict` to overlay (default: none).")
@click.option("-o", "--out", "--output", "dest", type=click.Path(path_type=Path), required=True,
              help="HTML file to write.")
@click.option("--start", type=float, default=None, help="First second to show (default: the sequence's start).")
@click.option("--end", type=float, default=None, help="Last second to show (default: the sequence's end).")
@click.option("--ego", type=int, default=None,
              help="Agent in the side panel (default: the one with the most predictions, else the most pose).")
def view(out: Path, dataset: str, split: str | None, sequence: str | None, predictions: Path | None, dest: Path,
         start: float | None, end: float | None, ego: int | None) -> None:
    """Write one sequence as a self-contained HTML page: tracks, boxes, skeletons, predictions, a scrubber.

    Open it in any browser (no network needed); add #t=SECONDS to its URL to open it at that time.

    Example: unihumotion view ./out --dataset h36m --split train --sequence S1/walking_1 --out scene.html
    """
    from .view import write_view

    r = write_view(out, dataset, split, sequence, dest, predictions=predictions, start=start, end=end, ego=ego)
    for note in r.notes:
        click.echo(f"note: {note}")
    preds = f", {r.predictions:,} predictions" if r.predictions else ""
    click.echo(f"wrote {dest} ({r.bytes / 1e6:.1f} MB: {r.agents} agent{'s' * (r.agents != 1)}, {r.frames:,} frames at "
               f"{r.fps / r.step:g} fps{preds}); open it in a browser, #t=SECONDS opens it at a time")


@cli.command()
@click.option("--check", is_flag=True, help="Fail if docs/schema.md or docs/datasets.md is out of date.")
@click.option("--docs-dir", type=click.Path(path_type=Path), default=Path("docs"), show_default=True)
def docs(check: bool, docs_dir: Path) -> None:
    """Render docs/schema.md and docs/datasets.md from the schema file and the converters.

    Example: unihumotion docs --check
    """
    from .docs import render_all

    stale = render_all(docs_dir, check=check)
    if check and stale:
        raise UnihumotionError(f"out of date: {', '.join(stale)}; run `unihumotion docs`")
    click.echo("docs up to date" if check else f"wrote {docs_dir}/schema.md and {docs_dir}/datasets.md")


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
