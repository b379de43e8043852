"""The task-template base class, the sample it returns, and the pieces several templates share.

A template is a frozen, keyword-only dataclass: its fields are the appendix's distributions (each
field's docstring says where its number comes from), its ``sample(rng, num_frames)`` draws one
:class:`TaskSample`. Variants are subclasses (Pour of Pick, Step & Punch of Punch); a changed
distribution is ``dataclasses.replace(TASKS["pick"], x_range_m=(0.25, 0.35))``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from protos.errors import InvalidInput
from protos.motion import FEATURE_FPS, MAX_FRAMES
from protos.rotations import mat_to_quat_np
from protos.tasks import FilterSpec, HandInterval, KeypointTarget, TaskInstance
from services.prior.sampling.guidance import Constraint
from services.prior.tasks.geometry import elbow_wrist_length, nominal_feet
from services.prior.tasks.post_optimize import PostOptWeights

__all__ = [
    "FeetStance",
    "KneeStance",
    "SideGraspElbow",
    "TaskSample",
    "TaskTemplate",
    "closed_from",
    "frame_in",
    "quat_of",
    "spec",
    "uniform",
]

Range = tuple[float, float]


def uniform(rng: np.random.Generator, bounds: Range) -> float:
    """One draw of U(lo, hi); the bounds may come in either order (the appendix has U(−0.20, −0.30))."""
    lo, hi = sorted(bounds)
    return float(rng.uniform(lo, hi))


def frame_in(rng: np.random.Generator, bounds: tuple[int, int]) -> int:
    """A frame drawn uniformly from the integers lo..hi, both included (the appendix's t ~ U(lo, hi))."""
    lo, hi = sorted(bounds)
    return int(rng.integers(lo, hi, endpoint=True))


def quat_of(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) rotation → unit quaternion w x y z as a tuple."""
    q = mat_to_quat_np(np.asarray(rotation))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def closed_from(frame: int, num_frames: int) -> tuple[HandInterval, ...]:
    """A hand closed from ``frame`` to the end of the clip."""
    return (HandInterval(start=frame, stop=num_frames),)


@dataclass(frozen=True, kw_only=True)
class KneeStance:
    """Knee targets that keep a stance stationary (appendix, Pick and Drawer Open)."""

    right_mean_m: tuple[float, float, float] = (-0.02, -0.13, 0.35)
    """Mean right-knee position (x, y, z): the appendix's Drawer Open N(−0.02, ·), N(−0.13, ·), N(0.35, ·)
    (≈ the G1 knee at the zero pose, (0, −0.119, 0.354)). The left knee mirrors y."""
    std_m: float = 0.01
    """Standard deviation of every coordinate, m (appendix: 0.01)."""
    frame_stride: int = 1
    """Knees are held at frames 0, stride, 2·stride, … of the clip (1 = every frame: stationary)."""

    def targets(self, rng: np.random.Generator, num_frames: int) -> tuple[KeypointTarget, ...]:
        """One sampled position per knee, held over the clip (role ``shaping``)."""
        frames = tuple(range(0, num_frames, max(1, self.frame_stride)))
        out = []
        for name, sign in (("right_knee", 1.0), ("left_knee", -1.0)):
            mean = np.array(self.right_mean_m) * np.array([1.0, sign, 1.0])
            xyz = rng.normal(mean, self.std_m)
            out.append(KeypointTarget(keypoint=name, frames=frames, xyz=(tuple(xyz),), role="shaping"))
        return tuple(out)


@dataclass(frozen=True, kw_only=True)
class FeetStance:
    """Both feet held at the G1's nominal stance over the clip (our addition, not the appendix's).

    The appendix keeps Pick and Drawer Open stationary with knee targets; a prior trained on little
    standing data (the demo mixture: climbing, crawling, carrying) walks whatever the prompt, and
    the ``foot_stability`` filter then rejects every sample. Holding the feet where the G1 stands at
    its nominal pose (``geometry.nominal_feet``) makes stationary samples in-distribution for the
    guidance. Set a template's ``feet`` to None for the appendix's prompts alone.
    """

    frame_stride: int = 1
    """Feet are held at frames 0, stride, 2·stride, … (1 = every frame)."""

    def targets(self, num_frames: int) -> tuple[KeypointTarget, ...]:
        """One held position per foot (role ``stance``)."""
        frames = tuple(range(0, num_frames, max(1, self.frame_stride)))
        return tuple(
            KeypointTarget(keypoint=name, frames=frames, xyz=(xyz,), role="stance")
            for name, xyz in nominal_feet().items()
        )


@dataclass(frozen=True, kw_only=True)
class SideGraspElbow:
    """The elbow condition that encourages a side grasp: p_elbow = [x − α·l·cos θ, y, z − l·sin θ]."""

    theta_rad: float = math.pi / 4
    """θ of the appendix (π/4): the forearm rises at 45° from the elbow to the wrist."""
    alpha: float = 1.0
    """α_l of the appendix, which does not define it; 1 puts the elbow l·cos θ behind the wrist, so
    that the elbow lies on the forearm of length l (our reading)."""

    def position(self, wrist: np.ndarray) -> tuple[float, float, float]:
        """Elbow target for a (3,) wrist target, with l = ``geometry.elbow_wrist_length()``."""
        length = elbow_wrist_length()
        x, y, z = (float(v) for v in wrist)
        return (
            x - self.alpha * length * math.cos(self.theta_rad),
            y,
            z - length * math.sin(self.theta_rad),
        )


@dataclass(frozen=True)
class TaskSample:
    """One sampled task: the shared :class:`protos.tasks.TaskInstance` plus views the prior needs."""

    instance: TaskInstance
    """Everything sampled (JSON-serialisable; the trainer reads the same object)."""
    template: TaskTemplate | None = field(default=None, compare=False, repr=False)
    """The template that drew it (a configured variant, not necessarily the registered one):
    screening reads its pre-filters, post-optimisation weights and filters. None: the registered
    template of ``instance.task``."""

    @property
    def task(self) -> str:
        """Task name."""
        return self.instance.task

    @property
    def text(self) -> str:
        """Text prompt."""
        return self.instance.text

    @property
    def num_frames(self) -> int:
        """Clip length T, frames at 20 fps."""
        return self.instance.num_frames

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """Every keypoint target (all roles) as a guidance ``Constraint`` for ``guidance.dense_hints``."""
        return tuple(
            Constraint(
                keypoint=t.keypoint, frames=tuple(t.frames), xyz=tuple((p[0], p[1], p[2]) for p in t.xyz)
            )
            for t in self.instance.targets
        )

    @property
    def hand_state(self) -> np.ndarray:
        """(T, 2) hand open/close schedule, left and right, 1 = closed (``RobotTrajectory.hand_state``)."""
        return self.instance.hands.to_array(self.num_frames)


@dataclass(frozen=True, kw_only=True)
class TaskTemplate(ABC):
    """A task as a typed config: prompt, constraint distributions, filters, post-optimisation weights."""

    name: ClassVar[str]
    """Registry name, shared with the trainer (``protos.tasks.TASK_NAMES``)."""

    text: str = ""
    """Text prompt (appendix, "Task-specific Text Prompts", verbatim)."""
    num_frames: int = 120
    """Default clip length T, frames at 20 fps."""
    pre_filters: tuple[FilterSpec, ...] = ()
    """Filters run on the F_post trajectory before post-optimisation (Bimanual Pick's root yaw)."""
    filters: tuple[FilterSpec, ...] = ()
    """Filters run after post-optimisation (``services.prior.filters.registry``)."""
    post_weights: PostOptWeights = field(default_factory=PostOptWeights)
    """Post-optimisation cost weights of this task."""
    sdf_frames: tuple[str, ...] = ()
    """G1 frames kept clear of the scene's obstacles by the post-optimisation (subset of
    ``post_optimize.SDF_FRAMES``)."""
    feet: FeetStance | None = None
    """Feet held at the nominal stance (stationary tasks set it; :class:`FeetStance`)."""

    @property
    @abstractmethod
    def min_num_frames(self) -> int:
        """Shortest clip whose frames hold every event the distributions can draw."""

    @abstractmethod
    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        """Draw one instance for a clip of ``num_frames`` frames (already checked)."""

    def sample(self, rng: np.random.Generator | int, num_frames: int | None = None) -> TaskSample:
        """Draw constraints, hand schedule and scene for one clip.

        Args:
            rng: A NumPy generator, or a seed for one (same seed, same sample).
            num_frames: Clip length T at 20 fps; the template's ``num_frames`` by default.

        Returns:
            The sample.

        Raises:
            InvalidInput: ``num_frames`` is too short for the task's events or longer than the prior's
                ``MAX_FRAMES``.
        """
        T = self.num_frames if num_frames is None else int(num_frames)
        if not self.min_num_frames <= T <= MAX_FRAMES:
            raise InvalidInput(
                "num_frames",
                f"{self.name} needs between {self.min_num_frames} and {MAX_FRAMES} frames at "
                f"{FEATURE_FPS:g} fps, got {T}",
            )
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        instance = self._sample(gen, T)
        if self.feet is not None:
            instance = instance.model_copy(update={"targets": (*instance.targets, *self.feet.targets(T))})
        return TaskSample(instance, self)


def spec(name: str, **params: object) -> FilterSpec:
    """Shorthand for a ``FilterSpec`` in a template's filter list."""
    return FilterSpec(name=name, params=dict(params))
