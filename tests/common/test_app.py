from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import APIRouter, FastAPI, HTTPException, Request
from prometheus_client import Counter
from pydantic import BaseModel, Field, SecretStr

from protos.errors import InvalidInput
from services.common.app import (
    MetricsRegistryDep,
    RequireToken,
    SettingsDep,
    create_app,
    metrics_registry,
)
from services.common.settings import CommonSettings

TOKEN = "s3cret-token-0123456789"
READ_TOKEN = "read-only-token-0123456789"
LIMIT = 1024


class Constraint(BaseModel):
    joint: str
    frame: int = Field(ge=0)


class Item(BaseModel):
    name: str
    constraints: list[Constraint] = []


router = APIRouter(tags=["test"])


@router.post("/items")
async def create_item(item: Item, settings: SettingsDep) -> dict[str, Any]:
    return {"name": item.name, "n": len(item.constraints), "home": str(settings.home)}


@router.get("/items")
async def list_items() -> dict[str, list[str]]:
    return {"items": []}


@router.get("/catalogue")
async def catalogue() -> dict[str, list[str]]:
    return {"entries": ["static", "description"]}


@router.get("/where")
async def where(settings: SettingsDep) -> dict[str, str]:
    raise InvalidInput(
        "body.path", f"cannot read {settings.home / 'datasets' / 'x'} (under {settings.data_roots[0]})"
    )


@router.get("/items/{item_id}")
async def get_item(item_id: str) -> dict[str, str]:
    if item_id == "missing":
        raise HTTPException(404, f"no item {item_id!r}")
    return {"id": item_id}


@router.post("/raw")
async def raw(request: Request) -> dict[str, int]:
    return {"size": len(await request.body())}


@router.post("/invalid")
async def invalid() -> None:
    raise InvalidInput("body.path", "'/etc/passwd' lies outside the data roots")


@router.get("/boom")
def boom() -> None:
    raise RuntimeError("secret internal detail at /srv/private")


@router.get("/private")
async def private(_: RequireToken) -> dict[str, bool]:
    return {"ok": True}


@router.post("/count")
async def count(registry: MetricsRegistryDep) -> dict[str, bool]:
    return {"same": registry is not None}


def make_app(
    tmp_path: Path, token: str | None = None, read_token: str | None = None, **kwargs: Any
) -> FastAPI:
    secret = SecretStr(token) if token else None
    read = SecretStr(read_token) if read_token else None
    settings = CommonSettings(home=tmp_path, api_token=secret, api_read_token=read, max_request_bytes=LIMIT)
    return create_app("test", settings, [router], version="1.2.3", **kwargs)


def call(app: FastAPI, method: str, url: str, **kwargs: Any) -> httpx.Response:
    async def go() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.request(method, url, **kwargs)

    return asyncio.run(go())


def error_of(response: httpx.Response) -> dict[str, Any]:
    body = response.json()
    assert set(body) == {"error"}
    error: dict[str, Any] = body["error"]
    assert set(error) == {"status", "code", "message", "field", "details"}
    assert error["status"] == response.status_code
    return error


@pytest.fixture
def app(tmp_path: Path) -> FastAPI:
    return make_app(tmp_path)


def test_healthz(app: FastAPI) -> None:
    response = call(app, "GET", "/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok", "service": "test"}


def test_readiness(tmp_path: Path) -> None:
    async def ready() -> bool:
        return True

    def broken() -> bool:
        raise ConnectionError("redis down")

    assert call(make_app(tmp_path, readiness=ready), "GET", "/healthz").status_code == 200
    for check in (lambda: False, broken):
        response = call(make_app(tmp_path, readiness=check), "GET", "/healthz")
        assert response.status_code == 503
        assert response.json() == {"status": "unavailable", "service": "test"}


