"""HTTP routes of the prior server (``dreamctl serve prior``). Routes only.

``GET /v1/models``, ``GET /v1/tasks[/{name}]``, ``POST /v1/samples`` (dynamic batching,
``services.prior.sampling.request_batcher``), ``POST /v1/batches``, ``GET /v1/batches/{id}`` and
``GET /v1/batches/{id}/trajectories``, ``POST /v1/trainings``, ``GET`` and ``DELETE
/v1/trainings/{id}``; ``GET /v1/robot[/meshes/{file}]`` (the G1 the page draws,
``services.prior.api.web``). Schemas: ``protos.api_prior``; batch work is done by ``dreamctl prior worker``
processes and trainings by ``dreamctl prior train-worker`` processes: this process only talks to
Redis and the store for them. A model a training commits is served by id at once.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from prometheus_client import Counter, Gauge, Histogram
from pydantic_core import to_jsonable_python

from protos.api import ErrorBody
from protos.api_prior import (
    NPZ_MEDIA_TYPE,
    BatchCreated,
    BatchStatus,
    BatchTrajectory,
    CreateBatchRequest,
    FilterResult,
    ModelList,
    PageInfo,
    PriorTrainRequest,
    PriorTrainStatus,
    SampleRequest,
    SampleResponse,
    TaskInfo,
    TaskList,
    TrajectoryPage,
    encode_page_npz,
)
from services.common.app import ArtifactIdPath, metrics_registry, settings_dependency, store_service
from services.common.app import create_app as create_service_app
from services.common.artifacts import ArtifactStore
from services.common.redis_server import connect
from services.common.settings import load_settings, public_path
from services.prior.api.model_registry import ModelRegistry
from services.prior.api.web import mount_web, robot_router
from services.prior.batches.jobs import BatchesService
from services.prior.config import PriorSettings
from services.prior.sampling.request_batcher import DynamicBatcher, QueueFull
from services.prior.sampling.serving import (
    BatchOutcome,
    Prepared,
    answer,
    answer_npz,
    merge_outcomes,
    next_round,
    prepare,
    run_batch,
    trajectory_arrays,
)
from services.prior.tasks import TASKS, TaskTemplate
from services.prior.training.jobs import TrainingConflict, TrainingsService

__all__ = ["create_app", "router"]

SettingsDep = Annotated[PriorSettings, Depends(settings_dependency(PriorSettings))]

PUBLIC_READS = ("/v1/tasks", "/v1/robot")
"""Reads that stay open with ``DREAMCTL_API_READ_TOKEN``: the task templates and the G1 model ship
with the code (no artifact, no job status); the page needs them before a token is entered."""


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

router = APIRouter()


def _wants_npz(request: Request) -> bool:
    return NPZ_MEDIA_TYPE in request.headers.get("accept", "")


_NPZ_RESPONSE: dict[int | str, dict[str, Any]] = {200: {"content": {NPZ_MEDIA_TYPE: {}}}}


@router.get("/models", response_model=ModelList, tags=["models"])
def list_models(registry: RegistryDep, settings: SettingsDep) -> ModelList:
    """Registered checkpoints; the first is the default (paths relative, ``ModelInfo.path``)."""
    infos = registry.info()
    return ModelList(models=[m.model_copy(update={"path": public_path(settings, m.path)}) for m in infos])


def _task_info(t: TaskTemplate) -> TaskInfo:
    return TaskInfo(
        name=t.name,
        text=t.text,
        num_frames=t.num_frames,
        min_num_frames=t.min_num_frames,
        pre_filters=list(t.pre_filters),
        filters=list(t.filters),
        config=to_jsonable_python(t),
    )


@router.get("/tasks", response_model=TaskList, tags=["tasks"])
def list_tasks() -> TaskList:
    """The eight task templates with their prompts, lengths and filters."""
    return TaskList(tasks=[_task_info(t) for t in TASKS.values()])


@router.get("/tasks/{name}", response_model=TaskInfo, tags=["tasks"])
def get_task_info(name: str) -> TaskInfo:
    """One task template."""
    if name not in TASKS:
        raise HTTPException(
            404, {"message": f"no task {name!r}; known: {', '.join(TASKS)}", "code": "not_found"}
        )
    return _task_info(TASKS[name])


@router.post(
    "/samples",
    response_model=SampleResponse,
    tags=["samples"],
    responses={**_NPZ_RESPONSE, 429: {"model": ErrorBody, "description": "Too Many Requests"}},
)
async def create_samples(
    body: SampleRequest, request: Request, registry: RegistryDep, batcher: BatcherDep, settings: SettingsDep
) -> Response:
    """Sample synchronously (batched with concurrent requests of the same model, preset and length).

    Rejected samples are replaced by new draws up to ``max_draws`` (``serving.next_round``).
    """
    model = registry.get(body.model, "body.model")
    prepared = prepare(body, model.id, settings.max_samples_per_request)
    rounds: list[BatchOutcome] = []
    while (part := next_round(prepared, rounds)) is not None:  # rejected draws are replaced
        try:
            rounds.append(await batcher.submit(part))
        except QueueFull:
            raise HTTPException(
                429,
                {
                    "message": f"{batcher.depth} requests are waiting; retry later",
                    "code": "too_many_requests",
                },
                headers={"Retry-After": str(settings.retry_after_s)},
            ) from None
    outcome = merge_outcomes(rounds)
    response = await run_in_threadpool(answer, prepared, outcome)
    _observe(request.app, prepared, response)
    if _wants_npz(request):
        data = await run_in_threadpool(answer_npz, prepared, outcome, response)
        return Response(data, media_type=NPZ_MEDIA_TYPE)
    return Response(response.model_dump_json(), media_type="application/json")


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
    responses={**_NPZ_RESPONSE, 409: {"model": ErrorBody, "description": "Conflict"}},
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
    if _wants_npz(request):  # arrays as arrays: no JSON page is built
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


def _metrics(app: FastAPI) -> dict[str, Any]:
    reg = metrics_registry(app)
    return {
        "batch_samples": Histogram(
            "dreamctl_prior_batch_samples",
            "Samples per shared forward pass.",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=reg,
        ),
        "batch_requests": Histogram(
            "dreamctl_prior_batch_requests",
            "Requests sharing one forward pass.",
            buckets=(1, 2, 4, 8, 16, 32, 64),
            registry=reg,
        ),
        "latency": Histogram(
            "dreamctl_prior_sample_request_seconds",
            "Arrival to answer of POST /v1/samples, s.",
            buckets=(0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 16, 32, 64),
            registry=reg,
        ),
        "verdicts": Counter(
            "dreamctl_prior_filter_verdicts",
            "Filter verdicts on served samples.",
            ["filter", "passed"],
            registry=reg,
        ),
        "acceptance": Gauge(
            "dreamctl_prior_batch_acceptance_rate",
            "Acceptance rate of the last batch read, per task.",
            ["task"],
            registry=reg,
        ),
        "queue": Gauge("dreamctl_prior_queue_depth", "Sampling requests waiting for a pass.", registry=reg),
    }


def _observe(app: FastAPI, prepared: Prepared, response: SampleResponse) -> None:
    m = app.state.prior_metrics
    m["latency"].observe(response.timings.total_s)
    for s in response.samples:
        for v in s.filters:
            m["verdicts"].labels(filter=v.name, passed=str(v.passed).lower()).inc()


def create_app(settings: PriorSettings | None = None) -> FastAPI:
    """The prior server app (``dreamctl serve prior``)."""
    settings = settings or load_settings(PriorSettings)
    store = ArtifactStore.from_settings(settings)
    registry = ModelRegistry(store, settings.checkpoints, settings.device, settings.mixed_precision)
    clients: list[redis.Redis] = []

    def run(items: Sequence[Prepared]) -> list[BatchOutcome]:
        return run_batch(registry.pipeline(items[0].model), items)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        metrics = app.state.prior_metrics

        def on_batch(samples: int, requests: int) -> None:
            metrics["batch_samples"].observe(samples)
            metrics["batch_requests"].observe(requests)

        batcher = DynamicBatcher(
            run, settings.batch_window_ms / 1000, settings.max_batch_samples, settings.max_queue, on_batch
        )
        metrics["queue"].set_function(lambda: batcher.depth)
        batcher.start()
        app.state.batcher = batcher
        try:
            yield
        finally:
            await batcher.stop()

    def ready() -> bool:
        if not clients:
            clients.append(connect(settings.redis_url, settings.home))
        return bool(clients[0].ping())

    from services.prior.batches.worker import enable_jax_cache

    enable_jax_cache(settings.compilation_cache)
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    app = create_service_app(
        "prior",
        settings,
        [router, robot_router],
        readiness=ready,
        lifespan=lifespan,
        public_reads=PUBLIC_READS,
    )
    mount_web(app)
    app.state.registry = registry
    app.state.prior_metrics = _metrics(app)
    return app
