"""Policy observation terms: one implementation for the trainer's env and the robot gateway.

Each term is a pure NumPy function ``(ObsSources) -> ndarray (..., size)`` registered in
:data:`TERMS` under its :data:`protos.policy.OBSERVATION_TERMS` name; leading dimensions are a
batch (the trainer's N environments) or absent (the gateway's one robot). The layout (order,
scale, clip) is the policy metadata's ``observation`` list; :func:`build_observation` applies it.

Sensors (what a G1 measures, and what the sim exposes the same way): the pelvis IMU
(``imu_in_pelvis``: orientation quaternion, gyro), joint positions/velocities in
``JOINT_NAMES`` order, the hand closure, and the task object's pose in the pelvis frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from protos.errors import InvalidInput
from protos.policy import OBSERVATION_TERMS, ObsTerm
from protos.reference_motion import ReferenceWindow

__all__ = [
    "TERMS",
    "ObsSources",
    "base_ang_vel",
    "base_quat",
    "build_observation",
    "clock",
    "episode_phase",
    "hand_state",
    "joint_pos_rel",
    "joint_vel_rel",
    "last_action",
    "object_pose_b",
    "projected_gravity",
    "projected_gravity_of",
    "ref_hand_state",
    "ref_joint_pos",
    "ref_root",
]


@dataclass(frozen=True)
class ObsSources:
    """What an observation term may read; every array has the same leading dims ``...``.

    Attributes:
        imu_quat: (..., 4) pelvis IMU orientation, w x y z (any norm).
        gyro: (..., 3) IMU angular velocity in the IMU frame, rad/s.
        q: (..., 29) joint positions, rad.
        dq: (..., 29) joint velocities, rad/s.
        hand_state: (..., 2) measured hand closure, 0 open .. 1 closed.
        object_pose: (..., 7) task object xyz + quat in the pelvis frame.
        last_action: (..., action_dim) previous raw policy output.
        default_joint_pos: (29,) the policy's default pose, rad.
        reference: The reference window being tracked, or None (no reference terms then).
        phase: (...,) the episode clock as a phase t / T in [0, 1] (:func:`episode_phase`), or
            None for a policy without a ``clock`` term.
    """

    imu_quat: np.ndarray
    gyro: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    hand_state: np.ndarray
    object_pose: np.ndarray
    last_action: np.ndarray
    default_joint_pos: np.ndarray
    reference: ReferenceWindow | None = None
    phase: np.ndarray | None = None


def episode_phase(t_s: np.ndarray | float, episode_s: float) -> np.ndarray:
    """The clock phase ``clip(t / T, 0, 1)`` of an episode at time ``t_s`` (s) of length ``T`` (s).

    The phase rests at 1 after the skill's end: the hold that follows the clip sees a constant clock.

    Raises:
        ValueError: ``episode_s`` is not positive.
    """
    if not episode_s > 0.0:
        raise ValueError(f"episode_s must be > 0, got {episode_s}")
    return np.clip(np.asarray(t_s, dtype=np.float64) / episode_s, 0.0, 1.0)


def projected_gravity_of(quat: np.ndarray) -> np.ndarray:
    """(..., 3) unit gravity in the frame of (..., 4) quaternions: ``Rᵀ · (0, 0, −1)``."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # minus the third row of the rotation matrix of (w, x, y, z)
    return -np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], -1)


def _positive_w(q: np.ndarray) -> np.ndarray:
    return np.where(q[..., :1] < 0, -q, q)


def base_ang_vel(s: ObsSources) -> np.ndarray:
    """(..., 3) IMU angular velocity in the IMU (pelvis) frame, rad/s."""
    return np.asarray(s.gyro, dtype=np.float64)


def projected_gravity(s: ObsSources) -> np.ndarray:
    """(..., 3) unit gravity direction expressed in the IMU frame."""
    return projected_gravity_of(s.imu_quat)


def base_quat(s: ObsSources) -> np.ndarray:
    """(..., 4) IMU orientation w x y z, normalised, sign fixed so that w ≥ 0."""
    q = np.asarray(s.imu_quat, dtype=np.float64)
    return _positive_w(q / np.linalg.norm(q, axis=-1, keepdims=True))


def joint_pos_rel(s: ObsSources) -> np.ndarray:
    """(..., 29) joint positions relative to the default pose, rad."""
    return np.asarray(s.q, dtype=np.float64) - s.default_joint_pos


