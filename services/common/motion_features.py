"""Motions → 263-dim features (protos.motion): G1 trajectories, and human SMPL-22 joint positions.

Robot: resample to 20 fps, FK, start frame, encode. Human (the prompt-calibration baseline's
human-space model, docs/prior.md): the 263-dim layout needs a world orientation per keypoint, which
joint positions alone do not give, so ``human_keypoint_rotations`` builds one frame per joint from
the positions (its bone direction + the body's left-right or up axis, Gram–Schmidt);
``encode_human_features`` encodes with those frames and replaces the G1 sole-point foot contacts by
contacts of the human ankle and foot joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protos import embodiment, motion
from protos.errors import InvalidInput
from protos.rotations import quat_mul_np
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import feature_keypoint_poses

__all__ = [
    "EncodedClip",
    "encode_human_features",
    "encode_trajectory",
    "human_foot_contacts",
    "human_keypoint_rotations",
    "smpl22_positions",
    "to_start_frame",
]

_NAMES = embodiment.FEATURE_KEYPOINT_NAMES
_IDX = {n: i for i, n in enumerate(_NAMES)}
_PARENTS = embodiment.SMPL_PARENTS
_CHILD: dict[str, str] = {
    "pelvis": "spine1",
    "left_hip": "left_knee",
    "right_hip": "right_knee",
    "spine1": "spine2",
    "left_knee": "left_ankle",
    "right_knee": "right_ankle",
    "spine2": "spine3",
    "left_ankle": "left_foot",
    "right_ankle": "right_foot",
    "spine3": "neck",
    "neck": "head",
    "left_collar": "left_shoulder",
    "right_collar": "right_shoulder",
    "left_shoulder": "left_elbow",
    "right_shoulder": "right_elbow",
    "left_elbow": "left_wrist",
    "right_elbow": "right_wrist",
}
"""The child whose bone gives a joint's primary axis; leaves (feet, head, wrists) use their own bone."""
_ARMS = frozenset(n for n in _NAMES if n.split("_", 1)[-1] in ("collar", "shoulder", "elbow", "wrist"))
_DEGENERATE_COS = 0.9
"""Above this |cos| between the bone and its secondary axis, the fallback axis is blended in."""
HUMAN_CONTACT_SPEED_MPS = motion.FOOT_CONTACT_SPEED_MPS
"""A human ankle / foot joint is in contact when slower than this (as the G1 features)..."""
HUMAN_CONTACT_HEIGHT_M = 0.05
"""... and lower than this above its lowest height in the clip (joints sit above the floor; the
same relative rule as the retargeter's source contacts)."""


