"""``POST /v1/trainings``, ``GET`` and ``DELETE /v1/trainings/{id}``: prior trainings as queued jobs."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response

from protos.api import ErrorBody
from protos.api_prior import (
    PriorTrainRequest,
    PriorTrainStatus,
)
from services.common.app import add_job_routes
from services.prior.api.deps import TrainingsDep, get_trainings
from services.prior.training.jobs import TrainingConflict

__all__ = ["router"]


router = APIRouter()


@router.post(
    "/trainings",
    response_model=PriorTrainStatus,
    status_code=202,
    tags=["trainings"],
    responses={
        200: {"model": PriorTrainStatus, "description": "The same training exists"},
        409: {"model": ErrorBody, "description": "Clashes with another training or checkpoint"},
    },
)
def create_training(body: PriorTrainRequest, service: TrainingsDep, response: Response) -> PriorTrainStatus:
    """Queue the training of a new prior (idempotent: the same request answers 200 with its job)."""
    try:
        job_id, created = service.submit(body)
    except TrainingConflict as exc:
        raise HTTPException(409, {"message": str(exc), "code": "conflict", "field": exc.field}) from None
    if not created:
        response.status_code = 200
    return service.status(job_id)


add_job_routes(router, "/trainings", get_trainings, PriorTrainStatus, "training", tags=["trainings"])
