"""The FastAPI app factory every service uses, and the dependencies its routes declare.

:func:`create_app` gives each service the same outer shell, so a service module holds routes
only (``services/<name>/app.py``)::

    router = APIRouter(prefix="/jobs", tags=["jobs"])


    @router.post("", status_code=202)
    async def submit(request: SubmitRequest, settings: SettingsDep) -> JobState: ...


    app = create_app("prior", load_settings(PriorSettings), [router], readiness=queue.ping)

What the shell provides:

- routers mounted under ``/v1``; ``/openapi.json`` and ``/docs``;
- ``GET /healthz`` → 200 ``{"status": "ok", "service": name}``, or 503 ``unavailable`` when the
  readiness callback returns False or raises;
- ``GET /metrics`` in Prometheus text from a per-app registry: ``dreamctl_http_requests_total``
  and ``dreamctl_http_request_duration_seconds`` labelled by route template, method and status.
  Services add their own metrics on :func:`metrics_registry` (or ``MetricsRegistryDep``);
- request bodies over ``settings.max_request_bytes`` → 413, by Content-Length or by counting the
  streamed bytes (a route may set FastAPI's ``max_body_size`` lower, not higher);
- with ``settings.api_token`` set, POST/PUT/PATCH/DELETE need ``Authorization: Bearer <token>``
  (else 401 with ``WWW-Authenticate: Bearer``); with ``settings.api_read_token`` set, every read
  under ``/v1`` needs the read token (or the API token), except the paths the service names in
  ``public_reads`` (static descriptions, e.g. the prior's task templates). ``/healthz``,
  ``/metrics``, ``/docs`` and ``/openapi.json`` stay open; without a read token reads stay open
  unless a route adds ``RequireToken``. The OpenAPI document declares the bearer scheme on exactly
  the operations that need it;
- a 405 lists every method of the path in ``Allow`` (Starlette names only the first route's);
- no absolute server path in a JSON response: routes name files by ids and relative paths
  (:func:`services.common.settings.public_path`), and ``RedactPathsMiddleware`` replaces the
  home, data roots and user home directory by ``$DREAMCTL_HOME``, ``<data root>`` and ``~`` in
  whatever else a body quotes (an exception text naming a file);
- every error as :class:`protos.api.ErrorBody`: 422 ``validation_error`` naming the first bad
  field, 422 ``invalid_input`` for :class:`protos.errors.InvalidInput`, HTTP exceptions with their
  status, 503 ``unavailable`` with ``Retry-After`` while Redis is unreachable (a
  ``redis.ConnectionError`` or ``redis.TimeoutError`` from a route; ``/healthz`` answers 503
  with ``Retry-After`` too), and 500 ``internal_error`` (traceback logged, never sent) for
  anything else.

The factory does not configure logging; the entry point calls
:func:`services.common.logging.setup_logging` and runs uvicorn with ``log_config=None``.
"""

from __future__ import annotations

import importlib.metadata
import inspect
import logging
import re
import threading
from collections.abc import Awaitable, Callable, Sequence
from http import HTTPStatus
from pathlib import Path
from typing import Annotated, Any, TypeVar

import redis.exceptions
from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi import Path as FastAPIPath
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Info,
    generate_latest,
)
from starlette.exceptions import HTTPException
from starlette.routing import compile_path
from starlette.types import Lifespan

from protos.api import ErrorBody, Health
from protos.errors import InvalidInput
from services.common.artifacts import ARTIFACT_ID_PATTERN
from services.common.middleware import (
    MUTATING_METHODS,
    BearerAuthMiddleware,
    BodyLimitMiddleware,
    CatchAllMiddleware,
    MetricsMiddleware,
    RedactPathsMiddleware,
    bearer_token_error,
    error_response,
)
from services.common.settings import CommonSettings

