"""Schemathesis (``st run --checks all``) over a live service's OpenAPI document, bounded.

Each service's ``test_fuzz.py`` starts its real app under uvicorn on a free loopback port, with
``DREAMCTL_API_TOKEN`` and ``DREAMCTL_API_READ_TOKEN`` set, and calls :func:`run_schemathesis`:
the ``st`` CLI of the installed schemathesis runs every phase (examples, coverage, fuzzing,
stateful) with every check — 5xx, status codes, content types, response schemas and headers,
positive data accepted (ST202), negative data rejected (ST201), missing headers, 405 with a full
``Allow`` (ST204/ST205), auth ignored (ST401), use after free (ST301), resource availability
(ST302) — with one worker, a fixed seed and few examples per operation, and must report no
failure. The command line is printed with the failures, so a finding reproduces outside pytest.

The response-time check (ST112) gets the request timeout as its limit: tests assert no timings.
Two documented tunings, both per service and never silent:

- ``semantic_422``: operations whose bodies obey rules JSON Schema cannot state (a path must
  name existing files, "exactly one of", a frame inside the requested clip, a model or dataset
  that must exist) may answer a schema-valid body with 422 naming the field (ST202 tuning that
  ``st explain ST202`` documents). Every other operation keeps the default statuses.
- ``excluded_checks``: a check that cannot pass by design, with the reason.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path

import httpx
import uvicorn
from fastapi import FastAPI

__all__ = ["MAX_EXAMPLES", "READ_TOKEN", "TOKEN", "run_schemathesis", "serve"]

TOKEN = "fuzz-api-token-0123456789"
"""``DREAMCTL_API_TOKEN`` of the fuzzed services."""
READ_TOKEN = "fuzz-read-token-0123456789"
"""``DREAMCTL_API_READ_TOKEN`` of the fuzzed services."""
MAX_EXAMPLES = 6
"""Examples per operation and phase: the four services together stay under a minute on 2 cores."""
REQUEST_TIMEOUT_S = 60
"""Limit of one request (a sampling request runs the model and F_post on a loaded 2-core machine)."""
POSITIVE_STATUSES = ["2xx", "3xx", "401", "403", "404", "409", "429", "5xx"]
"""Schemathesis 4.32's defaults for ``positive_data_acceptance`` (5xx is ``not_a_server_error``'s)."""
_ST = Path(sys.executable).with_name("st")


@contextlib.contextmanager
def serve(app: FastAPI, timeout_s: float = 60.0) -> Iterator[str]:
    """Run ``app`` under uvicorn on a free loopback port (lifespan on); yields its base URL."""
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", log_config=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    try:
        assert httpx.get(url + "/healthz", timeout=10).status_code == 200
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def _config(semantic_422: Mapping[str, str]) -> str:
    statuses = ", ".join(f'"{s}"' for s in [*POSITIVE_STATUSES, "422"])
    blocks = [
        f'# {why}\n[[operations]]\ninclude-name = "{label}"\n'
        f"checks.positive_data_acceptance.expected-statuses = [{statuses}]\n"
        for label, why in semantic_422.items()
    ]
    return "\n".join(blocks)


def run_schemathesis(
    base_url: str,
    workdir: Path,
    *,
    semantic_422: Mapping[str, str] = {},
    excluded_checks: Mapping[str, str] = {},
    max_examples: int = MAX_EXAMPLES,
    timeout_s: float = 300.0,
) -> str:
    """Run ``st run --checks all`` against ``base_url`` and fail the test on any finding.

    Args:
        base_url: The live service.
        workdir: Where the config file and the report go.
        semantic_422: ``{"POST /v1/x": reason}``: operations that may answer 422 to valid data.
        excluded_checks: ``{check name: reason}``: checks left out of ``all``.
        max_examples: Examples per operation and phase.
        timeout_s: Limit of the whole run.

    Returns:
        The CLI's output (for further assertions).
    """
    config = workdir / "schemathesis.toml"
    config.write_text(_config(semantic_422))
    command = [
        str(_ST),
        "--config-file",
        str(config),
        "--no-color",
        "run",
        f"{base_url}/openapi.json",
        "--checks",
        "all",
        "--max-examples",
        str(max_examples),
        "--seed",
        "0",
        "--generation-deterministic",
        "--workers",
        "1",
        "--request-timeout",
        str(REQUEST_TIMEOUT_S),
        # `--checks all` would also fail any response slower than 10 s (ST112): tests assert no
        # timings (benchmarks measure them, DESIGN.md), so the limit is the request timeout
        "--max-response-time",
        str(REQUEST_TIMEOUT_S),
        "--suppress-health-check",
        "all",
        "--header",
        f"Authorization: Bearer {TOKEN}",
        "--report-dir",
        str(workdir / "report"),
    ]
    if excluded_checks:
        command += ["--exclude-checks", ",".join(excluded_checks)]
    env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, env=env, check=False)
    output = done.stdout + done.stderr
    shown = " ".join(c if " " not in c else repr(c) for c in command)
    assert done.returncode == 0, f"{shown}\n{textwrap.indent(config.read_text(), '  ')}\n{output[-12000:]}"
    selected = re.search(r"Selected: (\d+)/(\d+)", output)
    tested = re.search(r"Tested: (\d+)", output)
    assert selected and tested, output[-4000:]
    assert int(tested.group(1)) == int(selected.group(2)) > 2, f"not every operation ran:\n{output[-4000:]}"
    return output
