"""Human joints → G1 on the shared optimiser: the defaults and the solve that every retargeting uses.

The retarget service (``services.retarget.retargeter``: windows, buckets, stitching, metrics) and
the prior's prompt-calibration baseline (``services.prior.evaluation.calibration``: generated human clips)
both track the 13 retargeting correspondences (``protos.embodiment.RETARGET_CORRESPONDENCES``) with
the cost weights and solver settings defined here, once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protos import embodiment as emb
from protos.human import REQUIRED_HUMAN_JOINTS
from services.common.kinematics import solver

__all__ = [
    "CHAIN_PAIRS",
    "CONTACT_HEIGHT_M",
    "CONTACT_SPEED_MPS",
    "RETARGET_FRAMES",
    "RETARGET_PAIRS",
    "RetargetSolution",
    "default_solver_options",
    "default_weights",
    "foot_contacts",
    "solve_retarget",
]

CHAIN_PAIRS: tuple[tuple[str, str], ...] = (
    ("pelvis", "left_hip"),
    ("pelvis", "right_hip"),
    ("left_hip", "left_knee"),
    ("right_hip", "right_knee"),
    ("left_knee", "left_ankle"),
    ("right_knee", "right_ankle"),
    ("pelvis", "left_shoulder"),
    ("pelvis", "right_shoulder"),
    ("left_shoulder", "left_elbow"),
    ("right_shoulder", "right_elbow"),
    ("left_elbow", "left_wrist"),
    ("right_elbow", "right_wrist"),
    ("left_hip", "right_hip"),
    ("left_shoulder", "right_shoulder"),
)
"""Kinematic-chain neighbours among the 13 retargeting joints, for the relative costs."""

RETARGET_FRAMES: tuple[str, ...] = tuple(f for _, f in emb.RETARGET_CORRESPONDENCES)
"""(13,) G1 frames tracking ``protos.human.REQUIRED_HUMAN_JOINTS``, in that order."""
RETARGET_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (REQUIRED_HUMAN_JOINTS.index(a), REQUIRED_HUMAN_JOINTS.index(b)) for a, b in CHAIN_PAIRS
)
"""``CHAIN_PAIRS`` as index pairs into the 13 joints."""

CONTACT_HEIGHT_M = 0.06
"""A source foot (toe, else ankle − its lowest height in the clip) is in contact below this height..."""
CONTACT_SPEED_MPS = 0.4
"""... and slower than this horizontal speed."""


def default_weights() -> solver.TrackingWeights:
    """Retargeting cost weights.

    Absolute keypoints dominate (the relative and direction terms only shape what positions leave
    open); soles near the floor must not slide (``ground_slip``) nor sink (``floor``: ≤ 2 mm on the
    demo clips); the scale stays within ~0.2 % of robot height / subject height unless the whole
    clip asks otherwise (the loss is a per-frame mean, so the one scale term needs a large weight).
    Measured on the five climbing demo clips, ``docs/benchmarks.md``.
    """
    return solver.TrackingWeights(
        absolute=3.0, relative=0.3, direction=0.05, ground_slip=20.0, floor=20.0, scale=100.0
    )


def default_solver_options() -> solver.SolverOptions:
    """Retargeting solver settings.

    4 per-frame Gauss-Newton steps (8 change the final keypoint error by < 0.6 mm on the demo
    clips, and cost ~25 % more time), then 40 small projected-Adam steps that finish the fit and add
    the terms coupling frames (foot slip, smoothness, speed limits); keypoint distances above 1 cm
    count linearly (pseudo-Huber), so a structurally unreachable keypoint (the pelvis site, ~8 cm
    from the mocap hip joint) does not drag the hands and feet off their targets.
    """
    return solver.SolverOptions(
        iterations=40, lr_q=0.01, lr_root_pos=0.0025, lr_root_rot=0.0025, warmup_steps=4, robust_delta_m=0.01
    )


def foot_contacts(
    feet: np.ndarray, fps: float, height_m: float = CONTACT_HEIGHT_M, speed_mps: float = CONTACT_SPEED_MPS
) -> np.ndarray:
    """(T, 2) left/right contacts of (T, 2, 3) source foot points (toe, else ankle): low and slow.

    Heights are relative to each point's lowest height in the clip, so an ankle joint that never goes
    below ~8 cm still reads as "on the floor" when the foot is flat.
    """
    p = np.asarray(feet, dtype=np.float64)
    h = p[..., 2] - p[..., 2].min(axis=0)
    v = np.linalg.norm(np.diff(p[..., :2], axis=0), axis=-1) * fps
    v = np.concatenate([v, v[-1:]])
    return ((h < height_m) & (v < speed_mps)).astype(np.float32)


@dataclass(frozen=True)
class RetargetSolution:
    """A solved batch: q (B, L, 29) rad, root_pos (B, L, 3) m, root_rot (B, L, 3, 3), scale (B,)."""

    q: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray
    scale: np.ndarray


def solve_retarget(
    target: np.ndarray,
    mask: np.ndarray,
    contact: np.ndarray,
    log_scale0: np.ndarray,
    scale_index: np.ndarray,
    q_nominal: np.ndarray,
    fps: float,
    weights: solver.TrackingWeights | None = None,
    options: solver.SolverOptions | None = None,
) -> RetargetSolution:
    """Solve B padded windows of the 13 retargeting joints (unscaled human positions, world frame).

    Warm start: root at the scaled pelvis, heading from hips and shoulders, joints at ``q_nominal``.

    Args:
        target: (B, L, 13, 3) human joints (``REQUIRED_HUMAN_JOINTS``), m; padding repeats a frame.
        mask: (B, L) 1 for real frames.
        contact: (B, L, 2) source foot contacts.
        log_scale0: (S,) initial log scales (human → robot length).
        scale_index: (B,) which scale each row uses.
        q_nominal: (29,) nominal pose.
        fps: Frame rate, Hz.
        weights: Cost weights (``default_weights()``).
        options: Solver settings (``default_solver_options()``).

    Returns:
        The solution; ``scale`` per row.
    """
    target = np.asarray(target, np.float32)
    B = target.shape[0]
    left = (target[:, :, 1] - target[:, :, 2]) + (target[:, :, 7] - target[:, :, 8])
    yaw = np.arctan2(-left[..., 0], left[..., 1])
    log_s0 = np.asarray(log_scale0, np.float32)
    index = np.asarray(scale_index, np.int32)
    s0 = np.exp(log_s0[index])[:, None, None]
    problem, out = solver.solve_tracking(
        target,
        np.ones((B, target.shape[2]), np.float32),
        mask,
        contact,
        yaw,
        target[:, :, 0] * s0,
        q_nominal,
        fps,
        RETARGET_FRAMES,
        RETARGET_PAIRS,
        weights or default_weights(),
        options or default_solver_options(),
        log_scale0=log_s0,
        scale_index=index,
    )
    rot = solver.root_rotation(problem, out)
    scale = np.exp(np.asarray(out.log_scale))[index]
    return RetargetSolution(np.asarray(out.q, np.float64), np.asarray(out.root_pos, np.float64), rot, scale)
