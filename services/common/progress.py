"""Training progress logs: one JSON object per line, appended by a worker, read by its API.

Both training services (the prior's ``/v1/trainings`` and the trainer's ``/v1/jobs``) keep one in
their run directory; a resumed job drops the lines past the checkpoint it resumes from, and curves
are served evenly subsampled.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from services.common.artifacts import atomic_write_bytes

__all__ = ["ProgressLog", "subsample"]

T = TypeVar("T")


def subsample(points: Sequence[T], limit: int) -> list[T]:
    """At most ``limit`` of ``points``, evenly spaced, the first and the last always kept."""
    if len(points) <= limit:
        return list(points)
    keep = np.unique(np.linspace(0, len(points) - 1, limit).round().astype(int))
    return [points[i] for i in keep]


class ProgressLog:
    """A ``progress.jsonl`` whose lines all carry the ``required`` keys (the first one counts)."""

    def __init__(self, path: Path, required: tuple[str, ...] = ("step",)) -> None:
        self.path = path
        """The file."""
        self.required = required
        """Keys a line must have to count; ``required[0]`` orders lines (step, iteration)."""

    def read(self) -> list[dict[str, Any]]:
        """Every complete line, in order (a line torn by a killed worker is skipped)."""
        if not self.path.is_file():
            return []
        entries = []
        for line in self.path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict) and all(k in entry for k in self.required):
                entries.append(entry)
        return entries

    def last(self) -> dict[str, Any]:
        """The newest complete line ({} when there is none)."""
        entries = self.read()
        return entries[-1] if entries else {}

    def append(self, entry: dict[str, Any]) -> None:
        """Add one line."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")

    def keep_until(self, last: int) -> list[dict[str, Any]]:
        """Drop the lines past ``last`` (the checkpoint a resumed job starts from); returns the rest."""
        key = self.required[0]
        kept = [e for e in self.read() if int(e[key]) <= last]
        atomic_write_bytes(self.path, "".join(json.dumps(e) + "\n" for e in kept).encode())
        return kept
