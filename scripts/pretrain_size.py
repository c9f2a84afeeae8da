"""The pre-training's model size, chosen on validation for its budget: one piece of each arm, for the same minutes
on one CPU thread each (run the two at once, so that they share the machine alike), scored zero-shot as the
shipped pre-training's pieces are (mtm/experiments/pretraining.py).

    OMP_NUM_THREADS=1 python scripts/pretrain_size.py small --data OUT --out DIR --minutes 25 --val V1 --val V2 ...
    OMP_NUM_THREADS=1 python scripts/pretrain_size.py large --data OUT --out DIR --minutes 25 --val V1 --val V2 ...

Both arms are mtm/configs/pretrain.toml with the arm's sizes (DIR/ARM.toml): ``small`` d_model 64, d_ff 256, 2
cross-modal layers; ``large`` d_model 128, d_ff 512, 4 cross-modal layers (as it ships). Each arm's record is
DIR/ARM/pieces.jsonl; DIR/ARM/last.pt resumes it, so that the arm that wins goes on as the shipped pre-training
(copy DIR/ARM to the pre-training's state folder).
"""

from __future__ import annotations

import dataclasses
import sys
from importlib import resources
from pathlib import Path

import click

from mtm.experiments.pretraining import load_pretraining, run_piece

ARMS = {"small": {"d_model": 64, "d_ff": 256, "cmt_layers": 2}, "large": {"d_model": 128, "d_ff": 512, "cmt_layers": 4}}


def arm_config(folder: Path, base: str, arm: str) -> Path:
    """The shipped pre-training config with the arm's sizes, as the TOML file ``folder/ARM.toml``."""
    text = (resources.files("mtm") / "configs" / f"{base}.toml").read_text(encoding="utf-8")
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        lines.append(f"{key} = {ARMS[arm][key]}" if key in ARMS[arm] else line)
    path = folder / f"{arm}.toml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


@click.command()
@click.argument("arm", type=click.Choice(["small", "large"]))
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--minutes", default=25.0, type=click.FloatRange(min=0, min_open=True))
@click.option("--val", multiple=True, type=click.Path(exists=True, file_okay=False))
def main(arm: str, data: str, out: str, minutes: float, val: tuple[str, ...]) -> None:
    rec = load_pretraining()
    rec = dataclasses.replace(rec, config=str(arm_config(Path(out), rec.config, arm)))
    record = run_piece(data, Path(out) / arm, minutes=minutes, val=list(val), recipe=rec, progress=False)
    click.echo(f"{arm}: steps {record['start_step']}..{record['end_step']}, zero-shot ADE / CV "
               f"{record.get('zero_shot_ratio')}")


if __name__ == "__main__":
    sys.exit(main())
