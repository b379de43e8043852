"""HTTP schemas of the trainer service (``/v1/jobs``): training job requests and status."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protos.jobs import JobStatus
from protos.tasks import TASK_NAMES

__all__ = ["TrainJobRequest", "TrainJobStatus"]

_ID = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"


class TrainJobRequest(BaseModel):
    """Body of ``POST /v1/jobs``: exactly one of ``batch_id`` and ``references``."""

    model_config = ConfigDict(extra="forbid")

    task: str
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

    @field_validator("task")
    @classmethod
    def _known_task(cls, value: str) -> str:
        if value not in (*TASK_NAMES, "none"):
            raise ValueError(f"unknown task {value!r} (known: {', '.join((*TASK_NAMES, 'none'))})")
        return value

    @model_validator(mode="after")
    def _one_source(self) -> TrainJobRequest:
        if (self.batch_id is None) == (self.references is None):
            raise ValueError("give exactly one of batch_id and references")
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
