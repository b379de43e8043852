"""Bimanual Pick (Deep Squat & Pick): both hands lift a box from the floor (appendix).

The appendix gives the prompt, the filters (root yaw |ψ| ≤ π/6 before optimisation) and the costs
(foot slip, inter-foot distance, inter-hand distance = box width) but no constraint distributions;
the box, its placement and the timing are config fields here. Both wrists are constrained at the
box's side faces at contact, and lifted to ``lift_height_m`` ``lift_delay_frames`` later.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.tasks import (
    DistanceTarget,
    FilterSpec,
    HandSchedule,
    KeypointTarget,
    Scene,
    SceneObject,
    TaskInstance,
)
from services.prior.tasks.base import FeetStance, TaskTemplate, closed_from, frame_in, spec, uniform
from services.prior.tasks.deep_squat import STANCE_WEIGHTS
from services.prior.tasks.post_optimize import PostOptWeights

__all__ = ["BimanualPickTask"]


@dataclass(frozen=True, kw_only=True)
class BimanualPickTask(TaskTemplate):
    """Bimanual Pick config; positions in the start frame."""

    name = "bimanual_pick"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person uses both hands to pick an object from the floor"
    num_frames: int = 160
    """8 s: squat and grasp by frame 80, lift by frame 120, stand."""
    box_size_m: tuple[float, float, float] = (0.25, 0.30, 0.30)
    """Box depth (x), width (y), height (z), m (our choice: the width fits between the G1's hands,
    0.45 m apart at rest; the height keeps the grasp within reach of a deep squat)."""
    x_range_m: tuple[float, float] = (0.40, 0.50)
    """Box centre x, m (our choice: the near face clears the knees of a squat, ~0.25 m)."""
    y_range_m: tuple[float, float] = (-0.05, 0.05)
    """Box centre y, m (our choice: centred on the robot)."""
    grip_above_center_m: float = 0.05
    """Wrist height at contact above the box centre, m (our choice: the upper half of the sides)."""
    contact_frames: tuple[int, int] = (60, 80)
    """Contact time, frames (our choice: 3–4 s to squat down)."""
    lift_delay_frames: int = 40
    """Frames from contact to the top of the lift (our choice: 2 s)."""
    lift_height_m: float = 0.80
    """Wrist height at the top of the lift, m (our choice: the box centre then reaches 0.75 m, above
    the reward's h > 0.65 m)."""
    pre_filters: tuple[FilterSpec, ...] = (spec("root_yaw"),)
    """Appendix: trajectories with |ψ_root| > π/6 are dropped before optimisation."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["left_wrist", "right_wrist"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )
    post_weights: PostOptWeights = field(default_factory=lambda: STANCE_WEIGHTS)

    @property
    def min_num_frames(self) -> int:
        """The latest contact frame plus the lift."""
        return max(self.contact_frames) + self.lift_delay_frames + 1

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        bx, by = uniform(rng, self.x_range_m), uniform(rng, self.y_range_m)
        _, width, height = self.box_size_m
        center = (bx, by, height / 2)
        z = height / 2 + self.grip_above_center_m
        t_c = frame_in(rng, self.contact_frames)
        t_l = t_c + self.lift_delay_frames
        targets = []
        for name, sign in (("left_wrist", 1.0), ("right_wrist", -1.0)):
            y = by + sign * width / 2
            targets.append(KeypointTarget(keypoint=name, frames=(t_c,), xyz=((bx, y, z),), role="goal"))
            targets.append(
                KeypointTarget(keypoint=name, frames=(t_l,), xyz=((bx, y, self.lift_height_m),), role="path")
            )
        hands = closed_from(t_c, num_frames)
        box = SceneObject(name="box", role="box", size=self.box_size_m, pos=center, movable=True)
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=tuple(targets),
            distances=(
                DistanceTarget(
                    frame_a="left_rubber_hand",
                    frame_b="right_rubber_hand",
                    frames=tuple(range(t_c, num_frames)),
                    distance_m=width,
                ),
            ),
            hands=HandSchedule(left=hands, right=hands),
            scene=Scene(objects=(box,), manipulated="box"),
            events={"contact": t_c, "lift": t_l},
            params={"box_x": bx, "box_y": by},
        )
