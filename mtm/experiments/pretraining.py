"""The shipped pre-training: one long training in resumable pieces, scored zero-shot after each piece, and the
shipped weights made from the piece that scored best.

    mtm experiment pretrain --data OUT --out results/pretrain --val V1 --val V2 ...  # one piece (recipe's minutes)
    mtm experiment pretrain --out results/pretrain --ship                             # mtm/weights/NAME.pt + card

The recipe is ``mtm/experiments/pretrain.toml`` (``[pretraining]``): the config, the weights' name, the minutes of
a piece, the frame setting and dataset of the zero-shot validation, and the sources' terms for the model card.
DIR is a state folder meant to be committed after every piece (one path, overwritten, so that git holds one copy):

- ``DIR/last.pt``: the resumable training checkpoint (weights, optimiser, RNG state, position in the schedule). A
  piece on another machine, given the same data (checked by its fingerprint), continues it bit for bit;
- ``DIR/metrics.jsonl``: the training log; ``DIR/pieces.jsonl``: one record per piece (steps, minutes, data
  fingerprint, the zero-shot scores of its last weights on every ``--val`` OUT against constant velocity);
- ``DIR/chosen.pt``: the weights alone (no optimiser) of the piece whose zero-shot score was best so far: what
  ``--ship`` ships. The training's own ``best.pt`` (chosen on OUT's val split) stays out of git (``.gitignore``).

The zero-shot score of a piece is the mean over the ``--val`` OUTs of ADE / constant velocity's ADE on their test
split (the source's own scenes where it has them); below 1 beats constant velocity.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from unihumotion.cliutil import dumps, plural

from ..checkpoint import load_checkpoint, save_atomic
from ..config import ConfigError, dataclass_from_table, load_config
from ..outputs import write_bytes_atomic
from ..shipped import weights_folder
from .records import data_fingerprint, portable

RECIPE = "pretrain"
WEIGHT_KEYS = ("model", "config", "step", "epoch", "total_steps", "datasets", "setting", "sources", "frame_settings",
               "schema_version")  # what shipped weights keep of a training checkpoint (no optimiser, no RNG)


@dataclass
class SourceTerms:
    dataset: str = ""
    title: str = ""
    licence: str = ""
    citation: str = ""
    homepage: str = ""


@dataclass
class Pretraining:
    """The ``[pretraining]`` table of the recipe."""

    config: str = "pretrain"
    weights: str = "pretrained"
    piece_minutes: float = 30.0
    val_dataset: str = "trajnetpp"
    val_setting: str = "trajnetpp"
    val_scenes: bool = True
    data: str = ""  # how OUT is made (for the card)
    size: str = ""  # how the model size was chosen (for the card)
    kept_out: str = ""
    source: list[SourceTerms] = field(default_factory=list)


def load_pretraining(path: str | Path | None = None) -> Pretraining:
    """The pre-training recipe (the shipped one by default); one line naming the file and key on a problem."""
    if path is None:
        where, text = f"mtm/experiments/{RECIPE}.toml", (resources.files("mtm") / "experiments" / f"{RECIPE}.toml")
        raw = tomllib.loads(text.read_text(encoding="utf-8"))
    else:
        where, raw = str(path), tomllib.loads(Path(path).read_text(encoding="utf-8"))
    if set(raw) != {"pretraining"}:
        raise ConfigError(f"{where}: a pre-training recipe holds one table, [pretraining]")
    p = dataclass_from_table(Pretraining, raw["pretraining"], "pretraining", where)
    if not p.piece_minutes > 0:
        raise ConfigError(f"{where}: pretraining.piece_minutes must be > 0")
    load_config(p.config)  # checked now, not after a piece
    return p


def _fingerprint(data: str | Path, datasets: list[str], verify: bool) -> str:
    import unihumotion

    ds = unihumotion.open(data, verify=verify)
    return data_fingerprint(ds, datasets or list(ds.datasets))


def _records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def run_piece(data: str | Path, state: str | Path, *, minutes: float | None = None, val: list[str | Path] = (),
              recipe: Pretraining | None = None, verify: bool = True, log: Any = print,
              progress: bool | None = None) -> dict[str, Any]:
    """Train one piece (``minutes``, default the recipe's) of the pre-training in ``state`` (resumed from its
    ``last.pt`` when there is one), score its last weights zero-shot on ``val``, and append the piece's record to
    ``pieces.jsonl``. Returns that record."""
    from ..training import train

    rec = recipe or load_pretraining()
    state = Path(state)
    cfg = load_config(rec.config)
    last = state / "last.pt"
    resume = last.is_file()
    fp = _fingerprint(data, cfg.train.datasets, verify)
    pieces = _records(state / "pieces.jsonl")
    if resume and pieces and pieces[-1].get("data") != fp:
        raise ConfigError(f"{state}: the pre-training was made on other data (fingerprint {pieces[-1].get('data')}, "
                          f"this OUT {fp}): convert it as scripts/pretrain_data.sh does, or start another DIR")
    start = load_checkpoint(last)["step"] if resume else 0
    state.mkdir(parents=True, exist_ok=True)
    (state / ".gitignore").write_text("best.pt\n*.tmp\n")
    t0 = time.time()
    summary = train(data, cfg, state, resume=resume, piece_minutes=minutes or rec.piece_minutes, log=log,
                    verify=verify, progress=progress)
    _portable_log(state / "metrics.jsonl")
    ck = load_checkpoint(last)
    record: dict[str, Any] = {"piece": len(pieces) + 1, "start_step": start, "end_step": ck["step"],
                              "total_steps": ck["total_steps"], "minutes": round((time.time() - t0) / 60, 2),
                              "done": not summary.get("stopped"), "data": fp, "config": portable(rec.config),
                              "threads": os.environ.get("OMP_NUM_THREADS", ""), "best_val": ck.get("best_val")}
    if val:
        record["zero_shot"] = zero_shot(last, val, rec, verify=verify)
        record["zero_shot_ratio"] = _mean_ratio(record["zero_shot"])
        best = min((p.get("zero_shot_ratio", math.inf) for p in pieces if p.get("zero_shot_ratio") is not None),
                   default=math.inf)
        if record["zero_shot_ratio"] is not None and record["zero_shot_ratio"] < best:
            save_atomic(weights_only(ck), state / "chosen.pt")
            record["chosen"] = True
    with open(state / "pieces.jsonl", "a") as f:
        f.write(dumps(record, indent=None) + "\n")
    return record


def _portable_log(path: Path) -> None:
    """The training log as it is committed: its summary lines name the state folder, not this machine's path."""
    lines = path.read_text().splitlines() if path.is_file() else []
    out = []
    for line in lines:
        rec = json.loads(line) if line.startswith('{"summary"') else None
        if rec is not None and Path(str(rec["summary"].get("out", ""))).is_absolute():
            rec["summary"]["out"] = Path(rec["summary"]["out"]).name
            line = dumps(rec, indent=None)
        out.append(line)
    if out != lines:
        write_bytes_atomic(path, ("\n".join(out) + "\n").encode())


