"""HTTP routes of the retarget service: dataset builds (``/v1/datasets``). Routes only.

``POST /v1/datasets`` plans and submits a build (``builds.DatasetsService.create``), ``GET
/v1/datasets/{id}`` reports it, ``GET /v1/datasets`` lists them. Workers
(``dreamctl retarget worker``) do the work; this process only talks to Redis and the store.
"""

from __future__ import annotations

from typing import Annotated

import redis
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, Response

from protos.api import ErrorBody
from protos.api_retarget import CreateDatasetRequest, CreateDatasetResponse, DatasetList, DatasetStatus
from services.common.app import ArtifactIdPath, settings_dependency, store_service
from services.common.app import create_app as create_service_app
from services.common.redis_server import connect
from services.common.settings import load_settings
from services.retarget.builds import DatasetExists, DatasetsService
from services.retarget.service_config import RetargetServiceSettings

__all__ = ["create_app", "router"]


SettingsDep = Annotated[RetargetServiceSettings, Depends(settings_dependency(RetargetServiceSettings))]


def get_service(request: Request, settings: SettingsDep) -> DatasetsService:
    """The app's ``DatasetsService``, connected to Redis on first use."""
    return store_service(request, "datasets", DatasetsService, settings)


ServiceDep = Annotated[DatasetsService, Depends(get_service)]

router = APIRouter(prefix="/datasets", tags=["datasets"])


@router.post(
    "",
    response_model=CreateDatasetResponse,
    status_code=201,
    responses={200: {"model": CreateDatasetResponse}, 409: {"model": ErrorBody, "description": "Conflict"}},
)
def create_dataset(
    body: CreateDatasetRequest, service: ServiceDep, response: Response
) -> CreateDatasetResponse:
    """Plan a build from its sources and enqueue one job per file (idempotent: 200 if it existed)."""
    try:
        created = service.create(body)
    except DatasetExists as exc:
        raise HTTPException(409, {"message": str(exc), "code": "conflict", "field": "body.name"}) from None
    if not created.created:
        response.status_code = 200
    return created


@router.get("", response_model=DatasetList)
def list_datasets(service: ServiceDep) -> DatasetList:
    """Every dataset build, newest first."""
    return service.list()


@router.get("/{dataset_id}", response_model=DatasetStatus)
def get_dataset(dataset_id: ArtifactIdPath, service: ServiceDep) -> DatasetStatus:
    """Status, progress, counts and failures of one build."""
    try:
        return service.status(dataset_id)
    except KeyError:
        raise HTTPException(404, {"message": f"no dataset {dataset_id!r}", "code": "not_found"}) from None


def create_app(settings: RetargetServiceSettings | None = None) -> FastAPI:
    """The retarget service app (``dreamctl serve retarget``)."""
    settings = settings or load_settings(RetargetServiceSettings)

    clients: list[redis.Redis] = []

    def ready() -> bool:
        if not clients:
            clients.append(connect(settings.redis_url, settings.home))
        return bool(clients[0].ping())

    return create_service_app("retarget", settings, [router], readiness=ready)
