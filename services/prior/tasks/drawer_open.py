"""Drawer Open: the right hand reaches a drawer handle and pulls it 0.2 m (appendix).

The right wrist follows the appendix's piecewise-linear τ: from its rest position p_init to the
handle p (sampled) at t_g, then along p_offset to the end of the clip. The appendix writes the
second piece as p + p_offset·t/T, which jumps by p_offset·t_g/T at t_g; we use the continuous
p + p_offset·(t − t_g)/(T − 1 − t_g), which starts at the handle and ends p_offset away at the
last frame. p_init is the right wrist of the G1 default pose (``geometry.rest_frame_pose``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.tasks import (
    FilterSpec,
    HandSchedule,
    KeypointTarget,
    OrientationTarget,
    Scene,
    SceneObject,
    SlideJoint,
    TaskInstance,
)
from services.prior.tasks.base import (
    FeetStance,
    KneeStance,
    TaskTemplate,
    closed_from,
    frame_in,
    quat_of,
    spec,
    uniform,
)
from services.prior.tasks.geometry import palm_offset, rest_frame_pose

__all__ = ["DrawerOpenTask"]


@dataclass(frozen=True, kw_only=True)
class DrawerOpenTask(TaskTemplate):
    """Drawer Open config; positions in the start frame."""

    name = "drawer_open"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person stands and pulls a drawer open with their right hand"
    num_frames: int = 120
    """6 s: the handle is reached by frame 40, the pull takes the rest."""
    x_range_m: tuple[float, float] = (0.3, 0.5)
    """Handle grasp position of the right wrist, x ~ U(0.3, 0.50) (appendix)."""
    y_range_m: tuple[float, float] = (-0.20, -0.30)
    """y ~ U(−0.20, −0.30) (appendix, on the robot's right, as printed)."""
    z_range_m: tuple[float, float] = (0.75, 0.82)
    """z ~ U(0.75, 0.82) (appendix)."""
    contact_frames: tuple[int, int] = (35, 40)
    """Target time t_g ~ U(35, 40) (appendix)."""
    pull_offset_m: tuple[float, float, float] = (-0.2, 0.0, 0.0)
    """p_offset: the appendix's 0.2 m opening distance, towards the robot (−x), the drawer's axis."""
    knees: KneeStance = field(default_factory=KneeStance)
    """Knee targets of a stationary stance (appendix: right knee N(−0.02, −0.13, 0.35), σ 0.01)."""
    handle_size_m: tuple[float, float, float] = (0.02, 0.02, 0.12)
    """Handle bar extents, m (our choice): a vertical bar, which the level hand with its palm towards
    the midline (the orientation target) closes around; its centre is at the palm of the wrist target."""
    handle_standoff_m: float = 0.04
    """Handle centre to the drawer front, m (our choice)."""
    drawer_size_m: tuple[float, float, float] = (0.35, 0.40, 0.15)
    """Drawer box depth, width, height, m (our choice)."""
    drawer_travel_m: float = 0.30
    """Slide range of the drawer, m (our choice: more than the 0.2 m pull and the reward's 5 cm)."""
    cabinet_size_m: tuple[float, float] = (0.40, 0.50)
    """Cabinet depth and width, m (our choice); it stands on the floor, 0.1 m above the drawer."""
    cabinet_top_margin_m: float = 0.10
    """Cabinet top above the drawer's top, m (our choice)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["right_wrist"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )
    sdf_frames: tuple[str, ...] = ("right_wrist_yaw_link", "right_elbow_link")

    @property
    def min_num_frames(self) -> int:
        """The latest t_g plus two frames of pulling."""
        return max(self.contact_frames) + 3

    def _scene(self, wrist: np.ndarray) -> Scene:
        handle = wrist + palm_offset("right")
        front = handle[0] + self.handle_standoff_m
        dx, dy, dz = self.drawer_size_m
        top = handle[2] + dz / 2 + self.cabinet_top_margin_m
        cx, cy = self.cabinet_size_m
        slide = SlideJoint(axis=(-1.0, 0.0, 0.0), range_m=(0.0, self.drawer_travel_m))
        objects = (
            SceneObject(
                name="cabinet", role="cabinet", size=(cx, cy, top), pos=(front + cx / 2, handle[1], top / 2)
            ),
            SceneObject(
                name="drawer",
                role="drawer",
                size=(dx, dy, dz),
                pos=(front + dx / 2, handle[1], handle[2]),
                parent="cabinet",
                slide=slide,
            ),
            SceneObject(
                name="handle", role="handle", size=self.handle_size_m, pos=tuple(handle), parent="drawer"
            ),
        )
        return Scene(objects=objects, manipulated="drawer")

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        p = np.array(
            [uniform(rng, self.x_range_m), uniform(rng, self.y_range_m), uniform(rng, self.z_range_m)]
        )
        t_g = frame_in(rng, self.contact_frames)
        p_init, _ = rest_frame_pose("right_wrist_yaw_link")
        approach = [tuple(p_init + (p - p_init) * t / t_g) for t in range(t_g)]
        last = num_frames - 1
        offset = np.asarray(self.pull_offset_m)
        pull = [tuple(p + offset * (t - t_g) / (last - t_g)) for t in range(t_g + 1, num_frames)]
        forward = quat_of(np.eye(3))
        targets = (
            KeypointTarget(
                keypoint="right_wrist", frames=tuple(range(t_g)), xyz=tuple(approach), role="shaping"
            ),
            KeypointTarget(keypoint="right_wrist", frames=(t_g,), xyz=(tuple(p),), role="goal"),
            KeypointTarget(
                keypoint="right_wrist", frames=tuple(range(t_g + 1, num_frames)), xyz=tuple(pull), role="path"
            ),
            *self.knees.targets(rng, num_frames),
        )
        orientations = (
            OrientationTarget(keypoint="right_wrist", frames=(t_g,), quat=(forward,), role="goal"),
            OrientationTarget(
                keypoint="right_wrist", frames=tuple(range(t_g + 1, num_frames)), quat=(forward,), role="path"
            ),
        )
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=targets,
            orientations=orientations,
            hands=HandSchedule(right=closed_from(t_g, num_frames)),
            scene=self._scene(p),
            events={"contact": t_g},
            params={"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        )
