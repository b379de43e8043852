"""``POST /v1/samples``: synchronous sampling through the request batcher (JSON or npz)."""

from __future__ import annotations

from fastapi import APIRouter, FastAPI, HTTPException, Request, Response
from fastapi.concurrency import run_in_threadpool

from protos.api import ErrorBody
from protos.api_prior import (
    NPZ_MEDIA_TYPE,
    SampleRequest,
    SampleResponse,
)
from services.prior.api.deps import NPZ_RESPONSE, BatcherDep, RegistryDep, SettingsDep, wants_npz
from services.prior.sampling.request_batcher import QueueFull
from services.prior.sampling.serving import (
    BatchOutcome,
    Prepared,
    answer,
    answer_npz,
    merge_outcomes,
    next_round,
    prepare,
)

__all__ = ["router"]


router = APIRouter()


@router.post(
    "/samples",
    response_model=SampleResponse,
    tags=["samples"],
    responses={**NPZ_RESPONSE, 429: {"model": ErrorBody, "description": "Too Many Requests"}},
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
    if wants_npz(request):
        data = await run_in_threadpool(answer_npz, prepared, outcome, response)
        return Response(data, media_type=NPZ_MEDIA_TYPE)
    return Response(response.model_dump_json(), media_type="application/json")


def _observe(app: FastAPI, prepared: Prepared, response: SampleResponse) -> None:
    m = app.state.prior_metrics
    m["latency"].observe(response.timings.total_s)
    for s in response.samples:
        for v in s.filters:
            m["verdicts"].labels(filter=v.name, passed=str(v.passed).lower()).inc()
