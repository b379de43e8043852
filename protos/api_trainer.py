"""HTTP schemas of the trainer service (``/v1/jobs``): training job requests and status."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protos.api import DEVICE_PATTERN
from protos.jobs import JobStatus
from protos.tasks import TASK_NAMES

__all__ = [
    "DEVICE_PATTERN",
    "CurvePoint",
    "PhysicsBackendName",
    "TrainCurve",
    "TrainJobRequest",
    "TrainJobStatus",
]

_ID = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
MAX_LEAD_S = 30.0
"""Longest lead before t_g, s: three times the longest prior clip (10 s)."""
TrainerTaskName = Literal[(*TASK_NAMES, "none")]  # type: ignore[valid-type]
"""A trainer task: one of ``protos.tasks.TASK_NAMES`` or ``none`` (an enum in the schema)."""
LeadS = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=MAX_LEAD_S)]
StepCount = Annotated[int, Field(ge=0, le=10_000_000)]
PhysicsBackendName = Literal["mujoco", "mjx", "warp"]
"""The trainer env's physics backends (``services.trainer.physics``), default first."""


class TrainJobRequest(BaseModel):
    """Body of ``POST /v1/jobs``: exactly one of ``batch_id`` and ``references``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    task: TrainerTaskName
    """Trainer task: one of ``protos.tasks.TASK_NAMES`` or ``none`` (tracking only)."""
    batch_id: str | None = Field(default=None, pattern=_ID)
    """A reference batch of the prior server (``GET {prior_url}/v1/batches/{id}/trajectories``)."""
    references: str | None = Field(default=None, min_length=1)
    """A directory of RobotTrajectory ``.npz`` files under the data roots."""
    iterations: int = Field(default=500, ge=1, le=100_000)
    """PPO iterations."""
    num_envs: int = Field(default=256, ge=1, le=4096)
    """Parallel environments."""
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    """Random seed."""
    job_id: str | None = Field(default=None, pattern=_ID)
    """Idempotency key: the same id again returns the existing job."""
    mode: Literal["autonomous", "tracking"] = "autonomous"
    """``autonomous``: the paper's policy (proprioception + task goal + clock in, no reference;
    run from a task command); ``tracking``: the reference-conditioned residual variant (not the
    paper's; the gateway replays its reference)."""
    goal_focus: float | None = Field(default=None, ge=0.0, le=1.0)
    """Fraction of episodes started shortly before the clip's t_g (default: the env's, 0: starts
    are failure-adaptive over the whole clip)."""
    goal_lead_s: tuple[LeadS, LeadS] | None = None
    """(lo, hi) lead of those starts before t_g, s (default: the env's, 0.7–2.5)."""
    push_ramp_steps: StepCount | None = None
    """Push curriculum: policy steps per env over which pushes grow from 0 to the task's velocity
    (default: the env's, 0: full pushes from the start; the evaluation always pushes fully)."""
    step_clamp_ramp_steps: tuple[StepCount, StepCount] | None = None
    """Step-clamp curriculum (start, end), policy steps per env: no target step clamp before start,
    the gateway's from end, shrinking in between (default: the gateway's clamp from the first step;
    the evaluation always clamps as the gateway does)."""
    root_cutoff_hz: float | None = Field(default=None, gt=0.0, le=100.0, allow_inf_nan=False)
    """Low-pass cutoff of the references' pelvis position and orientation, Hz (default: the
    joints' 8 Hz; 2 Hz calms the prior's pelvis wobble, docs/trainer.md)."""
    eval_envs: int = Field(default=0, ge=0, le=1000)
    """After export, evaluate over this many randomised environments (0: no evaluation)."""
    eval_start_lead_s: float | None = Field(default=None, gt=0.0, le=MAX_LEAD_S)
    """Evaluation episodes start this long before t_g (default: at the clip's first frame)."""
    video: bool = False
    """With an evaluation, render its first environment's episode (``GET /v1/jobs/{id}/video``)."""
    backend: PhysicsBackendName = "mujoco"
    """Physics backend: ``mujoco`` (MuJoCo C on CPU threads), ``mjx`` (MuJoCo's JAX port) or
    ``warp`` (MuJoCo Warp); the server refuses one it cannot run (422 naming ``backend``)."""
    device: str = Field(default="cpu", pattern=DEVICE_PATTERN)
    """Where torch (and ``mjx``'s physics) runs: ``cpu``, ``cuda`` or ``cuda:<index>``; the server
    refuses a CUDA device its torch lacks (422 naming ``device``)."""

    @field_validator("goal_lead_s")
    @classmethod
    def _lead(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not 0.0 < value[0] <= value[1] <= 30.0:
            raise ValueError(f"must be 0 < lo <= hi <= 30, got {list(value)}")
        return value

    @field_validator("step_clamp_ramp_steps")
    @classmethod
    def _ramp(cls, value: tuple[int, int] | None) -> tuple[int, int] | None:
        if value is not None and not value[0] <= value[1]:
            raise ValueError(f"must be start <= end, got {list(value)}")
        return value

    @model_validator(mode="after")
    def _one_source(self) -> TrainJobRequest:
        if (self.batch_id is None) == (self.references is None):
            raise ValueError("give exactly one of batch_id and references")
        if self.video and self.eval_envs == 0:
            raise ValueError("video needs an evaluation (eval_envs > 0)")
        if self.eval_start_lead_s is not None and self.task == "none":
            raise ValueError("eval_start_lead_s needs a task with an interaction time")
        return self


class TrainJobStatus(BaseModel):
    """``GET /v1/jobs/{id}``."""

    id: str
    """Job id (also the run and policy artifact id)."""
    status: JobStatus
    """Queue status."""
    task: str
    """Task name."""
    iterations: int
    """Requested PPO iterations."""
    iteration: int | None = None
    """Last finished iteration (0-based), None before the first."""
    env_steps: int = 0
    """Environment steps so far."""
    mean_reward: float | None = None
    """Mean per-step reward of the last iteration."""
    success_ratio: float | None = None
    """Success ratio of the last iteration's eligible episodes."""
    progress: float = Field(default=0.0, ge=0.0, le=1.0)
    """Fraction done."""
    attempts: int = 0
    """Worker attempts so far (a reclaimed job resumes from its checkpoint)."""
    message: str = ""
    """Latest progress message."""
    error: str | None = None
    """Last error."""
    policy_url: str | None = None
    """Where to download the exported policy once the job succeeded."""
    evaluation: dict[str, Any] | None = None
    """The post-training evaluation (``dreamctl trainer eval``'s JSON) once it ran."""
    video_url: str | None = None
    """Where to download the evaluation rollout GIF once it was rendered."""


class CurvePoint(BaseModel):
    """One PPO iteration of a job's learning curve."""

    iteration: int
    env_steps: int
    mean_reward: float
    success_ratio: float | None = None
    """Success ratio of the iteration's eligible episodes (None: none finished)."""
    control_error_m: float | None = None
    """Mean control error of those episodes, m."""
    iteration_s: float | None = None
    """Wall-clock of the iteration, s."""


class TrainCurve(BaseModel):
    """``GET /v1/jobs/{id}/curve``: the learning curve, evenly subsampled."""

    id: str
    iterations: int
    """Iterations recorded so far."""
    points: list[CurvePoint]
