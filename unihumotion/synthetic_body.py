"""Procedural walkers for synthetic fixtures: smooth ground paths and an articulated unified-joint skeleton.

Converter-agnostic: everything here is in the unified world frame (right-handed, z up, metres) and the 39
unified joints of the schema. A converter's ``synthesize`` maps the skeleton into its own convention with
:func:`unihumotion.joints.from_unified` and then into its raw coordinates.

The skeleton is a small forward-kinematics tree: every bone is a fixed-length segment per person (a random body
scale), so bone lengths are constant over time up to float rounding. The gait phase advances with the distance
walked (one stride per ``stride_length(speed)`` metres), so legs and arms swing faster when the person walks
faster and stand still when the person stops.
"""

from __future__ import annotations

import numpy as np

from .schema import get_schema

# Rest geometry of a 1.75 m person, body frame: x forward, y left, z up (metres).
_PELVIS_HEIGHT = 0.96
_THIGH = 0.44
_SHIN = 0.42
_FOOT_ARCH = 0.09
_TOES = 0.09
_HIP_HALF_WIDTH = 0.09
_UPPER_ARM = 0.29
_FOREARM = 0.26
_HAND = 0.08
_NECK_HEIGHT = 0.52  # above the pelvis
_CLAVICLE = 0.05
_SHOULDER = 0.14


def stride_length(speed: np.ndarray | float) -> np.ndarray:
    """Distance of one full gait cycle (two steps) at a walking speed in m/s (grows slowly with speed)."""
    speed = np.asarray(speed, dtype=np.float64)
    return np.clip(0.9 + 0.45 * speed, 0.9, 2.6)