__all__ = [
    "API_PREFIX",
    "ERROR_RESPONSES",
    "MUTATING_METHODS",
    "ArtifactIdPath",
    "MetricsRegistryDep",
    "Readiness",
    "RequireToken",
    "SettingsDep",
    "add_job_routes",
    "create_app",
    "error_response",
    "get_metrics_registry",
    "get_settings",
    "metrics_registry",
    "read_guard",
    "require_token",
    "settings_dependency",
    "store_service",
]

logger = logging.getLogger(__name__)

_V = TypeVar("_V")
_SERVICE_LOCK = threading.Lock()


def store_service(
    request: Request, attr: str, factory: Callable[[Any, Any, Any], _V], settings: CommonSettings
) -> _V:
    """A queue-backed service ``factory(settings, redis, store)`` kept in ``app.state.<attr>``.

    Made on first use (so an app starts without Redis) and shared by every later request; the
    Redis connection and artifact store come from ``settings``.
    """
    from services.common.artifacts import ArtifactStore
    from services.common.redis_server import connect

    with _SERVICE_LOCK:
        service: _V | None = getattr(request.app.state, attr, None)
        if service is None:
            client = connect(settings.redis_url, settings.home)
            service = factory(settings, client, ArtifactStore.from_settings(settings))
            setattr(request.app.state, attr, service)
        return service


Readiness = Callable[[], bool | Awaitable[bool]]
"""Readiness check for ``/healthz``: True when ready. Sync callables run in a thread."""

ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": HTTPStatus(status).phrase}
    for status in (400, 401, 404, 413, 422, 500, 503)
}
"""OpenAPI ``responses`` for the errors every ``/v1`` route can return."""

_S = TypeVar("_S", bound=CommonSettings)


# --- exception handlers -------------------------------------------------------------------------


def _dotted(loc: Sequence[Any]) -> str:
    return ".".join(str(part) for part in loc)


async def _on_validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    details: list[dict[str, Any]] = []
    for error in exc.errors():
        loc, message = list(error.get("loc", ())), str(error.get("msg", "invalid"))
        if error.get("type") == "json_invalid":  # loc is ("body", character offset)
            loc, message = loc[:1], f"invalid JSON ({error.get('ctx', {}).get('error', 'decode error')})"
        details.append({"field": _dotted(loc) or None, "message": message, "type": error.get("type")})
    if not details:
        return error_response(422, "invalid request")
    field, first = details[0]["field"], details[0]["message"]
    more = f" (and {len(details) - 1} more)" if len(details) > 1 else ""
    return error_response(422, f"{field}: {first}{more}" if field else first, field=field, details=details)


async def _on_invalid_input(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, InvalidInput)
    return error_response(422, str(exc), code="invalid_input", field=exc.field)


RETRY_AFTER_S = 2
"""``Retry-After`` of a 503 while Redis is unreachable, s: ``dreamctl up`` restarts a dead embedded
Redis after its 1 s back-off (``SupervisorOptions.backoff_s``) and it answers within about a second."""

REDIS_OUTAGE: tuple[type[Exception], ...] = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
"""Exceptions that mean Redis is unreachable (``BusyLoadingError``, an AOF replay, is a ConnectionError)."""


async def _on_redis_outage(request: Request, exc: Exception) -> Response:
    logger.warning("%s %s: redis unreachable (%s); answering 503", request.method, request.url.path, exc)
    message = f"the job store (Redis) is unreachable; retry in {RETRY_AFTER_S} s"
    return error_response(503, message, code="unavailable", headers={"Retry-After": str(RETRY_AFTER_S)})


def _allowed_methods(request: Request, given: str) -> str:
    """Every method the app accepts at this request's path, for a 405's ``Allow``.

    Starlette names the methods of the first route whose path matched; the methods of every
    OpenAPI path template matching the request are added (HEAD wherever GET is).
    """
    templates: list[tuple[re.Pattern[str], set[str]]] | None
    templates = getattr(request.app.state, "allow_templates", None)
    if templates is None:
        paths = request.app.openapi().get("paths", {})
        templates = [(compile_path(p)[0], {m.upper() for m in ops}) for p, ops in paths.items()]
        request.app.state.allow_templates = templates
    methods = {m.strip().upper() for m in given.split(",") if m.strip()}
    for regex, declared in templates:
        if regex.match(request.url.path):
            methods |= declared
    if "GET" in methods:
        methods.add("HEAD")
    return ", ".join(sorted(methods))


