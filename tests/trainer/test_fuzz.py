"""``st run --checks all`` over the trainer service's OpenAPI document (``tests/openapi_fuzz.py``).

A real uvicorn server on a free port, embedded Redis, a data root with two reference clips, both
tokens set. Submitted jobs are queued (no worker runs them); DELETE cancels them.
"""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path

from services.common.redis_server import ensure_embedded, stop_embedded
from services.trainer.app import create_app
from services.trainer.config import TrainerSettings
from tests.openapi_fuzz import READ_TOKEN, TOKEN, run_schemathesis, serve


def test_schemathesis_finds_nothing(tmp_path: Path, reference_dir: Path) -> None:
    root, home = tmp_path / "data", tmp_path / "home"
    shutil.copytree(reference_dir, root / "refs")
    ensure_embedded(home)
    settings = TrainerSettings(
        home=home,
        data_roots=[root],
        queue_prefix=f"t{uuid.uuid4().hex[:8]}",
        api_token=TOKEN,
        api_read_token=READ_TOKEN,
    )
    try:
        with serve(create_app(settings)) as url:
            run_schemathesis(
                url,
                tmp_path,
                semantic_422={
                    "POST /v1/jobs": "exactly one of batch_id and references; references must be a "
                    "directory under the data roots; video needs eval_envs > 0; lead lo <= hi",
                },
                excluded_checks={
                    "use_after_free": "DELETE /v1/jobs/{id} cancels a job; its record (status "
                    "cancelled, attempts, error) stays readable by design: the id is an "
                    "idempotency key and a cancelled run must remain auditable",
                },
            )
    finally:
        stop_embedded(home)