def walk_path(
    rng: np.random.Generator,
    frames: int,
    fps: float,
    *,
    start: tuple[float, float] = (0.0, 0.0),
    heading: float | None = None,
    speed: float = 1.3,
    turn_rate: float = 0.25,
    stop_probability: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth walking path: ``(positions (T, 2), headings (T,), speeds (T,))``.

    The heading follows a smoothed random walk with angular speed of the order of ``turn_rate`` rad/s; the speed
    varies slowly around ``speed`` (m/s). With ``stop_probability`` > 0 the walker may pause once.
    """
    dt = 1.0 / fps
    if heading is None:
        heading = float(rng.uniform(-np.pi, np.pi))
    kernel = np.hanning(max(3, int(fps * 2)) | 1)
    kernel /= kernel.sum()
    omega = np.convolve(rng.normal(0.0, turn_rate * 2.0, frames + len(kernel)), kernel, mode="same")[:frames]
    headings = heading + np.cumsum(omega) * dt
    dv = np.convolve(rng.normal(0.0, 0.25, frames + len(kernel)), kernel, mode="same")[:frames]
    speeds = np.clip(speed * (1.0 + dv), 0.4 * speed, 1.6 * speed)
    if stop_probability > 0 and rng.random() < stop_probability and frames > 4 * fps:
        a = int(rng.integers(int(fps), frames - int(2 * fps)))
        b = min(frames, a + int(fps * rng.uniform(1.0, 2.0)))
        ramp = np.ones(frames)
        ramp[a:b] = 0.0
        speeds = speeds * np.convolve(ramp, kernel, mode="same")
    velocity = np.stack([np.cos(headings), np.sin(headings)], axis=-1) * speeds[:, None]
    positions = np.asarray(start, dtype=np.float64) + np.concatenate(
        [np.zeros((1, 2)), np.cumsum(velocity[:-1] * dt, axis=0)], axis=0
    )
    return positions, headings, speeds


def _sagittal(length: float, angle: np.ndarray) -> np.ndarray:
    """A segment of ``length`` hanging down, swung forward by ``angle`` (rad) in the x-z plane: (T, 3)."""
    return np.stack([length * np.sin(angle), np.zeros_like(angle), -length * np.cos(angle)], axis=-1)


def walking_skeleton(
    positions: np.ndarray,
    headings: np.ndarray,
    speeds: np.ndarray,
    fps: float,
    *,
    scale: float = 1.0,
    phase0: float = 0.0,
    ground: float = 0.0,
) -> np.ndarray:
    """Unified joints ``(T, 39, 3)`` of a person walking along ``positions`` (T, 2) facing ``headings`` (T,).

    ``scale`` multiplies every bone (body height ~1.75 m x scale); ``ground`` is the z of the floor. Every unified
    joint is filled. Rigid bones have exactly constant length.
    """
    schema = get_schema()
    j = {name: i for i, name in enumerate(schema.joints)}
    positions = np.asarray(positions, dtype=np.float64)
    headings = np.asarray(headings, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64)
    t = len(positions)
    dist = np.concatenate([[0.0], np.cumsum(speeds[:-1] / fps)])
    phase = phase0 + 2.0 * np.pi * np.cumsum(np.concatenate([[0.0], np.diff(dist)]) / stride_length(speeds))
    amp = np.clip(speeds / 1.3, 0.0, 1.5)
    s = scale
    out = np.zeros((t, len(schema.joints), 3), dtype=np.float64)

    pelvis = np.zeros((t, 3))
    pelvis[:, 2] = s * _PELVIS_HEIGHT - s * 0.015 * amp * (1 - np.cos(2 * phase))
    out[:, j["pelvis"]] = pelvis

    for side, sign, offset in (("right", -1.0, 0.0), ("left", 1.0, np.pi)):
        ph = phase + offset
        hip = pelvis + np.array([0.0, sign * s * _HIP_HALF_WIDTH, -0.02 * s])
        thigh_angle = 0.40 * amp * np.sin(ph)
        knee_flex = 0.15 + 0.55 * amp * np.clip(np.sin(ph + 1.2), 0.0, None)
        knee = hip + _sagittal(s * _THIGH, thigh_angle)
        shin_angle = thigh_angle - knee_flex
        ankle = knee + _sagittal(s * _SHIN, shin_angle)
        arch = ankle + _sagittal(s * _FOOT_ARCH, shin_angle + 1.3)
        toes = arch + _sagittal(s * _TOES, shin_angle + 1.5)
        outer = hip + np.array([0.0, sign * s * 0.06, 0.0]) + _sagittal(s * 0.16, thigh_angle)
        out[:, j[f"{side}_hip"]] = hip
        out[:, j[f"{side}_knee"]] = knee
        out[:, j[f"{side}_ankle"]] = ankle
        out[:, j[f"{side}_foot_arch"]] = arch
        out[:, j[f"{side}_toes"]] = toes
        out[:, j[f"{side}_outer_thigh"]] = outer

    lean = 0.05 * amp  # forward torso lean
    up = np.stack([np.sin(lean), np.zeros(t), np.cos(lean)], axis=-1)

    def along(height: float) -> np.ndarray:
        return pelvis + up * (s * height)

    for name, height in (("spine0_jta", 0.08), ("spine1_jta", 0.19), ("spine2_jta", 0.30), ("spine3_jta", 0.41),
                         ("spine_h36m", 0.22), ("thorax", 0.40), ("spine1_smpl", 0.11), ("spine2_smpl", 0.24),
                         ("spine3_smpl", 0.37)):
        out[:, j[name]] = along(height)
    neck = along(_NECK_HEIGHT)
    out[:, j["neck"]] = neck
    head = neck + up * (s * 0.13) + np.array([s * 0.02, 0.0, 0.0])
    out[:, j["head_center"]] = head
    out[:, j["head_top"]] = head + up * (s * 0.11)
    out[:, j["nose"]] = head + np.array([s * 0.10, 0.0, -0.01 * s])
    out[:, j["forehead"]] = head + np.array([s * 0.09, 0.0, 0.05 * s])
    out[:, j["right_eye_jrdb"]] = head + np.array([s * 0.08, -0.032 * s, 0.02 * s])
    out[:, j["left_eye_jrdb"]] = head + np.array([s * 0.08, 0.032 * s, 0.02 * s])

    for side, sign, offset in (("right", -1.0, np.pi), ("left", 1.0, 0.0)):
        ph = phase + offset  # arms swing against the leg of the same side
        clav = neck + np.array([0.0, sign * s * _CLAVICLE, -0.02 * s])
        shoulder = clav + np.array([0.0, sign * s * _SHOULDER, -0.03 * s])
        arm_angle = 0.30 * amp * np.sin(ph)
        elbow = shoulder + _sagittal(s * _UPPER_ARM, arm_angle)
        fore_angle = arm_angle + 0.25 + 0.2 * amp * np.clip(np.sin(ph), 0.0, None)
        wrist = elbow + _sagittal(s * _FOREARM, fore_angle)
        hand = wrist + _sagittal(s * _HAND, fore_angle)
        out[:, j[f"{side}_clavicle"]] = clav
        out[:, j[f"{side}_shoulder"]] = shoulder
        out[:, j[f"{side}_elbow"]] = elbow
        out[:, j[f"{side}_wrist"]] = wrist
        out[:, j[f"{side}_hand"]] = hand

    # body frame -> world: rotate about +z by the heading, translate to the path, lift to the floor
    c, sn = np.cos(headings)[:, None], np.sin(headings)[:, None]
    x, y = out[..., 0].copy(), out[..., 1].copy()
    out[..., 0] = positions[:, :1] + c * x - sn * y
    out[..., 1] = positions[:, 1:2] + sn * x + c * y
    out[..., 2] += ground
    return out


# Our own SMPL-like rest skeleton for fixtures (metres, y up, facing +z, left = +x, pelvis at the origin), in the
# schema's "smplh" order for the 22 body joints; not taken from any body model.
_SMPL_BODY_REST = np.array([
    [0.0, 0.0, 0.0], [0.085, -0.085, -0.005], [-0.085, -0.085, -0.005], [0.0, 0.105, -0.025],
    [0.105, -0.47, -0.005], [-0.105, -0.47, -0.005], [0.0, 0.24, -0.02], [0.095, -0.87, -0.045],
    [-0.095, -0.87, -0.045], [0.0, 0.295, 0.0], [0.12, -0.93, 0.075], [-0.12, -0.93, 0.075],
    [0.0, 0.51, -0.035], [0.08, 0.42, -0.035], [-0.08, 0.42, -0.035], [0.0, 0.585, 0.015],
    [0.175, 0.455, -0.045], [-0.175, 0.455, -0.045], [0.435, 0.44, -0.07], [-0.435, 0.44, -0.07],
    [0.69, 0.45, -0.07], [-0.69, 0.45, -0.07],
])


def smpl_like_skeleton(convention: str) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic rest skeleton ``(J, 3)`` and parents ``(J,)`` for the ``smpl`` (24) or ``smplh`` (52) order.

    SMPL adds one hand joint 9 cm beyond each wrist; SMPL-H adds five three-segment fingers per hand.
    """
    conv = get_schema().conventions[convention]
    parents = np.asarray(conv.parents, dtype=np.int32)
    rest = np.zeros((len(conv.joints), 3))
    rest[:22] = _SMPL_BODY_REST
    wrists = ((1.0, conv.joints.index("left_wrist")), (-1.0, conv.joints.index("right_wrist")))
    if convention == "smpl":
        for side, wrist in wrists:
            rest[parents.tolist().index(wrist)] = rest[wrist] + [side * 0.09, 0.0, 0.0]
        return rest, parents
    lateral = {"index": 0.02, "middle": 0.0, "pinky": -0.035, "ring": -0.018}
    for j in range(22, len(conv.joints)):
        side = 1.0 if conv.joints[j].startswith("left") else -1.0
        finger, seg = conv.joints[j].split("_")[1][:-1], int(conv.joints[j][-1]) - 1
        wrist = dict((s, w) for s, w in wrists)[side]
        if finger == "thumb":
            rest[j] = rest[wrist] + [side * (0.025 + 0.028 * seg), -0.012, 0.03 + 0.01 * seg]
        else:
            rest[j] = rest[wrist] + [side * (0.085 + 0.03 * seg), 0.0, lateral[finger]]
    return rest, parents
