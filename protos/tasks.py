"""Task schema shared by the prior and the RL trainer: one sampled task instance as pure data.

A :class:`TaskInstance` is what a prior task template (``services.prior.tasks``) samples and what
the trainer builds its scene and rewards from: the task name and text prompt, the spatial targets
(keypoint, frames, xyz) that prompt the prior, orientation and distance targets used by the
post-optimisation, the hand open/close schedule and the scene objects with their poses and sizes.
It travels as JSON (``RobotTrajectory.meta["task"]``, HTTP bodies).

Frames and units (DESIGN.md): every position is in the clip's *start frame* — z up, facing +x,
y to the left, pelvis above the origin at t = 0, floor at z = 0 — in metres; quaternions are
w, x, y, z; frame indices count 20 fps frames from t = 0. Boxes are the only object shape: their
signed distance (:func:`box_sdf_np`) is exact and cheap, which the obstacle filters and costs use.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protos.api import FiniteJsonObject
from protos.embodiment import FEATURE_KEYPOINT_NAMES

__all__ = [
    "TASK_NAMES",
    "DistanceTarget",
    "FilterSpec",
    "HandInterval",
    "HandSchedule",
    "KeypointTarget",
    "ObjectRole",
    "OrientationTarget",
    "Scene",
    "SceneObject",
    "SlideJoint",
    "TargetRole",
    "TaskInstance",
    "TaskName",
    "box_sdf_np",
]

TaskName = Literal[
    "pick", "bimanual_pick", "drawer_open", "pour", "vertical_wipe", "deep_squat", "punch", "step_punch"
]
"""The paper's eight skills (appendix, "Task-specific Text Prompts"); names shared with the trainer."""
TASK_NAMES: tuple[str, ...] = TaskName.__args__  # type: ignore[attr-defined]

TargetRole = Literal["goal", "path", "shaping", "stance"]
"""What a target is for. ``goal``: the interaction point at its event frame(s) — it prompts the
prior, the post-optimisation pulls the robot onto it and the target filters check it. ``path``: a
trajectory to follow (drawer pull, wipe stroke) — prompt and post-optimisation, and the target
filters when asked for all frames. ``shaping``: a prompt only (the side-grasp elbow, the knees of a
stationary stance). ``stance``: feet held where the robot stands — prompt, and the
post-optimisation keeps the soles there."""

ObjectRole = Literal["table", "cube", "cup", "cabinet", "drawer", "handle", "wall", "box", "target"]
"""What a scene object is, so that the trainer can pick assets and rewards by role."""

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
_FROZEN = ConfigDict(frozen=True, extra="forbid")


def _finite(values: Any, what: str) -> None:
    if not np.all(np.isfinite(np.asarray(values, dtype=np.float64))):
        raise ValueError(f"{what} must be finite")


