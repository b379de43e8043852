"""The 263-dim HumanML3D-layout motion features for the 22 G1 keypoints: layout, encode, decode.

Layout (``FEATURE_SLICES``; one frame, k = 22 keypoints, docs/representation.md):

====== ======== ===========================================================================
dims   name     content
====== ======== ===========================================================================
0      root_rot root yaw change per frame, HumanML3D's convention: −Δψ/2 rad per frame
1:3    root_vel root x, z displacement per frame in the heading frame of the next frame, m
3      root_y   pelvis height above the floor, m
4:67   ric      keypoints 1–21 relative to the root's ground projection, heading-aligned, m
67:193 rot6d    21 × continuous-6D local rotations (first two matrix columns)
193:259 vel     22 keypoint displacements to the next frame, heading-aligned, m per frame
259:263 contact foot contacts: left heel, left toe, right heel, right toe (0 or 1)
====== ======== ===========================================================================

Frames: inputs are in a z-up world whose floor is z = 0 (MuJoCo's). ``encode_features``
canonicalises them to the clip's *start frame* (pelvis above the origin at t = 0, facing +x) and
then works in the HumanML3D *feature frame* (y up, facing +z) via ``embodiment.R_FEATURE_WORLD``.
Decoders return keypoints in the start frame (z up) unless asked for the feature frame.

A clip of T frames gives T − 1 feature rows (row t needs frame t + 1), as in HumanML3D.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from protos import embodiment as emb

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "FEATURE_DIM",
    "FEATURE_FPS",
    "FEATURE_SLICES",
    "FOOT_CONTACT_HEIGHT_M",
    "FOOT_CONTACT_SPEED_MPS",
    "MAX_FRAMES",
    "CanonicalClip",
    "canonicalize",
    "decode_keypoints_np",
    "decode_keypoints_torch",
    "encode_features",
    "feature_statistics",
    "heading_angle_np",
]

FEATURE_DIM = 263
FEATURE_FPS = 20.0
"""Frame rate of the prior's features (HumanML3D)."""
MAX_FRAMES = 200
"""Longest clip the prior handles: 10 s at 20 fps (HumanML3D itself uses 196)."""
J = emb.NUM_FEATURE_KEYPOINTS
FEATURE_SLICES: dict[str, slice] = {
    "root_rot": slice(0, 1),
    "root_vel": slice(1, 3),
    "root_y": slice(3, 4),
    "ric": slice(4, 4 + (J - 1) * 3),
    "rot6d": slice(4 + (J - 1) * 3, 4 + (J - 1) * 9),
    "vel": slice(4 + (J - 1) * 9, 4 + (J - 1) * 9 + J * 3),
    "contact": slice(4 + (J - 1) * 9 + J * 3, FEATURE_DIM),
}
assert FEATURE_SLICES["contact"].stop - FEATURE_SLICES["contact"].start == 4

FOOT_CONTACT_HEIGHT_M = 0.04
"""A heel/toe point is in contact when it is below this height above the floor (G1 sole points of
``embodiment.FOOT_SOLE_POINTS`` sit at ~0 m when the foot is flat; 4 cm tolerates retargeting
noise)."""
FOOT_CONTACT_SPEED_MPS = 0.5
"""... and moves horizontally slower than this (m/s; the speed OmniControl's skating metric uses)."""

_L_HIP, _R_HIP = emb.FEATURE_KEYPOINT_NAMES.index("left_hip"), emb.FEATURE_KEYPOINT_NAMES.index("right_hip")
_L_SH = emb.FEATURE_KEYPOINT_NAMES.index("left_shoulder")
_R_SH = emb.FEATURE_KEYPOINT_NAMES.index("right_shoulder")
_FEET = (emb.FEATURE_KEYPOINT_NAMES.index("left_foot"), emb.FEATURE_KEYPOINT_NAMES.index("right_foot"))
_R_FW = emb.R_FEATURE_WORLD


def heading_angle_np(positions: np.ndarray) -> np.ndarray:
    """Heading ψ about +z of each frame, from hips and shoulders (HumanML3D's ``across`` rule).

    Args:
        positions: (..., 22, 3) keypoints in a z-up frame, m.

    Returns:
        (...,) ψ in rad; the forward direction is (cos ψ, sin ψ, 0).
    """
    left = (positions[..., _L_HIP, :] - positions[..., _R_HIP, :]) + (
        positions[..., _L_SH, :] - positions[..., _R_SH, :]
    )
    # forward = left × up (x = y × z in the start frame)
    fwd_x, fwd_y = left[..., 1], -left[..., 0]
    return np.arctan2(fwd_y, fwd_x)