def weights_only(ck: dict[str, Any]) -> dict[str, Any]:
    """A training checkpoint less its optimiser and RNG state: what ships (and what ``mtm.load`` needs)."""
    return {k: ck[k] for k in WEIGHT_KEYS if k in ck}


def _eval(checkpoint: Path | None, out: Path, rec: Pretraining, verify: bool) -> dict[str, Any]:
    """One ``mtm eval --json`` result on the test split of ``out`` (a subprocess: the CLI's numbers exactly)."""
    args = [sys.executable, "-m", "mtm.cli", "eval", "--data", str(out), "--split", "test", "--datasets",
            rec.val_dataset, "--setting", rec.val_setting, "--json", "--quiet"]
    args += ["--checkpoint", str(checkpoint)] if checkpoint else ["--model", "cv"]
    args += ["--scenes"] if rec.val_scenes else []
    args += [] if verify else ["--no-verify"]
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode:
        raise ConfigError(f"zero-shot evaluation on {out} failed: {done.stderr.strip().splitlines()[-1:]}")
    obj = json.loads(done.stdout)
    return obj["results"][0] if "results" in obj else obj


def zero_shot(checkpoint: Path, val: list[str | Path], rec: Pretraining, verify: bool = True) -> dict[str, Any]:
    """Per ``--val`` OUT (named by its folder): the checkpoint's and constant velocity's ADE and FDE."""
    scores = {}
    for v in map(Path, val):
        m, cv = _eval(checkpoint, v, rec, verify), _eval(None, v, rec, verify)
        scores[v.name] = {"samples": m.get("samples"), "ade": m.get("ade"), "fde": m.get("fde"),
                          "mean_ade": m.get("mean_ade"), "cv_ade": cv.get("ade"), "cv_fde": cv.get("fde")}
    return scores


def _mean_ratio(scores: dict[str, Any]) -> float | None:
    r = [s["ade"] / s["cv_ade"] for s in scores.values() if s.get("ade") and s.get("cv_ade")]
    return round(sum(r) / len(r), 5) if r else None


