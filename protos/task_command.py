"""Task commands: what an autonomous policy is asked to do at run time, and what it accepts.

An autonomous policy (paper §II: the reference shapes the reward only) runs from a *task command*
instead of a reference motion: the goal pose of its task (a Punch target, an object pose) in the
clip's start frame (pelvis at the origin in xy at the start, facing +x, floor at z = 0; DESIGN.md
"Conventions"). The trainer writes a :class:`TaskCommandSpec` into the policy metadata (the
episode clock's length and the target range the policy was trained on); the gateway validates a
:class:`TaskCommand` against it with :func:`validate_command` and publishes the accepted command
on ``dreamctl/robot/{id}/task`` (JSON) so the robot side (the sim robot, or a perception stack)
places the object the command names.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protos.errors import InvalidInput

__all__ = ["MAX_POSITION_M", "MAX_SKILL_S", "TaskCommand", "TaskCommandSpec", "validate_command"]

MAX_POSITION_M = 100.0
"""Largest coordinate of a target, m, in the start frame (a skill reaches a few metres; the
bound only refuses absurd numbers, the trained range is checked by :func:`validate_command`)."""
MAX_SKILL_S = 3600.0
"""Longest skill duration, s (the prior's clips are 10 s; an hour is a typing mistake)."""

_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)


def _xyz(name: str, value: list[float] | None) -> list[float] | None:
    if value is None:
        return None
    if len(value) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_POSITION_M for v in value):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z in m, |v| <= {MAX_POSITION_M:g})")
    return [float(v) for v in value]


Coordinate = Annotated[float, Field(ge=-MAX_POSITION_M, le=MAX_POSITION_M)]
"""One coordinate of a position, m (finite through the models' config)."""


class TaskCommandSpec(BaseModel):
    """The task interface of an autonomous policy (in its metadata's ``task_command``)."""

    model_config = _CONFIG

    episode_s: float = Field(gt=0, le=MAX_SKILL_S)
    """T of the ``clock`` observation: the skill's duration, s (the phase t/T rests at 1 after)."""
    hold_s: float = Field(default=0.0, ge=0, le=MAX_SKILL_S)
    """How long after T the policy was trained to hold its final pose, s."""
    goal_time_s: float | None = Field(default=None, ge=0, le=MAX_SKILL_S)
    """t_g, the interaction time within the skill, s (None: the task has none)."""
    target_object: str | None = None
    """Scene object the command's ``target_pos`` places (e.g. ``target`` for Punch); None = the
    policy takes no target."""
    target_lower: list[Coordinate] | None = None
    """(3,) lowest target position the policy was trained on, start frame, m."""
    target_upper: list[Coordinate] | None = None
    """(3,) highest target position the policy was trained on, start frame, m."""
    default_target: list[Coordinate] | None = None
    """(3,) the nominal target (the middle of the training range), start frame, m."""

    @field_validator("target_lower", "target_upper", "default_target")
    @classmethod
    def _three(cls, value: list[float] | None, info: object) -> list[float] | None:
        return _xyz(getattr(info, "field_name", "target"), value)

    @model_validator(mode="after")
    def _consistent(self) -> TaskCommandSpec:
        given = [self.target_lower is not None, self.target_upper is not None]
        if self.target_object is not None and not all(given):
            raise ValueError("target_object needs target_lower and target_upper")
        lo_hi = (self.target_lower, self.target_upper)
        if (
            lo_hi[0] is not None
            and lo_hi[1] is not None
            and any(lo > hi for lo, hi in zip(lo_hi[0], lo_hi[1], strict=True))
        ):
            raise ValueError("target_lower must be <= target_upper in every axis")
        return self


class TaskCommand(BaseModel):
    """Body of a task command (``POST /v1/control/start`` ``{"command": ...}`` or Zenoh)."""

    model_config = _CONFIG

    target_pos: list[Coordinate] | None = Field(default=None, min_length=3, max_length=3)
    """(3,) the goal position in the start frame, m (Punch: where the right wrist should land)."""

    @field_validator("target_pos")
    @classmethod
    def _three(cls, value: list[float] | None) -> list[float] | None:
        return _xyz("target_pos", value)


def validate_command(spec: TaskCommandSpec | None, command: TaskCommand | None) -> TaskCommand:
    """The command an autonomous policy will run, checked against the task's trained ranges.

    A policy with a target needs one in the command (no silent default); a target outside the
    range the policy was trained on is refused, not clamped.

    Args:
        spec: The policy's task interface (None: a policy without one, e.g. reference tracking).
        command: The requested command (None: an empty one).

    Returns:
        The accepted command.

    Raises:
        InvalidInput: ``command.target_pos`` missing, unexpected or outside the range.
    """
    command = command or TaskCommand()
    wants_target = spec is not None and spec.target_object is not None
    if command.target_pos is None:
        if wants_target:
            assert spec is not None
            raise InvalidInput(
                "command.target_pos",
                f"this policy needs a target for its {spec.target_object!r} "
                f"(range {spec.target_lower} .. {spec.target_upper} m, start frame)",
            )
        return command
    if not wants_target:
        raise InvalidInput("command.target_pos", "this policy takes no target")
    assert spec is not None and spec.target_lower is not None and spec.target_upper is not None
    bounds = zip(command.target_pos, spec.target_lower, spec.target_upper, strict=True)
    for axis, (v, lo, hi) in enumerate(bounds):
        if not lo <= v <= hi:
            raise InvalidInput(
                "command.target_pos",
                f"{'xyz'[axis]} = {v:.3f} m is outside the range the policy was trained on "
                f"[{lo:.3f}, {hi:.3f}] m",
            )
    return command
