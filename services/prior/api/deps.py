"""Dependencies the prior server's routes declare.

Settings, the model registry, the request batcher, the batch and training services.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request

from protos.api_prior import (
    NPZ_MEDIA_TYPE,
)
from services.common.app import settings_dependency, store_service
from services.prior.api.model_registry import ModelRegistry
from services.prior.batches.jobs import BatchesService
from services.prior.config import PriorSettings
from services.prior.sampling.request_batcher import DynamicBatcher
from services.prior.training.jobs import TrainingsService

__all__ = [
    "NPZ_RESPONSE",
    "BatcherDep",
    "BatchesDep",
    "RegistryDep",
    "SettingsDep",
    "TrainingsDep",
    "get_batcher",
    "get_batches",
    "get_registry",
    "get_trainings",
    "wants_npz",
]


SettingsDep = Annotated[PriorSettings, Depends(settings_dependency(PriorSettings))]


def get_registry(request: Request) -> ModelRegistry:
    """The app's model registry."""
    registry: ModelRegistry = request.app.state.registry
    return registry


def get_batcher(request: Request) -> DynamicBatcher:
    """The app's dynamic batcher (started by the app's lifespan; 503 before)."""
    batcher: DynamicBatcher | None = getattr(request.app.state, "batcher", None)
    if batcher is None:
        raise HTTPException(503, {"message": "the sampler is not running yet", "code": "unavailable"})
    return batcher


def get_batches(request: Request, settings: SettingsDep) -> BatchesService:
    """The app's ``BatchesService``, connected to Redis on first use."""
    return store_service(request, "batches", BatchesService, settings)


def get_trainings(request: Request, settings: SettingsDep) -> TrainingsService:
    """The app's ``TrainingsService``, connected to Redis on first use."""
    return store_service(request, "trainings", TrainingsService, settings)


RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]


BatcherDep = Annotated[DynamicBatcher, Depends(get_batcher)]


BatchesDep = Annotated[BatchesService, Depends(get_batches)]


TrainingsDep = Annotated[TrainingsService, Depends(get_trainings)]


def wants_npz(request: Request) -> bool:
    """Whether the client asked for npz (``Accept: application/x-npz``)."""
    return NPZ_MEDIA_TYPE in request.headers.get("accept", "")


NPZ_RESPONSE: dict[int | str, dict[str, Any]] = {200: {"content": {NPZ_MEDIA_TYPE: {}}}}
