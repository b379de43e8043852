"""Automatic filters of generated trajectories (paper appendix, "Filtering Process & Optimization").

Each filter is a named check with documented parameters: ``Filter(name, params)(context)`` returns
a :class:`FilterVerdict` with the measured value, the threshold and a reason, so that a rejected
clip says why. ``FILTERS`` is the registry by name — an HTTP request asks for
``{"name": "obstacle_clearance", "params": {"min_clearance_m": 0.05}}`` (``protos.tasks.FilterSpec``)
— and each task template lists its defaults. Forward kinematics is MuJoCo's on the G1 model
(``kinematics.keypoints.frame_poses``, engine ``"mujoco"``), so filters never compile anything.

A filter that needs a task instance fails when the context has none; one whose targets or obstacles
the instance lacks passes with ``value = None`` (nothing to check).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.metrics import (
    SKATE_HEIGHT_M,
    SKATE_SPEED_MPS,
    foot_skating_ratio,
    joint_limit_violations,
    joint_velocity_violations,
)
from protos.rotations import quat_to_mat_np, rotation_angle_np
from protos.tasks import FilterSpec, TaskInstance
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import frame_poses, has_frame
from services.prior.filters.dynamics import DynamicsParams, analyse
from services.prior.tasks.geometry import sole_points

__all__ = [
    "FILTERS",
    "Filter",
    "FilterContext",
    "FilterDef",
    "FilterVerdict",
    "all_passed",
    "run_filters",
]

_KEYPOINT_FRAME = dict(emb.FEATURE_KEYPOINTS)


@dataclass(frozen=True)
class FilterVerdict:
    """The outcome of one filter on one clip."""

    name: str
    """Filter name."""
    passed: bool
    """Whether the clip is kept by this filter."""
    value: float | None
    """What was measured (None: nothing to measure)."""
    threshold: float | None
    """The limit it was compared with."""
    reason: str
    """Human-readable explanation."""


@dataclass
class FilterContext:
    """One clip to judge: its trajectory, its task instance, and cached forward kinematics."""

    trajectory: RobotTrajectory
    """The clip, in its start frame."""
    instance: TaskInstance | None = None
    """The task instance it was generated for."""
    hint: np.ndarray | None = None
    """(T, 22, 3) constraint targets of the request it was sampled for, start frame, m."""
    hint_mask: np.ndarray | None = None
    """(T, 22) bool, which entries of ``hint`` are constraints."""
    _poses: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    def poses(self, frames: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(T, K, 3) positions and (T, K, 3, 3) rotations of G1 frames (bodies or sites), cached."""
        missing = tuple(dict.fromkeys(f for f in frames if f not in self._poses))
        if missing:
            t = self.trajectory
            pos, rot = frame_poses(missing, t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
            for k, f in enumerate(missing):
                self._poses[f] = (pos[:, k], rot[:, k])
        return (
            np.stack([self._poses[f][0] for f in frames], axis=1),
            np.stack([self._poses[f][1] for f in frames], axis=1),
        )

    def keypoint_poses(self, keypoints: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """``poses`` of feature keypoints by name (``right_wrist`` → ``right_wrist_yaw_link``)."""
        return self.poses([_KEYPOINT_FRAME[k] for k in keypoints])


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def _known_keypoints(v: tuple[str, ...] | None) -> tuple[str, ...] | None:
    bad = [k for k in v or () if k not in _KEYPOINT_FRAME]
    if bad:
        raise ValueError(f"unknown keypoints {bad}; known: {', '.join(_KEYPOINT_FRAME)}")
    return v


class TargetErrorParams(_Params):
    """Parameters of ``target_error``."""

    keypoints: tuple[str, ...] | None = None
    """Feature keypoints to check; None: every keypoint with a goal target."""
    max_error_m: float = Field(default=0.15, gt=0.0)
    """The appendix's bound: the wrist must be within 0.15 m of its target at contact (Pick, Drawer)."""
    at: Literal["goal", "all"] = "goal"
    """``goal``: the contact targets only; ``all``: the path targets too (wipe stroke)."""

    @field_validator("keypoints")
    @classmethod
    def _keypoints(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        return _known_keypoints(v)


class ConstraintErrorParams(_Params):
    """Parameters of ``constraint_error``."""

    max_error_m: float = Field(default=0.15, gt=0.0)
    """The appendix's target bound (0.15 m, Pick), applied to every sampling constraint."""


class ClearanceParams(_Params):
    """Parameters of ``obstacle_clearance``."""

    frames: tuple[str, ...] = ("right_wrist_yaw_link",)
    """G1 frames (bodies or sites) that must keep clear."""
    min_clearance_m: float = 0.03
    """β of the appendix: the wrist avoids the obstacle by at least 0.03 m."""

    @field_validator("frames")
    @classmethod
    def _frames(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = [f for f in v if not has_frame(f)]
        if bad or not v:
            raise ValueError(
                f"need G1 body or site names; unknown: {bad}" if bad else "need at least one frame"
            )
        return v


class RootHeightParams(_Params):
    """Parameters of ``root_height``."""

    min_height_m: float = 0.25
    """Lowest pelvis height allowed, m (our choice: 0.10 m below the deepest prompted pelvis, the
    deep squat's 0.35 m; lower is a fall or a sit)."""


class FootSlipParams(_Params):
    """Parameters of ``foot_slip``."""

    max_skate_ratio: float = Field(default=0.10, ge=0.0, le=1.0)
    """Largest fraction of frames with a sliding grounded foot (our choice)."""
    height_m: float = SKATE_HEIGHT_M
    """A foot is grounded below this height (``protos.metrics``: 5 cm)."""
    speed_mps: float = SKATE_SPEED_MPS
    """... and slides above this horizontal speed (``protos.metrics``: 0.5 m/s)."""


class FootStabilityParams(_Params):
    """Parameters of ``foot_stability``."""

    max_displacement_m: float = Field(default=0.10, gt=0.0)
    """Largest horizontal drift of either foot from its frame-0 position, m (our choice: under half
    a G1 foot, 0.22 m: the stance stays where the scene expects it)."""


class RootYawParams(_Params):
    """Parameters of ``root_yaw``."""

    max_abs_yaw_rad: float = Field(default=math.pi / 6, gt=0.0)
    """The appendix's |ψ_root| ≤ π/6 (Deep Squat & Pick): trajectories keep facing forward."""


class OrientationParams(_Params):
    """Parameters of ``wrist_orientation``."""

    keypoints: tuple[str, ...] = ("right_wrist",)
    """Keypoints whose goal orientation targets are checked."""
    max_angle_rad: float = Field(default=math.pi / 4, gt=0.0)
    """Largest angle to the desired grasp orientation, rad (our choice: 45°, half the 90° between a
    side grasp and a top grasp)."""

    @field_validator("keypoints")
    @classmethod
    def _keypoints(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        return _known_keypoints(v)


class GroundedParams(_Params):
    """Parameters of ``grounded``."""

    max_height_m: float = Field(default=0.02, gt=0.0)
    """A frame is grounded when its lowest sole point (heel or toe of either foot,
    ``embodiment.FOOT_SOLE_POINTS``) is within this distance of the floor, above or below, m (issue
    15's bar: 2 cm; a real G1 clip's lowest sole sits at ~0 m, its ankle at 0.033-0.037 m)."""
    min_share: float = Field(default=0.9, ge=0.0, le=1.0)
    """Smallest share of grounded frames (issue 15: 90 %; walking keeps a foot down throughout,
    so lower it, or opt out, for jumps and runs)."""


class CountParams(_Params):
    """Parameters of ``joint_limits`` and ``joint_velocity``."""

    max_violations: int = Field(default=0, ge=0)
    """Largest number of (frame, joint) entries beyond the G1's limits."""


def _verdict(name: str, value: float, threshold: float, ok: bool, what: str, op: str) -> FilterVerdict:
    rel = op if ok else {"<": ">=", "<=": ">", ">=": "<"}[op]
    return FilterVerdict(
        name, ok, float(value), float(threshold), f"{what} {value:.4g} {rel} {threshold:.4g}"
    )


def _no_instance(name: str) -> FilterVerdict:
    return FilterVerdict(name, False, None, None, "needs the task instance, and the context has none")


def _target_error(ctx: FilterContext, p: TargetErrorParams) -> FilterVerdict:
    name = "target_error"
    if ctx.instance is None:
        return _no_instance(name)
    roles = ("goal",) if p.at == "goal" else ("goal", "path")
    targets = [t for t in ctx.instance.targets if t.role in roles]
    if p.keypoints is not None:
        targets = [t for t in targets if t.keypoint in p.keypoints]
    if not targets:
        return FilterVerdict(name, True, None, p.max_error_m, "no targets to check")
    worst, where = -1.0, ""
    for t in targets:
        pos, _ = ctx.keypoint_poses([t.keypoint])
        err = np.linalg.norm(pos[list(t.frames), 0] - t.positions(), axis=-1)
        i = int(np.argmax(err))
        if err[i] > worst:
            worst, where = float(err[i]), f"{t.keypoint} at frame {t.frames[i]}"
    return _verdict(
        name, worst, p.max_error_m, worst < p.max_error_m, f"largest target error ({where}), m", "<"
    )


def _constraint_error(ctx: FilterContext, p: ConstraintErrorParams) -> FilterVerdict:
    name = "constraint_error"
    if ctx.hint is None or ctx.hint_mask is None or not ctx.hint_mask.any():
        return FilterVerdict(name, True, None, p.max_error_m, "no constraints to check")
    pos, _ = ctx.keypoint_poses(emb.FEATURE_KEYPOINT_NAMES)
    T = min(len(pos), len(ctx.hint))
    err = np.where(ctx.hint_mask[:T], np.linalg.norm(pos[:T] - ctx.hint[:T], axis=-1), -1.0)
    f, k = np.unravel_index(int(np.argmax(err)), err.shape)
    value = float(err[f, k])
    what = f"largest constraint error on the robot ({emb.FEATURE_KEYPOINT_NAMES[k]} at frame {f}), m"
    return _verdict(name, value, p.max_error_m, value < p.max_error_m, what, "<")


def _obstacle_clearance(ctx: FilterContext, p: ClearanceParams) -> FilterVerdict:
    name = "obstacle_clearance"
    if ctx.instance is None:
        return _no_instance(name)
    if not ctx.instance.scene.obstacles():
        return FilterVerdict(name, True, None, p.min_clearance_m, "the scene has no obstacles")
    pos, _ = ctx.poses(p.frames)
    d = ctx.instance.scene.obstacle_sdf(pos)
    t, k = np.unravel_index(int(np.argmin(d)), d.shape)
    value = float(d[t, k])
    what = f"smallest obstacle distance ({p.frames[k]} at frame {t}), m"
    return _verdict(name, value, p.min_clearance_m, value >= p.min_clearance_m, what, ">=")


def _root_height(ctx: FilterContext, p: RootHeightParams) -> FilterVerdict:
    z = ctx.trajectory.root_pos[:, 2]
    value = float(z.min())
    what = f"lowest pelvis height (frame {int(np.argmin(z))}), m"
    return _verdict("root_height", value, p.min_height_m, value >= p.min_height_m, what, ">=")


def _sole_tracks(ctx: FilterContext) -> np.ndarray:
    """Heel and toe of both feet as four point tracks, (T, 4, 3).

    Each sole point is followed on its own: following "the lowest sole point" of a flat foot would
    jump between heel and toe (0.18 m apart) whenever their heights cross, which reads as sliding
    at several m/s while the foot stands still.
    """
    t = ctx.trajectory
    sole = sole_points(t.root_pos, t.root_quat, t.joint_pos)  # (T, 2, 2, 3)
    return sole.reshape(sole.shape[0], 4, 3)


def _foot_slip(ctx: FilterContext, p: FootSlipParams) -> FilterVerdict:
    ratio = foot_skating_ratio(_sole_tracks(ctx), ctx.trajectory.fps, p.height_m, p.speed_mps)
    return _verdict(
        "foot_slip", ratio, p.max_skate_ratio, ratio <= p.max_skate_ratio, "foot-skating ratio", "<="
    )


def _foot_stability(ctx: FilterContext, p: FootStabilityParams) -> FilterVerdict:
    t = ctx.trajectory
    centre = sole_points(t.root_pos, t.root_quat, t.joint_pos).mean(axis=2)[..., :2]  # (T, 2, 2)
    drift = np.linalg.norm(centre - centre[:1], axis=-1)
    f, foot = np.unravel_index(int(np.argmax(drift)), drift.shape)
    value = float(drift[f, foot])
    what = f"largest foot drift from frame 0 ({('left', 'right')[foot]} foot at frame {f}), m"
    return _verdict("foot_stability", value, p.max_displacement_m, value <= p.max_displacement_m, what, "<=")


def _root_yaw(ctx: FilterContext, p: RootYawParams) -> FilterVerdict:
    R = quat_to_mat_np(ctx.trajectory.root_quat)
    yaw = np.abs(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    value = float(yaw.max())
    what = f"largest |root yaw| (frame {int(np.argmax(yaw))}), rad"
    return _verdict("root_yaw", value, p.max_abs_yaw_rad, value <= p.max_abs_yaw_rad, what, "<=")


def _wrist_orientation(ctx: FilterContext, p: OrientationParams) -> FilterVerdict:
    name = "wrist_orientation"
    if ctx.instance is None:
        return _no_instance(name)
    targets = [o for o in ctx.instance.orientations if o.role == "goal" and o.keypoint in p.keypoints]
    if not targets:
        return FilterVerdict(name, True, None, p.max_angle_rad, "no orientation targets to check")
    worst, where = -1.0, ""
    for o in targets:
        _, rot = ctx.keypoint_poses([o.keypoint])
        ang = rotation_angle_np(rot[list(o.frames), 0], o.rotations())
        i = int(np.argmax(ang))
        if ang[i] > worst:
            worst, where = float(ang[i]), f"{o.keypoint} at frame {o.frames[i]}"
    what = f"largest angle to the desired orientation ({where}), rad"
    return _verdict(name, worst, p.max_angle_rad, worst <= p.max_angle_rad, what, "<=")


def _grounded(ctx: FilterContext, p: GroundedParams) -> FilterVerdict:
    lowest = _sole_tracks(ctx)[..., 2].min(axis=1)  # (T,)
    share = float(np.mean(np.abs(lowest) <= p.max_height_m))
    what = (
        f"share of frames with the lowest sole within {p.max_height_m:g} m of the floor "
        f"(median lowest sole {float(np.median(lowest)):.3f} m)"
    )
    return _verdict("grounded", share, p.min_share, share >= p.min_share, what, ">=")


def _joint_limits(ctx: FilterContext, p: CountParams) -> FilterVerdict:
    g = emb.g1()
    n = joint_limit_violations(ctx.trajectory.joint_pos, g.pos_lower, g.pos_upper)
    return _verdict(
        "joint_limits", n, p.max_violations, n <= p.max_violations, "joint-limit violations", "<="
    )


def _joint_velocity(ctx: FilterContext, p: CountParams) -> FilterVerdict:
    t = ctx.trajectory
    n = joint_velocity_violations(t.joint_pos, t.fps, emb.g1().vel_limit)
    return _verdict(
        "joint_velocity", n, p.max_violations, n <= p.max_violations, "joint-speed violations", "<="
    )


def _dynamics(ctx: FilterContext, p: DynamicsParams) -> FilterVerdict:
    report = analyse(ctx.trajectory, p)
    worst = report.worst_frame
    where = (
        "no frame has a centre of pressure"
        if worst is None
        else f"least inside {report.support_distance[worst]:+.3f} m at frame {worst}"
    )
    what = f"share of frames with the CoP {p.margin_m:g} m inside the support polygon ({where})"
    return _verdict("dynamics", report.share, p.min_share, report.share >= p.min_share, what, ">=")


@dataclass(frozen=True)
class FilterDef:
    """A registered filter: its parameter model and its check."""

    params: type[BaseModel]
    """Pydantic model of the parameters (defaults documented on its fields)."""
    check: Callable[[FilterContext, Any], FilterVerdict]
    """The check, ``(context, params) -> verdict``."""
    doc: str
    """What it measures."""


FILTERS: dict[str, FilterDef] = {
    "target_error": FilterDef(
        TargetErrorParams, _target_error, "keypoint-to-target distance at the task's targets"
    ),
    "constraint_error": FilterDef(
        ConstraintErrorParams, _constraint_error, "robot keypoint-to-constraint distance at every constraint"
    ),
    "obstacle_clearance": FilterDef(
        ClearanceParams, _obstacle_clearance, "SDF distance of frames to the obstacles"
    ),
    "root_height": FilterDef(RootHeightParams, _root_height, "lowest pelvis height"),
    "foot_slip": FilterDef(FootSlipParams, _foot_slip, "foot-skating ratio"),
    "grounded": FilterDef(GroundedParams, _grounded, "share of frames with a sole on the floor"),
    "foot_stability": FilterDef(FootStabilityParams, _foot_stability, "foot drift from frame 0"),
    "root_yaw": FilterDef(RootYawParams, _root_yaw, "largest |root yaw|"),
    "wrist_orientation": FilterDef(OrientationParams, _wrist_orientation, "angle to the grasp orientation"),
    "joint_limits": FilterDef(CountParams, _joint_limits, "joint position limit violations"),
    "joint_velocity": FilterDef(CountParams, _joint_velocity, "joint speed limit violations"),
    "dynamics": FilterDef(
        DynamicsParams, _dynamics, "share of frames whose inverse-dynamics CoP is inside the support polygon"
    ),
}
"""Every filter by name (docs/tasks.md has the table)."""


@dataclass(frozen=True)
class Filter:
    """A filter by name with parameter overrides, validated on construction; call it on a context."""

    name: str
    """A key of ``FILTERS``."""
    params: Mapping[str, Any] = field(default_factory=dict)
    """Overrides of the filter's parameters."""

    def __post_init__(self) -> None:
        if self.name not in FILTERS:
            raise InvalidInput("filters.name", f"unknown filter {self.name!r}; known: {', '.join(FILTERS)}")
        try:
            resolved = FILTERS[self.name].params.model_validate(dict(self.params))
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(x) for x in err["loc"])
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = f"unknown parameter; known: {', '.join(FILTERS[self.name].params.model_fields)}"
            raise InvalidInput(f"filters.{self.name}.params.{loc}", msg) from None
        object.__setattr__(self, "_resolved", resolved)

    @classmethod
    def from_spec(cls, spec: FilterSpec) -> Filter:
        """Build from the wire schema."""
        return cls(spec.name, spec.params)

    @property
    def resolved(self) -> BaseModel:
        """The full parameters (defaults filled in)."""
        return self._resolved  # type: ignore[attr-defined,no-any-return]

    def __call__(self, ctx: FilterContext) -> FilterVerdict:
        """Judge one clip."""
        return FILTERS[self.name].check(ctx, self.resolved)


def run_filters(filters: Sequence[Filter | FilterSpec], ctx: FilterContext) -> list[FilterVerdict]:
    """Every filter's verdict on one clip (they share the context's kinematics cache)."""
    return [(f if isinstance(f, Filter) else Filter.from_spec(f))(ctx) for f in filters]


def all_passed(verdicts: Sequence[FilterVerdict]) -> bool:
    """Whether a clip passes every filter."""
    return all(v.passed for v in verdicts)
