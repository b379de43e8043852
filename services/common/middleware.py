"""Pure-ASGI middleware of the service shell: body limit, bearer auth, catch-all 500, metrics.

:func:`services.common.app.create_app` installs them, outermost first: metrics (so every
response is counted, 401/413/500 included), catch-all, auth, body limit. They answer with
:func:`error_response`, the same body the exception handlers produce. Pure ASGI rather than
``BaseHTTPMiddleware`` so request bodies stream through untouched and exceptions are not wrapped
in exception groups.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry, Counter, Histogram
from pydantic import SecretStr
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.responses import Response
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "MUTATING_METHODS",
    "BearerAuthMiddleware",
    "BodyLimitMiddleware",
    "CatchAllMiddleware",
    "MetricsMiddleware",
    "RedactPathsMiddleware",
    "bearer_token_error",
    "error_response",
]

logger = logging.getLogger(__name__)

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
"""Methods that need the bearer token when one is configured."""

_KNOWN_METHODS = frozenset({"GET", "HEAD", "OPTIONS", *MUTATING_METHODS})
_CODES = {401: "unauthorized", 413: "payload_too_large", 422: "validation_error", 500: "internal_error"}


def _code(status: int) -> str:
    if status in _CODES:
        return _CODES[status]
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")
    except ValueError:
        return "error"


def error_response(
    status: int,
    message: str,
    *,
    code: str | None = None,
    field: str | None = None,
    details: Sequence[dict[str, Any]] = (),
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    """A JSON response with the uniform :class:`~protos.api.ErrorBody`.

    Args:
        status: HTTP status code.
        message: What went wrong and why, for a person.
        code: Stable machine-readable reason; defaults from the status (``not_found``, ...).
        field: Dotted location of the offending input, if any.
        details: Further structured items.
        headers: Extra response headers (``WWW-Authenticate``, ``Allow``, ...).
    """
    error = {"status": status, "code": code or _code(status), "message": message}
    body = {"error": {**error, "field": field, "details": list(details)}}
    return JSONResponse(body, status_code=status, headers=headers)


class _BodyTooLarge(HTTPException):
    """Raised from ``receive`` once the body passes the limit; handled like any HTTPException."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


class BodyLimitMiddleware:
    """413 for bodies over ``limit`` bytes, by Content-Length or by counting what arrives."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI connection."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = Headers(scope=scope).get("content-length", "")
        if length.isdigit() and int(length) > self.limit:
            return await _too_large(self.limit)(scope, receive, send)
        received, started = 0, False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise _BodyTooLarge(self.limit)
            return message

        async def watch_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, watch_send)
        except _BodyTooLarge:
            if started:
                raise
            await _too_large(self.limit)(scope, receive, send)


def _too_large(limit: int) -> Response:
    return error_response(413, f"request body exceeds the limit of {limit} bytes")


def bearer_token_error(
    authorization: str | None, expected: SecretStr, *also: SecretStr | None, name: str = "DREAMCTL_API_TOKEN"
) -> str | None:
    """Why ``authorization`` carries none of the expected bearer tokens, or None when it does.

    Args:
        authorization: The ``Authorization`` header, if any.
        expected: The token to accept.
        also: Further tokens to accept (None entries are skipped).
        name: The variable to name in the message of a missing token.
    """
    scheme, _, token = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return f"missing bearer token (send 'Authorization: Bearer <{name}>')"
    sent = token.strip().encode()
    accepted = [expected, *(t for t in also if t is not None)]
    # compare with every token (no early exit), so the time taken does not tell which one was close
    matches = [hmac.compare_digest(sent, t.get_secret_value().encode()) for t in accepted]
    return None if any(matches) else "invalid bearer token"


def _unauthorized(reason: str) -> Response:
    return error_response(401, reason, headers={"WWW-Authenticate": "Bearer"})


class BearerAuthMiddleware:
    """401 for requests without a configured bearer token.

    Mutating methods need ``token`` (when set). With ``read_token`` set, every other request whose
    path ``guarded_read`` accepts needs ``read_token`` or ``token``; the check runs before routing,
    so a guessed id answers 401 whether it exists or not.

    Args:
        app: The wrapped app.
        token: ``DREAMCTL_API_TOKEN``: guards POST/PUT/PATCH/DELETE; also accepted for reads.
        read_token: ``DREAMCTL_API_READ_TOKEN``: guards reads of the paths ``guarded_read`` names.
        guarded_read: Whether a read of this request path needs a token.
    """

    def __init__(
        self,
        app: ASGIApp,
        token: SecretStr | None,
        read_token: SecretStr | None = None,
        guarded_read: Callable[[str], bool] | None = None,
    ) -> None:
        self.app, self.token, self.read_token = app, token, read_token
        self.guarded_read = guarded_read or (lambda path: False)

    def _reason(self, scope: Scope) -> str | None:
        authorization = Headers(scope=scope).get("authorization")
        if scope["method"] in MUTATING_METHODS:
            return None if self.token is None else bearer_token_error(authorization, self.token)
        if self.read_token is None or not self.guarded_read(scope["path"]):
            return None
        return bearer_token_error(authorization, self.read_token, self.token, name="DREAMCTL_API_READ_TOKEN")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI connection."""
        if scope["type"] == "http":
            reason = self._reason(scope)
            if reason is not None:
                return await _unauthorized(reason)(scope, receive, send)
        await self.app(scope, receive, send)


