"""Helpers of the prior server tests: settings on a temporary home, the shared JAX test cache, datasets."""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from protos.human import TextSpan
from protos.motion import feature_statistics
from protos.robot_dataset import DATASET_SCHEMA
from protos.trajectory import RobotTrajectory
from services.prior.batches.worker import enable_jax_cache
from services.prior.config import PriorSettings

JAX_TEST_CACHE = Path(
    os.environ.get("DREAMCTL_TEST_JAX_CACHE", Path.home() / ".cache" / "dreamctl-tests" / "jax")
)
"""Persistent JAX cache shared by test runs and the worker processes they start (as the retarget
tests'): F_post and the post-optimisation compile once per machine."""


def settings_for(home: Path, checkpoint: Path | str | None, **fields: Any) -> PriorSettings:
    """Prior settings on ``home`` with one registered checkpoint (or none) and a fresh queue prefix."""
    enable_jax_cache(JAX_TEST_CACHE)
    base: dict[str, Any] = {
        "home": home,
        "checkpoints": [] if checkpoint is None else [str(checkpoint)],
        "queue_prefix": f"t{uuid.uuid4().hex[:8]}",
        "jax_cache_dir": JAX_TEST_CACHE,
        "torch_threads": 1,
    }
    return PriorSettings(**(base | fields))


def write_dataset(root: Path, trajectory: RobotTrajectory, text: str) -> Path:
    """A one-shard robot-space dataset at ``root``: windows of ``trajectory``, all in ``train``.

    Laid out as the retarget service writes one (``protos.robot_dataset``): ``manifest.json``,
    ``stats.npz`` and a window pack, cut by the retarget service's own windowing.
    """
    from protos.api_retarget import ProcessingOptions
    from services.retarget.processing import process_trajectory
    from services.retarget.shards import write_pack

    opts = ProcessingOptions(window_frames=60, overlap_frames=20, min_frames=20)
    windows = process_trajectory(trajectory, "g1:demo/clip", opts, texts=[TextSpan(text)])
    n = len(windows)
    write_pack(root / "shards" / "shard_00000.npz", windows, ["g1:demo"] * n, [1.0] * n, ["train"] * n)
    mean, std = feature_statistics([w.features for w in windows])
    np.savez(root / "stats.npz", mean=mean, std=std)
    manifest = {"schema": DATASET_SCHEMA, "shards": [{"path": "shards/shard_00000.npz", "windows": n}]}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root
