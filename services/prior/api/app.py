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
from typing import Any

import redis
from fastapi import APIRouter, FastAPI
from prometheus_client import Counter, Gauge, Histogram

from services.common.app import create_app as create_service_app
from services.common.app import metrics_registry
from services.common.artifacts import ArtifactStore
from services.common.redis_server import connect
from services.common.settings import load_settings
from services.prior.api import batches, catalog, samples, trainings
from services.prior.api.model_registry import ModelRegistry
from services.prior.api.web import mount_web, robot_router
from services.prior.config import PriorSettings
from services.prior.sampling.request_batcher import DynamicBatcher
from services.prior.sampling.serving import (
    BatchOutcome,
    Prepared,
    run_batch,
)

__all__ = ["create_app", "router"]

router = APIRouter()
"""Every ``/v1`` route of the prior server, one module per resource."""
for _resource in (catalog, samples, batches, trainings):
    router.include_router(_resource.router)


PUBLIC_READS = ("/v1/tasks", "/v1/robot")
"""Reads that stay open with ``DREAMCTL_API_READ_TOKEN``: the task templates and the G1 model ship
with the code (no artifact, no job status); the page needs them before a token is entered."""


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