def _unit(q: Quat) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(f"quaternion must have unit norm (w, x, y, z), got norm {n:.6g}")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _quat_to_mat(q: Quat) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def box_sdf_np(points: np.ndarray, center: np.ndarray, rotation: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance from points to a solid box: positive outside, negative inside, metres.

    Args:
        points: (..., 3) query points, m.
        center: (3,) box centre, m.
        rotation: (3, 3) box orientation ``R_world_box`` (columns are the box axes).
        half: (3,) half extents along the box axes, m.

    Returns:
        (...,) signed distances, m.
    """
    local = (np.asarray(points, dtype=np.float64) - center) @ np.asarray(rotation)
    q = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


class SlideJoint(BaseModel):
    """A prismatic joint of an articulated object (the drawer) relative to its parent."""

    model_config = _FROZEN

    axis: Vec3
    """Unit direction of positive travel in the start frame (the drawer opens towards the robot: −x)."""
    range_m: tuple[float, float]
    """Travel limits (lower, upper), m; 0 is the pose given in the scene (closed)."""

    @field_validator("axis")
    @classmethod
    def _axis(cls, v: Vec3) -> Vec3:
        n = math.sqrt(sum(c * c for c in v))
        if not math.isfinite(n) or n < 1e-9:
            raise ValueError("axis must be a finite non-zero vector")
        return (v[0] / n, v[1] / n, v[2] / n)

    @field_validator("range_m")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        _finite(v, "range_m")
        if v[0] > v[1]:
            raise ValueError(f"lower limit {v[0]} above upper limit {v[1]}")
        return v


class SceneObject(BaseModel):
    """One box-shaped object of the scene at t = 0."""

    model_config = _FROZEN

    name: str = Field(min_length=1)
    """Unique name within the scene."""
    role: ObjectRole
    """What it is (see ``ObjectRole``)."""
    size: Vec3
    """Full extents along its own x, y, z axes, m (> 0)."""
    pos: Vec3
    """Centre in the start frame, m."""
    quat: Quat = (1.0, 0.0, 0.0, 0.0)
    """Orientation in the start frame, w x y z."""
    movable: bool = False
    """A free body the robot moves (cube, box); False: fixed to the world or to its parent."""
    collides: bool = True
    """Takes part in collisions and in the obstacle SDF; False for visual markers (punch target)."""
    parent: str | None = None
    """Object this one is attached to (the drawer to its cabinet, the handle to the drawer)."""
    slide: SlideJoint | None = None
    """Prismatic joint to the parent, if articulated."""

    @field_validator("size")
    @classmethod
    def _size(cls, v: Vec3) -> Vec3:
        _finite(v, "size")
        if min(v) <= 0.0:
            raise ValueError(f"extents must be > 0, got {v}")
        return v

    @field_validator("pos")
    @classmethod
    def _pos(cls, v: Vec3) -> Vec3:
        _finite(v, "pos")
        return v

    @field_validator("quat")
    @classmethod
    def _quat(cls, v: Quat) -> Quat:
        return _unit(v)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) orientation ``R_world_object``."""
        return _quat_to_mat(self.quat)

    @property
    def half_extents(self) -> np.ndarray:
        """(3,) half sizes, m."""
        return np.asarray(self.size, dtype=np.float64) / 2.0

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of (..., 3) points to this box at its scene pose, (...,) m."""
        return box_sdf_np(points, np.asarray(self.pos), self.rotation, self.half_extents)


class Scene(BaseModel):
    """The objects of a task at t = 0 (the floor, z = 0, is implicit)."""

    model_config = _FROZEN

    objects: tuple[SceneObject, ...] = ()
    """All objects; a parent comes before its children."""
    manipulated: str | None = None
    """Name of the object whose pose ``RobotTrajectory.object_pose`` records, if any."""

    @model_validator(mode="after")
    def _check(self) -> Scene:
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        for i, o in enumerate(self.objects):
            if o.parent is not None and o.parent not in names[:i]:
                raise ValueError(f"objects.{i}: parent {o.parent!r} must be an earlier object")
        if self.manipulated is not None and self.manipulated not in names:
            raise ValueError(f"manipulated object {self.manipulated!r} is not in the scene")
        return self

    def object(self, name: str) -> SceneObject:
        """The object called ``name`` (KeyError if absent)."""
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no object {name!r} in the scene")

    def obstacles(self) -> tuple[SceneObject, ...]:
        """Objects the robot must keep clear of.

        Those that collide, are static (not movable, not articulated, not attached to an
        articulated parent) and are not the manipulated object.
        """
        moving: set[str] = set()
        for o in self.objects:
            if o.movable or o.slide is not None or (o.parent is not None and o.parent in moving):
                moving.add(o.name)
        return tuple(
            o for o in self.objects if o.collides and o.name not in moving and o.name != self.manipulated
        )

    def obstacle_sdf(self, points: np.ndarray) -> np.ndarray:
        """Smallest signed distance of (..., 3) points to any obstacle, (...,) m; +inf without obstacles."""
        pts = np.asarray(points, dtype=np.float64)
        out = np.full(pts.shape[:-1], np.inf)
        for o in self.obstacles():
            out = np.minimum(out, o.sdf(pts))
        return out


def _check_frames(frames: tuple[int, ...], what: str) -> None:
    if not frames:
        raise ValueError(f"{what}: at least one frame is needed")
    if min(frames) < 0:
        raise ValueError(f"{what}: frames must be >= 0, got {min(frames)}")


class KeypointTarget(BaseModel):
    """One feature keypoint held at positions over frames (a spatial prompt of the prior)."""

    model_config = _FROZEN

    keypoint: str
    """A name of ``protos.embodiment.FEATURE_KEYPOINT_NAMES`` (``right_wrist`` = ``right_wrist_yaw_link``)."""
    frames: tuple[int, ...]
    """Frame indices at 20 fps."""
    xyz: tuple[Vec3, ...]
    """One position for all frames, or one per frame, m, start frame."""
    role: TargetRole = "goal"
    """What the target is for (``TargetRole``)."""

    @model_validator(mode="after")
    def _check(self) -> KeypointTarget:
        if self.keypoint not in FEATURE_KEYPOINT_NAMES:
            raise ValueError(
                f"unknown keypoint {self.keypoint!r}; known: {', '.join(FEATURE_KEYPOINT_NAMES)}"
            )
        _check_frames(self.frames, "frames")
        if len(self.xyz) not in (1, len(self.frames)):
            raise ValueError(f"give 1 or {len(self.frames)} positions, got {len(self.xyz)}")
        _finite(self.xyz, "xyz")
        return self

    def positions(self) -> np.ndarray:
        """(len(frames), 3) position of every frame, m."""
        xyz = np.asarray(self.xyz, dtype=np.float64)
        return np.broadcast_to(xyz, (len(self.frames), 3)).copy()


class OrientationTarget(BaseModel):
    """Desired world orientation of a feature keypoint's frame over frames (post-optimisation, filters)."""

    model_config = _FROZEN

    keypoint: str
    """A name of ``protos.embodiment.FEATURE_KEYPOINT_NAMES``; its G1 frame is the one oriented."""
    frames: tuple[int, ...]
    """Frame indices at 20 fps."""
    quat: tuple[Quat, ...]
    """One orientation for all frames, or one per frame, w x y z, start frame."""
    role: Literal["goal", "path"] = "goal"
    """``goal``: checked by the orientation filter and optimised; ``path``: optimised only."""

    @model_validator(mode="after")
    def _check(self) -> OrientationTarget:
        if self.keypoint not in FEATURE_KEYPOINT_NAMES:
            raise ValueError(f"unknown keypoint {self.keypoint!r}")
        _check_frames(self.frames, "frames")
        if len(self.quat) not in (1, len(self.frames)):
            raise ValueError(f"give 1 or {len(self.frames)} quaternions, got {len(self.quat)}")
        return self

    @field_validator("quat")
    @classmethod
    def _quats(cls, v: tuple[Quat, ...]) -> tuple[Quat, ...]:
        return tuple(_unit(q) for q in v)

    def rotations(self) -> np.ndarray:
        """(len(frames), 3, 3) rotation of every frame."""
        mats = np.stack([_quat_to_mat(q) for q in self.quat])
        return np.broadcast_to(mats, (len(self.frames), 3, 3)).copy()


class DistanceTarget(BaseModel):
    """Desired distance between two G1 frames over frames (the bimanual inter-hand distance)."""

    model_config = _FROZEN

    frame_a: str
    """G1 body or site name."""
    frame_b: str
    """G1 body or site name."""
    frames: tuple[int, ...]
    """Frame indices at 20 fps."""
    distance_m: float = Field(gt=0.0)
    """Target distance, m."""

    @model_validator(mode="after")
    def _check(self) -> DistanceTarget:
        _check_frames(self.frames, "frames")
        return self


class HandInterval(BaseModel):
    """Frames ``[start, stop)`` during which a hand is closed."""

    model_config = _FROZEN

    start: int = Field(ge=0)
    """First closed frame."""
    stop: int = Field(ge=1)
    """One past the last closed frame."""

    @model_validator(mode="after")
    def _check(self) -> HandInterval:
        if self.stop <= self.start:
            raise ValueError(f"stop ({self.stop}) must be greater than start ({self.start})")
        return self


class HandSchedule(BaseModel):
    """Open/close commands s_t^left, s_t^right of the two hands (1 = closed) as closed intervals."""

    model_config = _FROZEN

    left: tuple[HandInterval, ...] = ()
    """Intervals in which the left hand is closed."""
    right: tuple[HandInterval, ...] = ()
    """Intervals in which the right hand is closed."""

    def to_array(self, num_frames: int) -> np.ndarray:
        """(T, 2) float schedule, columns left, right, in ``RobotTrajectory.hand_state`` layout."""
        out = np.zeros((num_frames, 2))
        for col, intervals in enumerate((self.left, self.right)):
            for iv in intervals:
                out[iv.start : iv.stop, col] = 1.0
        return out


class FilterSpec(BaseModel):
    """A filter asked for by name with parameters (``services.prior.filters.registry.FILTERS``)."""

    model_config = _FROZEN

    name: str
    """Registered filter name, e.g. ``target_error``."""
    params: FiniteJsonObject = Field(default_factory=dict)
    """Overrides of the filter's documented parameters (no ``inf`` or ``NaN`` inside)."""


class TaskInstance(BaseModel):
    """One sampled task: prompt, targets, hand schedule and scene (module doc for frames)."""

    model_config = _FROZEN

    task: TaskName
    """Which of the eight skills."""
    text: str
    """Text prompt of the prior (appendix table, verbatim)."""
    num_frames: int = Field(ge=2)
    """Clip length T in frames."""
    fps: float = 20.0
    """Frame rate of frame indices (the prior's, ``protos.motion.FEATURE_FPS``)."""
    targets: tuple[KeypointTarget, ...] = ()
    """Spatial prompts (all roles)."""
    orientations: tuple[OrientationTarget, ...] = ()
    """End-effector orientation targets."""
    distances: tuple[DistanceTarget, ...] = ()
    """Frame-to-frame distance targets."""
    hands: HandSchedule = Field(default_factory=HandSchedule)
    """Hand open/close schedule."""
    scene: Scene = Field(default_factory=Scene)
    """Objects at t = 0."""
    events: dict[str, int] = Field(default_factory=dict)
    """Named frames: ``contact`` (t_c / t_g of the appendix), ``lift``, ``pour``..."""
    params: dict[str, float] = Field(default_factory=dict)
    """The sampled scalars, for provenance."""

    @model_validator(mode="after")
    def _inside_clip(self) -> TaskInstance:
        T = self.num_frames
        groups: list[tuple[str, Any]] = [("targets", self.targets), ("orientations", self.orientations)]
        groups.append(("distances", self.distances))
        for name, items in groups:
            for i, item in enumerate(items):
                if max(item.frames) >= T:
                    raise ValueError(f"{name}.{i}: frame {max(item.frames)} outside the clip [0, {T})")
        for side in ("left", "right"):
            for i, iv in enumerate(getattr(self.hands, side)):
                if iv.stop > T:
                    raise ValueError(f"hands.{side}.{i}: stop {iv.stop} beyond the clip length {T}")
        for key, frame in self.events.items():
            if not 0 <= frame < T:
                raise ValueError(f"events.{key}: frame {frame} outside the clip [0, {T})")
        return self

    def targets_of(self, keypoint: str, roles: tuple[str, ...] = ("goal",)) -> tuple[KeypointTarget, ...]:
        """Targets of one keypoint with one of ``roles``."""
        return tuple(t for t in self.targets if t.keypoint == keypoint and t.role in roles)
