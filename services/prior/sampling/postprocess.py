"""F_post: generated features → executable G1 motion (paper §III-B "Post-Processing").

The decoded 22 keypoints are tracked by the shared optimiser (``services.common.kinematics.solver``
— the same one retargeting uses) with the 22 feature keypoint frames as targets, scale fixed at 1,
the waist locked (27-DoF) by default. Output: a RobotTrajectory at 20 fps in the clip's start frame.

Two things make the output honour what was asked rather than what was decoded (issue 15):

* **Constraints on the robot.** The request's constraints (``hint``/``hint_mask``: keypoint, frame,
  start-frame xyz) replace the decoded targets of their entries and weigh
  ``PostConfig.constraint_weight`` times a decoded keypoint, so the robot's own FK is pulled onto
  them; every other entry keeps tracking the decoded keypoints (the prior's motion).
* **Feet from the predicted contacts.** The four contact dims of the features say which foot is
  grounded on which frame (``foot_contacts``; a frame they leave empty takes its lower foot when
  that foot stands still, or always for a clip in ``stance`` — what a free request judged by the
  ``grounded`` filter gets). Before the solve the decoded keypoints are shifted vertically
  (:func:`ground_keypoints`) so that a grounded foot's ankle sits at its flat-sole height and no
  foot goes below it — a clip the model generated hovering comes down to the floor; the solver then
  holds grounded soles on the floor (``contact_height``), still (``foot_slip``) and never below it
  (``floor``). A clip with no predicted contact at all is lowered until its lowest foot touches the
  floor once (a jump stays a jump, but nothing hovers for the whole clip).

Shapes are fixed per (batch, bucket), and per-frame keypoint weights are always (B, L, 22), so the
solver compiles once per bucket whatever the constraints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from protos import embodiment as emb
from protos.motion import (
    FEATURE_FPS,
    FEATURE_SLICES,
    FOOT_CONTACT_SPEED_MPS,
    MAX_FRAMES,
    heading_angle_np,
)
from protos.rotations import mat_to_quat_np
from protos.trajectory import RobotTrajectory
from services.common.kinematics import solver
from services.common.kinematics.keypoints import frame_poses

__all__ = [
    "FLAT_ANKLE_HEIGHT_M",
    "PostConfig",
    "features_to_trajectories",
    "foot_contacts",
    "ground_keypoints",
]

_FRAMES = tuple(f for _, f in emb.FEATURE_KEYPOINTS)
_PAIRS = tuple((p, k) for k, p in enumerate(emb.SMPL_PARENTS) if p >= 0)
_FEET = (emb.FEATURE_KEYPOINT_NAMES.index("left_foot"), emb.FEATURE_KEYPOINT_NAMES.index("right_foot"))
FLAT_ANKLE_HEIGHT_M = -emb.FOOT_SOLE_POINTS["heel"][2]
"""Height of the ``*_ankle_roll_link`` frame (the ``left_foot``/``right_foot`` keypoints) when its
sole is flat on the floor: 0.037 m, the depth of ``embodiment.FOOT_SOLE_POINTS`` below it."""


@dataclass(frozen=True)
class PostConfig:
    """F_post settings."""

    buckets: tuple[int, ...] = (64, 128, MAX_FRAMES)
    """Padded lengths (one compilation each)."""
    batch_size: int = 4
    """Clips solved together."""
    weights: solver.TrackingWeights = field(
        default_factory=lambda: solver.TrackingWeights(
            relative=0.5,
            direction=0.1,
            posture=0.01,
            scale=0.0,
            floor=10.0,
            foot_slip=10.0,
            contact_height=10.0,
            foot_roll=3.0,
        )
    )
    """Costs: keypoint tracking dominates (the targets are robot keypoints already); a grounded
    foot (predicted contact) rests on the floor and stays put, and no sole point goes below it.
    Measured on a real G1 lifting clip (60 frames): foot_slip 3 leaves the grounded feet sliding
    at 0.18 m/s on average, 10 at 0.05 m/s; on 4 demo-prior punches, contact_height 3 leaves the
    lowest sole within 2 cm of the floor on 83-98.5 % of frames, 10 on 99.5-100 %; the former
    floor and foot_slip of 1.0 let clips hover (issue 15). A grounded sole is held level
    (``foot_roll``): without it the demo prior's references stood on the edges of their feet
    (grounded-foot roll median 20°, ``scripts/foot_roll.py``)."""
    constraint_weight: float = 30.0
    """Per-keypoint weight of a constrained (frame, keypoint) entry; a decoded one weighs 1 (its
    square, 900, is what one constraint entry counts against one decoded keypoint in the loss).
    Measured on a real G1 clip lifted 0.3 m with a wrist target 0.3 m off the decoded wrist: 10
    leaves 7.6 mm on the robot, 30 leaves 2.6 mm, the feet on the floor either way."""
    ground: bool = True
    """Shift the decoded keypoints onto the floor by the predicted contacts (``ground_keypoints``)."""
    fill_still_contacts: bool = True
    """Count a still lower foot as grounded where the features predict no contact
    (``foot_contacts``)."""
    ground_smooth_frames: int = 5
    """Width of the moving average over the per-frame grounding shift (0.25 s at 20 fps), so that
    contact flicker does not shake the root."""
    options: solver.SolverOptions = field(
        default_factory=lambda: solver.SolverOptions(
            iterations=200,
            optimise_scale=False,
            lr_q=0.05,
            lr_root_pos=0.02,
            limit_factor=emb.TARGET_SOFT_LIMIT_FACTOR,
        )
    )
    """Solver settings. The joint box is the gateway's soft limit: the demo prior's references held
    the ankle roll at its MJCF limit (±0.262 rad, beyond the gateway's ±0.236) on 44–75 % of their
    frames and Deep Squat's ankle pitch at −0.873 rad (gateway: −0.803) on a third, so a policy was
    rewarded for joint angles the robot is never sent."""


def foot_contacts(
    features: np.ndarray, keypoints: np.ndarray, fill_still: bool = True, stance: bool = False
) -> np.ndarray:
    """Grounded (left, right) feet per frame: the features' contact dims, filled in where they say none.

    A foot is grounded where either of its two contact dims (heel, toe) is above 0.5. A frame where
    neither foot is predicted grounded takes its lower foot as grounded: always with ``stance`` (a
    motion that keeps a foot on the floor, what the ``grounded`` filter asks of free requests), and
    with ``fill_still`` when that foot moves slower than ``FOOT_CONTACT_SPEED_MPS`` (the feature
    encoder's own contact rule, without its height test: the height is what grounding fixes).
    Measured on the demo prior (``right_wrist:100:0.5,-0.05,1.0``, 4 samples): it predicts contact
    on 0-39 % of frames and its decoded feet move at 1-1.8 m/s (median) where it predicts none, so
    the still rule alone left the robot on the floor on 55-74 % of frames.

    Args:
        features: (N, 263) raw features.
        keypoints: (N, 22, 3) decoded keypoints, m.
        fill_still: Fill frames without a predicted contact with a still lower foot.
        stance: Fill every frame without a predicted contact with its lower foot.

    Returns:
        (N, 2) float 0/1.
    """
    c = features[..., FEATURE_SLICES["contact"]] > 0.5
    out = np.stack([c[..., 0] | c[..., 1], c[..., 2] | c[..., 3]], -1)
    if (fill_still or stance) and len(keypoints) > 1:
        feet = keypoints[:, list(_FEET)]  # (N, 2, 3)
        step = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * FEATURE_FPS  # (N - 1, 2)
        speed = np.concatenate([step[:1], np.maximum(step[1:], step[:-1]), step[-1:]])
        lower = np.argmin(feet[..., 2], axis=1)
        idx = np.arange(len(feet))
        fill = ~out.any(axis=1) & ((speed[idx, lower] < FOOT_CONTACT_SPEED_MPS) | stance)
        out[idx[fill], lower[fill]] = True
    return out.astype(np.float32)


def ground_keypoints(keypoints: np.ndarray, contact: np.ndarray, smooth_frames: int = 5) -> np.ndarray:
    """Shift a decoded clip vertically so that its grounded feet stand on the floor.

    Per frame, the shift is the height of the lowest grounded foot keypoint above
    ``FLAT_ANKLE_HEIGHT_M``; frames without a grounded foot interpolate it linearly between their
    neighbours (held at the ends); a clip with no grounded frame at all takes one shift, its lowest
    foot over the clip. The shift is smoothed over ``smooth_frames``, then raised where a foot would
    end below its flat height (no frame below the floor).

    Args:
        keypoints: (N, 22, 3) decoded keypoints, start frame, m.
        contact: (N, 2) grounded (left, right) feet, 0/1.
        smooth_frames: Moving-average width, frames (1: none).

    Returns:
        (N, 22, 3) shifted keypoints.
    """
    feet = keypoints[:, list(_FEET), 2] - FLAT_ANKLE_HEIGHT_M  # (N, 2)
    lowest = feet.min(axis=1)
    grounded = contact > 0.5
    on = grounded.any(axis=1)
    shift = np.where(grounded, feet, np.inf).min(axis=1)
    n = len(keypoints)
    if on.any():
        idx = np.arange(n)
        shift = np.interp(idx, idx[on], shift[on])
    else:
        shift = np.full(n, lowest.min())
    w = max(1, min(int(smooth_frames), n))
    if w > 1:
        padded = np.concatenate([np.full(w // 2, shift[0]), shift, np.full(w - 1 - w // 2, shift[-1])])
        shift = np.convolve(padded, np.ones(w) / w, mode="valid")
    shift = np.minimum(shift, lowest)
    out = keypoints.copy()
    out[..., 2] -= shift[:, None]
    return out


def features_to_trajectories(
    features: np.ndarray,
    keypoints: np.ndarray,
    texts: Sequence[str],
    config: PostConfig | None = None,
    hand_state: np.ndarray | None = None,
    hint: np.ndarray | None = None,
    hint_mask: np.ndarray | None = None,
    stance: Sequence[bool] | None = None,
) -> tuple[list[RobotTrajectory], np.ndarray]:
    """Solve joint angles and root poses for generated clips (module doc).

    Args:
        features: (B, N, 263) raw features (for the contact dims).
        keypoints: (B, N, 22, 3) decoded keypoints in the start frame, m.
        texts: (B,) prompts, stored in the trajectories.
        config: Settings.
        hand_state: optional (B, N, 2) hand open/close schedules.
        hint: optional (B, N, 22, 3) constraint targets in the start frame, m (the sampling hint).
        hint_mask: optional (B, N, 22) bool, which entries of ``hint`` are constraints.
        stance: optional (B,) whether clip b keeps a foot on the floor on every frame
            (``foot_contacts``); False for all by default.

    Returns:
        ``(trajectories, errors)``: one RobotTrajectory per clip (20 fps, start frame) and the
        (B, N, 22) distance between the robot's keypoints and the decoded ones, m.
    """
    cfg = config or PostConfig()
    B, N = keypoints.shape[:2]
    if (hint is None) != (hint_mask is None):
        raise ValueError("give both hint and hint_mask, or neither")
    if hint is not None and hint_mask is not None:
        hint, hint_mask = np.asarray(hint, np.float64), np.asarray(hint_mask, bool)
        if hint.shape != (B, N, 22, 3) or hint_mask.shape != (B, N, 22):
            raise ValueError(
                f"hint (B, N, 22, 3) and hint_mask (B, N, 22) expected for {keypoints.shape[:2]}, got "
                f"{hint.shape} and {hint_mask.shape}"
            )
    L = min(b for b in cfg.buckets if b >= N)
    g = emb.g1()
    qn = g.lock_waist(g.default_pos) if cfg.options.lock_waist else g.default_pos
    trajs: list[RobotTrajectory] = []
    errors = np.zeros((B, N, len(_FRAMES)))
    for start in range(0, B, cfg.batch_size):
        rows = list(range(start, min(B, start + cfg.batch_size)))
        S = cfg.batch_size
        target = np.zeros((S, L, 22, 3), np.float32)
        weight = np.ones((S, L, 22), np.float32)
        mask = np.zeros((S, L), np.float32)
        contact = np.zeros((S, L, 2), np.float32)
        for i in range(S):
            r = rows[i] if i < len(rows) else rows[0]
            c = foot_contacts(
                features[r], keypoints[r], cfg.fill_still_contacts, bool(stance[r]) if stance else False
            )
            kp = ground_keypoints(keypoints[r], c, cfg.ground_smooth_frames) if cfg.ground else keypoints[r]
            if hint is not None and hint_mask is not None:
                kp = np.where(hint_mask[r][..., None], hint[r], kp)
                weight[i, :N] = np.where(hint_mask[r], cfg.constraint_weight, 1.0)
            target[i, :N] = kp
            target[i, N:] = kp[-1]
            contact[i, :N] = c
            if i < len(rows):
                mask[i, :N] = 1.0
        yaw = heading_angle_np(target)
        problem, out = solver.solve_tracking(
            target,
            weight,
            mask,
            contact,
            yaw,
            target[:, :, 0],
            qn,
            FEATURE_FPS,
            _FRAMES,
            _PAIRS,
            cfg.weights,
            cfg.options,
        )
        rot = solver.root_rotation(problem, out)
        q = np.clip(np.asarray(out.q, np.float64), *g.soft_bounds(cfg.options.limit_factor))
        pos = np.asarray(out.root_pos, np.float64)
        for i, r in enumerate(rows):
            quat = mat_to_quat_np(rot[i, :N])
            traj = RobotTrajectory(
                fps=FEATURE_FPS,
                root_pos=pos[i, :N],
                root_quat=quat,
                joint_pos=q[i, :N],
                hand_state=None if hand_state is None else hand_state[r],
                text=texts[r],
                source="dreamctl.prior",
                meta={"frame": "start"},
            )
            got, _ = frame_poses(_FRAMES, traj.root_pos, traj.root_quat, traj.joint_pos)
            errors[r] = np.linalg.norm(got - keypoints[r], axis=-1)
            trajs.append(traj)
    return trajs, errors
