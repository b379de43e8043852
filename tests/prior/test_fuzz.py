"""``st run --checks all`` over the prior server's OpenAPI document (``tests/openapi_fuzz.py``).

A real uvicorn server on a free port runs the app (tiny checkpoint, real sampling and F_post,
embedded Redis), both tokens set. Examples per operation are bounded so the run stays well under a
minute once the JAX test cache holds F_post's compilations. Batches and trainings are queued (no
worker runs them).
"""

from __future__ import annotations

from pathlib import Path

from services.common.redis_server import ensure_embedded, stop_embedded
from services.prior.api.app import create_app
from tests.openapi_fuzz import READ_TOKEN, TOKEN, run_schemathesis, serve
from tests.prior.server_env import settings_for

MAX_EXAMPLES = 3
"""Examples per operation and phase: each accepted sampling request runs the model and F_post."""


def test_schemathesis_finds_nothing(tmp_path: Path, tiny_checkpoint: Path) -> None:
    home = tmp_path / "home"
    ensure_embedded(home)
    settings = settings_for(
        home,
        tiny_checkpoint,
        batch_window_ms=0,
        max_samples_per_request=1,  # one sample per accepted request: bounded cost
        api_token=TOKEN,
        api_read_token=READ_TOKEN,
    )
    try:
        with serve(create_app(settings)) as url:
            run_schemathesis(
                url,
                tmp_path,
                max_examples=MAX_EXAMPLES,
                semantic_422={
                    "POST /v1/samples": "constraint frames must lie inside length_s; max_draws >= "
                    "num_samples; num_samples <= the server's limit; a filter and its parameters "
                    "must exist; the model must be registered",
                    "POST /v1/batches": "num_frames >= the task's min_num_frames; filters and "
                    "their parameters must exist; the model must be registered",
                    "POST /v1/trainings": "the dataset must exist under <home>/datasets and the "
                    "checkpoint id must be free",
                },
                excluded_checks={
                    "use_after_free": "DELETE /v1/trainings/{id} cancels a training; its record "
                    "(status cancelled, steps, losses) stays readable by design: the id is an "
                    "idempotency key and a cancelled run must remain auditable",
                },
            )
    finally:
        stop_embedded(home)
