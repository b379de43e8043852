"""Privileged critic inputs: pure functions ``(StepView) -> Tensor[N, size]``.

The actor sees only what a real G1 measures (``protos.observations``); the critic may also see the
simulator's truth (asymmetric actor-critic, as BeyondMimic and mjlab): base velocity, the errors to
the reference the rewards are computed from, and the time left to the interaction.
"""

from __future__ import annotations

import torch

from services.trainer.mdp.rewards import anchor_aligned
from services.trainer.mdp.view import StepView

__all__ = [
    "base_lin_vel_b",
    "body_pos_error",
    "goal_time",
    "joint_pos_error",
    "root_pos_error",
    "target_error",
]


def _rot_t(quat: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """Rᵀ(q) · v for (N, 4) w x y z quaternions and (N, 3) vectors: world → body frame."""
    w, xyz = quat[:, :1], quat[:, 1:]
    t = 2.0 * torch.cross(xyz, vec, dim=-1)
    return vec - w * t + torch.cross(xyz, t, dim=-1)


def base_lin_vel_b(v: StepView) -> torch.Tensor:
    """(N, 3) pelvis linear velocity in the pelvis frame, m/s."""
    return _rot_t(v.root_quat, v.root_lin_vel_w)


def root_pos_error(v: StepView) -> torch.Tensor:
    """(N, 3) reference pelvis minus pelvis, in the pelvis frame, m."""
    return _rot_t(v.root_quat, v.ref_root_pos - v.root_pos)


def body_pos_error(v: StepView) -> torch.Tensor:
    """(N, 3K) yaw-aligned anchor-relative key-body errors (``rewards.anchor_aligned``), m."""
    return (anchor_aligned(v) - v.key_pos).reshape(v.key_pos.shape[0], -1)


def joint_pos_error(v: StepView) -> torch.Tensor:
    """(N, 29) reference minus measured joint positions, rad."""
    return v.ref_q - v.q


def goal_time(v: StepView, hz: float = 50.0) -> torch.Tensor:
    """(N, 1) time to the interaction t_g, s (negative after it)."""
    return ((v.goal_frame - v.frame).to(v.root_pos.dtype) / hz)[:, None]


def target_error(v: StepView) -> torch.Tensor:
    """(N, 3) the interaction point relative to the pelvis, in the pelvis frame, m."""
    return _rot_t(v.root_quat, v.target_pos - v.root_pos)
