"""Settings of the retarget service's queue, workers and API (env ``DREAMCTL_RETARGET_*``).

They extend ``config.RetargetSettings`` with the fields the dataset service needs; they belong
there, and move once that file is free to change (one settings class per service, STYLE.md).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.common.settings import JobQueueSettings
from services.retarget.config import RetargetSettings
from services.retarget.jit_cache import compilation_cache_dir

__all__ = ["QUEUE_KIND", "RetargetServiceSettings"]

QUEUE_KIND = "retarget"
"""The job stream of dataset items and finalisations (DESIGN.md: one stream per job kind)."""


class RetargetServiceSettings(RetargetSettings, JobQueueSettings):
    """Retarget service settings; its own fields read ``DREAMCTL_RETARGET_<FIELD>``."""

    model_config = RetargetSettings.model_config  # the env prefix (a second base would override it)

    claim_idle_ms: int = Field(default=30_000, ge=100)
    """A job whose worker stopped heartbeating for this long is re-claimed by another, ms
    (``services.common.queue``; 30 s rides out GC pauses and a slow first compilation)."""
    jax_cache_dir: Path | None = None
    """JAX's persistent compilation cache; None = ``<home>/cache/jax``. Share it between processes
    so that only the first one compiles (``services.retarget.jit_cache``)."""

    @property
    def compilation_cache(self) -> Path:
        """The JAX cache directory in force."""
        return (
            self.jax_cache_dir.expanduser().resolve()
            if self.jax_cache_dir
            else compilation_cache_dir(self.home)
        )
