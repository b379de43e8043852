"""Punch and Step & Punch: the right wrist reaches a target at t_g (paper appendix).

Reward r1 and success (appendix "Task-specific Rewards"): ``‖p_target − p_wrist‖²₂ ≤ λ`` with
λ = 0.05 (a squared distance: the wrist within √0.05 ≈ 0.224 m), counted within ``window_s`` of
t_g; two dense kernels ``exp(−d²/σ²)`` (σ 0.5 m and 0.05 m) in the same window shape it towards the
target itself. The strict criterion reported beside it reads λ as a distance: d ≤ 0.05 m.
The target is a non-colliding marker (the prior's template: ``services/prior/tasks/punch.py``).
Without a task instance (a clip not generated for the task) the interaction point is the
reference's own: the right wrist where it reaches furthest ahead of the pelvis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from protos.tasks import SceneObject, TaskInstance
from services.trainer.mdp.terms import TerminationTerm
from services.trainer.mdp.view import StepView
from services.trainer.scene import KEY_BODIES
from services.trainer.tasks.base import (
    DomainRandomization,
    EpisodeTask,
    TaskConfig,
    feet_only_terminations,
    goal_frame_of,
)

__all__ = ["PunchTask", "StepPunchTask"]

_WRIST = KEY_BODIES.index("right_wrist_yaw_link")


@dataclass(frozen=True, kw_only=True)
class PunchTask(TaskConfig):
    """Punch config."""

    name: str = "punch"
    reach_sq_m2: float = 0.05
    """λ of the appendix: success when the squared wrist-to-target distance is ≤ λ, m²."""
    strict_reach_m: float = 0.05
    """The strict criterion reported beside it: the distance itself ≤ this, m."""
    shaping_sigma_m: float = 0.5
    """σ of the wide dense reach kernel, m. The wrist of a robot standing in its default pose is
    0.6–0.7 m from the target: at σ 0.2 m the kernel there is e⁻¹⁰ (no signal — a 30-minute run
    learnt to stand and never moved the arm, control error flat at 0.65 m); at 0.5 m it is 0.18
    and rises to 0.85 at 0.2 m."""
    precise_sigma_m: float = 0.05
    """σ of the narrow kernel that pulls the wrist onto the target, m."""
    task_weight: float = 5.0
    """Per second of the window: the reach must outweigh the tracking terms the wrist leaves."""
    target_size_m: float = 0.08
    """Edge of the marker (the prior's template)."""
    hz: float = 50.0
    domain: DomainRandomization = field(default_factory=lambda: DomainRandomization(object_pos_m=0.07))
    """Targets ±7 cm around each clip's own: the policy generalises between the batch's clips
    instead of memorising them, and a 16-clip demo batch (targets x 0.45–0.54, y −0.13–0.06,
    z 0.95–1.08 m) then covers the appendix's whole range (x 0.45–0.55, y −0.2–0.1, z 0.95–1.1)."""
    terminations: tuple[TerminationTerm, ...] = field(default_factory=feet_only_terminations)
    """Ankles only for the end-effector test: a sampled punch swings the arms faster than the
    G1's PD-driven arms follow, and a wrist-height termination ended 60 of 64 episodes of a partly
    trained policy in the second before t_g (where the task is scored)."""

    @property
    def command_object(self) -> str | None:
        """The target marker."""
        return "target"

    def objects(self) -> tuple[SceneObject, ...]:
        """The target marker (mocap, no collisions)."""
        s = self.target_size_m
        return (
            SceneObject(name="target", role="target", size=(s, s, s), pos=(0.5, 0.0, 1.0), collides=False),
        )

    def episode(
        self,
        instance: TaskInstance | None,
        hand_pos: np.ndarray,
        key_pos: np.ndarray,
        rng: np.random.Generator | None,
    ) -> EpisodeTask:
        """Target and t_g from the instance, else from the reference's furthest right-wrist reach."""
        target, frame = None, None
        if instance is not None and instance.task == self.name:
            goals = instance.targets_of("right_wrist")
            frame = goal_frame_of(instance, self.hz)
            if goals and frame is not None:
                target = np.asarray(goals[0].xyz[0], dtype=np.float64)
        if target is None or frame is None:
            wrist = key_pos[:, _WRIST]
            pelvis = key_pos[:, 0]
            lo, hi = min(int(self.hz), len(wrist) - 1), max(int(self.hz), len(wrist) - int(self.hz // 2))
            ahead = wrist[lo:hi, 0] - pelvis[lo:hi, 0]
            frame = lo + int(np.argmax(ahead))
            target = wrist[frame].copy()
        if rng is not None:
            target = target + rng.uniform(-1, 1, 3) * self.domain.object_pos_m
        pose = np.r_[target, 1.0, 0.0, 0.0, 0.0]
        return EpisodeTask({"target": pose}, target, int(frame))

    def _distance(self, v: StepView) -> torch.Tensor:
        return torch.linalg.norm(v.key_pos[:, _WRIST] - v.target_pos, dim=-1)

    def task_reward(self, v: StepView) -> torch.Tensor:
        """Indicator ``d² ≤ λ`` plus the two dense kernels, inside the window around t_g."""
        d = self._distance(v)
        r = (
            (d**2 <= self.reach_sq_m2).to(d.dtype)
            + torch.exp(-(d**2) / self.shaping_sigma_m**2)
            + torch.exp(-(d**2) / self.precise_sigma_m**2)
        )
        return r * self.in_window(v).to(d.dtype)

    def success(self, v: StepView) -> torch.Tensor:
        """The paper's test: ``‖p_target − p_wrist‖²₂ ≤ λ`` inside the window."""
        return (self._distance(v) ** 2 <= self.reach_sq_m2) & self.in_window(v)

    def success_strict(self, v: StepView) -> torch.Tensor:
        """The strict test: the wrist within ``strict_reach_m`` of the target inside the window."""
        return (self._distance(v) <= self.strict_reach_m) & self.in_window(v)

    def control_error(self, v: StepView) -> torch.Tensor:
        """Wrist-to-target distance inside the window (+inf outside it)."""
        d = self._distance(v)
        return torch.where(self.in_window(v), d, torch.full_like(d, float("inf")))


@dataclass(frozen=True, kw_only=True)
class StepPunchTask(PunchTask):
    """Step & Punch: Punch with a target a step away (the feet move; same reward)."""

    name: str = "step_punch"
