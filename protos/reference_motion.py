"""A reference motion played in time: the per-frame quantities the policy observes about it.

The trainer's env and the gateway both turn a :class:`~protos.trajectory.RobotTrajectory` into a
:class:`ReferenceMotion` at the control rate and read windows of it at the policy's look-ahead
offsets (:data:`REFERENCE_OFFSETS_S`: t, t + 0.1 s, t + 0.2 s; paper §III-C). Only quantities a
robot can be given without a global position estimate are exposed: joint positions, the root's
height, tilt (gravity in the root frame) and root-frame linear/angular velocities, and the hand
commands. The robot's own measurements supply everything else (``protos.observations``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protos.embodiment import NUM_JOINTS
from protos.rotations import quat_mul_np, quat_to_mat_np
from protos.trajectory import RobotTrajectory

__all__ = [
    "REFERENCE_OFFSETS_S",
    "REFERENCE_ROOT_DIM",
    "ReferenceMotion",
    "ReferenceWindow",
    "offsets_in_frames",
    "quat_conj_np",
    "quat_log_np",
]

REFERENCE_OFFSETS_S: tuple[float, ...] = (0.0, 0.1, 0.2)
"""Look-ahead of the reference observation, s (paper §III-C: the reference at t, t+0.1, t+0.2)."""

REFERENCE_ROOT_DIM = 10
"""Per offset: root height (1), gravity in the root frame (3), root linear (3) and angular (3)
velocity in the root frame."""


def quat_conj_np(q: np.ndarray) -> np.ndarray:
    """Conjugate of (..., 4) w x y z quaternions."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_log_np(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of (..., 4) unit quaternions (shortest rotation)."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-9, v / np.maximum(s, 1e-12) * angle, 2.0 * v)


def offsets_in_frames(hz: float) -> np.ndarray:
    """:data:`REFERENCE_OFFSETS_S` as whole frames at ``hz``."""
    return np.rint(np.asarray(REFERENCE_OFFSETS_S) * hz).astype(np.int64)


@dataclass(frozen=True)
class ReferenceWindow:
    """The reference at the look-ahead offsets, for a batch (leading dims ``...``).

    Attributes:
        joint_pos: (..., K, 29) joint positions, rad.
        root: (..., K, 10) root height, gravity in root frame, root-frame lin/ang velocity.
        hand_state: (..., K, 2) hand commands, 1 = closed.
    """

    joint_pos: np.ndarray
    root: np.ndarray
    hand_state: np.ndarray


@dataclass(frozen=True)
class ReferenceMotion:
    """Per-frame reference quantities at the control rate (arrays of T frames).

    Attributes:
        hz: Frame rate, Hz (the control rate).
        joint_pos: (T, 29) joint positions, rad.
        root_pos: (T, 3) pelvis position in the world, m.
        root_quat: (T, 4) pelvis orientation w x y z.
        root: (T, 10) height, gravity in root frame, root-frame lin/ang velocity.
        hand_state: (T, 2) hand commands (zeros when the clip has none).
        object_pose: (T, 7) object pose in the world, or None.
    """

    hz: float
    joint_pos: np.ndarray
    root_pos: np.ndarray
    root_quat: np.ndarray
    root: np.ndarray
    hand_state: np.ndarray
    object_pose: np.ndarray | None

    def crop(self, start: int, stop: int | None = None) -> ReferenceMotion:
        """Frames ``start:stop`` of this motion (the root terms are per frame, so they carry over)."""
        sl = slice(start, stop)
        return ReferenceMotion(
            hz=self.hz,
            joint_pos=self.joint_pos[sl],
            root_pos=self.root_pos[sl],
            root_quat=self.root_quat[sl],
            root=self.root[sl],
            hand_state=self.hand_state[sl],
            object_pose=None if self.object_pose is None else self.object_pose[sl],
        )

    @property
    def num_frames(self) -> int:
        """Number of frames T."""
        return int(self.joint_pos.shape[0])

    @classmethod
    def from_trajectory(cls, traj: RobotTrajectory, hz: float) -> ReferenceMotion:
        """Resample ``traj`` to ``hz`` and derive the root terms (finite differences)."""
        clip = traj if np.isclose(traj.fps, hz) else traj.resample(hz)
        pos = np.asarray(clip.root_pos, dtype=np.float64)
        quat = np.asarray(clip.root_quat, dtype=np.float64)
        T = pos.shape[0]
        R = quat_to_mat_np(quat)  # R_world_root
        gravity = -R[:, 2, :]  # R^T (0, 0, -1)
        if T > 1:
            vel_w = np.gradient(pos, 1.0 / hz, axis=0)
            dq = quat_mul_np(quat_conj_np(quat[:-1]), quat[1:])
            ang = quat_log_np(dq) * hz  # body-frame angular velocity between frames
            ang = np.concatenate([ang, ang[-1:]], axis=0)
        else:
            vel_w, ang = np.zeros((1, 3)), np.zeros((1, 3))
        vel_b = np.einsum("tji,tj->ti", R, vel_w)
        root = np.concatenate([pos[:, 2:3], gravity, vel_b, ang], axis=1)
        hands = clip.hand_state if clip.hand_state is not None else np.zeros((T, 2))
        return cls(
            hz=float(hz),
            joint_pos=np.asarray(clip.joint_pos, dtype=np.float64).reshape(T, NUM_JOINTS),
            root_pos=pos,
            root_quat=quat,
            root=root,
            hand_state=np.asarray(hands, dtype=np.float64),
            object_pose=None if clip.object_pose is None else np.asarray(clip.object_pose, np.float64),
        )

    def window(self, frame: np.ndarray | int) -> ReferenceWindow:
        """The reference at ``frame + offsets`` (frames clamped to the last one).

        Args:
            frame: (...,) integer frame indices at ``hz``.
        """
        idx = np.asarray(frame, dtype=np.int64)[..., None] + offsets_in_frames(self.hz)
        idx = np.clip(idx, 0, self.num_frames - 1)
        return ReferenceWindow(self.joint_pos[idx], self.root[idx], self.hand_state[idx])
