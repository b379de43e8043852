"""Checks the API tests apply to every response: no absolute server path in a JSON body.

``forbid_server_paths(client, home, *roots)`` installs a response hook on an httpx (or FastAPI
``TestClient``) client: every JSON response it receives is walked, and the test fails when a
string in it contains one of the given server directories or the user's home directory, or is
itself an absolute path (starts with ``/`` and is not one of the services' URLs, :data:`API_SEGMENTS`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx

__all__ = ["API_SEGMENTS", "forbid_server_paths", "server_paths_in"]

_C = TypeVar("_C")  # an httpx client, or FastAPI's TestClient (httpx2 in this environment)

API_SEGMENTS = frozenset({"v1", "healthz", "metrics", "docs", "redoc", "openapi.json", "static", ""})
"""First path segments of the services' own URLs (``/v1/jobs/x/policy``): not server files."""


def _strings(value: Any) -> Iterator[str]:
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for key, item in value.items():
            yield str(key)
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)


def server_paths_in(body: Any, directories: list[str]) -> list[str]:
    """The strings of a decoded JSON body that name a server directory or an absolute path."""
    found = []
    for text in _strings(body):
        first = text[1:].split("/", 1)[0].split("?", 1)[0]
        absolute = text.startswith("/") and first not in API_SEGMENTS
        if absolute or any(d in text for d in directories):
            found.append(text)
    return found


def forbid_server_paths(client: _C, *directories: Path) -> _C:
    """Fail on any JSON response of ``client`` that names ``directories`` or the user's home.

    Returns:
        ``client``, for chaining.
    """
    forbidden = [str(d) for d in (*directories, Path.home()) if len(str(d)) > 1]

    def check(response: httpx.Response) -> None:
        if not response.headers.get("content-type", "").startswith("application/json"):
            return
        response.read()
        leaks = server_paths_in(response.json(), forbidden)
        request = response.request
        assert not leaks, f"{request.method} {request.url.path} answered server paths: {leaks}"

    hooks: Any = client
    hooks.event_hooks = {**hooks.event_hooks, "response": [*hooks.event_hooks["response"], check]}
    return client
