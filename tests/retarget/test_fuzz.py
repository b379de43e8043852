"""``st run --checks all`` over the retarget service's OpenAPI document (``tests/openapi_fuzz.py``).

A real uvicorn server on a free port, embedded Redis, the test data root, both tokens set. POSTed
builds are planned and queued (no worker runs them).
"""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from services.common.redis_server import ensure_embedded, stop_embedded
from services.retarget.app import create_app
from tests.openapi_fuzz import READ_TOKEN, TOKEN, run_schemathesis, serve
from tests.retarget.build_fixtures import make_subset, settings_for


def test_schemathesis_finds_nothing(tmp_path: Path, demo_dir: Path) -> None:
    root, home = make_subset(tmp_path / "data", demo_dir), tmp_path / "home"
    ensure_embedded(home)
    settings = settings_for(
        home, root, f"t{uuid.uuid4().hex[:8]}", api_token=TOKEN, api_read_token=READ_TOKEN
    )
    try:
        with serve(create_app(settings)) as url:
            run_schemathesis(
                url,
                tmp_path,
                semantic_422={
                    "POST /v1/datasets": "a source path must match files under the data roots; "
                    "split ratios sum to 1, overlap_frames < window_frames, retarget overrides "
                    "are RetargetConfig fields: rules JSON Schema cannot state",
                },
            )
    finally:
        stop_embedded(home)


pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