def test_routes_under_v1_and_openapi(app: FastAPI) -> None:
    assert call(app, "GET", "/v1/items/abc").json() == {"id": "abc"}
    assert call(app, "GET", "/items/abc").status_code == 404
    schema = call(app, "GET", "/openapi.json").json()
    assert schema["info"]["version"] == "1.2.3"
    assert "/v1/items" in schema["paths"] and "/healthz" in schema["paths"]
    assert "ErrorBody" in schema["components"]["schemas"]
    responses = schema["paths"]["/v1/items"]["post"]["responses"]
    assert responses["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    assert call(app, "GET", "/docs").status_code == 200


def test_metrics_count_requests(app: FastAPI) -> None:
    call(app, "POST", "/v1/items", json={"name": "walk"})
    call(app, "GET", "/v1/items/xyz")
    call(app, "GET", "/no/such/route")
    response = call(app, "GET", "/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    text = response.text
    assert 'dreamctl_http_requests_total{method="POST",route="/v1/items",status="200"} 1.0' in text
    assert 'route="/v1/items/{item_id}"' in text
    assert 'route="<unmatched>"' in text and "xyz" not in text
    assert "dreamctl_http_request_duration_seconds_bucket" in text
    assert 'dreamctl_build_info{service="test",version="1.2.3"} 1.0' in text


def test_service_metrics_on_app_registry(tmp_path: Path) -> None:
    first, second = make_app(tmp_path), make_app(tmp_path)  # per-app registries do not collide
    jobs = Counter("dreamctl_test_jobs", "Jobs.", registry=metrics_registry(first))
    jobs.inc(3)
    assert call(first, "POST", "/v1/count").json() == {"same": True}
    assert "dreamctl_test_jobs_total 3.0" in call(first, "GET", "/metrics").text
    assert "dreamctl_test_jobs_total" not in call(second, "GET", "/metrics").text


def test_oversize_body_with_content_length(app: FastAPI) -> None:
    for url in ("/v1/raw", "/v1/items"):
        response = call(app, "POST", url, content=b"x" * (LIMIT + 1))
        assert response.status_code == 413
        error = error_of(response)
        assert error["code"] == "payload_too_large" and str(LIMIT) in error["message"]
    assert call(app, "POST", "/v1/raw", content=b"x" * LIMIT).json() == {"size": LIMIT}


def test_oversize_body_chunked(app: FastAPI) -> None:
    async def chunks(n: int) -> AsyncIterator[bytes]:
        for _ in range(n):
            yield b"y" * 300

    for url in ("/v1/raw", "/v1/items"):
        response = call(app, "POST", url, content=chunks(4))
        assert response.status_code == 413, url
        assert error_of(response)["code"] == "payload_too_large"
    assert call(app, "POST", "/v1/raw", content=chunks(3)).json() == {"size": 900}


def test_token_required_on_mutations(tmp_path: Path) -> None:
    app = make_app(tmp_path, token=TOKEN)
    body = {"name": "walk"}
    for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": TOKEN}):
        response = call(app, "POST", "/v1/items", json=body, headers=headers)
        assert response.status_code == 401
        assert response.headers["www-authenticate"].startswith("Bearer")
        error = error_of(response)
        assert error["code"] == "unauthorized" and TOKEN not in response.text
    assert call(app, "POST", "/v1/items", json=body, headers={"Authorization": f"Bearer {TOKEN}"}).is_success
    assert call(app, "POST", "/v1/items", json=body, headers={"authorization": f"bearer {TOKEN}"}).is_success
    assert call(app, "GET", "/v1/items/abc").status_code == 200
    assert call(app, "GET", "/healthz").status_code == 200
    assert call(app, "GET", "/metrics").status_code == 200
    assert call(app, "GET", "/v1/private").status_code == 401
    assert call(app, "GET", "/v1/private", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    assert call(make_app(tmp_path), "GET", "/v1/private").status_code == 200  # no token configured


def test_validation_error_names_field(app: FastAPI) -> None:
    bad = {"name": "walk", "constraints": [{"joint": "pelvis", "frame": "first"}]}
    response = call(app, "POST", "/v1/items", json=bad)
    assert response.status_code == 422
    error = error_of(response)
    assert error["code"] == "validation_error"
    assert error["field"] == "body.constraints.0.frame"
    assert error["message"].startswith("body.constraints.0.frame: ") and "integer" in error["message"]
    assert error["details"][0]["field"] == "body.constraints.0.frame"
    missing = error_of(call(app, "POST", "/v1/items", json={"constraints": [{"joint": "x", "frame": -1}]}))
    assert missing["field"] == "body.name" and "(and 1 more)" in missing["message"]
    broken = error_of(
        call(app, "POST", "/v1/items", content=b"{nope", headers={"content-type": "application/json"})
    )
    assert broken["field"] == "body" and "invalid JSON" in broken["message"]


def test_invalid_input_and_http_exceptions(app: FastAPI) -> None:
    response = call(app, "POST", "/v1/invalid")
    assert response.status_code == 422
    error = error_of(response)
    assert error["code"] == "invalid_input" and error["field"] == "body.path"
    assert "outside the data roots" in error["message"]
    missing = call(app, "GET", "/v1/items/missing")
    assert missing.status_code == 404
    assert error_of(missing)["code"] == "not_found" and "missing" in error_of(missing)["message"]
    assert error_of(call(app, "GET", "/nowhere"))["code"] == "not_found"
    not_allowed = call(app, "DELETE", "/v1/items/abc")
    assert not_allowed.status_code == 405 and not_allowed.headers["allow"] == "GET, HEAD"
    assert error_of(not_allowed)["code"] == "method_not_allowed"
    # two routes share /v1/items (GET and POST): the 405 names both, not only the first route's
    for method in ("OPTIONS", "PUT", "DELETE"):
        response = call(app, method, "/v1/items")
        assert response.status_code == 405 and response.headers["allow"] == "GET, HEAD, POST", method


def test_read_token_guards_reads_under_v1(tmp_path: Path) -> None:
    app = make_app(tmp_path, token=TOKEN, read_token=READ_TOKEN, public_reads=("/v1/catalogue",))
    for url in ("/v1/items/abc", "/v1/items", "/v1/items/missing", "/v1/nothing-here"):
        response = call(app, "GET", url)
        assert response.status_code == 401, url  # before routing: a guessed id learns nothing
        assert response.headers["www-authenticate"].startswith("Bearer")
        assert "DREAMCTL_API_READ_TOKEN" in error_of(response)["message"]
        wrong = call(app, "GET", url, headers={"Authorization": "Bearer wrong-token-0123456789"})
        assert wrong.status_code == 401 and error_of(wrong)["message"] == "invalid bearer token"
    for token in (READ_TOKEN, TOKEN):  # the API token reads too
        assert (
            call(app, "GET", "/v1/items/abc", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        )
    for url in ("/healthz", "/metrics", "/openapi.json", "/docs", "/v1/catalogue"):
        assert call(app, "GET", url).status_code == 200, url
    assert call(app, "GET", "/v1/catalogue/../items").status_code == 401
    read_only = {"Authorization": f"Bearer {READ_TOKEN}"}
    assert call(app, "POST", "/v1/items", json={"name": "walk"}, headers=read_only).status_code == 401
    # without a read token reads stay open, as before
    assert call(make_app(tmp_path, token=TOKEN), "GET", "/v1/items/abc").status_code == 200
    only_reads = make_app(tmp_path, read_token=READ_TOKEN)
    assert call(only_reads, "GET", "/v1/items/abc").status_code == 401
    assert call(only_reads, "POST", "/v1/items", json={"name": "walk"}).status_code == 200


def test_openapi_declares_security_where_a_token_is_needed(tmp_path: Path) -> None:
    def secured(app: FastAPI) -> set[str]:
        paths = call(app, "GET", "/openapi.json").json()["paths"]
        return {f"{m.upper()} {p}" for p, ops in paths.items() for m, op in ops.items() if op.get("security")}

    assert secured(make_app(tmp_path)) == {"GET /v1/private"}  # RequireToken declares its own
    writes = {"POST /v1/items", "POST /v1/raw", "POST /v1/invalid", "POST /v1/count"}
    assert secured(make_app(tmp_path, token=TOKEN)) == writes | {"GET /v1/private"}
    both = secured(make_app(tmp_path, token=TOKEN, read_token=READ_TOKEN, public_reads=("/v1/catalogue",)))
    reads = {"GET /v1/items", "GET /v1/items/{item_id}", "GET /v1/boom", "GET /v1/private", "GET /v1/where"}
    assert both == writes | reads  # not /healthz, /metrics, /v1/catalogue


def test_server_directories_never_reach_a_response(tmp_path: Path) -> None:
    response = call(make_app(tmp_path), "GET", "/v1/where")
    assert response.status_code == 422
    message = error_of(response)["message"]
    assert str(tmp_path) not in response.text and str(Path.home()) not in response.text
    assert message == "body.path: cannot read $DREAMCTL_HOME/datasets/x (under <data root>)"
    assert int(response.headers["content-length"]) == len(response.content)


def test_unexpected_exception_is_uniform_500(app: FastAPI, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.ERROR):
        response = call(app, "GET", "/v1/boom")
    assert response.status_code == 500
    error = error_of(response)
    assert error["code"] == "internal_error" and "request id" in error["message"]
    assert "secret internal detail" not in response.text and "Traceback" not in response.text
    assert any("secret internal detail" in (r.exc_text or "") for r in caplog.records)
    assert 'status="500"' in call(app, "GET", "/metrics").text


# --- a real server --------------------------------------------------------------------------------


@pytest.fixture
def live_url(tmp_path: Path) -> Iterator[str]:
    config = uvicorn.Config(
        make_app(tmp_path, token=TOKEN), host="127.0.0.1", port=0, log_config=None, lifespan="off"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


def test_real_server(live_url: str) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=live_url, timeout=10) as client:
        assert client.get("/healthz").json() == {"status": "ok", "service": "test"}
        assert client.post("/v1/items", json={"name": "walk"}).status_code == 401
        created = client.post("/v1/items", json={"name": "walk"}, headers=auth)
        assert created.status_code == 200 and created.json()["n"] == 0
        sized = client.post("/v1/raw", content=b"z" * (LIMIT + 10), headers=auth)
        assert sized.status_code == 413 and error_of(sized)["code"] == "payload_too_large"
        chunked = client.post("/v1/raw", content=iter([b"z" * 400] * 4), headers=auth)
        assert chunked.status_code == 413 and error_of(chunked)["code"] == "payload_too_large"
        small = client.post("/v1/raw", content=iter([b"z" * 400] * 2), headers=auth)
        assert small.json() == {"size": 800}
        bad = client.post("/v1/items", json={"name": 3}, headers=auth)
        assert bad.status_code == 422 and error_of(bad)["field"] == "body.name"
        assert client.get("/v1/boom").status_code == 500
        metrics = client.get("/metrics").text
        assert 'dreamctl_http_requests_total{method="POST",route="/v1/raw",status="413"} 2.0' in metrics
