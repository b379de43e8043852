"""Punch and Step & Punch: the right wrist reaches a target at t_g (appendix).

The target object is a non-colliding marker centred on the wrist target (the reward is the wrist's
distance to it, appendix "Task-specific Rewards"). A punch is thrown with a fist: the right hand is
closed for the whole clip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.tasks import (
    FilterSpec,
    HandInterval,
    HandSchedule,
    KeypointTarget,
    Scene,
    SceneObject,
    TaskInstance,
)
from services.prior.tasks.base import FeetStance, TaskTemplate, frame_in, spec, uniform
from services.prior.tasks.post_optimize import PostOptWeights

__all__ = ["PunchTask", "StepPunchTask"]


@dataclass(frozen=True, kw_only=True)
class PunchTask(TaskTemplate):
    """Punch config; positions in the start frame."""

    name = "punch"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person punches with the right wrist"
    num_frames: int = 160
    """8 s: the punch lands by frame 120, then the arm retracts."""
    x_range_m: tuple[float, float] = (0.45, 0.55)
    """Target x ~ U(0.45, 0.55) (appendix)."""
    y_range_m: tuple[float, float] = (-0.2, 0.1)
    """Target y ~ U(−0.2, 0.1) (appendix)."""
    z_range_m: tuple[float, float] = (0.95, 1.1)
    """Target z ~ U(0.95, 1.1) (appendix)."""
    contact_frames: tuple[int, int] = (90, 120)
    """t_g ~ U(90, 120) (appendix)."""
    target_size_m: float = 0.08
    """Edge of the target marker, m (our choice; it does not collide)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["right_wrist"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )

    @property
    def min_num_frames(self) -> int:
        """The latest t_g plus one frame."""
        return max(self.contact_frames) + 2

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        p = (uniform(rng, self.x_range_m), uniform(rng, self.y_range_m), uniform(rng, self.z_range_m))
        t_g = frame_in(rng, self.contact_frames)
        s = self.target_size_m
        target = SceneObject(name="target", role="target", size=(s, s, s), pos=p, collides=False)
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=(KeypointTarget(keypoint="right_wrist", frames=(t_g,), xyz=(p,), role="goal"),),
            hands=HandSchedule(right=(HandInterval(start=0, stop=num_frames),)),
            scene=Scene(objects=(target,)),
            events={"contact": t_g},
            params={"x": p[0], "y": p[1], "z": p[2]},
        )


@dataclass(frozen=True, kw_only=True)
class StepPunchTask(PunchTask):
    """Step & Punch config: Punch with a target a step away; the feet may move."""

    name = "step_punch"
    feet: FeetStance | None = None
    """The feet step: no stance is held."""
    text: str = "a person steps forward and punches with the right wrist"
    num_frames: int = 180
    """9 s: the punch lands by frame 140."""
    x_range_m: tuple[float, float] = (0.95, 1.05)
    """Target x ~ U(0.95, 1.05) (appendix): out of reach without a step."""
    contact_frames: tuple[int, int] = (110, 140)
    """t_g ~ U(110, 140) (appendix)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["right_wrist"]),
        spec("root_height"),
        spec("foot_slip"),
    )
    """No foot-stability filter: the robot steps."""
    post_weights: PostOptWeights = field(default_factory=lambda: PostOptWeights(foot_distance=0.0))
    """The step changes the inter-foot distance, so that cost is off."""
