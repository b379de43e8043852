"""The ``/v1/datasets`` API over real Redis: 4xx naming the field, idempotence, status transitions."""

from __future__ import annotations

import copy
import json
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

import pytest
from fastapi.testclient import TestClient

from protos.api_retarget import FormatName
from protos.jobs import JobStatus
from services.common.queue import Worker
from services.common.redis_server import ensure_embedded, stop_embedded
from services.retarget.app import create_app
from services.retarget.builds import DatasetsService
from services.retarget.formats import FORMATS
from services.retarget.worker import RetargetHandler
from tests.api_checks import forbid_server_paths
from tests.retarget.build_fixtures import build_request, enable_test_cache, make_subset, settings_for

G1_ONLY: dict[str, Any] = {"sources": [{"format": "g1", "path": "g1/*.npz"}]}


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory, demo_dir: Path) -> Iterator[dict[str, Path]]:
    base = tmp_path_factory.mktemp("app")
    root = make_subset(base / "data", demo_dir)
    home = base / "home"
    ensure_embedded(home)
    yield {"home": home, "root": root}
    stop_embedded(home)


@pytest.fixture
def client(env: dict[str, Path]) -> TestClient:
    app = create_app(settings_for(env["home"], env["root"], f"t{uuid.uuid4().hex[:8]}"))
    return forbid_server_paths(TestClient(app), env["home"], env["root"])


def _edit(path: str, value: Any) -> dict[str, Any]:
    body = copy.deepcopy(build_request())
    *parents, last = path.split(".")
    node: Any = body
    for key in parents:
        node = node[int(key)] if key.isdigit() else node.setdefault(key, {})
    if value is _DELETE:
        del node[last]
    elif last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return body


_DELETE = object()

BAD_REQUESTS = [
    ("unknown format", _edit("sources.0.format", "fbx"), "body.sources.0.format", "'intermimic'"),
    (
        "path outside roots",
        _edit("sources.1.path", "/etc/*"),
        "body.sources.1.path",
        "outside the data roots",
    ),
    ("path escapes root", _edit("sources.0.path", "../../../etc/passwd"), "body.sources.0.path", "outside"),
    ("no files match", _edit("sources.0.path", "omomo/*.bvh"), "body.sources.0.path", "matches no files"),
    ("empty sources", _edit("sources", []), "body.sources", "at least 1"),
    ("bad ratios", _edit("options.split.val", 0.3), "body.options.split", "must be 1"),
    ("negative ratio", _edit("options.split.test", -0.2), "body.options.split.test", ""),
    ("zero weight", _edit("sources.0.weight", 0), "body.sources.0.weight", "greater than 0"),
    ("unknown format option", _edit("sources.0.options", {"fpz": 30}), "body.sources.0.options.fpz", ""),
    ("bad format option", _edit("sources.0.options", {"fps": -1}), "body.sources.0.options.fps", ""),
    (
        "unknown retarget field",
        _edit("options.retarget", {"bucketz": [8]}),
        "body.options.retarget.bucketz",
        "",
    ),
    (
        "bad retarget value",
        _edit("options.retarget", {"batch_size": 0}),
        "body.options.retarget.batch_size",
        "",
    ),
    (
        "overlap too long",
        _edit("options.processing.overlap_frames", 100),
        "body.options.processing",
        "overlap",
    ),
    ("bad name", _edit("name", "../x"), "body.name", "pattern"),
    ("unknown field", _edit("colour", "red"), "body.colour", "Extra inputs"),
    ("missing path", _edit("sources.0.path", _DELETE), "body.sources.0.path", "required"),
]


@pytest.mark.parametrize(("why", "body", "field", "text"), BAD_REQUESTS, ids=[b[0] for b in BAD_REQUESTS])
def test_bad_requests_get_4xx_naming_the_field(
    client: TestClient, why: str, body: Any, field: str, text: str
) -> None:
    response = client.post("/v1/datasets", json=body)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["field"] == field, error
    assert text in error["message"], error


def test_same_file_twice_and_malformed_json(client: TestClient) -> None:
    body = build_request()
    body["sources"].append({"format": "intermimic", "path": "omomo/sub3*.pt"})
    response = client.post("/v1/datasets", json=body)
    assert response.status_code == 422 and response.json()["error"]["field"] == "body.sources.4.path"
    assert "also named by sources.0" in response.json()["error"]["message"]
    raw = client.post("/v1/datasets", content=b"{not json", headers={"content-type": "application/json"})
    assert raw.status_code == 422 and raw.json()["error"]["code"] == "validation_error"


def test_unknown_and_invalid_dataset_ids(client: TestClient) -> None:
    assert client.get("/v1/datasets/nope").status_code == 404
    bad = client.get("/v1/datasets/-x")
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "path.dataset_id"


