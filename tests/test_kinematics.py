"""Rotations, forward kinematics identities and body geometry of unihumotion.kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from unihumotion import kinematics as K
from unihumotion.errors import FormatError, UnihumotionError


def test_axis_angle_identity_and_quarter_turn():
    assert np.allclose(K.axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    rz = K.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(rz @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    assert np.allclose(K.expmap_to_matrix(np.array([np.pi / 2, 0, 0])) @ [0, 1.0, 0], [0, 0, 1.0])


def test_rotations_are_proper_and_round_trip():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(200, 3))
    aa *= (rng.uniform(0, np.pi * 0.999, size=(200, 1)) / np.linalg.norm(aa, axis=1, keepdims=True))
    r = K.axis_angle_to_matrix(aa)
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    assert np.allclose(K.axis_angle_to_matrix(K.matrix_to_axis_angle(r)), r, atol=1e-9)
    near_pi = K.axis_angle_to_matrix(np.array([[0.0, np.pi, 0.0]]))
    assert np.allclose(K.axis_angle_to_matrix(K.matrix_to_axis_angle(near_pi)), near_pi, atol=1e-9)


def test_y_up_to_z_up_is_a_proper_rotation():
    m = K.Y_UP_TO_Z_UP
    assert np.isclose(np.linalg.det(m), 1.0)
    assert np.allclose(K.y_up_to_z_up(np.array([0.0, 1.0, 0.0])), [0, 0, 1])
    assert np.allclose(K.y_up_to_z_up(np.array([0.0, 0.0, 1.0])), [0, -1, 0])


def test_smpl_fk_zero_pose_is_rest_skeleton_plus_translation():
    rest = np.array([[0.0, 0.0, 0.0], [0.1, -0.1, 0.0], [0.1, -0.5, 0.0], [0.0, 0.3, 0.0]])
    parents = [-1, 0, 1, 0]
    trans = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    out = K.smpl_fk(np.zeros((2, 12)), parents, rest, trans)
    assert np.allclose(out[0], rest + trans[0])
    assert np.allclose(out[1], rest)


def test_fk_rotation_correctness():
    rest = np.array([[0.0, 0.0, 0.0], [0.0, -0.4, 0.0], [0.0, -0.8, 0.0]])
    poses = np.zeros((1, 9))
    poses[0, 3:6] = [np.pi / 2, 0, 0]  # rotate joint 1 about x: its child swings from -y to -z
    out = K.smpl_fk(poses, [-1, 0, 1], rest)
    assert np.allclose(out[0, 1], [0, -0.4, 0])
    assert np.allclose(out[0, 2], [0, -0.4, -0.4])
    poses[0, 0:3] = [0, 0, np.pi]  # root half-turn about z flips the whole chain
    out = K.smpl_fk(poses, [-1, 0, 1], rest)
    assert np.allclose(out[0, 2], [0, 0.4, -0.4])


def test_parents_must_precede_children():
    with pytest.raises(UnihumotionError):
        K.check_parents([-1, 2, 0])
    with pytest.raises(UnihumotionError):
        K.check_parents([0, 0])


def test_h36m_zero_expmap_gives_rest_offsets_and_bone_lengths():
    out = K.h36m_expmap_fk(np.zeros((3, 99)))
    off = K.H36M_OFFSETS_MM
    expected = np.zeros((32, 3))
    for j, p in enumerate(K.H36M_PARENTS):
        expected[j] = off[j] + (expected[p] if p >= 0 else 0)
    assert np.allclose(out[0], expected)
    assert np.allclose(np.linalg.norm(out[0, 2] - out[0, 1]), 442.894612)


def test_h36m_root_deltas_integrate_in_the_root_frame():
    ch = np.zeros((4, 99))
    ch[:, 2] = 10.0  # 10 mm forward (+z) per frame
    ch[:, 4] = np.pi / 2  # and a quarter turn about y each frame
    _, pos = K.h36m_integrate_root(ch)
    # step 1 in the identity frame, then each step is turned: +z, then -x? follow the row-vector convention
    steps = np.diff(np.vstack([np.zeros(3), pos]), axis=0)
    assert np.allclose(np.linalg.norm(steps, axis=1), 10.0)
    assert np.allclose(steps[0], [0, 0, 10])
    assert np.allclose(steps[2], -steps[0])  # two quarter turns later it walks back
    assert np.allclose(pos[3], [0, 0, 0], atol=1e-9)  # four steps round a square


def test_heading_and_bbox3d():
    # a body facing +x: left hip at +y
    left, right = np.array([[0.0, 0.1, 1.0]]), np.array([[0.0, -0.1, 1.0]])
    assert np.allclose(K.heading_from_hips(left, right), 0.0)
    assert np.allclose(np.abs(K.heading_from_hips(right, left)), np.pi)
    pts = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 2.0], [0.5, 0.3, 1.0], [np.nan, np.nan, np.nan]]])
    box = K.bbox3d_from_joints(pts, np.array([0.0]))
    assert np.allclose(box[0], [0.5, 0.15, 1.0, 1.0, 0.3, 2.0, 0.0])
    rot = K.bbox3d_from_joints(pts, np.array([np.pi / 2]))
    assert np.allclose(rot[0, 3:6], [0.3, 1.0, 2.0])


def test_projection_of_the_optical_axis_hits_the_principal_point():
    ext = np.eye(4)[None]
    k = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    uv = K.project_points(np.array([[[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0, 0, -1.0]]]), ext, k)
    assert np.allclose(uv[0, 0], [320, 240])
    assert np.allclose(uv[0, 1], [520, 240])
    assert np.all(np.isnan(uv[0, 2]))
    assert np.allclose(K.bbox2d_from_points(uv)[0], [320, 240, 200, 0])


def test_body_model_rest_joints(tmp_path):
    rng = np.random.default_rng(3)
    v, j = 40, 4
    vt = rng.normal(size=(v, 3))
    jreg = np.abs(rng.normal(size=(j, v)))
    jreg /= jreg.sum(1, keepdims=True)
    sd = rng.normal(size=(v, 3, 10)) * 0.01
    kin = np.array([[2**32 - 1, 0, 1, 0], [0, 1, 2, 3]], dtype=np.int64)
    np.savez(tmp_path / "m.npz", J_regressor=jreg, v_template=vt, shapedirs=sd, kintree_table=kin)
    rest, par = K.body_model_rest_joints(tmp_path / "m.npz")
    assert np.allclose(rest, jreg @ vt) and list(par) == [-1, 0, 1, 0]
    betas = rng.normal(size=10)
    rest_b, _ = K.body_model_rest_joints(tmp_path / "m.npz", betas)
    assert np.allclose(rest_b, jreg @ (vt + sd @ betas))
    np.savez(tmp_path / "bad.npz", v_template=vt)
    with pytest.raises(FormatError, match="bad.npz"):
        K.body_model_rest_joints(tmp_path / "bad.npz")


def test_mean_skeleton_loader_rejects_bad_files(tmp_path):
    np.savez(tmp_path / "s.npz", p3d0=np.zeros((1, 3, 3)), parents=np.array([-1, 0, 0]))
    rest, par = K.load_mean_skeleton(tmp_path / "s.npz")
    assert rest.shape == (3, 3) and list(par) == [-1, 0, 0]
    np.savez(tmp_path / "nan.npz", p3d0=np.full((1, 3, 3), np.nan), parents=np.array([-1, 0, 0]))
    with pytest.raises(FormatError, match="nan.npz"):
        K.load_mean_skeleton(tmp_path / "nan.npz")
    (tmp_path / "trunc.npz").write_bytes((tmp_path / "s.npz").read_bytes()[:50])
    with pytest.raises(FormatError, match="trunc.npz"):
        K.load_mean_skeleton(tmp_path / "trunc.npz")


def test_walking_gait_cadence_matches_speed():
    g = K.walking_gait(1200, 120.0, np.random.default_rng(0), speed=1.2)
    steps = np.linalg.norm(np.diff(g["xy"], axis=0), axis=1) * 120
    assert np.allclose(steps, 1.2)
    cycle_hz = np.diff(g["phase"]).mean() * 120 / (2 * np.pi)
    assert 0.7 < cycle_hz < 1.0  # about 1.7 steps per second
