"""Settings of the prior server and its batch workers (env ``DREAMCTL_PRIOR_*``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import NoDecode

from protos.api_prior import MAX_SAMPLES_PER_REQUEST
from services.common.devices import DEVICE_PATTERN
from services.common.settings import JobQueueSettings

__all__ = ["QUEUE_KIND", "TRAIN_QUEUE_KIND", "PriorSettings"]

QUEUE_KIND = "prior-batch"
"""The job stream of reference batches (DESIGN.md: one stream per job kind)."""
TRAIN_QUEUE_KIND = "prior-train"
"""The job stream of prior trainings (``POST /v1/trainings``, ``dreamctl prior train-worker``)."""


class PriorSettings(JobQueueSettings):
    """Prior service settings; its own fields read ``DREAMCTL_PRIOR_<FIELD>``."""

    model_config = JobQueueSettings.model_config | {"env_prefix": "DREAMCTL_PRIOR_"}

    checkpoints: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Checkpoints to register: directories or ids under ``<home>/checkpoints`` (comma-separated in
    the environment; ``--checkpoint`` on the command line). The first is the default model."""
    batch_window_ms: float = Field(default=10.0, ge=0.0, le=1000.0)
    """How long the first request of a forward pass waits for others to share it, ms: 10 ms is
    small next to one pass (~0.5 s for 4 samples of 6 s on a 2-core CPU), large enough to catch
    clients that fire together."""
    max_batch_samples: int = Field(default=64, ge=1, le=1024)
    """Most samples in one shared forward pass (memory and latency bound)."""
    max_queue: int = Field(default=64, ge=1, le=10_000)
    """Requests waiting for a forward pass beyond which new ones get 429."""
    retry_after_s: int = Field(default=1, ge=1, le=3600)
    """``Retry-After`` of a 429, s."""
    max_samples_per_request: int = Field(default=MAX_SAMPLES_PER_REQUEST, ge=1, le=MAX_SAMPLES_PER_REQUEST)
    """Most samples per synchronous request."""
    torch_threads: int | None = Field(default=None, ge=1, le=256)
    """torch intra-op threads of the server / worker (None: torch's choice)."""
    device: str = Field(default="cpu", pattern=DEVICE_PATTERN)
    """torch device of the server's, batch workers' and train workers' models: ``cpu``, ``cuda``,
    ``cuda:N`` (``DREAMCTL_PRIOR_DEVICE``; a worker pinned to one GPU: ``cuda:1``)."""
    mixed_precision: bool = False
    """bf16 autocast for the transformer's forward (sampling and training; guidance float32)."""
    train_save_every_s: float = Field(default=60.0, ge=1.0, le=86_400.0)
    """A training job also saves its checkpoint this often, s, whatever the preset's step interval
    (a re-claimed job resumes there): 60 s loses at most a minute of a killed worker's training
    (the ``demo`` preset saves every 400 steps, ~6 min on a 2-core CPU) for one ~10 MB write of
    weights, EMA and optimiser state (``demo`` model) a minute."""
    train_cancel_poll_s: float = Field(default=1.0, ge=0.05, le=60.0)
    """How often a training job checks whether it was cancelled (one Redis round trip), s."""

    jax_cache_dir: Path | None = None
    """JAX's persistent compilation cache (F_post and post-optimisation); None = ``<home>/cache/jax``,
    the directory retargeting uses. Shared by processes, so only the first one compiles."""

    @property
    def compilation_cache(self) -> Path:
        """The JAX cache directory in force."""
        return (self.jax_cache_dir or self.home / "cache" / "jax").expanduser().resolve()

    @field_validator("checkpoints", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return value
