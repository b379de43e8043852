"""Export a trained actor: TorchScript + ONNX (rsl-rl's exporters), metadata sidecars, reference.

The artifact directory follows ``protos.policy``: ``policy.pt`` / ``policy.onnx`` with their
``.json`` :class:`~protos.policy.PolicyMetadata` (the gateway's contract: joint order, default pose,
kp/kd, action scale, observation layout, control rate, task) and, because the observation holds
reference terms, ``reference.npz``: the RobotTrajectory the gateway plays in time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from protos.embodiment import g1
from protos.policy import REFERENCE_FILE, PolicyFormat, PolicyMetadata, default_metadata, export_rsl_rl_actor
from protos.reference_motion import ReferenceMotion
from protos.trajectory import RobotTrajectory
from services.trainer.env import EnvConfig, policy_observation_terms

__all__ = ["export_policy", "policy_metadata", "reference_trajectory"]


def policy_metadata(task: str, env_cfg: EnvConfig, meta: dict[str, Any] | None = None) -> PolicyMetadata:
    """The metadata of a policy trained with ``env_cfg`` on ``task`` (format set per file)."""
    base = default_metadata(g1(), task=task)
    return base.model_copy(
        update={
            "action_scale": env_cfg.action_scales().tolist(),
            "observation": policy_observation_terms(),
            "control_hz": env_cfg.control_hz,
            "action_offset": env_cfg.action_offset,
            "meta": dict(meta or {}),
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
    task: str,
    env_cfg: EnvConfig,
    reference: ReferenceMotion,
    out_dir: Path,
    meta: dict[str, Any] | None = None,
    formats: tuple[PolicyFormat, ...] = ("torchscript", "onnx"),
) -> dict[PolicyFormat, Path]:
    """Write the policy artifact into ``out_dir``; returns the metadata path per format.

    Args:
        actor: The rsl-rl actor (``runner.alg.get_policy()``).
        task: Task name.
        env_cfg: The env settings it was trained with (action scale, rate).
        reference: The reference the gateway plays (``reference.npz``).
        out_dir: Artifact directory.
        meta: Provenance for the metadata's ``meta``.
        formats: Formats to export.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    reference_trajectory(reference).save(out_dir / REFERENCE_FILE)
    actor = actor.to("cpu").eval()
    return export_rsl_rl_actor(actor, policy_metadata(task, env_cfg, meta), out_dir, formats)
