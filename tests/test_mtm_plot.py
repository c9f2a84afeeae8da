"""``mtm plot``: every mode a line with its number and score in the legend, baselines labelled as baselines,
predictions in world coordinates (those of ``mtm predict``), the ego's skeleton beside its track with the
schema's bones, times in seconds in titles, ``--dpi``, ``--scene`` and ``--gif``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from mtm.cli import main
from unihumotion.schema import get_schema

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402  (pillow comes with matplotlib)

from mtm.evaluation.plot import collect, figure, plot_windows  # noqa: E402

from .conftest import one_error_line  # noqa: E402

torch.set_num_threads(1)
# trajnet_model (6 modes, heading frame), jta_model (3D pose): (OUT, tiny checkpoint) fixtures of tests/conftest.py


def _labels(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_every_mode_a_labelled_line_in_world_coordinates_with_baseline(trajnet_model: tuple[Path, Path],
                                                                       tmp_path: Path) -> None:
    out, ck = trajnet_model
    w = 5
    groups = collect(out, checkpoint=ck, windows=[w], baselines=["cv"])
    v = groups[0][0]
    fig = figure(groups)
    ax = fig.axes[0]
    modes = [ln for ln in ax.get_lines() if re.fullmatch(r"mode \d+: p = \d\.\d\d( \(best-scored\))?", ln.get_label())]
    K = v.modes.shape[0]
    assert K == 6 and len(modes) == K
    assert sorted(int(ln.get_label().split()[1][:-1]) for ln in modes) == list(range(K))
    assert sum("best-scored" in ln.get_label() for ln in modes) == 1
    assert all(ln.get_label() in _labels(ax) for ln in modes)  # each mode has its legend entry
    assert "constant velocity (baseline)" in _labels(ax)
    # the lines are mtm predict's world coordinates (the model works in a rotated ego frame)
    predict_out = tmp_path / "pred.parquet"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(ck), "--data", str(out), "--out", str(predict_out)])
    assert r.exit_code == 0, r.output
    row = pq.read_table(predict_out).slice(w, 1).to_pylist()[0]
    assert (row["sequence"], row["ego"], row["start_frame"]) == (v.sequence, v.ego, v.start_frame)
    want = np.asarray(row["traj"], np.float32).reshape(row["k"], row["pred_frames"], 2)
    for ln in modes:
        k = int(ln.get_label().split()[1][:-1])
        xy = np.stack(ln.get_data(), -1)[1:]  # the first point joins the last observed position
        np.testing.assert_allclose(xy, want[k], atol=1e-5)
        assert abs(float(ln.get_label().split("= ")[1][:4]) - row["scores"][k]) <= 0.005
    # the baseline continues the ego's last observed step, in world coordinates
    base = next(ln for ln in ax.get_lines() if ln.get_label() == "constant velocity (baseline)")
    obs = v.traj[0, :v.obs_frames]
    step = obs[-1] - obs[-2]
    np.testing.assert_allclose(np.stack(base.get_data(), -1)[1:3], [obs[-1] + step, obs[-1] + 2 * step], atol=1e-4)
    title = ax.get_title()
    assert "observed 3.6 s, predicted 4.8 s at 2.5 fps" in title
    assert f"from t = {v.start_frame / 2.5:.1f} s" in title


def test_without_checkpoint_the_baseline_is_drawn_and_labelled(trajnet_out: Path) -> None:
    ax = figure(collect(trajnet_out, windows=[0])).axes[0]
    assert "constant velocity (baseline)" in _labels(ax)
    assert not any(lb.startswith("mode ") for lb in _labels(ax))  # a baseline is never shown as a model's mode


def test_pose_and_track_in_one_3d_frame_with_the_schemas_bones(jta_model: tuple[Path, Path]) -> None:
    out, ck = jta_model
    groups = collect(out, checkpoint=ck, windows=[3])
    v = groups[0][0]
    assert v.has_pose and v.pred_pose is not None
    ax = figure(groups).axes[0]
    assert hasattr(ax, "zaxis")  # tracks and skeletons share one 3D axes
    labels = _labels(ax)
    assert "last observed pose" in labels
    assert any(lb.startswith("predicted pose (+") and lb.endswith(" s)") for lb in labels)
    assert "observed 2 s, predicted 4 s at 5 fps" in ax.get_title()
    last = next(ln for ln in ax.get_lines() if ln.get_label() == "last observed pose")
    x, y, z = (np.asarray(a, float) for a in last.get_data_3d())
    pose = v.pose[v.obs_frames - 1]
    ok = np.isfinite(pose).all(-1)
    bones = [(i, j) for i, j, _ in get_schema().bones if ok[i] and ok[j]]
    assert len(bones) > 10 and len(x) == 3 * len(bones)  # one segment (and a NaN break) per schema bone
    seg = np.stack([x, y, z], -1).reshape(len(bones), 3, 3)
    np.testing.assert_allclose(seg[:, 0], pose[[i for i, _ in bones]], atol=1e-5)
    np.testing.assert_allclose(seg[:, 1], pose[[j for _, j in bones]], atol=1e-5)
    np.testing.assert_allclose(pose[0, :2], v.traj[0, v.obs_frames - 1], atol=1e-4)  # the pelvis stands on its track


def test_scene_draws_every_agent_with_its_own_window_as_ego(trajnet_model: tuple[Path, Path]) -> None:
    out, ck = trajnet_model
    import unihumotion

    idx = unihumotion.open(out).windows("trajnetpp", "test", "trajnetpp").index.to_pandas()
    counts = idx.groupby(["sequence", "start_frame"]).size()
    seq, start = counts.idxmax()
    w = int(np.flatnonzero((idx["sequence"] == seq) & (idx["start_frame"] == start))[0])
    want = sorted(idx[(idx["sequence"] == seq) & (idx["start_frame"] == start)]["ego"].tolist())
    assert len(want) > 1
    groups = collect(out, checkpoint=ck, windows=[w], scene=True)
    assert sorted(v.ego for v in groups[0]) == want
    ax = figure(groups, scene=True).axes[0]
    agents = [lb for lb in _labels(ax) if lb.startswith("agent ")]
    assert sorted(int(lb.split()[1].rstrip(":")) for lb in agents) == want
    assert f"{len(want)} agent(s) as ego" in ax.get_title() and "at 2.5 fps" in ax.get_title()
    modes = [ln for ln in ax.get_lines() if ln.get_label().startswith("_")]  # unlabelled lines: modes, truths
    assert len(modes) >= len(want) * (6 + 1)


def test_dpi_changes_the_pixel_size(trajnet_model: tuple[Path, Path], tmp_path: Path) -> None:
    out, ck = trajnet_model
    sizes = []
    for dpi in (20, 40):
        path = tmp_path / f"fig{dpi}.png"
        assert plot_windows(out, path, checkpoint=ck, windows=[0], dpi=dpi) == [path]
        sizes.append(Image.open(path).size)
    assert sizes[1] == (2 * sizes[0][0], 2 * sizes[0][1])
    assert not list(tmp_path.glob(".*"))  # written through a temporary file, none left


def test_gif_has_one_frame_per_window_frame(trajnet_model: tuple[Path, Path], tmp_path: Path) -> None:
    out, ck = trajnet_model
    gif = tmp_path / "w.gif"
    r = CliRunner().invoke(main, ["plot", "--checkpoint", str(ck), "--data", str(out), "--window", "2", "--scene",
                                  "--baseline", "cv", "--gif", str(gif), "--dpi", "20"])
    assert r.exit_code == 0, r.output
    im = Image.open(gif)
    assert im.n_frames == 9 + 12  # observed then predicted frames of the trajnetpp setting
    assert im.info["duration"] == 400  # at the window's rate, 2.5 fps
    assert not list(tmp_path.glob(".*"))


def test_cli_errors_are_one_line(trajnet_model: tuple[Path, Path], tmp_path: Path) -> None:
    out, ck = trajnet_model
    base = ["plot", "--checkpoint", str(ck), "--data", str(out)]
    cases = [([], "--out FILE"), (["--window", "0,1", "--gif", str(tmp_path / "a.gif")], "--gif animates one window"),
             (["--gif", str(tmp_path / "a.png")], ".gif file"), (["--window", "99999", "--out", str(tmp_path / "a.png")],
                                                                 "out of range")]
    for extra, words in cases:
        line = one_error_line(CliRunner().invoke(main, base + extra))
        assert words in line, line
    r = CliRunner().invoke(main, base + ["--dpi", "5", "--out", str(tmp_path / "a.png")])
    assert r.exit_code == 2 and "--dpi" in r.output
    assert not list(tmp_path.iterdir())
