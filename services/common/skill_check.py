"""Judge a skill where its user meets it: from the robot's own state stream.

A :class:`SkillMonitor` is fed the :class:`~protos.robot.StateMsg` samples a robot (or the MuJoCo
sim robot) publishes while a policy runs, stamped with the time since the skill's clock started.
From them alone — no simulator internals — it measures what the paper's Task-wise Performance
table asks of a Punch: whether the right wrist came within the success radius of the target inside
the goal window, and whether the robot stayed upright the whole time. The wrist is placed by
forward kinematics of the measured joint positions in the pelvis frame (MuJoCo, the G1 model), the
target is the task object's pose in the pelvis frame that the state carries; both are in the same
frame, so no world localisation is needed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from protos.embodiment import JOINT_NAMES, load_model
from protos.observations import projected_gravity_of
from protos.robot import StateMsg

__all__ = ["SkillMonitor", "SkillOutcome", "tilt_of"]

UPRIGHT_TILT_RAD = math.radians(45.0)
"""A pelvis tilted further than this from vertical counts as fallen (the gateway's own fall test
uses a tilt limit of the same order)."""


def tilt_of(imu_quat: np.ndarray) -> float:
    """Angle between the pelvis z axis and the world vertical, rad."""
    g = projected_gravity_of(np.asarray(imu_quat, dtype=np.float64))
    return float(np.arccos(np.clip(-g[2], -1.0, 1.0)))


@dataclass(frozen=True)
class SkillOutcome:
    """What one run did.

    Attributes:
        samples: State samples seen while the skill ran.
        duration_s: Time covered, s.
        upright: There were samples and the pelvis tilt stayed under :data:`UPRIGHT_TILT_RAD` on
            every one.
        max_tilt_rad: Largest tilt seen, rad.
        min_wrist_error_m: Smallest wrist-to-target distance inside the goal window, m (None: no
            sample in the window).
        success: ``min_wrist_error_m² ≤ reach_sq_m2`` (the paper's criterion).
        success_strict: ``min_wrist_error_m ≤ strict_m``.
    """

    samples: int
    duration_s: float
    upright: bool
    max_tilt_rad: float
    min_wrist_error_m: float | None
    success: bool
    success_strict: bool

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict."""
        return asdict(self)


class SkillMonitor:
    """Accumulates one run of a reaching skill (Punch) from state samples."""

    def __init__(
        self,
        goal_time_s: float,
        window_s: float = 0.5,
        wrist_body: str = "right_wrist_yaw_link",
        reach_sq_m2: float = 0.05,
        strict_m: float = 0.05,
    ) -> None:
        """Set up the FK model.

        Args:
            goal_time_s: t_g on the skill's clock, s.
            window_s: Half-width of the goal window around t_g, s (the trainer task's).
            wrist_body: The body whose origin must reach the target (the trainer's right wrist).
            reach_sq_m2: λ of the paper's criterion (squared distance), m².
            strict_m: The strict criterion's radius, m.
        """
        self.model = load_model("mjx")
        self.data = mujoco.MjData(self.model)
        self._qadr = [
            int(self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n)])
            for n in JOINT_NAMES
        ]
        self._wrist = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, wrist_body)
        self.goal_time_s, self.window_s = goal_time_s, window_s
        self.reach_sq_m2, self.strict_m = reach_sq_m2, strict_m
        self.samples, self.t_last, self.max_tilt = 0, 0.0, 0.0
        self.min_error = math.inf

    def wrist_in_pelvis(self, q: np.ndarray) -> np.ndarray:
        """(3,) the wrist body's origin in the pelvis frame for joint positions ``q`` (29,)."""
        self.data.qpos[:] = 0.0
        self.data.qpos[3] = 1.0  # pelvis at the origin, identity orientation
        self.data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self._wrist].copy()

    def add(self, t_s: float, state: StateMsg) -> None:
        """Take one sample ``t_s`` seconds after the skill's clock started."""
        self.samples += 1
        self.t_last = max(self.t_last, t_s)
        self.max_tilt = max(self.max_tilt, tilt_of(state.imu_quat))
        if abs(t_s - self.goal_time_s) <= self.window_s:
            d = float(np.linalg.norm(self.wrist_in_pelvis(state.q) - state.object_pose[:3]))
            self.min_error = min(self.min_error, d)

    def outcome(self) -> SkillOutcome:
        """The run's :class:`SkillOutcome` so far."""
        err = None if math.isinf(self.min_error) else self.min_error
        return SkillOutcome(
            samples=self.samples,
            duration_s=self.t_last,
            upright=self.samples > 0 and self.max_tilt < UPRIGHT_TILT_RAD,
            max_tilt_rad=self.max_tilt,
            min_wrist_error_m=err,
            success=err is not None and err**2 <= self.reach_sq_m2,
            success_strict=err is not None and err <= self.strict_m,
        )
