"""Registered prior checkpoints: resolve ``PATH|ID``, load each pipeline once, describe them."""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from protos.api_prior import ModelInfo
from protos.errors import InvalidInput
from services.common.artifacts import ARTIFACT_ID_PATTERN, ArtifactKind, ArtifactStore

if TYPE_CHECKING:
    from services.prior.pipeline import PriorPipeline

__all__ = ["ModelRegistry", "RegisteredModel", "resolve_checkpoint"]


def resolve_checkpoint(store: ArtifactStore, value: str, field: str = "checkpoint") -> tuple[str, Path]:
    """``(id, directory)`` of a checkpoint given by id in the store or by path.

    An id (``<home>/checkpoints/<id>``) wins over a relative path of the same name; a path's id is
    its directory name.

    Raises:
        InvalidInput: neither names a checkpoint directory (one with a ``config.json``).
    """
    if ARTIFACT_ID_PATTERN.fullmatch(value) and store.exists(ArtifactKind.CHECKPOINTS, value):
        path = store.path(ArtifactKind.CHECKPOINTS, value)
        if (path / "config.json").is_file():
            return value, path.resolve()
    path = Path(value).expanduser()
    if (path / "config.json").is_file():
        return path.resolve().name, path.resolve()
    raise InvalidInput(
        field,
        f"{value!r} is neither a checkpoint id in {store.kind_dir('checkpoints')} nor a checkpoint directory",
    )


@dataclass(frozen=True)
class RegisteredModel:
    """One checkpoint the server can sample from."""

    id: str
    path: Path


class ModelRegistry:
    """The server's models: the first registered is the default; pipelines load on first use."""

    def __init__(self, store: ArtifactStore, checkpoints: Sequence[str]) -> None:
        models: dict[str, RegisteredModel] = {}
        for i, value in enumerate(checkpoints):
            mid, path = resolve_checkpoint(store, value, f"checkpoint[{i}]")
            if mid in models and models[mid].path != path:
                raise InvalidInput(f"checkpoint[{i}]", f"two checkpoints are called {mid!r}")
            models[mid] = RegisteredModel(mid, path)
        self.models = models
        """Registered models by id, in registration order."""
        self._pipelines: dict[str, PriorPipeline] = {}
        self._lock = threading.Lock()

    @property
    def default(self) -> str | None:
        """Id of the default model (None when none is registered)."""
        return next(iter(self.models), None)

    def get(self, model_id: str | None, field: str = "model") -> RegisteredModel:
        """A registered model by id (the default for None).

        Raises:
            InvalidInput: unknown id, or no model registered.
        """
        mid = model_id or self.default
        if mid is None or mid not in self.models:
            known = ", ".join(self.models) or "none (start the server with --checkpoint)"
            raise InvalidInput(field, f"unknown model {model_id!r}; registered: {known}")
        return self.models[mid]

    def pipeline(self, model_id: str) -> PriorPipeline:
        """The loaded pipeline of a registered model (loaded once, thread-safe)."""
        from services.prior.pipeline import load_pipeline

        with self._lock:
            if model_id not in self._pipelines:
                self._pipelines[model_id] = load_pipeline(self.models[model_id].path)
            return self._pipelines[model_id]

    def info(self) -> list[ModelInfo]:
        """Descriptions for ``GET /v1/models`` (read from each ``config.json``, nothing loaded)."""
        out = []
        for mid, m in self.models.items():
            cfg = json.loads((m.path / "config.json").read_text())
            out.append(
                ModelInfo(
                    id=mid,
                    path=str(m.path),
                    default=mid == self.default,
                    step=int(cfg.get("step", 0)),
                    text_encoder=str(cfg.get("text_encoder", "")),
                    config=dict(cfg.get("model", {})),
                )
            )
        return out