def smpl22_positions(joint_names: tuple[str, ...], positions: np.ndarray) -> np.ndarray | None:
    """(T, 22, 3) SMPL-22 joints (``protos.human.HUMAN_JOINT_NAMES`` order) of a clip, or None.

    A missing joint whose SMPL parent and child are present is their midpoint (mocap53 has no
    ``spine2``: the middle of ``spine1`` and ``spine3``); any other missing joint gives None.
    """
    pos = np.asarray(positions, dtype=np.float64)
    out = np.zeros((pos.shape[0], len(_NAMES), 3))
    for k, name in enumerate(_NAMES):
        if name in joint_names:
            out[:, k] = pos[:, joint_names.index(name)]
            continue
        parent = _NAMES[_PARENTS[k]] if _PARENTS[k] >= 0 else None
        child = _CHILD.get(name)
        if parent not in joint_names or child not in joint_names:
            return None
        out[:, k] = 0.5 * (pos[:, joint_names.index(parent)] + pos[:, joint_names.index(child)])
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _frame(primary: np.ndarray, secondary: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation with z along ``primary`` and y towards ``secondary`` (Gram–Schmidt).

    Where the two are nearly parallel, ``fallback`` is blended into the secondary axis.
    """
    z = _unit(primary)
    cos = np.abs(np.sum(z * secondary, axis=-1, keepdims=True))
    w = np.clip((cos - _DEGENERATE_COS) / (1.0 - _DEGENERATE_COS), 0.0, 1.0)
    sec = (1.0 - w) * secondary + w * fallback
    y = _unit(sec - np.sum(sec * z, axis=-1, keepdims=True) * z)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def human_keypoint_rotations(positions: np.ndarray) -> np.ndarray:
    """World orientations of the 22 SMPL joints from their positions alone.

    Per joint: z along its bone to ``_CHILD`` (leaves: from the parent to the joint), y towards
    the body's left axis (hips + shoulders, as ``protos.motion.heading_angle_np``) — for arm joints,
    whose bones lie along that axis in a T-pose, towards the torso's up axis (pelvis → spine3) —
    made orthogonal by Gram–Schmidt, x = y × z. The pelvis gets the spine direction and the hip
    line. Where a bone is nearly parallel to its secondary axis the body's forward axis is blended
    in, so the frames stay proper rotations in every pose.

    Args:
        positions: (T, 22, 3) joints, z up, m.

    Returns:
        (T, 22, 3, 3) rotation matrices (columns x, y, z).
    """
    p = np.asarray(positions, dtype=np.float64)
    left = _unit(
        p[:, _IDX["left_hip"]]
        - p[:, _IDX["right_hip"]]
        + p[:, _IDX["left_shoulder"]]
        - p[:, _IDX["right_shoulder"]]
    )
    up = _unit(p[:, _IDX["spine3"]] - p[:, _IDX["pelvis"]])
    forward = _unit(np.cross(left, up))
    out = np.zeros((*p.shape[:2], 3, 3))
    for k, name in enumerate(_NAMES):
        child = _CHILD.get(name)
        bone = p[:, _IDX[child]] - p[:, k] if child else p[:, k] - p[:, _PARENTS[k]]
        secondary = up if name in _ARMS else left
        if name == "pelvis":
            secondary = _unit(p[:, _IDX["left_hip"]] - p[:, _IDX["right_hip"]])
        out[:, k] = _frame(bone, secondary, forward)
    return out


def human_foot_contacts(positions: np.ndarray, fps: float = motion.FEATURE_FPS) -> np.ndarray:
    """(T − 1, 4) contacts (left ankle, left foot, right ankle, right foot) of (T, 22, 3) joints.

    The layout of the features' contact dims (heel, toe per side): a joint is in contact when it is
    within ``HUMAN_CONTACT_HEIGHT_M`` of its lowest height in the clip and slower than
    ``HUMAN_CONTACT_SPEED_MPS`` horizontally.
    """
    idx = [_IDX["left_ankle"], _IDX["left_foot"], _IDX["right_ankle"], _IDX["right_foot"]]
    pts = np.asarray(positions, dtype=np.float64)[:, idx]
    speed = np.linalg.norm(pts[1:, :, :2] - pts[:-1, :, :2], axis=-1) * fps
    height = pts[:-1, :, 2] - pts[:, :, 2].min(axis=0)
    return ((height < HUMAN_CONTACT_HEIGHT_M) & (speed < HUMAN_CONTACT_SPEED_MPS)).astype(np.float32)


def encode_human_features(positions: np.ndarray, fps: float = motion.FEATURE_FPS) -> np.ndarray:
    """(T, 22, 3) human joints (z up, floor z = 0, m, human scale) → (T − 1, 263) features.

    Same layout as the G1 features (``protos.motion.encode_features``) with the orientations of
    ``human_keypoint_rotations`` and no rest-pose correction; contact dims from
    ``human_foot_contacts``. ``protos.motion.decode_keypoints_np`` inverts the position dims.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[1:] != (len(_NAMES), 3) or pos.shape[0] < 2:
        raise InvalidInput("positions", f"expected (T >= 2, {len(_NAMES)}, 3), got {pos.shape}")
    if not np.isfinite(pos).all():
        raise InvalidInput("positions", "non-finite joint positions")
    feats = motion.encode_features(pos, human_keypoint_rotations(pos), None, fps=fps)
    feats[:, motion.FEATURE_SLICES["contact"]] = human_foot_contacts(pos, fps)
    return feats


@dataclass(frozen=True)
class EncodedClip:
    """Features of one trajectory and what is needed to check them.

    Attributes:
        features: (N, 263) float32 features at 20 fps (N = frames − 1).
        keypoints: (N, 22, 3) keypoints decoded from ``features``, start frame, m.
        start_yaw: heading ψ₀ of the input at t = 0, rad.
        start_origin: (3,) input point that became the start-frame origin, m.
        trajectory: the input resampled to 20 fps (input world frame).
    """

    features: np.ndarray
    keypoints: np.ndarray
    start_yaw: float
    start_origin: np.ndarray
    trajectory: RobotTrajectory


def encode_trajectory(traj: RobotTrajectory, fps: float = motion.FEATURE_FPS) -> EncodedClip:
    """Encode a RobotTrajectory into features (see docs/representation.md).

    Raises:
        InvalidInput: the clip is shorter than two frames at ``fps``.
    """
    clip = traj.resample(fps) if traj.fps != fps else traj
    if clip.num_frames < 2:
        raise InvalidInput("trajectory", f"needs at least 2 frames at {fps:g} fps, has {clip.num_frames}")
    pos, rot = feature_keypoint_poses(clip.root_pos, clip.root_quat, clip.joint_pos)
    canon = motion.canonicalize(pos, rot)
    feats = motion.encode_features(pos, rot, embodiment.feature_rest_local_rotations(), fps=fps)
    return EncodedClip(
        features=feats,
        keypoints=motion.decode_keypoints_np(feats).astype(np.float32),
        start_yaw=canon.yaw0,
        start_origin=canon.origin,
        trajectory=clip,
    )


def to_start_frame(traj: RobotTrajectory, yaw: float, origin: np.ndarray) -> RobotTrajectory:
    """Express a trajectory in a start frame given by ``canonicalize``'s ``yaw0`` and ``origin``."""
    c, s = np.cos(-yaw), np.sin(-yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    q_yaw = np.array([np.cos(-yaw / 2), 0.0, 0.0, np.sin(-yaw / 2)])
    obj = None
    if traj.object_pose is not None:
        obj = np.concatenate(
            [(traj.object_pose[:, :3] - origin) @ R.T, quat_mul_np(q_yaw, traj.object_pose[:, 3:])], axis=1
        )
    return RobotTrajectory(
        fps=traj.fps,
        root_pos=(traj.root_pos - origin) @ R.T,
        root_quat=quat_mul_np(q_yaw, traj.root_quat),
        joint_pos=traj.joint_pos,
        hand_state=traj.hand_state,
        object_pose=obj,
        text=traj.text,
        source=traj.source,
        meta=traj.meta,
    )
