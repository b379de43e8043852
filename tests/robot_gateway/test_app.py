"""HTTP routes of the gateway (in-process ASGI client; the app opens a real, isolated Zenoh session)."""

from __future__ import annotations

import base64
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from protos.policy import PolicyFormat, PolicyMetadata
from services.robot_gateway.app import create_gateway_app
from services.robot_gateway.config import GatewaySettings
from tests.api_checks import forbid_server_paths

TOKEN = "app-test-token-0123456789"
READ_TOKEN = "app-read-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client(tmp_path: Path, robot_id: str, exported_policy: dict[PolicyFormat, Path]) -> Iterator[TestClient]:
    shutil.copytree(exported_policy["torchscript"].parent, tmp_path / "home" / "policies" / "job-7")
    settings = GatewaySettings(
        robot_id=robot_id,
        home=tmp_path / "home",
        data_roots=[exported_policy["torchscript"].parent],
        api_token=TOKEN,
    )
    with TestClient(create_gateway_app(settings)) as test_client:
        yield forbid_server_paths(test_client, tmp_path, exported_policy["torchscript"].parent)


def test_status_and_metrics_are_open(client: TestClient) -> None:
    body = client.get("/v1/status").json()
    assert body["mode"] == "idle" and body["policy"] is None and body["last_state_age_ms"] is None
    assert client.get("/healthz").json()["status"] == "ok"
    assert 'dreamctl_gateway_mode{mode="idle"} 1.0' in client.get("/metrics").text


def test_mutations_need_the_token(client: TestClient) -> None:
    for route in ("/v1/policies", "/v1/control/start", "/v1/control/stop", "/v1/control/estop"):
        response = client.post(route)
        assert response.status_code == 401 and response.json()["error"]["code"] == "unauthorized"


def test_load_by_artifact_path_and_upload(
    client: TestClient, exported_policy: dict[PolicyFormat, Path]
) -> None:
    response = client.post("/v1/policies", json={"artifact_id": "job-7"}, headers=AUTH)
    assert response.status_code == 200, response.text
    assert response.json()["format"] == "torchscript"
    response = client.post("/v1/policies", json={"path": str(exported_policy["onnx"])}, headers=AUTH)
    assert response.status_code == 200 and response.json()["format"] == "onnx"
    meta = PolicyMetadata.load(exported_policy["onnx"])
    data = base64.b64encode((exported_policy["onnx"].parent / "policy.onnx").read_bytes()).decode()
    upload = {"metadata": meta.model_dump(by_alias=True), "data_base64": data}
    response = client.post("/v1/policies", json={"upload": upload}, headers=AUTH)
    assert response.status_code == 200, response.text
    assert response.json()["metadata_path"].startswith("policies/upload-")  # relative to the home
    assert client.get("/v1/status").json()["policy"].startswith("none (policy.onnx.json")


@pytest.mark.parametrize(
    ("body", "status", "field"),
    [
        ({"artifact_id": "no-such-job"}, 422, "artifact_id"),
        ({"path": "/etc/passwd"}, 422, "path"),
        ({}, 422, "body"),
        ({"upload": {"metadata": {"task": "x"}, "data_base64": "AA=="}}, 422, "body.upload.metadata.format"),
    ],
)
def test_bad_policy_requests(client: TestClient, body: dict[str, object], status: int, field: str) -> None:
    response = client.post("/v1/policies", json=body, headers=AUTH)
    assert response.status_code == status, response.text
    assert response.json()["error"]["field"].startswith(field)


def test_mismatched_policy_is_refused(
    client: TestClient, exported_policy: dict[PolicyFormat, Path], tmp_path: Path
) -> None:
    home = tmp_path / "home"
    meta = PolicyMetadata.load(exported_policy["torchscript"]).model_copy(update={"kp": [1.0] * 29})
    data = base64.b64encode((exported_policy["torchscript"].parent / "policy.pt").read_bytes()).decode()
    upload = {"metadata": meta.model_dump(by_alias=True), "data_base64": data}
    response = client.post("/v1/policies", json={"upload": upload}, headers=AUTH)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "metadata.kp"
    policies = home / "policies"
    assert sorted(p.name for p in policies.iterdir()) == ["job-7"]  # the refused upload left nothing
    # the same file with the right metadata is another artifact, accepted and stored
    good = PolicyMetadata.load(exported_policy["torchscript"]).model_dump(by_alias=True)
    response = client.post("/v1/policies", json={"upload": {**upload, "metadata": good}}, headers=AUTH)
    assert response.status_code == 200, response.text
    assert len([p for p in policies.iterdir() if p.name.startswith("upload-")]) == 1


def test_read_token_guards_status(tmp_path: Path, robot_id: str) -> None:
    settings = GatewaySettings(
        robot_id=robot_id, home=tmp_path / "home", api_token=TOKEN, api_read_token=READ_TOKEN
    )
    with TestClient(create_gateway_app(settings)) as client:
        assert client.get("/v1/status").status_code == 401
        assert (
            client.get("/v1/status", headers={"Authorization": "Bearer nope-0123456789abcdef"}).status_code
            == 401
        )
        for token in (READ_TOKEN, TOKEN):
            assert client.get("/v1/status", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert client.get("/healthz").status_code == 200 and client.get("/metrics").status_code == 200
        read_only = {"Authorization": f"Bearer {READ_TOKEN}"}
        assert client.post("/v1/control/estop", headers=read_only).status_code == 401  # reads only


def test_control_conflicts(client: TestClient) -> None:
    response = client.post("/v1/control/start", headers=AUTH)
    assert response.status_code == 409 and "no policy" in response.json()["error"]["message"]
    assert client.post("/v1/policies", json={"artifact_id": "job-7"}, headers=AUTH).status_code == 200
    response = client.post("/v1/control/start", headers=AUTH)
    assert response.status_code == 409 and "no fresh robot state" in response.json()["error"]["message"]
    # a policy without a task interface: an empty body is the bodiless start, a target is refused
    response = client.post("/v1/control/start", json={"command": {}}, headers=AUTH)
    assert response.status_code == 409 and "no fresh robot state" in response.json()["error"]["message"]
    response = client.post("/v1/control/start", json={"command": {"target_pos": [0.4, 0, 1]}}, headers=AUTH)
    assert response.status_code == 422 and response.json()["error"]["field"] == "command.target_pos"
    assert "takes no target" in response.json()["error"]["message"]
    assert client.get("/v1/status").json()["mode"] == "idle"
    assert client.post("/v1/control/stop", headers=AUTH).json() == {"mode": "idle"}
    assert client.post("/v1/control/estop", headers=AUTH).json() == {"mode": "damping"}
    assert client.get("/v1/status").json()["safety_events"][-1]["kind"] == "estop"