@pytest.mark.parametrize("number", ["1e999", "-1e999", "Infinity", "NaN"])
@pytest.mark.parametrize(
    "field",
    [
        "sources.0.options.fps",
        "sources.0.weight",
        "options.filters.max_penetration_m",
        "options.split.train",
        "sources.0.options.xsens.adam_lr",
        "options.retarget.solver.lr_q",
    ],
)
def test_non_finite_numbers_get_422_naming_the_field(client: TestClient, number: str, field: str) -> None:
    """``1e999`` reads as inf in Python's json; before, fps = inf reached the build record: a 500."""
    marker = 123456.789
    text = json.dumps(_edit(field, marker)).replace(str(marker), number)
    response = client.post("/v1/datasets", content=text, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == f"body.{field}", response.json()


def test_token_required_for_post(env: dict[str, Path]) -> None:
    token = "t0ken-for-the-tests-0123456789"
    settings = settings_for(env["home"], env["root"], "tok", api_token=token)
    client = TestClient(create_app(settings))
    assert client.post("/v1/datasets", json=G1_ONLY).status_code == 401
    ok = client.post("/v1/datasets", json=G1_ONLY, headers={"Authorization": f"Bearer {token}"})
    assert ok.status_code == 201
    assert client.get("/v1/datasets").status_code == 200


def _drain(service: DatasetsService, handler: RetargetHandler, until: Any, max_runs: int = 20) -> None:
    worker = Worker(service.queue, handler, block_ms=200)
    for _ in range(max_runs):
        if until():
            return
        worker.run_once(block_ms=200)
    assert until()


def test_build_through_the_api_with_an_in_process_worker(client: TestClient) -> None:
    enable_test_cache()
    created = client.post("/v1/datasets", json={"name": "g1-only", **G1_ONLY})
    assert created.status_code == 201 and created.json() == {"id": "g1-only", "items": 2, "created": True}
    conflict = client.post(
        "/v1/datasets", json={"name": "g1-only", "sources": [{"format": "g1", "path": "g1"}]}
    )
    assert conflict.status_code == 409 and conflict.json()["error"]["field"] == "body.name"
    status = client.get("/v1/datasets/g1-only").json()
    assert (status["status"], status["progress"]) == ("queued", {"done": 0, "total": 2})
    service = client.app.state.datasets  # type: ignore[attr-defined]
    handler = RetargetHandler(service)

    def done() -> bool:
        return client.get("/v1/datasets/g1-only").json()["status"] == "succeeded"

    _drain(service, handler, done)
    status = client.get("/v1/datasets/g1-only").json()
    assert status["counts"] == {
        "sources": 2,
        "clips": 1,
        "windows": 1,
        "frames": 129,
        "rejected": 1,
        "failed": 0,
    }
    assert status["rejected"][0]["reasons"][0]["value"] == "crawl" and status["path"].endswith(
        "datasets/g1-only"
    )
    listing = {d["id"]: d for d in client.get("/v1/datasets").json()["datasets"]}
    assert listing["g1-only"]["status"] == "succeeded" and listing["g1-only"]["rejected"] == []


def test_a_lost_item_still_finalises_with_its_failure(client: TestClient, env: dict[str, Path]) -> None:
    created = client.post("/v1/datasets", json={"name": "lossy", **G1_ONLY}).json()
    assert created["items"] == 2
    service = client.app.state.datasets  # type: ignore[attr-defined]
    assert service.queue.cancel("lossy.00000")  # as if its worker died on the last attempt
    handler = RetargetHandler(service)
    _drain(service, handler, lambda: client.get("/v1/datasets/lossy").json()["status"] == "succeeded")
    status = client.get("/v1/datasets/lossy").json()
    assert status["progress"] == {"done": 2, "total": 2}
    assert status["counts"]["failed"] == 1 and status["counts"]["clips"] == 1
    (failure,) = status["failures"]
    assert failure["source_id"] == "g1:g1/motion_crawl_slope.npz" and "cancelled" in failure["reason"]
    assert service.queue.get("lossy.finalise").status == JobStatus.SUCCEEDED
    assert status["path"] == "datasets/lossy"  # relative to the home, never an absolute path
    manifest = json.loads((env["home"] / status["path"] / "manifest.json").read_text())
    assert manifest["failures"] == status["failures"]


def test_a_build_whose_every_item_failed_is_failed(client: TestClient, env: dict[str, Path]) -> None:
    body = {"name": "all-bad", "sources": [{"format": "intermimic", "path": "bad/*.pt"}]}
    assert client.post("/v1/datasets", json=body).json()["items"] == 2
    service = client.app.state.datasets  # type: ignore[attr-defined]

    def final() -> bool:
        return client.get("/v1/datasets/all-bad").json()["status"] in ("succeeded", "failed")

    _drain(service, RetargetHandler(service), final)
    status = client.get("/v1/datasets/all-bad").json()
    assert status["status"] == "failed", status
    assert "no clip was accepted" in status["error"] and status["path"] is None
    assert {f["source_id"] for f in status["failures"]} == {
        "intermimic:bad/corrupt.pt",
        "intermimic:bad/empty.pt",
    }
    assert status["counts"]["failed"] == 2 and status["counts"]["clips"] == 0
    assert not (env["home"] / "datasets" / "all-bad").exists()  # nothing committed


def test_format_names_match_the_registry() -> None:
    assert set(get_args(FormatName)) == set(FORMATS)


def test_openapi_and_health(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert {"/v1/datasets", "/v1/datasets/{dataset_id}"} <= set(spec["paths"])
    assert "CreateDatasetRequest" in spec["components"]["schemas"]
    assert client.get("/healthz").json() == {"status": "ok", "service": "retarget"}
