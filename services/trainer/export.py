"""Export a trained actor: TorchScript + ONNX (rsl-rl's exporters) and metadata sidecars.

The artifact directory follows ``protos.policy``: ``policy.pt`` / ``policy.onnx`` with their
``.json`` :class:`~protos.policy.PolicyMetadata` (the gateway's contract: joint order, default pose,
kp/kd, action scale, observation layout, control rate, task). An autonomous policy (the default)
also declares its task interface, :class:`~protos.task_command.TaskCommandSpec`: the clock's
length and the range of task targets it was trained on, against which the gateway validates a
task command; it needs no reference at run time. A ``tracking``-mode policy (reference-conditioned,
not the paper's) carries ``reference.npz``, the RobotTrajectory the gateway plays in time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from protos.embodiment import g1
from protos.policy import REFERENCE_FILE, PolicyFormat, PolicyMetadata, default_metadata
from protos.reference_motion import ReferenceMotion
from protos.task_command import TaskCommandSpec
from protos.trajectory import RobotTrajectory
from services.common.policy_export import export_rsl_rl_actor
from services.trainer.env import EnvConfig, policy_observation_terms
from services.trainer.references import ReferenceBank
from services.trainer.tasks.base import TaskConfig

__all__ = ["export_policy", "policy_metadata", "reference_trajectory", "task_command_spec"]


def task_command_spec(task: TaskConfig, bank: ReferenceBank, hz: float) -> TaskCommandSpec:
    """The task interface of a policy trained on ``bank``: clock length, t_g, the target range.

    The range is the bounding box of the clips' own targets widened by the per-episode target
    randomisation (``task.domain.object_pos_m``): what the policy saw in training, and no more.
    """
    durations = (bank.clip_len - 1) / hz
    goals, targets = [], []
    name = task.command_object
    for c in range(bank.num_clips):
        s, n = int(bank.clip_start[c]), int(bank.clip_len[c])
        ep = task.episode(bank.tasks[c], bank.hand_pos[s : s + n], bank.key_pos[s : s + n], None)
        goals.append(ep.goal_frame / hz)
        pose = ep.object_poses.get(name, ep.target_pos) if name is not None else ep.target_pos
        targets.append(np.asarray(pose, dtype=np.float64)[:3])
    spec: dict[str, Any] = {
        "episode_s": float(np.median(durations)),
        "hold_s": float(task.hold_s),
        "goal_time_s": float(np.median(goals)) if task.name != "none" else None,
    }
    if name is not None:
        pts = np.asarray(targets)
        r = float(task.domain.object_pos_m)
        spec |= {
            "target_object": name,
            "target_lower": (pts.min(axis=0) - r).tolist(),
            "target_upper": (pts.max(axis=0) + r).tolist(),
            "default_target": pts.mean(axis=0).tolist(),
        }
    return TaskCommandSpec.model_validate(spec)


def policy_metadata(
    task: TaskConfig,
    env_cfg: EnvConfig,
    bank: ReferenceBank | None = None,
    meta: dict[str, Any] | None = None,
) -> PolicyMetadata:
    """The metadata of a policy trained with ``env_cfg`` on ``task`` (format set per file).

    Args:
        task: The task config (its observation layout and task interface).
        env_cfg: The env settings (mode, action scale, rate).
        bank: The references it was trained on (an autonomous policy's task interface comes from
            them); required in ``autonomous`` mode.
        meta: Provenance for the metadata's ``meta``.

    Raises:
        ValueError: ``autonomous`` mode without ``bank``.
    """
    base = default_metadata(g1(), task=task.name)
    command = None
    if env_cfg.mode == "autonomous":
        if bank is None:
            raise ValueError("an autonomous policy's metadata needs the reference bank (task interface)")
        command = task_command_spec(task, bank, env_cfg.control_hz)
    return base.model_copy(
        update={
            "action_scale": env_cfg.action_scales().tolist(),
            "observation": policy_observation_terms(task, env_cfg.mode),
            "control_hz": env_cfg.control_hz,
            "action_offset": env_cfg.action_offset,
            "task_command": command,
            "meta": dict(meta or {}) | {"mode": env_cfg.mode},
        }
    )


def reference_trajectory(motion: ReferenceMotion, text: str = "") -> RobotTrajectory:
    """A reference motion written back as a RobotTrajectory at its control rate."""
    return RobotTrajectory(
        fps=motion.hz,
        root_pos=motion.root_pos,
        root_quat=motion.root_quat,
        joint_pos=motion.joint_pos,
        hand_state=motion.hand_state,
        object_pose=motion.object_pose,
        text=text,
        source="dreamctl trainer reference",
    )


def export_policy(
    actor: torch.nn.Module,
    task: TaskConfig,
    env_cfg: EnvConfig,
    bank: ReferenceBank,
    out_dir: Path,
    meta: dict[str, Any] | None = None,
    formats: tuple[PolicyFormat, ...] = ("torchscript", "onnx"),
    reference: ReferenceMotion | None = None,
) -> dict[PolicyFormat, Path]:
    """Write the policy artifact into ``out_dir``; returns the metadata path per format.

    Args:
        actor: The rsl-rl actor (``runner.alg.get_policy()``).
        task: Task config.
        env_cfg: The env settings it was trained with (mode, action scale, rate).
        bank: The references it was trained on.
        out_dir: Artifact directory.
        meta: Provenance for the metadata's ``meta``.
        formats: Formats to export.
        reference: ``tracking`` mode only: the reference the gateway plays (``reference.npz``);
            default clip 0 of ``bank``.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    if env_cfg.mode == "tracking":
        reference_trajectory(reference or bank.motions[0]).save(out_dir / REFERENCE_FILE)
    actor = actor.to("cpu").eval()
    return export_rsl_rl_actor(actor, policy_metadata(task, env_cfg, bank, meta), out_dir, formats)