def ship(state: str | Path, recipe: Pretraining | None = None, folder: Path | None = None) -> Path:
    """Write the chosen piece's weights as ``mtm/weights/NAME.pt`` and their model card ``NAME.md``."""
    rec = recipe or load_pretraining()
    state = Path(state)
    src = state / "chosen.pt"
    if not src.is_file():
        raise ConfigError(f"{state}: no chosen.pt to ship (run a piece with --val first)")
    ck = load_checkpoint(src)
    folder = folder or weights_folder()
    folder.mkdir(parents=True, exist_ok=True)
    dest = folder / f"{rec.weights}.pt"
    if not _same_weights(dest, ck):  # the same piece shipped again keeps its file (and its sha256)
        save_atomic(weights_only(ck), dest)
    write_bytes_atomic(folder / f"{rec.weights}.md", model_card(ck, _records(state / "pieces.jsonl"), rec).encode())
    return dest


def _same_weights(path: Path, ck: dict[str, Any]) -> bool:
    if not path.is_file():
        return False
    old = load_checkpoint(path)
    return old.get("step") == ck.get("step") and old["model"].keys() == ck["model"].keys() and all(
        old["model"][k].dtype == v.dtype and old["model"][k].shape == v.shape and bool((old["model"][k] == v).all())
        for k, v in ck["model"].items())


def model_card(ck: dict[str, Any], pieces: list[dict[str, Any]], rec: Pretraining) -> str:
    """The model card: sources and their terms, what was kept out, steps, hours, data, scores, how to re-make it."""
    m = ck["config"]["model"]
    chosen = next((p for p in reversed(pieces) if p.get("chosen") and p["end_step"] == ck["step"]), None)
    hours = sum(p["minutes"] for p in pieces if p["end_step"] <= ck["step"]) / 60
    lines = [f"# {rec.weights}: Multi-Transmotion pre-trained on {len(rec.source)} real sources, CPU scale", "",
             f"A d {m['d_model']}, {m['cmt_layers']} + {m['social_layers']} layer model, K = {m['k_modes']} "
             f"trajectory modes and a 3D pose head, pre-trained with `mtm/configs/{rec.config}.toml` "
             f"(every modality of its sources, the dynamic mask, the 50 fps time grid). Load it by name: "
             f"`mtm.load(\"{rec.weights}\")`, `--checkpoint {rec.weights}`, `--init {rec.weights}`.", "",
             "## Training", "",
             f"- steps: {ck['step']:,} of a {ck.get('total_steps', 0):,}-step schedule, batch "
             f"{ck['config']['train']['batch_size']}, in {plural(sum(1 for p in pieces if p['end_step'] <= ck['step']), 'piece')}, "
             f"{hours:.2f} hours on {pieces[-1].get('threads') or 'all'} CPU thread(s)" if pieces else
             f"- steps: {ck['step']:,}",
             f"- weights: {sum(t.numel() for t in ck['model'].values()):,} values in {len(ck['model'])} tensors",
             *([f"- model size: {rec.size}"] if rec.size else []),
             f"- data fingerprint: `{pieces[-1]['data']}` (the shards' sha256, `{rec.data}`)" if pieces else "",
             f"- frame settings: {', '.join(sorted(ck.get('frame_settings') or {}))}",
             f"- trained on: {', '.join(ck.get('sources') or [])}", "",
             "## Sources and their terms", "",
             "| dataset | licence | citation | homepage |", "|---|---|---|---|"]
    lines += [f"| {s.title} | {s.licence} | {s.citation} | {s.homepage} |" for s in rec.source]
    names = list(pieces[-1].get("zero_shot") or {}) if pieces else []
    lines += ["", "## Kept out", "", rec.kept_out, "", "## Zero-shot validation (each piece's last weights)", "",
              "| piece | step | " + "".join(f"{k} ADE / CV | " for k in names) + "mean ratio |",
              "|---|---|" + "---|" * (len(names) + 1)]
    for p in pieces:
        zs = p.get("zero_shot") or {}
        cells = "".join(f"{zs[k]['ade']:.3f} / {zs[k]['cv_ade']:.3f} | " if zs.get(k, {}).get("ade") else "- | "
                        for k in names)
        mark = " (shipped)" if chosen is p else ""
        lines.append(f"| {p['piece']}{mark} | {p['end_step']:,} | {cells}{p.get('zero_shot_ratio') or '-'} |")
    lines += ["", "The scores are on validation files: they chose the shipped piece, so they are not test scores.",
              "", "## Re-make it", "", "    bash scripts/pretrain_data.sh OUT",
              f"    mtm experiment {RECIPE} --data OUT --out DIR --val V ...   # once per piece, until the schedule ends",
              f"    mtm experiment {RECIPE} --out DIR --ship", ""]
    return "\n".join(lines)
