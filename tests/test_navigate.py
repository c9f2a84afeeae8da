"""Robot navigation (mtm navigate): scenario geometry and determinism, the collision test on hand-made cases, the
Trajnet++ writer by a round trip through the converter, a 10-episode smoke run of each predictor, the animation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mtm.cli import main
from mtm.navigate.evaluate import mcnemar_exact, paired_collisions
from mtm.navigate.navigator import RobotParams, collides, robot_velocity, step_gaps
from mtm.navigate.predictors import make_predictor, positions_at, resample_history
from mtm.navigate.scenario import ROBOT_GOAL, ROBOT_START, Episode, Scenario
from unihumotion.errors import UnihumotionError

from .conftest import one_error_line


def _has_jupedsim() -> bool:
    try:
        import jupedsim  # noqa: F401
    except ImportError:
        return False
    return True


needs_jupedsim = pytest.mark.skipif(
    not _has_jupedsim(),
    reason="jupedsim not installed (pip install 'unihumotion[nav]'): the crowd simulator is needed")


# ------------------------------------------------------------------------------------------ paired collision test
@pytest.mark.parametrize("only_a, only_b, p", [
    (0, 0, 1.0),  # no discordant pair: no evidence either way
    (0, 5, 2 / 32),  # 5 of 5 one way: 2 * (1/2)^5
    (5, 0, 2 / 32),  # symmetric
    (1, 9, 2 * 11 / 1024),  # 2 * (C(10,0) + C(10,1)) / 2^10
    (2, 8, 2 * 56 / 1024),  # 2 * (1 + 10 + 45) / 2^10
    (3, 3, 1.0),  # balanced: capped at 1
    (0, 1, 1.0),  # a single discordant pair can never be significant
])
def test_exact_mcnemar_on_known_tables(only_a: int, only_b: int, p: float) -> None:
    assert mcnemar_exact(only_a, only_b) == pytest.approx(p, rel=1e-12)


def test_exact_mcnemar_matches_the_binomial_test_and_rejects_negatives() -> None:
    for a, b in ((4, 17), (12, 20), (0, 7), (30, 31)):  # the binomial test: outcomes no likelier than the one seen
        n = a + b
        pmf = [math.comb(n, k) / 2**n for k in range(n + 1)]
        assert mcnemar_exact(a, b) == pytest.approx(min(1.0, sum(q for q in pmf if q <= pmf[a] * (1 + 1e-9))))
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 3)


def test_paired_collisions_counts_the_discordant_episodes() -> None:
    a = [True, True, False, False, True, False]  # this run
    b = [True, False, True, True, True, True]  # the baseline
    out = paired_collisions(a, b)
    assert (out["collision_only_this"], out["collision_only_baseline"], out["collision_both"]) == (1, 3, 2)
    assert out["collision_rate_diff"] == pytest.approx((3 - 5) / 6)
    lo, hi = out["collision_rate_diff_95ci"]
    assert lo <= out["collision_rate_diff"] <= hi
    assert out["collision_mcnemar_p"] == pytest.approx(10 / 16)  # 1 against 3: 2 * (1 + 4) / 2^4
    with pytest.raises(ValueError):
        paired_collisions([True], [True, False])


# ------------------------------------------------------------------------------------------ collision geometry
def test_collision_on_hand_made_cases() -> None:
    r = lambda *p: np.array(p, float)  # noqa: E731
    # head-on: both pass through each other within the step; the endpoints are 2 m apart
    assert collides(r(0, -1), r(0, 1), r([0, 1]), r([0, -1]))
    assert step_gaps(r(0, -1), r(0, 1), r([0, 1]), r([0, -1]))[0] == pytest.approx(-0.6)
    # side by side, centres 0.7 m apart the whole step: a 0.1 m gap, no collision
    assert step_gaps(r(0, 0), r(1, 0), r([0, 0.7]), r([1, 0.7]))[0] == pytest.approx(0.1)
    assert not collides(r(0, 0), r(1, 0), r([0, 0.7]), r([1, 0.7]))
    # exactly touching (centres 0.6 m apart) is no collision, a millimetre closer is one
    assert not collides(r(0, 0), r(0, 0), r([0.6, 0]), r([0.6, 0]))
    assert collides(r(0, 0), r(0, 0), r([0.599, 0]), r([0.599, 0]))
    # paths that cross, but the human is past the crossing point before the robot gets there
    assert not collides(r(0, -1.0), r(0, -0.75), r([-0.25, 0]), r([1.0, 0]))
    # a standing robot and a human who passes 0.5 m from it in mid-step, endpoints 1.1 m away
    assert collides(r(0, 0), r(0, 0), r([-1, 0.5]), r([1, 0.5]))
    # only the closest of several humans counts
    gaps = step_gaps(r(0, 0), r(0.25, 0), r([3, 0], [0.5, 0.5], [-2, -2]), r([3, 0], [0.5, 0.5], [-2, -2]))
    assert gaps.shape == (3,) and int(np.argmin(gaps)) == 1 and gaps[1] < 0


def test_robot_velocity_attraction_repulsion_and_predictions() -> None:
    p = RobotParams()
    pos, vel, goal = np.array([0.0, 0.0]), np.zeros(2), np.array([0.0, 4.0])
    v = robot_velocity(pos, vel, goal, np.zeros((0, 2)), 0.25, p)
    assert v[0] == pytest.approx(0) and v[1] == pytest.approx(0.25 * p.relax * p.v_pref)  # towards the goal
    v = robot_velocity(pos, np.array([0.0, 1.0]), goal, np.array([[0.3, 0.7]]), 0.25, p)
    assert v[0] < 0 and np.hypot(*v) <= p.v_pref + 1e-12  # pushed away from a human ahead-right, speed capped
    # the weights sum to one: a standing human and a standing robot give the push without a predictor ...
    far = np.array([[2.0, 1.0]])
    times = np.arange(1, 13) / 2.5
    standing = np.repeat(far[:, None, :], 12, axis=1)
    assert np.allclose(robot_velocity(pos, vel, goal, far, 0.25, p, standing, times),
                       robot_velocity(pos, vel, goal, far, 0.25, p))
    # ... and a human predicted to walk across the robot's path slows it down
    base = robot_velocity(pos, np.array([0.0, 1.0]), goal, far, 0.25, p)
    coming = far[:, None, :] + times[None, :, None] * np.array([-1.0, 0.0])  # walks across the robot's path
    v = robot_velocity(pos, np.array([0.0, 1.0]), goal, far, 0.25, p, coming, times)
    assert v[1] < base[1]  # the robot slows down for the human it will meet
    # several futures per human: the weighted mean of their pushes; a weight of one is that future alone
    two = np.stack([coming[0], standing[0]])[None]  # (1, 2, 12, 2)
    args = (pos, np.array([0.0, 1.0]), goal, far, 0.25, p)
    assert np.allclose(robot_velocity(*args, two, times, mode_weights=np.array([[1.0, 0.0]])), v)
    assert np.allclose(robot_velocity(*args, two, times, mode_weights=np.array([[0.0, 1.0]])),
                       robot_velocity(*args, standing, times))
    half = robot_velocity(*args, two, times, mode_weights=np.array([[0.5, 0.5]]))
    assert np.allclose(robot_velocity(*args, two, times), half)  # no weights: uniform
    assert v[1] < half[1] < robot_velocity(*args, standing, times)[1]


def _straight_episode(human_start, human_goal, seconds: float = 22.0) -> Episode:
    """A hand-made episode: one human walking at 1 m/s from start to goal, then standing."""
    sc = Scenario("circle", 1, time_limit=20.0)
    t = np.arange(0, seconds + 1e-9, sc.dt)
    a, b = np.array(human_start, float), np.array(human_goal, float)
    frac = np.clip(t / max(np.hypot(*(b - a)), 1e-9), 0, 1)[:, None]
    humans = (a + frac * (b - a))[:, None, :]
    return Episode(0, 0, sc, np.array(ROBOT_START, float), np.array(ROBOT_GOAL, float), a[None], b[None], humans)


def test_episode_outcomes_on_hand_made_cases() -> None:
    from mtm.navigate.evaluate import run_episode

    blind = RobotParams(strength=0.0)  # a robot that ignores the humans walks into one coming straight at it
    ep = _straight_episode((0, 4), (0, -4))
    res = run_episode(ep, make_predictor("none"), blind)
    assert res.outcome == "collision" and res.min_gap == 0.0 and res.time < 6
    ep = _straight_episode((0.3, 4), (0.3, -6))  # slightly off the robot's line: the social-force robot steps aside
    res = run_episode(ep, make_predictor("none"), RobotParams())
    assert res.outcome == "success" and res.min_gap > 0 and 7.5 < res.time < 14
    away = _straight_episode((6, 6), (9, 9))  # nobody in the way: straight to the goal
    res = run_episode(away, make_predictor("none"), RobotParams())
    assert res.outcome == "success" and res.discomfort_steps == 0 and res.time == pytest.approx(8.5, abs=0.5)
    stuck = _straight_episode((0, 0), (0, 0))  # a human standing on the line, a robot that cannot see it
    res = run_episode(stuck, make_predictor("none"), blind)
    assert res.outcome == "collision"


def test_resampling_to_the_predictor_frames() -> None:
    dt, t = 0.25, np.arange(0, 5.01, 0.25)
    hist = np.stack([np.stack([t, 2 * t], -1), np.stack([-t, 0 * t], -1)], 1)  # (T, 2 humans, 2), linear
    obs = resample_history(hist, dt, 2.5, 9)  # 9 frames 0.4 s apart ending at t = 5
    want_t = 5.0 - 0.4 * np.arange(8, -1, -1)
    assert np.allclose(obs[:, 0, 0], want_t) and np.allclose(obs[:, 0, 1], 2 * want_t) and np.allclose(obs[:, 1, 0], -want_t)
    early = resample_history(hist[:4], dt, 2.5, 9)  # at t = 0.75 s two frames (0.35, 0.75) lie in the episode
    assert np.allclose(early[:7], hist[0]) and np.allclose(early[7:, 0, 0], [0.35, 0.75])  # before: the start
    assert np.allclose(positions_at(hist, dt, np.array([0.4, 4.8]))[:, 0, 0], [0.4, 4.8])
    with pytest.raises(UnihumotionError):
        positions_at(hist, dt, np.array([6.0]))


# -------------------------------------------------------------------------------- scenario (needs jupedsim)
@needs_jupedsim
@pytest.mark.parametrize("seed", [0, 7])
def test_circle_crossing_geometry(seed: int) -> None:
    from mtm.navigate.scenario import make_episode

    ep = make_episode(seed, 3, Scenario("circle", 5), extra_seconds=0.0)
    assert ep.humans.shape == (101, 5, 2)  # 25 s at 0.25 s, both ends included
    assert np.array_equal(ep.robot_start, [0, -4]) and np.array_equal(ep.robot_goal, [0, 4])
    r = np.hypot(ep.starts[:, 0], ep.starts[:, 1])
    assert np.all(np.abs(r - 4.0) <= 0.5 * math.sqrt(2) + 1e-9)  # on the 4 m circle, perturbed by +-0.5 m
    assert np.allclose(ep.goals, -ep.starts)  # to the opposite point
    pts = np.concatenate([ep.starts, [ep.robot_start, ep.robot_goal]])
    d = np.linalg.norm(ep.starts[:, None] - pts[None], axis=-1)
    d[np.arange(5), np.arange(5)] = np.inf
    assert d.min() >= 0.8  # 2 radii + 0.2 m discomfort from every start and goal
    assert np.allclose(ep.humans[0], ep.starts)
    assert np.abs(ep.humans[-1] - ep.goals).max() < 0.05  # arrived, and standing at the goal
    pair = np.linalg.norm(ep.humans[:, :, None] - ep.humans[:, None], axis=-1)
    pair[:, np.arange(5), np.arange(5)] = np.inf
    assert pair.min() > 0.6  # the humans do not overlap one another
    speed = np.linalg.norm(np.diff(ep.humans, axis=0), axis=-1) / ep.dt
    assert speed.max() <= 1.0 + 1e-6 and speed.mean() > 0.2


@needs_jupedsim
def test_square_crossing_and_human_count() -> None:
    from mtm.navigate.scenario import make_episode

    ep = make_episode(0, 0, Scenario("square", 20), extra_seconds=0.0)
    assert ep.starts.shape == (20, 2)
    assert np.abs(ep.starts).max() <= 5 and np.abs(ep.goals).max() <= 5
    assert np.all(np.sign(ep.starts[:, 0]) * np.sign(ep.goals[:, 0]) <= 0)  # to the other side
    d = np.linalg.norm(ep.starts[:, None] - ep.starts[None], axis=-1) + np.eye(20) * 9
    assert d.min() >= 0.8
    for bad in (0, 21):
        with pytest.raises(UnihumotionError, match="humans must be"):
            Scenario("circle", bad)
    with pytest.raises(UnihumotionError, match="unknown scenario"):
        Scenario("triangle", 5)


@needs_jupedsim
def test_episodes_are_deterministic_in_their_seed() -> None:
    from mtm.navigate.scenario import make_episode

    a, b = make_episode(3, 2, Scenario()), make_episode(3, 2, Scenario())
    assert np.array_equal(a.humans, b.humans) and np.array_equal(a.starts, b.starts)
    assert not np.array_equal(a.starts, make_episode(3, 1, Scenario()).starts)
    assert not np.array_equal(a.starts, make_episode(4, 2, Scenario()).starts)
    sfm = make_episode(3, 2, Scenario(human_model="sfm"))
    assert np.array_equal(sfm.starts, a.starts) and not np.array_equal(sfm.humans, a.humans)


# ------------------------------------------------------------------------------------------ Trajnet++ writer
@needs_jupedsim
def test_simulated_tree_round_trips_through_the_converter(tmp_path: Path, cli) -> None:
    import unihumotion
    from mtm.navigate.scenario import make_episode
    from mtm.navigate.trajnet import episode_records, file_name

    raw, out = tmp_path / "raw", tmp_path / "out"
    r = CliRunner().invoke(main, ["navigate", "simulate", "--episodes", "5", "--seed", "1", "--out", str(raw)])
    assert r.exit_code == 0, r.output
    assert sorted(p.relative_to(raw).as_posix() for p in raw.rglob("*.ndjson")) == sorted(
        f"{'test' if i == 4 else 'train'}/{file_name(Scenario(), 1, i)}.ndjson" for i in range(5))
    cli("convert", "trajnetpp", raw, out)
    ds = unihumotion.open(out)
    assert ds.splits("trajnetpp") == ["test", "train"]
    tracks = ds.tracks_df("trajnetpp", "train")
    assert sorted(tracks["sequence"].unique()) == [file_name(Scenario(), 1, i) for i in range(4)]
    for i in (0, 3):
        frames, agents, xy, scenes = episode_records(make_episode(1, i, Scenario(), extra_seconds=0.0))
        got = tracks[tracks["sequence"] == file_name(Scenario(), 1, i)].sort_values(["frame", "agent"])
        assert np.array_equal(got["frame"].to_numpy(), frames) and np.array_equal(got["agent"].to_numpy(), agents)
        assert np.array_equal(np.stack(got["traj"].to_numpy()), xy.astype(np.float32))
    written = sum(1 for f in (raw / "train").glob("*.ndjson") for ln in f.read_text().splitlines() if '"scene"' in ln)
    sc = ds.windows("trajnetpp", "train", "trajnetpp", scenes=True)
    assert written > 0 and len(sc) == written  # every scene record is a benchmark scene of the trajnetpp setting
    assert set(sc.index.column("tag").to_pylist()) <= {2, 3, 4}
    # a second simulate into the same folder is refused, and leaves it as it was
    before = sorted(p.name for p in raw.rglob("*"))
    r = CliRunner().invoke(main, ["navigate", "simulate", "--episodes", "2", "--out", str(raw)])
    assert "not an empty folder" in one_error_line(r)
    assert sorted(p.name for p in raw.rglob("*")) == before


# -------------------------------------------------------------------------------------------- smoke runs
def _tiny_checkpoint(path: Path) -> Path:
    from mtm.checkpoint import save_atomic
    from mtm.config import Config
    from mtm.model import MultiTransmotion
    from unihumotion.schema import get_schema

    cfg = Config.from_dict({"model": {"d_model": 16, "n_heads": 2, "d_ff": 32, "cmt_layers": 1, "social_layers": 1,
                                      "k_modes": 3, "modalities": ["traj"], "predict_pose": False,
                                      "cv_anchor": True, "heading_frame": True},
                            "mask": {"enabled": False}, "train": {"neighbours": 4}})
    torch.manual_seed(0)
    model = MultiTransmotion(cfg.model, cfg.mask)
    fs = get_schema().frame_setting("trajnetpp")
    frame_settings = {"trajnetpp": {"obs_seconds": fs.obs_seconds, "pred_seconds": fs.pred_seconds, "fps": 2.5}}
    save_atomic({"model": model.state_dict(), "config": cfg.to_dict(), "schema_version": get_schema().version,
                 "frame_settings": frame_settings, "setting": "trajnetpp", "datasets": ["trajnetpp"]}, path)
    return path


@needs_jupedsim
@pytest.mark.parametrize("predictor", ["none", "cv", "oracle", "mtm"])
def test_ten_episode_smoke_run(predictor: str, tmp_path: Path) -> None:
    args = ["navigate", "run", "--predictor", predictor, "--episodes", "10", "--seed", "0", "--json",
            "--out", str(tmp_path / "r.json")]
    if predictor == "mtm":
        args += ["--checkpoint", str(_tiny_checkpoint(tmp_path / "tiny.pt"))]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s == json.loads((tmp_path / "r.json").read_text())
    assert s["episodes"] == 10 and s["predictor"] == predictor
    for key in ("success_rate", "collision_rate", "timeout_rate", "time_mean", "predictor_ms_mean"):
        assert key in s
    assert s["success_rate"] + s["collision_rate"] + s["timeout_rate"] == pytest.approx(1.0)
    assert s["success_rate"] >= 0.5 and 7.5 < s["time_mean"] < 25
    assert [e["index"] for e in s["per_episode"]] == list(range(10))
    lo, hi = s["collision_rate_95ci"]
    assert 0 <= lo <= s["collision_rate"] <= hi <= 1
    if predictor == "none":
        assert "vs_none" not in s and s["predictor_ms_mean"] == 0
    else:
        assert s["vs_none"]["episodes"] == 10 and s["predictor_horizon_s"] == pytest.approx(4.8)
        assert 0 < s["predictor_ms_mean"] < 250  # well inside the 0.25 s control step even on a loaded CI machine
    if predictor == "mtm":  # every mode, weighted: the same episodes, another robot input
        assert s["modes"] == "all"  # the default
        r2 = CliRunner().invoke(main, ["navigate", "run", "--predictor", "mtm", "--checkpoint", args[-1], "--episodes",
                                       "10", "--json", "--modes", "best", "--no-baseline"])
        assert r2.exit_code == 0, r2.output
        s2 = json.loads(r2.output)
        assert s2["modes"] == "best" and s2["episodes"] == 10 and 0 < s2["predictor_ms_mean"] < 250
    else:
        r3 = CliRunner().invoke(main, ["navigate", "run", "--predictor", predictor, "--modes", "best", "--episodes", "1"])
        assert r3.exit_code != 0 and "--modes is only for --predictor mtm" in r3.output
    if predictor == "oracle":  # paired: the same episodes as a run without a predictor
        r0 = CliRunner().invoke(main, ["navigate", "run", "--episodes", "10", "--json"])
        none = json.loads(r0.output)
        assert s["vs_none"]["collision_rate_diff"] == pytest.approx(s["collision_rate"] - none["collision_rate"])
        # with no weight on its predictions the robot drives as without a predictor, episode for episode
        r4 = CliRunner().invoke(main, ["navigate", "run", "--predictor", "oracle", "--episodes", "10", "--json",
                                       "--pred-gain", "0", "--no-baseline"])
        blind = json.loads(r4.output)
        assert blind["robot"] == {"pred_gain": 0.0, "pred_tau": 1.0} and s["robot"]["pred_gain"] == 4.0
        same = ("outcome", "time", "min_gap")
        assert [[e[k] for k in same] for e in blind["per_episode"]] == [[e[k] for k in same] for e in none["per_episode"]]


@needs_jupedsim
def test_gif_shows_humans_robot_goal_and_predictions(tmp_path: Path) -> None:
    from PIL import Image

    from mtm.navigate.animate import write_gif
    from mtm.navigate.evaluate import run_episode
    from mtm.navigate.scenario import make_episode

    pytest.importorskip("matplotlib")
    ep = make_episode(0, 1, Scenario(time_limit=2.0), extra_seconds=5.0)
    res = run_episode(ep, make_predictor("cv"), keep=True)
    n = write_gif(tmp_path / "ep.gif", ep, res, "cv", fps=4)
    im = Image.open(tmp_path / "ep.gif")
    assert im.format == "GIF" and im.n_frames == n == res.steps + 1
    im.seek(4)
    px = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    def share(rgb) -> float:  # noqa: E306
        return float((np.abs(px - np.array(rgb)).sum(1) < 60).mean())
    assert share((214, 39, 40)) > 1e-4  # the robot (tab:red)
    assert share((44, 160, 44)) > 1e-4  # the goal (tab:green)
    assert share((31, 119, 180)) > 1e-3  # humans and predictions (tab:blue, with fading tracks)


def test_cli_user_errors_are_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(main, ["navigate", "run", "--predictor", "mtm", "--episodes", "1"])
    assert "--checkpoint" in one_error_line(r)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = CliRunner().invoke(main, ["navigate", "run", "--predictor", "mtm", "--checkpoint", str(bad), "--episodes", "1"])
    assert "bad.pt" in one_error_line(r)
    r = CliRunner().invoke(main, ["navigate", "run", "--humans", "4"])
    assert r.exit_code == 2 and "Traceback" not in r.output
