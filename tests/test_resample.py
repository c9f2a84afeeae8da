from fractions import Fraction

import numpy as np

from unihumotion.resample import resample_agent
from unihumotion.sequence import AgentTrack


def track(frames, xy, **extra):
    return AgentTrack(1, "pedestrian", np.asarray(frames), {"traj": np.asarray(xy, np.float32), **extra})


def test_identity_is_exact():
    xy = np.random.default_rng(0).normal(size=(10, 2)).astype(np.float32)
    f, data, present = resample_agent(track(range(10), xy), Fraction(5), Fraction(5))
    assert np.array_equal(f, np.arange(10)) and np.array_equal(data["traj"], xy) and present["traj"].all()


def test_integer_downsampling_picks_exact_source_frames():
    xy = np.random.default_rng(1).normal(size=(60, 2)).astype(np.float32)
    f, data, _ = resample_agent(track(range(60), xy), Fraction(30), Fraction(5))
    assert np.array_equal(f, np.arange(10))
    assert np.array_equal(data["traj"], xy[::6])


def test_upsampling_interpolates_linearly():
    xy = np.array([[0, 0], [1, 2], [2, 4]], np.float32)
    f, data, _ = resample_agent(track([0, 1, 2], xy), Fraction(5, 2), Fraction(5))
    assert np.array_equal(f, np.arange(5))
    assert np.allclose(data["traj"][:, 0], [0, 0.5, 1, 1.5, 2])


def test_no_interpolation_across_long_gaps():
    frames = [0, 1, 2, 6, 7]  # 3 missing samples between 2 and 6
    xy = np.arange(10, dtype=np.float32).reshape(5, 2)
    f, _, _ = resample_agent(track(frames, xy), Fraction(10), Fraction(20), max_gap=2)
    # target n sits at source n / 2: 5..11 fall inside the 3-sample gap between sources 2 and 6
    assert np.array_equal(f, [0, 1, 2, 3, 4, 12, 13, 14])
    f2, _, _ = resample_agent(track(frames, xy), Fraction(10), Fraction(20), max_gap=3)
    assert np.array_equal(f2, np.arange(15))


def test_non_integer_ratio():
    # 30 -> 25 fps: target n sits at source 1.2 n
    x = np.arange(31, dtype=np.float32)
    xy = np.stack([x, x * 0], axis=1)
    f, data, _ = resample_agent(track(range(31), xy), Fraction(30), Fraction(25))
    assert np.array_equal(f, np.arange(26))
    assert np.allclose(data["traj"][:, 0], 1.2 * f, atol=1e-5)


def test_yaw_is_interpolated_through_the_unwrapped_angle():
    box = np.zeros((2, 7), np.float32)
    box[:, 3:6] = 1
    box[0, 6], box[1, 6] = np.pi - 0.1, -np.pi + 0.1
    f, data, _ = resample_agent(track([0, 1], [[0, 0], [1, 0]], bbox3d=box), Fraction(1), Fraction(2))
    mid = data["bbox3d"][1, 6]
    assert abs(abs(mid) - np.pi) < 1e-5  # halfway across the wrap, not through zero


def test_missing_joints_stay_missing():
    pose = np.zeros((3, 39, 3), np.float32)
    pose[:, 5] = np.nan
    pose[1, 7] = np.nan
    f, data, present = resample_agent(track([0, 1, 2], np.zeros((3, 2)), pose3d=pose), Fraction(2), Fraction(4))
    p = data["pose3d"].reshape(-1, 39, 3)
    assert np.isnan(p[:, 5]).all() and present["pose3d"].all()
    assert np.isnan(p[1, 7]).all() and np.isnan(p[2, 7]).all() and not np.isnan(p[0, 7]).any()


def test_same_rate_fast_path_matches_the_general_path():
    rng = np.random.default_rng(4)
    xy = rng.normal(size=(8, 2)).astype(np.float32)
    fast = resample_agent(track(range(3, 11), xy), Fraction(5), Fraction(5))
    gappy = resample_agent(track([3, 4, 5, 6, 7, 8, 9, 10, 14], np.vstack([xy, xy[:1]])), Fraction(5), Fraction(5))
    assert np.array_equal(fast[0], np.arange(3, 11)) and np.array_equal(fast[1]["traj"], xy)
    assert np.array_equal(gappy[0], np.arange(3, 11).tolist() + [14])  # gap of 3 > max_gap: not filled
    assert np.array_equal(gappy[1]["traj"][:8], xy)