async def _on_http_exception(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    if exc.status_code == 405:
        headers = dict(exc.headers or {})
        exc.headers = {**headers, "Allow": _allowed_methods(request, headers.get("Allow", ""))}
    detail: Any = exc.detail
    if isinstance(detail, dict):
        message = str(detail.get("message", HTTPStatus(exc.status_code).phrase))
        code, field = detail.get("code"), detail.get("field")
        return error_response(exc.status_code, message, code=code, field=field, headers=exc.headers)
    return error_response(exc.status_code, str(detail), headers=exc.headers)


# --- dependencies -------------------------------------------------------------------------------


def get_settings(request: Request) -> CommonSettings:
    """The settings the app was created with."""
    settings: CommonSettings = request.app.state.settings
    return settings


def settings_dependency(cls: type[_S]) -> Callable[[Request], _S]:
    """A dependency returning the app's settings typed as a service's subclass ``cls``.

    Example: ``PriorSettingsDep = Annotated[PriorSettings, Depends(settings_dependency(PriorSettings))]``.
    """

    def dependency(request: Request) -> _S:
        settings = get_settings(request)
        if not isinstance(settings, cls):
            raise TypeError(f"app settings are {type(settings).__name__}, not {cls.__name__}")
        return settings

    return dependency


def metrics_registry(app: FastAPI) -> CollectorRegistry:
    """The app's Prometheus registry: pass it as ``registry=`` to a service's own metrics."""
    registry: CollectorRegistry = app.state.metrics_registry
    return registry


def get_metrics_registry(request: Request) -> CollectorRegistry:
    """Dependency form of :func:`metrics_registry`."""
    return metrics_registry(request.app)


_bearer = HTTPBearer(auto_error=False, description="DREAMCTL_API_TOKEN, when the service has one")


async def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Require the bearer token on any method (mutating ones are checked by middleware anyway)."""
    expected = get_settings(request).api_token
    if expected is not None:
        reason = bearer_token_error(request.headers.get("authorization"), expected)
        if reason is not None:
            raise HTTPException(401, reason, headers={"WWW-Authenticate": "Bearer"})


SettingsDep = Annotated[CommonSettings, Depends(get_settings)]
"""The app's settings, as a route parameter: ``settings: SettingsDep``."""
MetricsRegistryDep = Annotated[CollectorRegistry, Depends(get_metrics_registry)]
"""The app's Prometheus registry, as a route parameter."""
RequireToken = Annotated[None, Depends(require_token)]
"""Add ``_: RequireToken`` to a read route that must not stay open."""
ArtifactIdPath = Annotated[
    str,
    FastAPIPath(
        pattern=f"^{ARTIFACT_ID_PATTERN.pattern}$",
        description="An artifact or job id: 1-128 of A-Z a-z 0-9 . _ -, starting alphanumeric.",
    ),
]
"""A path parameter holding an artifact or job id, its pattern in the OpenAPI document (so a
malformed id is a 422 naming ``path.<name>``, and every id the schema allows reaches the route)."""


# --- reads and the OpenAPI security declaration -------------------------------------------------

API_PREFIX = "/v1"
"""Where the service routers are mounted; reads under it are what the read token guards."""
_BEARER_SCHEME = "HTTPBearer"
"""Name of the bearer scheme in the OpenAPI document (FastAPI's name for ``HTTPBearer``)."""


def read_guard(public_reads: Sequence[str]) -> Callable[[str], bool]:
    """Whether a read of a path needs the read token: any path under ``/v1`` but ``public_reads``.

    Args:
        public_reads: Paths (and everything below them) that stay open, e.g. ``"/v1/tasks"``.
    """
    public = tuple(p.rstrip("/") for p in public_reads)

    def guarded(path: str) -> bool:
        if path != API_PREFIX and not path.startswith(API_PREFIX + "/"):
            return False
        if ".." in path.split("/"):
            return True
        return not any(path == p or path.startswith(p + "/") for p in public)

    return guarded


def _declare_security(
    schema: dict[str, Any], settings: CommonSettings, guarded: Callable[[str], bool]
) -> None:
    """Mark the operations that need a bearer token with ``security`` (what clients and fuzzers read)."""
    marked = False
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            if not isinstance(operation, dict):
                continue
            needs = (
                settings.api_token is not None
                if method.upper() in MUTATING_METHODS
                else settings.api_read_token is not None and guarded(path)
            )
            if needs:
                operation["security"] = [{_BEARER_SCHEME: []}]
                marked = True
    if marked:
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes.setdefault(_BEARER_SCHEME, {"type": "http", "scheme": "bearer"})
        schemes[_BEARER_SCHEME]["description"] = (
            "DREAMCTL_API_TOKEN on mutating routes; DREAMCTL_API_READ_TOKEN (or the API token) on reads"
        )


def _server_directories(settings: CommonSettings) -> list[tuple[str, str]]:
    """Directories no response may name, with their placeholders (``RedactPathsMiddleware``)."""
    pairs = [(str(root), "<data root>") for root in settings.data_roots]
    pairs.append((str(settings.home), "$DREAMCTL_HOME"))
    user_home = str(Path.home())
    return [*pairs, (user_home, "~")]


# --- factory ------------------------------------------------------------------------------------


async def _is_ready(name: str, readiness: Readiness) -> bool:
    try:
        if inspect.iscoroutinefunction(readiness):
            return bool(await readiness())
        result = await run_in_threadpool(readiness)
        return bool(await result if inspect.isawaitable(result) else result)
    except Exception:
        logger.warning("readiness check of %s failed", name, exc_info=True)
        return False


def _package_version() -> str:
    try:
        return importlib.metadata.version("dreamctl")
    except importlib.metadata.PackageNotFoundError:
        return "0.0.0+unknown"


def create_app(
    name: str,
    settings: CommonSettings,
    routers: Sequence[APIRouter] = (),
    version: str | None = None,
    *,
    readiness: Readiness | None = None,
    lifespan: Lifespan[FastAPI] | None = None,
    public_reads: Sequence[str] = (),
) -> FastAPI:
    """Build a service's FastAPI app with the shared shell described in the module docstring.

    Args:
        name: Service name, e.g. ``"prior"``; in the title, ``/healthz`` and ``dreamctl_build_info``.
        settings: The service's settings (``CommonSettings`` or a subclass); on ``app.state``.
        routers: Routers to mount under ``/v1``.
        version: Reported API version; defaults to the installed ``dreamctl`` version.
        readiness: Optional check behind ``/healthz``; keep it fast.
        lifespan: Optional FastAPI lifespan (start-up / shut-down of queues, models, ...).
        public_reads: Paths under ``/v1`` whose reads stay open with a read token: static
            descriptions shipped with the code, never artifacts or job status.

    Returns:
        The app, ready for uvicorn.
    """
    version = version or _package_version()
    app = FastAPI(title=f"dreamctl {name}", version=version, lifespan=lifespan)
    registry = CollectorRegistry(auto_describe=True)
    app.state.settings, app.state.metrics_registry = settings, registry
    Info("dreamctl_build", "Service build.", registry=registry).info({"service": name, "version": version})

    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(InvalidInput, _on_invalid_input)
    app.add_exception_handler(HTTPException, _on_http_exception)
    for outage in REDIS_OUTAGE:
        app.add_exception_handler(outage, _on_redis_outage)

    @app.get("/healthz", response_model=Health, tags=["ops"], responses={503: {"model": Health}})
    async def healthz() -> Response:
        ready = readiness is None or await _is_ready(name, readiness)
        body = Health(status="ok" if ready else "unavailable", service=name)
        headers = None if ready else {"Retry-After": str(RETRY_AFTER_S)}
        return JSONResponse(body.model_dump(), status_code=200 if ready else 503, headers=headers)

    @app.get("/metrics", tags=["ops"], response_class=Response)
    async def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    for router in routers:
        app.include_router(router, prefix=API_PREFIX, responses=ERROR_RESPONSES)

    guarded = read_guard(public_reads)
    plain_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            _declare_security(plain_openapi(), settings, guarded)
        return app.openapi_schema or plain_openapi()

    app.openapi = openapi  # type: ignore[method-assign]

    app.add_middleware(RedactPathsMiddleware, replacements=_server_directories(settings))
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_request_bytes)
    if settings.api_token is not None or settings.api_read_token is not None:
        app.add_middleware(
            BearerAuthMiddleware,
            token=settings.api_token,
            read_token=settings.api_read_token,
            guarded_read=guarded,
        )
    app.add_middleware(CatchAllMiddleware)
    app.add_middleware(MetricsMiddleware, fastapi_app=app, registry=registry)
    return app


