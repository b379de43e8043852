"""The server's prior checkpoints: resolve ``PATH|ID``, find new ones in the store, load each once.

Checkpoints given at start-up (``--checkpoint``, by id or path) come first, and the first is the
default model. Any other *finished* prior checkpoint in ``<home>/checkpoints/<id>/`` — one that a
training job committed (``POST /v1/trainings``) or ``dreamctl prior train`` wrote — is found by id
when a request names it, and listed by :meth:`ModelRegistry.info`, without a restart. Checkpoints
are immutable once committed, so a loaded pipeline is kept for the life of the process.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protos.api_prior import ModelInfo
from protos.errors import InvalidInput
from services.common.artifacts import ARTIFACT_ID_PATTERN, ArtifactKind, ArtifactStore

if TYPE_CHECKING:
    from services.prior.sampling.pipeline import PriorPipeline

__all__ = [
    "CHECKPOINT_FORMAT",
    "ModelRegistry",
    "RegisteredModel",
    "is_finished_checkpoint",
    "resolve_checkpoint",
]

CHECKPOINT_FORMAT = "dreamctl.prior_checkpoint/1"
"""``format`` of a prior checkpoint's ``config.json`` (``services.prior.model.checkpoint``)."""

_WEIGHTS = ("model.safetensors", "stats.safetensors")
"""Files a checkpoint needs besides ``config.json`` to be sampled from."""


def _config(path: Path) -> dict[str, Any] | None:
    """The checkpoint's ``config.json``, or None when absent or not a JSON object."""
    try:
        cfg = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) else None


def is_finished_checkpoint(path: Path) -> bool:
    """Whether ``path`` holds a prior checkpoint that finished training.

    That is: a ``config.json`` of format :data:`CHECKPOINT_FORMAT`, the weights and statistics, and
    a step at or past the training steps it records (a checkpoint saved mid-training is not one).
    """
    cfg = _config(path)
    if cfg is None or cfg.get("format") != CHECKPOINT_FORMAT:
        return False
    if not all((path / name).is_file() for name in _WEIGHTS):
        return False
    planned = cfg.get("extra", {}).get("train", {}).get("steps")
    return planned is None or int(cfg.get("step", 0)) >= int(planned)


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
    """The server's models: start-up checkpoints first (the first is the default), then the store's.

    Thread-safe: routes look models up on the event loop while the batcher loads pipelines in its
    own thread.
    """

    def __init__(
        self,
        store: ArtifactStore,
        checkpoints: Sequence[str],
        device: str = "cpu",
        mixed_precision: bool = False,
    ) -> None:
        self.device = device
        """torch device the pipelines load on (``PriorSettings.device``)."""
        self.mixed_precision = mixed_precision
        """bf16 autocast of their transformers (``PriorSettings.mixed_precision``)."""
        models: dict[str, RegisteredModel] = {}
        for i, value in enumerate(checkpoints):
            mid, path = resolve_checkpoint(store, value, f"checkpoint[{i}]")
            if mid in models and models[mid].path != path:
                raise InvalidInput(f"checkpoint[{i}]", f"two checkpoints are called {mid!r}")
            models[mid] = RegisteredModel(mid, path)
        self.store = store
        """Where new checkpoints are looked for (``<home>/checkpoints``)."""
        self.models = models
        """Known models by id: the start-up ones in order, then those found in the store."""
        self.default: str | None = next(iter(models), None)
        """Id of the default model: the first start-up checkpoint (None when none was given)."""
        self._pipelines: dict[str, PriorPipeline] = {}
        self._lock = threading.Lock()  # guards ``models``: held briefly, also on the event loop
        self._load_lock = threading.Lock()  # guards ``_pipelines``: held while a pipeline loads

    def _find(self, model_id: str) -> RegisteredModel | None:
        """Register ``<home>/checkpoints/<model_id>`` if it is a finished checkpoint (lock held)."""
        if not ARTIFACT_ID_PATTERN.fullmatch(model_id):
            return None
        path = self.store.path(ArtifactKind.CHECKPOINTS, model_id)
        if not is_finished_checkpoint(path):
            return None
        model = RegisteredModel(model_id, path.resolve())
        self.models[model_id] = model
        return model

    def get(self, model_id: str | None, field: str = "model") -> RegisteredModel:
        """A model by id (the default for None), found in the store if not known yet.

        Raises:
            InvalidInput: unknown id, or None and no default model.
        """
        with self._lock:
            if model_id is None:
                if self.default is None:
                    raise InvalidInput(
                        field,
                        "no model; train one with POST /v1/trainings, then name it in "
                        f"{field.rsplit('.', 1)[-1]!r} (or start the server with --checkpoint)",
                    )
                return self.models[self.default]
            found = self.models.get(model_id) or self._find(model_id)
            if found is None:
                known = ", ".join(self.models) or "none"
                raise InvalidInput(
                    field,
                    f"unknown model {model_id!r}; known: {known} (a model of POST /v1/trainings is "
                    "known once its training succeeded)",
                )
            return found

    def pipeline(self, model_id: str) -> PriorPipeline:
        """The loaded pipeline of a known model (loaded once, thread-safe)."""
        from services.prior.sampling.pipeline import load_pipeline

        with self._lock:
            path = self.models[model_id].path
        with self._load_lock:
            if model_id not in self._pipelines:
                self._pipelines[model_id] = load_pipeline(
                    path, device=self.device, mixed_precision=self.mixed_precision
                )
            return self._pipelines[model_id]

    def info(self) -> list[ModelInfo]:
        """Descriptions for ``GET /v1/models``: every known model and every finished one in the store.

        Read from each ``config.json``; nothing is loaded.
        """
        with self._lock:
            for mid in self.store.list(ArtifactKind.CHECKPOINTS):
                if mid not in self.models:
                    self._find(mid)
            models = list(self.models.values())
        out = []
        for m in models:
            cfg = _config(m.path) or {}
            out.append(
                ModelInfo(
                    id=m.id,
                    path=str(m.path),
                    default=m.id == self.default,
                    step=int(cfg.get("step", 0)),
                    text_encoder=str(cfg.get("text_encoder", "")),
                    config=dict(cfg.get("model", {})),
                )
            )
        return out
