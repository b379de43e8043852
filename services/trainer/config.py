"""Settings of the trainer service, its workers and API (env ``DREAMCTL_TRAINER_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.common.progress import ProgressLog
from services.common.settings import JobQueueSettings

__all__ = ["QUEUE_KIND", "TrainerSettings", "progress_log"]

QUEUE_KIND = "train"
"""The job stream of training jobs (DESIGN.md: one stream per job kind)."""


def progress_log(run_dir: Path) -> ProgressLog:
    """A run's ``progress.jsonl``: one :class:`~services.trainer.train.Progress` per iteration."""
    return ProgressLog(run_dir / "progress.jsonl", ("iteration",))


class TrainerSettings(JobQueueSettings):
    """Trainer settings; its own fields read ``DREAMCTL_TRAINER_<FIELD>``."""

    model_config = JobQueueSettings.model_config | {"env_prefix": "DREAMCTL_TRAINER_"}

    prior_url: str = "http://127.0.0.1:8102"
    """Base URL of the prior server that reference batches are pulled from."""
    threads: int = Field(default=2, ge=1, le=256)
    """Physics threads per training job."""
    steps_per_env: int = Field(default=24, ge=1, le=1000)
    """PPO rollout length per iteration."""
    save_interval: int = Field(default=10, ge=1)
    """Checkpoint every N iterations (what a reclaimed job can lose)."""
    http_timeout_s: float = Field(default=30.0, gt=0)
    """Timeout of one request to the prior server, s."""
