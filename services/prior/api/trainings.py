"""``POST /v1/trainings``, ``GET`` and ``DELETE /v1/trainings/{id}``: prior trainings as queued jobs."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Response

from protos.api import ErrorBody
from protos.api_prior import (
    PriorTrainRequest,
    PriorTrainStatus,
)
from services.common.app import ArtifactIdPath
from services.prior.api.deps import TrainingsDep
from services.prior.training.jobs import TrainingConflict

__all__ = ["router"]


router = APIRouter()


_TRAINING_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such training"}
}


def _no_training(job_id: str) -> HTTPException:
    return HTTPException(404, {"message": f"no training {job_id!r}", "code": "not_found", "field": "job_id"})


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


@router.get(
    "/trainings/{job_id}", response_model=PriorTrainStatus, tags=["trainings"], responses=_TRAINING_NOT_FOUND
)
def get_training(job_id: ArtifactIdPath, service: TrainingsDep) -> PriorTrainStatus:
    """Status, step, latest loss and the (subsampled) loss curve of a training."""
    try:
        return service.status(job_id)
    except KeyError:
        raise _no_training(job_id) from None


@router.delete(
    "/trainings/{job_id}", response_model=PriorTrainStatus, tags=["trainings"], responses=_TRAINING_NOT_FOUND
)
def cancel_training(job_id: ArtifactIdPath, service: TrainingsDep) -> PriorTrainStatus:
    """Cancel a queued or running training (its worker saves a checkpoint and stops)."""
    try:
        service.cancel(job_id)
        return service.status(job_id)
    except KeyError:
        raise _no_training(job_id) from None
