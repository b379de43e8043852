"""Helpers of the prior server tests: settings on a temporary home, the shared JAX test cache."""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

from services.prior.config import PriorSettings
from services.prior.worker import enable_jax_cache

JAX_TEST_CACHE = Path(
    os.environ.get("DREAMCTL_TEST_JAX_CACHE", Path.home() / ".cache" / "dreamctl-tests" / "jax")
)
"""Persistent JAX cache shared by test runs and the worker processes they start (as the retarget
tests'): F_post and the post-optimisation compile once per machine."""


def settings_for(home: Path, checkpoint: Path | str, **fields: Any) -> PriorSettings:
    """Prior settings on ``home`` with one registered checkpoint and a fresh queue prefix."""
    enable_jax_cache(JAX_TEST_CACHE)
    base: dict[str, Any] = {
        "home": home,
        "checkpoints": [str(checkpoint)],
        "queue_prefix": f"t{uuid.uuid4().hex[:8]}",
        "jax_cache_dir": JAX_TEST_CACHE,
        "torch_threads": 1,
    }
    return PriorSettings(**(base | fields))
