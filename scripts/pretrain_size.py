"""Arms of the pre-training, chosen on validation for its budget: one piece of each, on one CPU thread each (run
two at once, so that they share the machine alike), scored zero-shot as the shipped pre-training's pieces are
(mtm/experiments/pretraining.py).

    OMP_NUM_THREADS=1 python scripts/pretrain_size.py small --data OUT --out DIR --minutes 25 --val V1 --val V2 ...
    OMP_NUM_THREADS=1 python scripts/pretrain_size.py large --data OUT --out DIR --minutes 25 --val V1 --val V2 ...
    OMP_NUM_THREADS=1 python scripts/pretrain_size.py crowds --data OUT-CROWDS --out DIR --minutes 60 --val V1 ...

Every arm is mtm/configs/pretrain.toml with the arm's changes (DIR/ARM.toml):
- the model size: ``small`` d_model 64, d_ff 256, 2 cross-modal layers; ``large`` d_model 128, d_ff 512, 4
  cross-modal layers (as it ships);
- ``mix``: the shipped piece itself (its size, sources and 731 steps at a constant lr), for other seeds;
- ``crowds``: the shipped size and sources, and simulated crowds as one more source (OUT-CROWDS: OUT of
  scripts/pretrain_data.sh with the episodes of ``mtm navigate simulate`` converted into it as trajnetpp, in place
  of any real Trajnet++ file), a fifth of the batches; 731 steps at a constant lr, as the shipped piece trained,
  so that the two compare at equal steps.
``--seed S`` sets ``train.seed`` (DIR/ARM-sS).
Each arm's record is DIR/ARM/pieces.jsonl; DIR/ARM/last.pt resumes it, so that the arm that wins goes on as the
shipped pre-training (copy DIR/ARM to the pre-training's state folder).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from importlib import resources
from pathlib import Path

import click

from mtm.experiments.pretraining import load_pretraining, run_piece

SHIPPED_PIECE = {"train.max_steps": 731, "train.lr_drop_fraction": 1.0}  # its 731 steps, at a constant lr
ARMS: dict[str, dict[str, object]] = {
    "small": {"model.d_model": 64, "model.d_ff": 256, "model.cmt_layers": 2},
    "large": {"model.d_model": 128, "model.d_ff": 512, "model.cmt_layers": 4},
    "mix": SHIPPED_PIECE,  # seed 0: the shipped piece's steps
    "crowds": {**SHIPPED_PIECE,
               "train.datasets": ["trajnet2018", "eth_ucy", "nba", "jrdb_pose", "h36m", "amass", "trajnetpp"],
               "train.weights": [3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0]},
}


def _toml(value: object) -> str:
    return json.dumps(value) if isinstance(value, (list, str)) else str(value).lower() if isinstance(value, bool) \
        else str(value)


def arm_config(folder: Path, base: str, arm: str, seed: int = 0) -> Path:
    """The shipped pre-training config with the arm's changes (and ``train.seed`` unless 0), as the TOML file
    ``folder/NAME.toml`` (:func:`arm_name`): a key the base sets is replaced in place, one it leaves to the default
    is added at the end of its table."""
    text = (resources.files("mtm") / "configs" / f"{base}.toml").read_text(encoding="utf-8")
    todo, lines, table = {**ARMS[arm], **({"train.seed": seed} if seed else {})}, [], ""

    def close(table: str) -> None:  # the arm's keys of this table that the base did not set
        for name in [k for k in todo if k.rsplit(".", 1)[0] == table]:
            lines.append(f"{name.rsplit('.', 1)[1]} = {_toml(todo.pop(name))}")

    for line in text.splitlines():
        if line.startswith("["):
            close(table)
            table = line.strip("[] ")
        name = f"{table}.{line.split('=')[0].strip()}"
        lines.append(f"{name.rsplit('.', 1)[1]} = {_toml(todo.pop(name))}" if name in todo and "=" in line else line)
    close(table)
    path = folder / f"{arm_name(arm, seed)}.toml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def arm_name(arm: str, seed: int) -> str:
    return f"{arm}-s{seed}" if seed else arm


@click.command()
@click.argument("arm", type=click.Choice(sorted(ARMS)))
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--minutes", default=25.0, type=click.FloatRange(min=0, min_open=True))
@click.option("--val", multiple=True, type=click.Path(exists=True, file_okay=False))
@click.option("--seed", default=0, type=click.IntRange(min=0), help="train.seed (DIR/ARM-sSEED unless 0)")
def main(arm: str, data: str, out: str, minutes: float, val: tuple[str, ...], seed: int) -> None:
    rec = load_pretraining()
    rec = dataclasses.replace(rec, config=str(arm_config(Path(out), rec.config, arm, seed)))
    record = run_piece(data, Path(out) / arm_name(arm, seed), minutes=minutes, val=list(val), recipe=rec,
                       progress=False)
    click.echo(f"{arm_name(arm, seed)}: steps {record['start_step']}..{record['end_step']}, zero-shot ADE / CV "
               f"{record.get('zero_shot_ratio')}")


if __name__ == "__main__":
    sys.exit(main())
