"""Tracking rewards and regularisers: pure functions ``(StepView, **params) -> Tensor[N]``.

Tracking terms are BeyondMimic's kernels ``exp(−err² / σ²)`` with DESIGN.md's σ: 0.3 m for
positions, 0.4 rad for orientations (and joint angles), 1.0 m/s, 3.14 rad/s. Body positions are
compared in the robot's own anchor frame, yaw-aligned (:func:`anchor_aligned`): the reference's
key bodies are moved so that its pelvis sits at the robot's pelvis (xy, reference height) with the
robot's heading, so a robot that drifted or turned a little is not punished on every body for it.
Regularisers return a non-negative cost; their config weight is negative. Weights live only in the
task config (``tasks.base``); the env scales the weighted sum by the policy step.
"""

from __future__ import annotations

import torch

from services.trainer.mdp.view import StepView

__all__ = [
    "action_rate",
    "alive",
    "anchor_aligned",
    "body_pos",
    "foot_slip",
    "hand_state",
    "joint_deviation_l1",
    "joint_limits",
    "joint_pos",
    "quat_angle",
    "root_ang_vel",
    "root_lin_vel",
    "root_ori",
    "root_planar_velocity",
    "root_pos",
    "target_clamp",
    "terminated",
    "torques",
    "yaw_of",
]