def joint_vel_rel(s: ObsSources) -> np.ndarray:
    """(..., 29) joint velocities (relative to the default velocity, zero), rad/s."""
    return np.asarray(s.dq, dtype=np.float64)


def last_action(s: ObsSources) -> np.ndarray:
    """(..., action_dim) the previous raw action."""
    return np.asarray(s.last_action, dtype=np.float64)


def hand_state(s: ObsSources) -> np.ndarray:
    """(..., 2) measured hand closure."""
    return np.asarray(s.hand_state, dtype=np.float64)


def object_pose_b(s: ObsSources) -> np.ndarray:
    """(..., 7) task object position (m) and quaternion w x y z in the pelvis frame (w ≥ 0)."""
    pose = np.asarray(s.object_pose, dtype=np.float64)
    return np.concatenate([pose[..., :3], _positive_w(pose[..., 3:])], axis=-1)


def clock(s: ObsSources) -> np.ndarray:
    """(..., 3) the episode clock: phase p = t/T, sin 2πp, cos 2πp (DreamControl's time encoding)."""
    if s.phase is None:
        raise ValueError("observation term clock needs the episode phase and none is given")
    p = np.asarray(s.phase, dtype=np.float64)
    return np.stack([p, np.sin(2.0 * np.pi * p), np.cos(2.0 * np.pi * p)], axis=-1)


def _reference(s: ObsSources, name: str) -> ReferenceWindow:
    if s.reference is None:
        raise ValueError(f"observation term {name} needs a reference motion and none is loaded")
    return s.reference


def ref_joint_pos(s: ObsSources) -> np.ndarray:
    """(..., 3·29) reference joint positions relative to the default pose at t, t+0.1, t+0.2 s."""
    ref = _reference(s, "ref_joint_pos")
    rel = ref.joint_pos - s.default_joint_pos
    return rel.reshape(*rel.shape[:-2], -1)


def ref_root(s: ObsSources) -> np.ndarray:
    """(..., 3·10) reference root height, tilt and root-frame velocities at the offsets."""
    ref = _reference(s, "ref_root").root
    return ref.reshape(*ref.shape[:-2], -1)


def ref_hand_state(s: ObsSources) -> np.ndarray:
    """(..., 3·2) reference hand commands at the offsets."""
    ref = _reference(s, "ref_hand_state").hand_state
    return ref.reshape(*ref.shape[:-2], -1)


TERMS: dict[str, Callable[[ObsSources], np.ndarray]] = {
    "base_ang_vel": base_ang_vel,
    "projected_gravity": projected_gravity,
    "base_quat": base_quat,
    "joint_pos_rel": joint_pos_rel,
    "joint_vel_rel": joint_vel_rel,
    "last_action": last_action,
    "hand_state": hand_state,
    "object_pose_b": object_pose_b,
    "clock": clock,
    "ref_joint_pos": ref_joint_pos,
    "ref_root": ref_root,
    "ref_hand_state": ref_hand_state,
}
"""Observation term functions by name; keys equal ``protos.policy.OBSERVATION_TERMS``."""


def check_layout(terms: Sequence[ObsTerm]) -> None:
    """Refuse a layout naming a term :data:`TERMS` does not have.

    Raises:
        InvalidInput: ``metadata.observation.<k>.name`` of the first unknown term.
    """
    for k, term in enumerate(terms):
        if term.name not in TERMS or term.name not in OBSERVATION_TERMS:
            raise InvalidInput(f"metadata.observation.{k}.name", f"unknown term {term.name!r}")


def build_observation(terms: Sequence[ObsTerm], sources: ObsSources) -> np.ndarray:
    """Concatenate ``clip(scale · term)`` of every term in order: (..., obs_dim) float32.

    Raises:
        InvalidInput: An unknown term.
        ValueError: A term produced the wrong number of values.
    """
    check_layout(terms)
    parts = []
    for term in terms:
        value = TERMS[term.name](sources) * term.scale
        if term.clip is not None:
            value = np.clip(value, -term.clip, term.clip)
        if value.shape[-1] != term.size:
            raise ValueError(f"observation term {term.name} gave {value.shape[-1]} values, not {term.size}")
        parts.append(value)
    return np.concatenate(parts, axis=-1).astype(np.float32)
