"""The per-step quantities every reward, termination and task term reads (torch, batch N)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["StepView"]


@dataclass(frozen=True)
class StepView:
    """The robot, its reference and the task after one policy step; tensors of batch N.

    Attributes:
        frame: (N,) frame of the reference reached (in-clip index at the control rate).
        root_pos: (N, 3) pelvis position, m.
        root_quat: (N, 4) pelvis orientation w x y z.
        root_lin_vel_w: (N, 3) pelvis velocity in the world, m/s.
        root_ang_vel_b: (N, 3) pelvis angular velocity in the pelvis frame, rad/s.
        q: (N, 29) joint positions, rad.
        dq: (N, 29) joint velocities, rad/s.
        torque: (N, 29) PD torques of the last physics step, N·m.
        key_pos: (N, K, 3) key-body positions (``scene.KEY_BODIES``), m.
        foot_vel: (N, 2, 3) foot linear velocities, m/s.
        foot_z: (N, 2) foot heights, m.
        action: (N, A) this step's raw action.
        prev_action: (N, A) the previous raw action.
        ref_root_pos: (N, 3) reference pelvis position.
        ref_root_quat: (N, 4) reference pelvis orientation.
        ref_root_lin_vel_w: (N, 3) reference pelvis velocity in the world.
        ref_root_ang_vel_b: (N, 3) reference pelvis angular velocity in its frame.
        ref_q: (N, 29) reference joint positions.
        ref_key_pos: (N, K, 3) reference key-body positions.
        pos_lower: (29,) soft lower joint limits.
        pos_upper: (29,) soft upper joint limits.
        effort_limit: (29,) torque limits.
        object_pos: (N, 3) task object position (zeros without an object), m.
        object_rest_pos: (N, 3) its position at the episode's start, m.
        slide_pos: (N,) travel of the articulated object's slide joint (zeros without one), m.
        target_pos: (N, 3) the task's interaction point in the world, m.
        goal_frame: (N,) the reference frame t_g of the interaction.
        phase: (N,) the episode clock's phase t/T in [0, 1] (``protos.observations.episode_phase``).
        terminated: (N,) bool, this step ends the episode early (False while terminations are
            being evaluated; the rewards see the outcome).
        hand_state: (N, 2) closure of the left and right hands in [0, 1] (None: not tracked).
        ref_hand_state: (N, 2) the reference's hand commands at this frame (None: not tracked).
        target_excess: (N, 29) the policy's joint targets minus those sent after the gateway's
            clamps, rad: what the clamps took away this step (None: not tracked).
    """

    frame: torch.Tensor
    root_pos: torch.Tensor
    root_quat: torch.Tensor
    root_lin_vel_w: torch.Tensor
    root_ang_vel_b: torch.Tensor
    q: torch.Tensor
    dq: torch.Tensor
    torque: torch.Tensor
    key_pos: torch.Tensor
    foot_vel: torch.Tensor
    foot_z: torch.Tensor
    action: torch.Tensor
    prev_action: torch.Tensor
    ref_root_pos: torch.Tensor
    ref_root_quat: torch.Tensor
    ref_root_lin_vel_w: torch.Tensor
    ref_root_ang_vel_b: torch.Tensor
    ref_q: torch.Tensor
    ref_key_pos: torch.Tensor
    pos_lower: torch.Tensor
    pos_upper: torch.Tensor
    effort_limit: torch.Tensor
    object_pos: torch.Tensor
    object_rest_pos: torch.Tensor
    slide_pos: torch.Tensor
    target_pos: torch.Tensor
    goal_frame: torch.Tensor
    phase: torch.Tensor
    terminated: torch.Tensor
    hand_state: torch.Tensor | None = None
    ref_hand_state: torch.Tensor | None = None
    target_excess: torch.Tensor | None = None
