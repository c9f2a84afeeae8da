"""ETH/UCY pedestrians: the SGAN/Trajectron txt files and the original ETH (BIWI EWAP) ``obsmat.txt``.

Raw layout: any folder tree holding ``<name>.txt`` files (``frame<TAB>ped<TAB>x<TAB>y``, metres, frame numbers
every 10 video frames) and/or ``seq_*/obsmat.txt`` files (``frame ped pos_x pos_z pos_y v_x v_z v_y``); a folder
named train/val/test above a file gives its split, else ``--split`` (default train). A txt file is one
sequence named by its stem; an obsmat file is one sequence named by its folder (``seq_eth``). Any of these files
may be gzipped (``students001.txt.gz``, ``seq_eth/obsmat.txt.gz``): it is read decompressed and named the same.

Source rates (frame numbers are video frames, so the rate is video fps / frame step):
- SGAN ``biwi_eth.txt`` (any stem starting with ``biwi_eth``): obsmat re-interpolated onto multiples of 10 of the
  15 fps video, so one sample every 10/15 s = 1.5 fps. It is not relabelled to the customary 0.4 s.
- every other SGAN txt file: 2.5 fps (0.4 s). ``--source-fps`` overrides both.
- obsmat: annotated at 2.5 fps every ``step`` video frames (6 in seq_eth, 10 in seq_hotel, read from the data),
  so the video runs at 2.5 x step fps. seq_eth shifts its annotation phase by 3 or 5 frames in places, so obsmat
  frames are kept as video frames (source fps 15 or 25) and off-grid samples are interpolated onto the target
  grid; ``--max-gap`` then counts annotated samples.
Transform: none for txt (already metres); obsmat keeps x = pos_x and y = pos_y (pos_z is unused by the release).
Modalities: traj only.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from unihumotion.errors import FormatError
from unihumotion.rawio import beyond, raw_files, raw_name, raw_stem, read_numeric_table
from unihumotion.schema import exact_fps, limits
from unihumotion.sequence import Sequence, tracks_from_points
from unihumotion.synthetic import walking_crowd

from .base import Converter, ConverterOption, DatasetCard, SequenceRef

SPLIT_FOLDERS = ("train", "val", "test")
SGAN_FPS = Fraction(5, 2)
SGAN_BIWI_ETH_FPS = Fraction(3, 2)
OBSMAT_FPS = Fraction(5, 2)
_SKIP = {"h.txt", "info.txt", "groups.txt", "destinations.txt", "readme.txt"}


class EthUcyConverter(Converter):
    name = "eth_ucy"
    title = "ETH/UCY"
    source_fps = "2.5 (biwi_eth SGAN file: 1.5)"
    card = DatasetCard(
        licence="research use (no open licence)",
        terms="ETH (BIWI Walking Pedestrians) and UCY (Crowds by Example, "
              "https://graphics.cs.ucy.ac.cy/research/downloads/crowd-data) are published for research without an "
              "open licence: cite both papers and do not redistribute the files.",
        homepage="https://icu.ee.ethz.ch/research/datsets.html",
        citation="""@inproceedings{pellegrini2009you,
  title = {You'll Never Walk Alone: Modeling Social Behavior for Multi-Target Tracking},
  author = {Pellegrini, Stefano and Ess, Andreas and Schindler, Konrad and Van Gool, Luc},
  booktitle = {IEEE 12th International Conference on Computer Vision (ICCV)},
  pages = {261--268},
  year = {2009}
}
@article{lerner2007crowds,
  title = {Crowds by Example},
  author = {Lerner, Alon and Chrysanthou, Yiorgos and Lischinski, Dani},
  journal = {Computer Graphics Forum},
  volume = {26},
  pages = {655--664},
  year = {2007}
}""",
        real="R", modalities=("traj",), note="trajectories only")
    source_unit = "m"
    options = (ConverterOption("source_fps", "float", None, "override the sampling rate of SGAN txt files"),)
    raw_layout = """\
RAW/
├── biwi_eth.txt                 # SGAN / Trajectron layout: frame<TAB>ped<TAB>x<TAB>y
├── biwi_hotel.txt
├── crowds_zara01.txt
├── students001.txt.gz           # any file may be gzipped (read decompressed)
├── train/ val/ test/            # optional: SGAN leave-one-out folders give the split
└── ewap_dataset/                # and/or the original ETH release
    ├── seq_eth/obsmat.txt
    └── seq_hotel/obsmat.txt"""

    def sequences(self) -> list[SequenceRef]:
        root = self.raw.parent if self.raw.is_file() else self.raw
        files = [self.raw] if self.raw.is_file() else raw_files(self.raw, "*.txt", recursive=True)  # and *.txt.gz
        refs = []
        for f in files:
            fname = raw_name(f)  # without .gz
            has_obsmat = (f.parent / "obsmat.txt").exists() or (f.parent / "obsmat.txt.gz").exists()
            if fname.lower() in _SKIP or (fname != "obsmat.txt" and has_obsmat):
                continue
            rel = f.relative_to(root).parts[:-1]
            split = next((p for p in rel if p in SPLIT_FOLDERS), "train")
            name = f.parent.name if fname == "obsmat.txt" else raw_stem(f)
            refs.append(SequenceRef(split, name, str(f), "obsmat" if fname == "obsmat.txt" else "sgan"))
        if not refs:
            raise FormatError("no ETH/UCY .txt or obsmat.txt files found", self.raw)
        return refs

    def read(self, ref: SequenceRef) -> Sequence:
        path = Path(ref.path)
        obsmat = ref.key == "obsmat"
        table, lines = read_numeric_table(path, 8 if obsmat else 4)
        frame_f, ped_f = table[:, 0], table[:, 1]
        xy = table[:, [2, 4]] if obsmat else table[:, [2, 3]]
        lim = limits()
        for col, what, lo, hi in ((frame_f, "frame", 0, lim.max_frame),
                                  (ped_f, "pedestrian id", -lim.max_id, lim.max_id)):
            bad = np.flatnonzero(col != np.round(col))
            if len(bad):
                raise FormatError(f"{what} {col[bad[0]]} is not an integer", path, int(lines[bad[0]]))
            bad = np.flatnonzero((col < lo) | (col > hi))
            if len(bad):
                raise FormatError(f"{what} {col[bad[0]]:.0f} is outside {lo}..{hi} (the schema's limit)", path,
                                  int(lines[bad[0]]))
        bad = np.flatnonzero(beyond(table[:, 2:], lim.max_abs_metres))
        if len(bad):
            raise FormatError(f"a position or velocity is beyond +-{lim.max_abs_metres:g} m (the schema's limit)",
                              path, int(lines[bad[0]]))
        frame, ped = frame_f.astype(np.int64), ped_f.astype(np.int64)
        if obsmat:
            # frames are video frames annotated every `step` (with occasional phase shifts in seq_eth): keep
            # them at the video rate and let the resampler interpolate the off-grid samples
            step = annotation_step(frame, ped)
            f0 = int(frame.min())
            agents = tracks_from_points(ped, frame - f0, xy, "pedestrian", str(path), lines)
            return Sequence(self.name, ref.split, ref.name, OBSMAT_FPS * step, agents,
                            meta={"frame_step": step}, annotation_step=step, frame_offset=f0)
        else:
            step = 10
            fps = SGAN_BIWI_ETH_FPS if ref.name.startswith("biwi_eth") else SGAN_FPS
            if self.opts["source_fps"]:
                fps = exact_fps(self.opts["source_fps"], "--source-fps")
        f0 = int(frame.min())
        off = (frame - f0) % step
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise FormatError(f"frame {frame[k]} is not on the {step}-frame grid starting at {f0}", path, int(lines[k]))
        agents = tracks_from_points(ped, (frame - f0) // step, xy, "pedestrian", str(path), lines)
        return Sequence(self.name, ref.split, ref.name, fps, agents, meta={"frame_step": step}, frame_offset=f0,
                        frame_step=step)

    @classmethod
    def synthesize(cls, raw: Path, *, seed: int = 0, size: int = 1, frames: int = 600, agents: int = 24) -> None:
        """``size`` SGAN-layout txt files at 2.5 fps (frame step 10), plus one ETH obsmat at step 6.

        Every obsmat column carries its own values, so a reader that takes the wrong column is seen: pos_z is a
        head height of about 1.7 m that sways (unused by the converter, never equal or proportional to pos_y)
        and v_x, v_z, v_y are the finite-difference velocities of pos_x, pos_z, pos_y."""
        raw.mkdir(parents=True, exist_ok=True)
        for i in range(size):
            tracks = walking_crowd(seed * 1000 + 500 + i, frames, 2.5, num_agents=agents)
            recs = sorted((int(f) * 10, tr.agent, x, y) for tr in tracks for f, (x, y) in zip(tr.frames, tr.xy))
            (raw / f"synth_scene_{i:04d}.txt").write_text(
                "".join(f"{f}\t{float(p)}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in recs))
        tracks = walking_crowd(seed * 1000 + 999, frames, 2.5, num_agents=agents)
        seq = raw / "ewap_dataset" / "seq_synth"
        seq.mkdir(parents=True, exist_ok=True)
        recs = []
        for tr in tracks:
            t = tr.frames / 2.5  # seconds
            z = 1.65 + 0.01 * (tr.agent % 7) + 0.03 * np.sin(2 * np.pi * 1.8 * t + tr.agent)
            pos = np.column_stack([tr.xy[:, 0], z, tr.xy[:, 1]])  # obsmat order: pos_x, pos_z, pos_y
            vel = np.gradient(pos, t, axis=0)  # v_x, v_z, v_y in m/s
            recs += [(int(f) * 6, tr.agent, *p, *v) for f, p, v in zip(tr.frames, pos, vel)]
        recs.sort()
        (seq / "obsmat.txt").write_text("".join(
            f"   {f:.7e}   {p:.7e}" + "".join(f"   {v:.7e}" for v in values) + "\n" for f, p, *values in recs))


def annotation_step(frame: np.ndarray, ped: np.ndarray) -> int:
    """The most common frame difference between consecutive samples of one pedestrian (1 when there is none)."""
    order = np.lexsort((frame, ped))
    f, p = frame[order], ped[order]
    d = np.diff(f)[p[1:] == p[:-1]]
    d = d[d > 0]
    if len(d) == 0:
        return 1
    values, counts = np.unique(d, return_counts=True)
    return int(values[np.argmax(counts)])

