"""HTTP routes of the trainer service: training jobs (``/v1/jobs``). Routes only.

``POST /v1/jobs`` queues a job on the ``train`` stream, ``GET /v1/jobs/{id}`` reports it (iteration,
reward, success), ``GET /v1/jobs/{id}/policy`` downloads the exported policy (zip), ``DELETE
/v1/jobs/{id}`` cancels it. Workers (``dreamctl trainer worker``) train.
"""

from __future__ import annotations

from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Response

from protos.api import ErrorBody
from protos.api_trainer import TrainCurve, TrainJobRequest, TrainJobStatus
from services.common.app import ArtifactIdPath, add_job_routes, settings_dependency, store_service
from services.common.app import create_app as create_service_app
from services.common.redis_server import connect
from services.common.settings import load_settings
from services.trainer.config import TrainerSettings
from services.trainer.jobs import TrainJobs

__all__ = ["create_app", "router"]


SettingsDep = Annotated[TrainerSettings, Depends(settings_dependency(TrainerSettings))]


def get_jobs(request: Request, settings: SettingsDep) -> TrainJobs:
    """The app's :class:`TrainJobs`, connected to Redis on first use."""
    return store_service(request, "train_jobs", TrainJobs, settings)


JobsDep = Annotated[TrainJobs, Depends(get_jobs)]

router = APIRouter(prefix="/jobs", tags=["jobs"])

_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody, "description": "No such job"}}

_POLICY_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/zip": {}}},
    409: {"model": ErrorBody, "description": "No exported policy yet"},
    **_NOT_FOUND,
}


def _missing(job_id: str) -> HTTPException:
    return HTTPException(
        404, {"message": f"no training job {job_id!r}", "code": "not_found", "field": "job_id"}
    )


@router.post("", response_model=TrainJobStatus, status_code=202)
def submit_job(body: TrainJobRequest, jobs: JobsDep) -> TrainJobStatus:
    """Queue a training job (idempotent on ``job_id``)."""
    return jobs.status(jobs.submit(body))


add_job_routes(router, "", get_jobs, TrainJobStatus, "training job")


@router.get(
    "/{job_id}/policy",
    response_class=Response,
    responses=_POLICY_RESPONSES,
)
def download_policy(job_id: ArtifactIdPath, jobs: JobsDep) -> Response:
    """The exported policy directory as a zip (policy.pt, policy.onnx, their .json, reference.npz)."""
    try:
        data = jobs.policy_archive(job_id)
    except KeyError:
        raise _missing(job_id) from None
    except FileNotFoundError:
        raise HTTPException(
            409,
            {"message": f"job {job_id!r} has no exported policy yet", "code": "conflict", "field": "job_id"},
        ) from None
    headers = {"Content-Disposition": f'attachment; filename="{job_id}-policy.zip"'}
    return Response(data, media_type="application/zip", headers=headers)


@router.get("/{job_id}/curve", response_model=TrainCurve, responses=_NOT_FOUND)
def get_curve(
    job_id: ArtifactIdPath, jobs: JobsDep, max_points: Annotated[int, Query(ge=2, le=10_000)] = 200
) -> TrainCurve:
    """The learning curve (reward, success ratio, control error per iteration), subsampled."""
    try:
        return jobs.curve(job_id, max_points)
    except KeyError:
        raise _missing(job_id) from None


@router.get(
    "/{job_id}/video",
    response_class=Response,
    responses={200: {"content": {"image/gif": {}}}, 409: {"model": ErrorBody}, **_NOT_FOUND},
)
def download_video(job_id: ArtifactIdPath, jobs: JobsDep) -> Response:
    """The evaluation rollout GIF (a job submitted with ``video: true``, once it finished)."""
    if jobs.get(job_id) is None:
        raise _missing(job_id)
    path = jobs.video_path(job_id)
    if not path.is_file():
        raise HTTPException(
            409, {"message": f"job {job_id!r} has no rollout video", "code": "conflict", "field": "job_id"}
        )
    return Response(path.read_bytes(), media_type="image/gif")


def create_app(settings: TrainerSettings | None = None) -> FastAPI:
    """The trainer service app (``dreamctl serve trainer``)."""
    settings = settings or load_settings(TrainerSettings)
    clients: list[redis.Redis] = []

    def ready() -> bool:
        if not clients:
            clients.append(connect(settings.redis_url, settings.home))
        return bool(clients[0].ping())

    return create_service_app("trainer", settings, [router], readiness=ready)