@dataclass(frozen=True)
class CanonicalClip:
    """Keypoints moved to the clip's start frame.

    Attributes:
        positions: (T, 22, 3) start-frame positions, m.
        rotations: (T, 22, 3, 3) start-frame orientations of the keypoint frames.
        yaw0: heading of the input at t = 0, rad (the start frame is rotated by −yaw0 about z).
        origin: (3,) input-frame point moved to the start-frame origin (pelvis xy at t = 0, z = 0).
    """

    positions: np.ndarray
    rotations: np.ndarray
    yaw0: float
    origin: np.ndarray

    def to_start(self, points: np.ndarray) -> np.ndarray:
        """Map (..., 3) input-frame points into this clip's start frame."""
        c, s = np.cos(-self.yaw0), np.sin(-self.yaw0)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return (np.asarray(points) - self.origin) @ R.T


def canonicalize(positions: np.ndarray, rotations: np.ndarray) -> CanonicalClip:
    """Move a clip to its start frame: pelvis xy at the origin and facing +x at t = 0.

    Args:
        positions: (T, 22, 3) keypoints in a z-up world with the floor at z = 0, m.
        rotations: (T, 22, 3, 3) world orientations of the keypoint frames.
    """
    positions = np.asarray(positions, dtype=np.float64)
    rotations = np.asarray(rotations, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (J, 3):
        raise ValueError(f"positions: expected (T, {J}, 3), got {positions.shape}")
    if rotations.shape != (*positions.shape, 3):
        raise ValueError(f"rotations: expected {(*positions.shape, 3)}, got {rotations.shape}")
    yaw0 = float(heading_angle_np(positions[0]))
    origin = np.array([positions[0, 0, 0], positions[0, 0, 1], 0.0])
    c, s = np.cos(-yaw0), np.sin(-yaw0)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return CanonicalClip((positions - origin) @ R.T, R @ rotations, yaw0, origin)


def _rot_y_apply(theta: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Apply R_y(θ) (θ: (...,)) to vectors v (..., 3) or (..., K, 3) broadcasting over K."""
    c, s = np.cos(theta), np.sin(theta)
    while c.ndim < v.ndim - 1:
        c, s = c[..., None], s[..., None]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], -1)


def _foot_contacts(positions: np.ndarray, rotations: np.ndarray, fps: float) -> np.ndarray:
    """(T, 22, 3), (T, 22, 3, 3) start frame -> (T - 1, 4) contacts (left heel, toe, right heel, toe)."""
    offsets = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])
    cols = []
    for foot in _FEET:
        pts = positions[:, foot, None, :] + np.einsum("tij,pj->tpi", rotations[:, foot], offsets)  # (T, 2, 3)
        speed = np.linalg.norm(pts[1:, :, :2] - pts[:-1, :, :2], axis=-1) * fps
        low = pts[:-1, :, 2] < FOOT_CONTACT_HEIGHT_M
        cols.append((low & (speed < FOOT_CONTACT_SPEED_MPS)).astype(np.float64))
    return np.concatenate(cols, axis=1)


def encode_features(
    positions: np.ndarray,
    rotations: np.ndarray,
    rest_local_rotations: np.ndarray | None = None,
    fps: float = FEATURE_FPS,
) -> np.ndarray:
    """Encode a clip of the 22 keypoints into (T − 1, 263) features.

    Args:
        positions: (T, 22, 3) keypoint positions in a z-up world with the floor at z = 0, m,
            sampled at ``fps``; T ≥ 2. The clip is canonicalised to its start frame first.
        rotations: (T, 22, 3, 3) world orientations of the keypoint frames.
        rest_local_rotations: (22, 3, 3) parent-relative rotations at the rest pose (all joints
            zero), so that the rest pose encodes as identity (``embodiment.feature_rest_local_rotations``);
            None leaves the local rotations as they are.
        fps: Sampling rate of the input; the prior uses 20.

    Returns:
        (T − 1, 263) float32 features in the layout of ``FEATURE_SLICES``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[0] < 2:
        raise ValueError(f"positions: expected (T >= 2, {J}, 3), got {positions.shape}")
    clip = canonicalize(positions, rotations)
    P = clip.positions @ _R_FW.T  # feature frame, y up, facing +z
    T = P.shape[0]
    psi = heading_angle_np(clip.positions)  # heading about +z (start) == about +y (feature)
    psi = np.unwrap(psi)
    dpsi = np.diff(psi)
    root = P[:, 0]
    root_rot = -dpsi / 2.0  # HumanML3D: arcsin(y of quat(R_y(-Δψ))) = -Δψ/2
    root_vel = _rot_y_apply(-psi[1:], root[1:] - root[:-1])[:, [0, 2]]
    root_y = root[:-1, 1:2]
    rel = P.copy()
    rel[:, :, 0] -= root[:, None, 0]
    rel[:, :, 2] -= root[:, None, 2]
    ric = _rot_y_apply(-psi, rel)[:-1, 1:].reshape(T - 1, -1)
    R = clip.rotations
    parents = np.array(emb.SMPL_PARENTS[1:])
    local = np.swapaxes(R[:, parents], -1, -2) @ R[:, 1:]  # (T, 21, 3, 3)
    if rest_local_rotations is not None:
        local = local @ np.swapaxes(np.asarray(rest_local_rotations)[1:], -1, -2)
    rot6d = np.concatenate([local[..., :, 0], local[..., :, 1]], -1)[:-1].reshape(T - 1, -1)
    vel = _rot_y_apply(-psi[:-1], P[1:] - P[:-1]).reshape(T - 1, -1)
    contact = _foot_contacts(clip.positions, R, fps)
    feats = np.concatenate([root_rot[:, None], root_vel, root_y, ric, rot6d, vel, contact], axis=1)
    assert feats.shape == (T - 1, FEATURE_DIM)
    return feats.astype(np.float32)


def decode_keypoints_np(features: np.ndarray, frame: str = "start") -> np.ndarray:
    """Keypoint positions from features (NumPy): root from integrated yaw and velocity, then dims 4:67.

    Args:
        features: (..., N, 263) features.
        frame: ``"start"`` (z up, facing +x) or ``"feature"`` (HumanML3D: y up, facing +z).

    Returns:
        (..., N, 22, 3) positions, m.
    """
    x = np.asarray(features, dtype=np.float64)
    rot_vel = x[..., 0]
    ang = np.zeros_like(rot_vel)
    ang[..., 1:] = rot_vel[..., :-1]
    psi = -2.0 * np.cumsum(ang, axis=-1)  # heading of each frame
    step = np.zeros((*x.shape[:-1], 3))
    step[..., 1:, 0] = x[..., :-1, 1]
    step[..., 1:, 2] = x[..., :-1, 2]
    r_pos = np.cumsum(_rot_y_apply(psi, step), axis=-2)
    r_pos[..., 1] = x[..., 3]
    ric = x[..., FEATURE_SLICES["ric"]].reshape(*x.shape[:-1], J - 1, 3)
    joints = _rot_y_apply(psi, ric)
    joints[..., 0] += r_pos[..., None, 0]
    joints[..., 2] += r_pos[..., None, 2]
    out = np.concatenate([r_pos[..., None, :], joints], axis=-2)
    return out if frame == "feature" else out @ _R_FW


def decode_keypoints_torch(features: torch.Tensor, frame: str = "start") -> torch.Tensor:
    """Differentiable, batched twin of ``decode_keypoints_np``: (..., N, 263) -> (..., N, 22, 3)."""
    import torch  # a contract module loads no training stack at import time (issue 17)

    x = features
    rot_vel = x[..., 0]
    ang = torch.cat([torch.zeros_like(rot_vel[..., :1]), rot_vel[..., :-1]], dim=-1)
    psi = -2.0 * torch.cumsum(ang, dim=-1)
    c, s = torch.cos(psi), torch.sin(psi)
    zero = torch.zeros_like(x[..., :1, 1])
    sx = torch.cat([zero, x[..., :-1, 1]], dim=-1)
    sz = torch.cat([zero, x[..., :-1, 2]], dim=-1)
    r_x = torch.cumsum(c * sx + s * sz, dim=-1)
    r_z = torch.cumsum(-s * sx + c * sz, dim=-1)
    r_y = x[..., 3]
    ric = x[..., FEATURE_SLICES["ric"]].reshape(*x.shape[:-1], J - 1, 3)
    c1, s1 = c[..., None], s[..., None]
    jx = c1 * ric[..., 0] + s1 * ric[..., 2] + r_x[..., None]
    jz = -s1 * ric[..., 0] + c1 * ric[..., 2] + r_z[..., None]
    joints = torch.stack([jx, ric[..., 1], jz], dim=-1)
    root = torch.stack([r_x, r_y, r_z], dim=-1)[..., None, :]
    out = torch.cat([root, joints], dim=-2)
    if frame == "feature":
        return out
    return out @ torch.as_tensor(_R_FW, dtype=out.dtype, device=out.device)


def feature_statistics(features: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over a dataset, std averaged per group as HumanML3D does.

    Args:
        features: clips of (N_i, 263) features.

    Returns:
        ``(mean, std)``, each (263,) float32. Within each group of ``FEATURE_SLICES`` the std is
        replaced by its mean over the group's dims (HumanML3D's ``cal_mean_variance`` with all
        weights 1); a zero std becomes 1 so normalisation never divides by zero.
    """
    if not features:
        raise ValueError("features: need at least one clip")
    data = np.concatenate([np.asarray(f, dtype=np.float64) for f in features], axis=0)
    if data.ndim != 2 or data.shape[1] != FEATURE_DIM:
        raise ValueError(f"features: expected (N, {FEATURE_DIM}) clips, got {data.shape}")
    mean = data.mean(axis=0)
    std = data.std(axis=0)
    for sl in FEATURE_SLICES.values():
        std[sl] = std[sl].mean()
    std[std < 1e-8] = 1.0
    return mean.astype(np.float32), std.astype(np.float32)
