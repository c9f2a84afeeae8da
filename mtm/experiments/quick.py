"""``mtm experiment --quick``: synthetic raw data for a recipe's datasets, converted, so that a recipe runs end
to end on any machine in seconds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from unihumotion.paths import inside

from ..config import ConfigError

# synthetic raw data for --quick, per dataset (unihumotion's synthesizers); h36m: S11 (both sub-actions) is test,
# long enough for HRI's 256 test windows
QUICK_SYNTH: dict[str, dict[str, int]] = {
    "trajnetpp": {"size": 3, "frames": 120, "agents": 6}, "eth_ucy": {"size": 3, "frames": 120, "agents": 6},
    "h36m": {"size": 14, "frames": 400}, "jrdb_pose": {"size": 3, "frames": 150}, "nba": {"size": 1},
    "amass": {"size": 3}, "jta": {"size": 2}, "3dpw": {"size": 3}, "trajnet2018": {"size": 1, "frames": 120, "agents": 6}}



def make_quick_data(folder: str | Path, datasets: Sequence[str]) -> Path:
    """Synthetic raw data for ``datasets`` converted into ``folder/out`` (the ones already there are kept): the
    last sequence is ``test`` and the one before ``val``; Human3.6M holds out S11 as ``test``."""
    import unihumotion
    from unihumotion.convert import convert_dataset
    from unihumotion.converters.registry import get_converter

    folder = Path(folder)
    out = folder / "out"
    have = set(unihumotion.open(out).datasets) if (out / "manifest.json").is_file() else set()
    for name in datasets:
        if name in have:
            continue
        if name not in QUICK_SYNTH:
            raise ConfigError(f"--quick has no synthetic data for dataset {name!r}; it makes "
                              f"{', '.join(QUICK_SYNTH)}")
        raw = inside(folder, f"raw-{name}")
        cls = get_converter(name)
        cls.synthesize(raw, seed=0, **QUICK_SYNTH[name])
        seqs = [ref.name for ref in cls(raw).sequences()]
        if name == "h36m":
            split = tuple(f"{q}=test" for q in seqs if q.startswith("S11/"))
        else:
            split = ("train", *([f"{seqs[-1]}=test"] if len(seqs) >= 2 else []),
                     *([f"{seqs[-2]}=val"] if len(seqs) >= 3 else []))
        convert_dataset(name, raw, out, split=split)
    return out
