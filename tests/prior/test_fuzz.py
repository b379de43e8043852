"""Schema-driven fuzzing of the prior server's OpenAPI spec over real HTTP: never a 5xx.

schemathesis generates valid and invalid requests for every operation from ``/openapi.json``; a
uvicorn server on a free port runs the app (tiny checkpoint, real sampling and F_post, embedded
Redis). Examples per operation are bounded so the run stays well under a minute once the JAX
test cache holds F_post's compilations.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.modes import GenerationMode

from services.common.redis_server import ensure_embedded, stop_embedded
from services.prior.api.app import create_app
from tests.prior.server_env import settings_for

MAX_EXAMPLES = 20
"""Examples per operation (about 9 operations)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def base_url(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    home = tmp_path_factory.mktemp("prior-fuzz")
    ensure_embedded(home)
    app = create_app(settings_for(home, tiny_checkpoint, batch_window_ms=0, max_samples_per_request=2))
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", log_config=None)
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert httpx.get(url + "/healthz").status_code == 200
    yield url
    server.should_exit = True
    thread.join(timeout=30)
    stop_embedded(home)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_server_errors(base_url: str, mode: GenerationMode) -> None:
    schema = schemathesis.openapi.from_url(base_url + "/openapi.json")
    seen = []
    for result in schema.get_all_operations():
        operation = result.ok()
        seen.append(operation.label)

        @given(operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def check(case: schemathesis.Case) -> None:
            response = case.call(base_url=base_url, timeout=120)
            assert response.status_code < 500, (
                f"{case.method} {case.formatted_path} {case.body!r}: {response.status_code} {response.text}"
            )

        try:
            check()
        except Unsatisfiable:  # nothing to negate (an operation without parameters)
            assert mode == GenerationMode.NEGATIVE
    assert "POST /v1/samples" in seen and "POST /v1/batches" in seen
