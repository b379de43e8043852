"""Settings of the trainer service, its workers and API (env ``DREAMCTL_TRAINER_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.common.progress import ProgressLog
from services.common.settings import CommonSettings

__all__ = ["QUEUE_KIND", "TrainerSettings", "progress_log"]

QUEUE_KIND = "train"
"""The job stream of training jobs (DESIGN.md: one stream per job kind)."""


def progress_log(run_dir: Path) -> ProgressLog:
    """A run's ``progress.jsonl``: one :class:`~services.trainer.train.Progress` per iteration."""
    return ProgressLog(run_dir / "progress.jsonl", ("iteration",))


class TrainerSettings(CommonSettings):
    """Trainer settings; its own fields read ``DREAMCTL_TRAINER_<FIELD>``."""

    model_config = CommonSettings.model_config | {"env_prefix": "DREAMCTL_TRAINER_"}

    prior_url: str = "http://127.0.0.1:8102"
    """Base URL of the prior server that reference batches are pulled from."""
    queue_prefix: str = Field(default="dreamctl", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
    """Prefix of every Redis key of the service (tests use their own to share one server)."""
    claim_idle_ms: int = Field(default=60_000, ge=100)
    """A job whose worker stopped heart-beating this long is re-claimed (and resumes), ms."""
    max_attempts: int = Field(default=3, ge=1, le=100)
    """Attempts per job before it is dead-lettered."""
    block_ms: int = Field(default=2000, ge=10, le=60_000)
    """How long a worker's read waits for a job, ms."""
    threads: int = Field(default=2, ge=1, le=256)
    """Physics threads per training job."""
    steps_per_env: int = Field(default=24, ge=1, le=1000)
    """PPO rollout length per iteration."""
    save_interval: int = Field(default=10, ge=1)
    """Checkpoint every N iterations (what a reclaimed job can lose)."""
    http_timeout_s: float = Field(default=30.0, gt=0)
    """Timeout of one request to the prior server, s."""