class RedactPathsMiddleware:
    """Replace server directories in JSON response bodies by placeholders (a safety net).

    Responses name files by ids and relative paths (``settings.public_path``); this catches the
    rest, e.g. an exception text quoting a file: each of ``replacements`` (longest first) is
    replaced in every ``application/json`` body, raw and as JSON escapes it. Other bodies (npz,
    zip, gif) pass untouched; a body that had been streamed in parts is buffered first.

    Args:
        app: The wrapped app.
        replacements: ``(server directory, placeholder)`` pairs, e.g. ``("/srv/home", "$DREAMCTL_HOME")``.
    """

    def __init__(self, app: ASGIApp, replacements: Sequence[tuple[str, str]]) -> None:
        self.app = app
        pairs: dict[bytes, bytes] = {}
        for directory, placeholder in replacements:
            directory = directory.rstrip("/")
            if len(directory) < 2:  # "/" itself would redact every path
                continue
            for form in (directory.encode(), json.dumps(directory)[1:-1].encode()):
                pairs.setdefault(form, placeholder.encode())
        self.pairs = pairs
        needles = sorted(pairs, key=len, reverse=True)  # the longest first: a root inside the home
        # whole path components only: "<home>/data" is not the start of "<home>/datasets"
        self.pattern = re.compile(b"(" + b"|".join(map(re.escape, needles)) + rb")(?![A-Za-z0-9._-])")

    def _redact(self, body: bytes) -> bytes:
        return self.pattern.sub(lambda m: self.pairs[m.group(1)], body)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI connection."""
        if scope["type"] != "http" or not self.pairs or scope["method"] == "HEAD":  # HEAD: no body
            return await self.app(scope, receive, send)
        start: Message | None = None
        parts: list[bytes] = []

        async def redacting_send(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start":
                content_type = Headers(raw=message.get("headers", [])).get("content-type", "")
                if not content_type.startswith("application/json"):
                    return await send(message)
                start = message
                return None
            if start is None or message["type"] != "http.response.body":
                return await send(message)
            parts.append(message.get("body", b""))
            if message.get("more_body", False):
                return None
            body = self._redact(b"".join(parts))
            headers = [(k, v) for k, v in start.get("headers", []) if k.lower() != b"content-length"]
            headers.append((b"content-length", str(len(body)).encode()))
            await send({**start, "headers": headers})
            await send({"type": "http.response.body", "body": body})
            return None

        await self.app(scope, receive, redacting_send)


class CatchAllMiddleware:
    """Turn any unhandled exception into a logged, uniform 500 that reveals nothing."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI connection."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def watch_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, watch_send)
        except Exception:
            request_id = uuid.uuid4().hex[:12]
            logger.exception("unhandled error in %s %s [%s]", scope["method"], scope["path"], request_id)
            if started:
                raise
            message = f"internal server error (request id {request_id}; details are in the service log)"
            await error_response(500, message)(scope, receive, send)


class MetricsMiddleware:
    """Count requests and time them, labelled by method, route template and status.

    The template is the full path pattern (``/v1/jobs/{job_id}``), found among the OpenAPI paths
    (built once, on the first request) and disambiguated by the route the router selected; routes
    outside the schema use their own pattern, and requests that match nothing ``<unmatched>``, so
    label values stay few whatever clients send.
    """

    def __init__(self, app: ASGIApp, fastapi_app: FastAPI, registry: CollectorRegistry) -> None:
        self.app, self.fastapi_app = app, fastapi_app
        self._templates: list[tuple[str, re.Pattern[str]]] | None = None
        labels = ("method", "route", "status")
        self.requests = Counter("dreamctl_http_requests", "HTTP requests handled.", labels, registry=registry)
        self.latency = Histogram(
            "dreamctl_http_request_duration_seconds", "HTTP request latency.", labels, registry=registry
        )

    def _template(self, scope: Scope) -> str:
        if self._templates is None:
            try:
                paths = self.fastapi_app.openapi().get("paths", {})
            except Exception:  # a broken schema must not break every request
                logger.warning("cannot build the OpenAPI schema; metrics use relative routes", exc_info=True)
                paths = {}
            self._templates = [(path, compile_path(path)[0]) for path in paths]
        selected = getattr(scope.get("route"), "path", None)
        matching = [path for path, regex in self._templates if regex.match(scope["path"])]
        if selected is not None:
            return next((path for path in matching if path.endswith(selected)), str(selected))
        return matching[0] if matching else "<unmatched>"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI connection."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        method = scope["method"] if scope["method"] in _KNOWN_METHODS else "other"
        status, start = 500, time.perf_counter()

        async def watch_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, watch_send)
        finally:
            labels = (method, self._template(scope), str(status))
            self.requests.labels(*labels).inc()
            self.latency.labels(*labels).observe(time.perf_counter() - start)
