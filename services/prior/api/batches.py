"""Reference batches: ``POST /v1/batches``, ``GET /v1/batches/{id}``, ``…/trajectories`` (JSON or npz)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response

from protos.api import ErrorBody
from protos.api_prior import (
    NPZ_MEDIA_TYPE,
    BatchCreated,
    BatchStatus,
    BatchTrajectory,
    CreateBatchRequest,
    FilterResult,
    PageInfo,
    TrajectoryPage,
    encode_page_npz,
)
from services.common.app import ArtifactIdPath
from services.prior.api.deps import NPZ_RESPONSE, BatchesDep, RegistryDep, wants_npz
from services.prior.sampling.serving import (
    trajectory_arrays,
)

__all__ = ["router"]


router = APIRouter()


@router.post(
    "/batches",
    response_model=BatchCreated,
    status_code=201,
    tags=["batches"],
    responses={200: {"model": BatchCreated}},
)
def create_batch(
    body: CreateBatchRequest, registry: RegistryDep, service: BatchesDep, response: Response
) -> BatchCreated:
    """Queue a reference batch (idempotent: the same request answers 200 with the same id)."""
    created = service.create(body, registry.get(body.model, "body.model"))
    if not created.created:
        response.status_code = 200
    return created


def _not_found(bid: str) -> HTTPException:
    return HTTPException(404, {"message": f"no batch {bid!r}", "code": "not_found", "field": "batch_id"})


@router.get("/batches/{batch_id}", response_model=BatchStatus, tags=["batches"])
def get_batch(batch_id: ArtifactIdPath, service: BatchesDep, request: Request) -> BatchStatus:
    """Progress, acceptance rate and per-filter rejection counts."""
    try:
        status = service.status(batch_id)
    except KeyError:
        raise _not_found(batch_id) from None
    if status.acceptance_rate is not None:
        request.app.state.prior_metrics["acceptance"].labels(task=status.task).set(status.acceptance_rate)
    return status


@router.get(
    "/batches/{batch_id}/trajectories",
    response_model=TrajectoryPage,
    tags=["batches"],
    responses={**NPZ_RESPONSE, 409: {"model": ErrorBody, "description": "Conflict"}},
)
def get_batch_trajectories(
    batch_id: ArtifactIdPath,
    service: BatchesDep,
    request: Request,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> Response:
    """A page of a finished batch's accepted trajectories (JSON, or npz for ``Accept: application/x-npz``)."""
    try:
        total, rows = service.page(batch_id, offset, limit)
    except KeyError:
        raise _not_found(batch_id) from None
    except LookupError:
        raise HTTPException(
            409,
            {"message": f"batch {batch_id!r} is not finished yet", "code": "not_ready", "field": "batch_id"},
        ) from None
    nxt = offset + len(rows) if offset + len(rows) < total else None
    if wants_npz(request):  # arrays as arrays: no JSON page is built
        info = PageInfo(batch=batch_id, offset=offset, limit=limit, total=total, next_offset=nxt)
        return Response(encode_page_npz(info, rows), media_type=NPZ_MEDIA_TYPE)
    items = [
        BatchTrajectory(
            index=i,
            trajectory=trajectory_arrays(t),
            instance=dict(t.meta.get("task", {})),
            filters=[FilterResult.model_validate(f) for f in t.meta.get("filters", [])],
        )
        for i, t in rows
    ]
    page = TrajectoryPage(
        batch=batch_id, offset=offset, limit=limit, total=total, next_offset=nxt, items=items
    )
    return Response(page.model_dump_json(), media_type="application/json")
