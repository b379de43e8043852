"""Pick: the right hand picks a cube from a table (paper appendix, "SpatioTemporal Prompts").

Axis reading. The appendix samples the right wrist at x ~ U(−0.22, 0.12), y ~ U(0.2, 0.4), z = 0.94.
Read literally in our start frame (x forward, y left) that puts the right wrist 0.2–0.4 m to the
robot's *left*, at or behind the pelvis, with the side-grasp elbow 0.13 m further back — out of the
arm's reach (shoulder → elbow 0.19 m) and with any table under it overlapping the robot at t = 0.
Mirroring y only moves the problem to the robot's right side. The other tasks' ranges are in our
frame (the Drawer Open knee N(−0.02, −0.13, 0.35) is the G1 knee at the zero pose; Punch x 0.5 vs
Step & Punch x 1.0 is forward), so we read Pick's (and Pour's) two horizontal ranges as swapped:
forward x ~ U(0.2, 0.4), lateral y ~ U(−0.22, 0.12) — mostly on the right for the right hand, a
table in front, a side grasp with the elbow behind the table's edge. Set ``x_range_m`` /
``y_range_m`` to the printed values to get the literal reading (the table still goes in front).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protos.tasks import (
    FilterSpec,
    HandSchedule,
    KeypointTarget,
    ObjectRole,
    OrientationTarget,
    Scene,
    SceneObject,
    TaskInstance,
)
from services.prior.tasks.base import (
    FeetStance,
    KneeStance,
    SideGraspElbow,
    TaskTemplate,
    closed_from,
    frame_in,
    quat_of,
    spec,
    uniform,
)
from services.prior.tasks.geometry import palm_offset

__all__ = ["MANIPULATION_FILTERS", "PickTask"]

MANIPULATION_FILTERS: tuple[FilterSpec, ...] = (
    spec("target_error", keypoints=["right_wrist"]),
    spec("obstacle_clearance", frames=["right_wrist_yaw_link"]),
    spec("wrist_orientation", keypoints=["right_wrist"]),
    spec("root_height"),
    spec("foot_slip"),
    spec("foot_stability"),
)
"""Pick / Pour filters: the appendix's wrist-to-target error (< 0.15 m) and wrist clearance of the
table (≥ β = 0.03 m), the grasp orientation, and the generic stance checks."""


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True, kw_only=True)
class PickTask(TaskTemplate):
    """Pick config; every range is in the start frame (module doc for the axis reading)."""

    name = "pick"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person picks an object with their right hand"
    num_frames: int = 120
    """6 s: the reach ends by frame 50 (2.5 s), the rest is grasp and lift."""
    x_range_m: tuple[float, float] = (0.2, 0.4)
    """Forward reach of the right wrist: the appendix's printed y ~ U(0.2, 0.4) (axis reading)."""
    y_range_m: tuple[float, float] = (-0.22, 0.12)
    """Lateral position (left +) of the right wrist: the appendix's printed x ~ U(−0.22, 0.12)."""
    z_m: float = 0.94
    """Wrist height at contact (appendix: z = 0.94)."""
    contact_frames: tuple[int, int] = (40, 50)
    """Contact time t ~ U(40, 50) (appendix), frames, both ends included."""
    elbow: SideGraspElbow = field(default_factory=SideGraspElbow)
    """Side-grasp elbow condition at the contact frame (appendix)."""
    knees: KneeStance = field(default_factory=KneeStance)
    """Both knees held for a stationary stance (appendix; values from its Drawer Open knee)."""
    grasp_pitch_rad: float = 0.0
    """Desired hand pitch about y at contact. 0 = the G1 wrist frame at the zero pose (identity in
    the start frame): the hand level, pointing +x, palm facing the midline — a side grasp. The
    forearm still rises at θ (the elbow condition); the wrist pitch joint levels the hand."""
    object_role: ObjectRole = "cube"
    """Role of the grasped object."""
    object_size_m: tuple[float, float, float] = (0.08, 0.08, 0.08)
    """Cube edges, m (our choice: with the palm at its centre the G1 hand capsule, radius 3.5 cm,
    clears the table top, and a lift of 1 cm beats the pick reward's h > 0.95 m)."""
    table_size_m: tuple[float, float] = (0.5, 0.8)
    """Table top depth (x) and width (y), m (our choice); its height puts the cube on it."""
    table_edge_inset_m: float = 0.02
    """Distance from the table's near edge to the cube's near face, m (our choice; the wrist then
    stays ≥ 4 cm from the table, above the filters' β = 0.03 m)."""
    filters: tuple[FilterSpec, ...] = MANIPULATION_FILTERS
    sdf_frames: tuple[str, ...] = ("right_wrist_yaw_link", "right_elbow_link")
    """The palm is left out: it must reach the cube, which sits on the table."""

    @property
    def min_num_frames(self) -> int:
        """The latest contact frame plus one frame of grasp."""
        return max(self.contact_frames) + 2

    def grasp_rotation(self) -> np.ndarray:
        """(3, 3) desired right-wrist orientation at contact."""
        return _rot_y(self.grasp_pitch_rad)

    def _scene(self, wrist: np.ndarray) -> Scene:
        """Object at the palm of the wrist target in the grasp orientation; the table under it, in front."""
        size = np.asarray(self.object_size_m)
        center = wrist + self.grasp_rotation() @ palm_offset("right")
        top = center[2] - size[2] / 2
        depth, width = self.table_size_m
        near = center[0] - size[0] / 2 - self.table_edge_inset_m
        table = SceneObject(
            name="table",
            role="table",
            size=(depth, width, top),
            pos=(near + depth / 2, float(center[1]), top / 2),
        )
        obj = SceneObject(
            name=self.object_role, role=self.object_role, size=tuple(size), pos=tuple(center), movable=True
        )
        return Scene(objects=(table, obj), manipulated=obj.name)

    def _orientations(self, contact: int, num_frames: int) -> tuple[OrientationTarget, ...]:
        """The grasp orientation at contact (goal), held while the object is lifted (path)."""
        q = quat_of(self.grasp_rotation())
        out = [OrientationTarget(keypoint="right_wrist", frames=(contact,), quat=(q,), role="goal")]
        if contact + 1 < num_frames:
            out.append(
                OrientationTarget(
                    keypoint="right_wrist",
                    frames=tuple(range(contact + 1, num_frames)),
                    quat=(q,),
                    role="path",
                )
            )
        return tuple(out)

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        wrist = np.array([uniform(rng, self.x_range_m), uniform(rng, self.y_range_m), self.z_m])
        contact = frame_in(rng, self.contact_frames)
        targets = (
            KeypointTarget(keypoint="right_wrist", frames=(contact,), xyz=(tuple(wrist),), role="goal"),
            KeypointTarget(
                keypoint="right_elbow", frames=(contact,), xyz=(self.elbow.position(wrist),), role="shaping"
            ),
            *self.knees.targets(rng, num_frames),
        )
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=targets,
            orientations=self._orientations(contact, num_frames),
            hands=HandSchedule(right=closed_from(contact, num_frames)),
            scene=self._scene(wrist),
            events={"contact": contact},
            params={"x": float(wrist[0]), "y": float(wrist[1]), "z": float(wrist[2])},
        )