def add_job_routes(
    router: APIRouter,
    path: str,
    service: Callable[..., Any],
    status_model: type,
    noun: str,
    tags: Sequence[str] | None = None,
) -> None:
    """``GET path/{job_id}`` (status) and ``DELETE path/{job_id}`` (cancel) of a job service.

    The two routes every queued-job resource has, written once: ``service`` is the dependency
    giving a ``queue.JobService`` with ``status(job_id)`` and ``cancel(job_id)`` (both raise
    ``KeyError`` for an unknown id → 404 ``not_found`` naming ``job_id``); ``status_model`` is the
    response model.

    Args:
        router: Where to add them.
        path: The collection path, e.g. ``/trainings`` ("" for a router already prefixed).
        service: The FastAPI dependency callable returning the service.
        status_model: Response model of both routes.
        noun: What a job is called in messages and docs ("training", "training job").
        tags: OpenAPI tags.
    """
    from fastapi import HTTPException as RouteError  # a dict detail, as the services' routes raise

    missing: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody, "description": f"No such {noun}"}}

    def not_found(job_id: str) -> RouteError:
        return RouteError(404, {"message": f"no {noun} {job_id!r}", "code": "not_found", "field": "job_id"})

    def get_status(job_id: str, svc: Any) -> Any:
        try:
            return svc.status(job_id)
        except KeyError:
            raise not_found(job_id) from None

    def cancel(job_id: str, svc: Any) -> Any:
        try:
            svc.cancel(job_id)
            return svc.status(job_id)
        except KeyError:
            raise not_found(job_id) from None

    params = [
        inspect.Parameter("job_id", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=ArtifactIdPath),
        inspect.Parameter(
            "svc", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Annotated[Any, Depends(service)]
        ),
    ]
    for fn, doc in (
        (get_status, f"Status of a {noun}."),
        (cancel, f"Cancel a queued or running {noun} (its worker checkpoints and stops)."),
    ):
        fn.__signature__ = inspect.Signature(params, return_annotation=status_model)  # type: ignore[attr-defined]
        fn.__doc__ = doc
    route = f"{path}/{{job_id}}"
    router.add_api_route(
        route,
        get_status,
        methods=["GET"],
        response_model=status_model,
        responses=missing,
        tags=list(tags or ()),
        name=f"get_{noun.replace(' ', '_')}",
    )
    router.add_api_route(
        route,
        cancel,
        methods=["DELETE"],
        response_model=status_model,
        responses=missing,
        tags=list(tags or ()),
        name=f"cancel_{noun.replace(' ', '_')}",
    )
