"""Deep Squat: the pelvis is conditioned low and slightly back (appendix).

The appendix samples p_pelvis at x ~ U(−0.15, −0.05), y ~ U(−0.04, 0.04), z ~ U(0.35, 0.45) but
gives no time; ``goal_frames`` is our choice. The feet are kept still by the post-optimisation
(foot slip and inter-foot distance costs, appendix: "Similar to Bimanual Pick").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.tasks import FilterSpec, HandSchedule, KeypointTarget, Scene, TaskInstance
from services.prior.tasks.base import FeetStance, TaskTemplate, frame_in, spec, uniform
from services.prior.tasks.post_optimize import PostOptWeights

__all__ = ["STANCE_WEIGHTS", "DeepSquatTask"]

STANCE_WEIGHTS = PostOptWeights(foot_slip=5.0, foot_distance=5.0)
"""Squat tasks weigh the appendix's foot-slip and inter-foot-distance penalties 5× the default."""


@dataclass(frozen=True, kw_only=True)
class DeepSquatTask(TaskTemplate):
    """Deep Squat config; positions in the start frame."""

    name = "deep_squat"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person performs squats"
    num_frames: int = 120
    """6 s: down by the goal frame, then up again."""
    x_range_m: tuple[float, float] = (-0.15, -0.05)
    """Pelvis x ~ U(−0.15, −0.05) (appendix): the hips go back."""
    y_range_m: tuple[float, float] = (-0.04, 0.04)
    """Pelvis y ~ U(−0.04, 0.04) (appendix)."""
    z_range_m: tuple[float, float] = (0.35, 0.45)
    """Pelvis z ~ U(0.35, 0.45) (appendix; standing is 0.755 m)."""
    goal_frames: tuple[int, int] = (50, 70)
    """Frame of the lowest point (our choice: 2.5–3.5 s, the appendix gives none)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["pelvis"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )
    post_weights: PostOptWeights = field(default_factory=lambda: STANCE_WEIGHTS)

    @property
    def min_num_frames(self) -> int:
        """The latest goal frame plus one frame to rise."""
        return max(self.goal_frames) + 2

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        p = (uniform(rng, self.x_range_m), uniform(rng, self.y_range_m), uniform(rng, self.z_range_m))
        t_g = frame_in(rng, self.goal_frames)
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=(KeypointTarget(keypoint="pelvis", frames=(t_g,), xyz=(p,), role="goal"),),
            hands=HandSchedule(),
            scene=Scene(),
            events={"contact": t_g},
            params={"x": p[0], "y": p[1], "z": p[2]},
        )
