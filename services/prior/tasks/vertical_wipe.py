"""Vertical Wipe: the right hand wipes a wall in front of the robot (appendix).

The appendix leaves the wrist free until t_g (τ = 0: no constraint), then makes it follow the line
p_start − p_offset·t/T; it gives no values for p_start, p_offset or t_g, so they are config fields
here. As for the drawer, the line is made continuous: p_start − p_offset·(t − t_g)/(T − 1 − t_g),
from p_start at t_g to p_start − p_offset at the last frame. The wall's face stands
``wall_standoff_m`` beyond p_start, so the hand (palm site 8 cm along it) touches it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.tasks import FilterSpec, HandSchedule, KeypointTarget, Scene, SceneObject, TaskInstance
from services.prior.tasks.base import FeetStance, TaskTemplate, frame_in, spec, uniform

__all__ = ["VerticalWipeTask"]


@dataclass(frozen=True, kw_only=True)
class VerticalWipeTask(TaskTemplate):
    """Vertical Wipe config; positions in the start frame."""

    name = "vertical_wipe"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person wipes a vertical surface"
    num_frames: int = 120
    """6 s: the stroke starts by frame 40 (our choice)."""
    start_x_range_m: tuple[float, float] = (0.35, 0.45)
    """p_start x, m (our choice: a comfortable forward reach at chest height)."""
    start_y_range_m: tuple[float, float] = (-0.30, -0.15)
    """p_start y, m (our choice: in front of the right shoulder, y = −0.10)."""
    start_z_range_m: tuple[float, float] = (1.00, 1.10)
    """p_start z, m (our choice: about shoulder height, 1.05 m)."""
    stroke_range_m: tuple[float, float] = (0.25, 0.35)
    """Length of the downward stroke, |p_offset| with p_offset = (0, 0, stroke), m (our choice)."""
    contact_frames: tuple[int, int] = (30, 40)
    """t_g: the first frame on the wall (our choice: 1.5–2 s to reach it)."""
    wall_standoff_m: float = 0.12
    """Wall face beyond p_start in x, m: the palm site (0.08 m) plus 4 cm of hand (our choice)."""
    wall_size_m: tuple[float, float, float] = (0.05, 1.5, 2.0)
    """Wall thickness, width, height, m (our choice)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["right_wrist"], at="all"),
        spec("obstacle_clearance", frames=["right_wrist_yaw_link"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )
    sdf_frames: tuple[str, ...] = ("right_wrist_yaw_link", "right_elbow_link")

    @property
    def min_num_frames(self) -> int:
        """The latest t_g plus two frames of stroke."""
        return max(self.contact_frames) + 3

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        start = np.array(
            [
                uniform(rng, self.start_x_range_m),
                uniform(rng, self.start_y_range_m),
                uniform(rng, self.start_z_range_m),
            ]
        )
        stroke = uniform(rng, self.stroke_range_m)
        offset = np.array([0.0, 0.0, stroke])
        t_g = frame_in(rng, self.contact_frames)
        last = num_frames - 1
        line = [tuple(start - offset * (t - t_g) / (last - t_g)) for t in range(t_g + 1, num_frames)]
        wx, _, wz = self.wall_size_m
        wall = SceneObject(
            name="wall",
            role="wall",
            size=self.wall_size_m,
            pos=(start[0] + self.wall_standoff_m + wx / 2, 0.0, wz / 2),
        )
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=(
                KeypointTarget(keypoint="right_wrist", frames=(t_g,), xyz=(tuple(start),), role="goal"),
                KeypointTarget(
                    keypoint="right_wrist",
                    frames=tuple(range(t_g + 1, num_frames)),
                    xyz=tuple(line),
                    role="path",
                ),
            ),
            hands=HandSchedule(),
            scene=Scene(objects=(wall,)),
            events={"contact": t_g},
            params={"x": float(start[0]), "y": float(start[1]), "z": float(start[2]), "stroke": stroke},
        )