def quat_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (N,) between (N, 4) unit quaternions, rad."""
    dot = torch.abs(torch.sum(a * b, dim=-1)).clamp(max=1.0)
    return 2.0 * torch.acos(dot)


def yaw_of(quat: torch.Tensor) -> torch.Tensor:
    """(N,) heading angle of (N, 4) w x y z quaternions, rad."""
    w, x, y, z = quat.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def anchor_aligned(v: StepView) -> torch.Tensor:
    """(N, K, 3) the reference's key bodies moved into the robot's yaw-aligned anchor frame.

    ``p̃_k = (x_root, y_root, ẑ_root) + R_z(ψ_root − ψ̂_root) · (p̂_k − p̂_root)`` (BeyondMimic's
    ``body_pos_relative_w``, anchored at the pelvis).
    """
    d = yaw_of(v.root_quat) - yaw_of(v.ref_root_quat)
    c, s = torch.cos(d)[:, None], torch.sin(d)[:, None]
    rel = v.ref_key_pos - v.ref_root_pos[:, None]
    x = c * rel[..., 0] - s * rel[..., 1]
    y = s * rel[..., 0] + c * rel[..., 1]
    anchor = torch.stack([v.root_pos[:, 0], v.root_pos[:, 1], v.ref_root_pos[:, 2]], -1)
    return anchor[:, None] + torch.stack([x, y, rel[..., 2]], -1)


def root_pos(v: StepView, sigma: float = 0.3) -> torch.Tensor:
    """exp(−|p_root − p_ref|² / σ²) (world: the skill's global placement)."""
    return torch.exp(-torch.sum((v.root_pos - v.ref_root_pos) ** 2, -1) / sigma**2)


def root_ori(v: StepView, sigma: float = 0.4) -> torch.Tensor:
    """exp(−angle(q_root, q_ref)² / σ²)."""
    return torch.exp(-(quat_angle(v.root_quat, v.ref_root_quat) ** 2) / sigma**2)


def body_pos(v: StepView, sigma: float = 0.3) -> torch.Tensor:
    """exp(−mean_k |p_k − p̃_k|² / σ²), p̃ the yaw-aligned anchor-relative reference.

    p̃ is :func:`anchor_aligned`.
    """
    return torch.exp(-torch.mean(torch.sum((v.key_pos - anchor_aligned(v)) ** 2, -1), -1) / sigma**2)


def joint_pos(v: StepView, sigma: float = 0.4) -> torch.Tensor:
    """exp(−mean_j (q_j − q̂_j)² / σ²)."""
    return torch.exp(-torch.mean((v.q - v.ref_q) ** 2, -1) / sigma**2)


def joint_deviation_l1(v: StepView) -> torch.Tensor:
    """mean_j |q_j − q̂_j|, rad (cost; the DreamControl code's L1 joint deviation penalty)."""
    return torch.mean(torch.abs(v.q - v.ref_q), -1)


def root_lin_vel(v: StepView, sigma: float = 1.0) -> torch.Tensor:
    """exp(−|v_root − v_ref|² / σ²), world frame."""
    return torch.exp(-torch.sum((v.root_lin_vel_w - v.ref_root_lin_vel_w) ** 2, -1) / sigma**2)


def root_ang_vel(v: StepView, sigma: float = 3.14) -> torch.Tensor:
    """exp(−|ω_root − ω_ref|² / σ²), root frames."""
    return torch.exp(-torch.sum((v.root_ang_vel_b - v.ref_root_ang_vel_b) ** 2, -1) / sigma**2)


def alive(v: StepView) -> torch.Tensor:
    """1 on every step that did not end in a termination."""
    return (~v.terminated).to(v.root_pos.dtype)


def terminated(v: StepView) -> torch.Tensor:
    """1 on the step that ends the episode early (weight negative: the termination penalty)."""
    return v.terminated.to(v.root_pos.dtype)


def action_rate(v: StepView) -> torch.Tensor:
    """|a_t − a_{t−1}|² (cost)."""
    return torch.sum((v.action - v.prev_action) ** 2, -1)


def joint_limits(v: StepView) -> torch.Tensor:
    """Σ_j distance beyond the soft joint limits, rad (cost)."""
    below = (v.pos_lower - v.q).clamp(min=0.0)
    above = (v.q - v.pos_upper).clamp(min=0.0)
    return torch.sum(below + above, -1)


def target_clamp(v: StepView) -> torch.Tensor:
    """Σ_j |target asked − target sent|, rad: how far the gateway's clamps cut this step's targets (cost).

    Isaac Lab's ``applied_torque_limits`` idea on the targets: a target beyond a clamp changes
    nothing on the robot, so without a cost the policy drifts there at no loss and then cannot
    correct quickly (run E's policy held its left ankle-roll target beyond the soft limit on 92 % of
    its evaluation steps). 0 where the env does not track it.
    """
    if v.target_excess is None:
        return torch.zeros(v.q.shape[0], dtype=v.q.dtype)
    return torch.sum(torch.abs(v.target_excess), -1)


def torques(v: StepView) -> torch.Tensor:
    """Σ_j (τ_j / τ_max,j)² (cost; normalised so that every joint counts alike)."""
    return torch.sum((v.torque / v.effort_limit) ** 2, -1)


def foot_slip(v: StepView, contact_height: float = 0.05) -> torch.Tensor:
    """Σ_feet |v_xy|² of feet below ``contact_height`` (in contact), (m/s)² (cost)."""
    contact = (v.foot_z < contact_height).to(v.foot_vel.dtype)
    return torch.sum(torch.sum(v.foot_vel[..., :2] ** 2, -1) * contact, -1)


def root_planar_velocity(v: StepView) -> torch.Tensor:
    """|v_xy|² + ω_z² of the root (cost; Deep Squat and Bimanual Pick, paper appendix)."""
    return torch.sum(v.root_lin_vel_w[:, :2] ** 2, -1) + v.root_ang_vel_b[:, 2] ** 2


def hand_state(v: StepView) -> torch.Tensor:
    """1 − mean_h |c_h − ĉ_h|: the hands' closure follows the reference's hand commands.

    The reference closes the grasping hand at contact (the prior's hand schedule); without this
    term a policy must find by chance that a closed hand near the object holds it. 0 when the
    view carries no hand state.
    """
    if v.hand_state is None or v.ref_hand_state is None:
        return torch.zeros(v.frame.shape[0], dtype=v.root_pos.dtype)
    return 1.0 - torch.mean(torch.abs(v.hand_state - v.ref_hand_state), -1)
