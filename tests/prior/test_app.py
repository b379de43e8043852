"""The prior server over HTTP (httpx on the ASGI app, lifespan running): sampling, batching, limits.

Real torch sampling on the ``tiny`` checkpoint of ``conftest``; real F_post (JAX, shared test cache).
"""

from __future__ import annotations

import asyncio
import io
import json
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from protos.api_prior import GuidanceName
from protos.tasks import TASK_NAMES
from services.common.kinematics.keypoints import frame_poses
from services.prior.api.app import create_app
from services.prior.sampling.guidance import PRESETS
from tests.api_checks import forbid_server_paths
from tests.prior.server_env import settings_for

TOKEN = "t" * 32
PUNCH = {"keypoint": "right_wrist", "frames": [30], "xyz": [0.4, -0.1, 1.0]}


@pytest.fixture(scope="module")
def client(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    home = tmp_path_factory.mktemp("prior-app")
    with TestClient(create_app(settings_for(home, tiny_checkpoint, batch_window_ms=0))) as c:
        yield forbid_server_paths(c, home, tiny_checkpoint.parent)


@asynccontextmanager
async def running(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """An httpx client on the app with its lifespan (batcher) running."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://prior", timeout=120) as c:
            yield c


def test_guidance_names_match_the_presets() -> None:
    assert set(GuidanceName.__args__) == set(PRESETS)  # type: ignore[attr-defined]


def test_models_and_tasks(client: TestClient, tiny_checkpoint: Path) -> None:
    models = client.get("/v1/models").json()["models"]
    assert [(m["id"], m["default"], m["path"]) for m in models] == [
        (tiny_checkpoint.name, True, tiny_checkpoint.name)  # outside the home: its name, not its path
    ]
    tasks = client.get("/v1/tasks").json()["tasks"]
    assert tuple(t["name"] for t in tasks) == TASK_NAMES
    assert all(t["text"] and t["filters"] and t["num_frames"] >= t["min_num_frames"] for t in tasks)
    punch = client.get("/v1/tasks/punch").json()
    assert punch["config"]["text"] == punch["text"]
    assert client.get("/v1/tasks/juggle").status_code == 404


def test_sample_json_and_npz(client: TestClient) -> None:
    body = {
        "text": "a person punches forward",
        "length_s": 2.0,
        "constraints": [PUNCH],
        "num_samples": 2,
        "seed": 3,
        "filters": [{"name": "root_height"}, {"name": "joint_limits"}],
        "return": ["trajectory", "keypoints"],
    }
    r = client.post("/v1/samples", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["num_frames"] == 40 and len(out["samples"]) == 2
    s = out["samples"][0]
    assert np.asarray(s["keypoints"]).shape == (40, 22, 3)
    traj = s["trajectory"]
    assert np.asarray(traj["joint_pos"]).shape == (40, 29) and np.asarray(traj["root_quat"]).shape == (40, 4)
    (err,) = s["constraint_errors"]
    assert err["keypoint"] == "right_wrist" and err["frame"] == "right_wrist_yaw_link"
    assert err["mean_m"] == pytest.approx(s["constraint_error_m"])
    assert err["decoded_mean_m"] == pytest.approx(s["decoded_constraint_error_m"])
    # the robot's error, by MuJoCo FK of the returned trajectory
    pos, _ = frame_poses(
        ("right_wrist_yaw_link",),
        np.asarray(traj["root_pos"]),
        np.asarray(traj["root_quat"]),
        np.asarray(traj["joint_pos"]),
        engine="mujoco",
    )
    robot = float(np.linalg.norm(pos[30, 0] - PUNCH["xyz"]))
    assert s["constraint_error_m"] == pytest.approx(robot, abs=1e-6)
    assert err["mean_m"] < 0.05  # F_post put the robot's wrist on the target
    assert [v["name"] for v in s["filters"]] == ["grounded", "root_height", "joint_limits"]  # default first
    assert out["filters"] == ["grounded", "root_height", "joint_limits"]
    assert s["kept"] == all(v["passed"] for v in s["filters"])
    assert s["rejected_by"] == [f"{v['name']}: {v['reason']}" for v in s["filters"] if not v["passed"]]
    assert out["num_accepted"] + out["num_rejected"] == 2
    assert s["features"] is None and s["f_post_error_m"] is not None
    assert out["timings"]["batch_samples"] == 2

    npz = client.post("/v1/samples", json=body, headers={"Accept": "application/x-npz"})
    assert npz.status_code == 200 and npz.headers["content-type"] == "application/x-npz"
    z = np.load(io.BytesIO(npz.content))
    assert str(z["schema"]) == "dreamctl.prior_samples/1"
    assert z["constraint_error_m"][0] == pytest.approx(s["constraint_error_m"], abs=1e-6)
    assert z["decoded_constraint_error_m"][0] == pytest.approx(s["decoded_constraint_error_m"], abs=1e-6)
    assert z["kept"].tolist() == [int(x["kept"]) for x in out["samples"]]
    assert z["joint_pos"].shape == (2, 40, 29) and z["keypoints"].shape == (2, 40, 22, 3)
    np.testing.assert_allclose(z["keypoints"][0], s["keypoints"], atol=1e-5)  # same seed, same draw
    summary = json.loads(str(z["summary"]))
    assert summary["samples"][0]["trajectory"] is None and summary["samples"][0]["filters"]


def test_rejected_draws_are_replaced_within_max_draws(client: TestClient) -> None:
    """A filter nothing passes: every draw is rejected, saying why, and the budget bounds the draws."""
    never = {"name": "grounded", "params": {"max_height_m": 1e-9, "min_share": 1.0}}
    body = {"text": "a person waves", "length_s": 2.0, "num_samples": 2, "max_draws": 3, "filters": [never]}
    out = client.post("/v1/samples", json=body).json()
    assert len(out["samples"]) == 3 and out["num_accepted"] == 0 and out["num_rejected"] == 3
    assert out["filters"] == ["joint_limits", "grounded"]  # the request's grounded replaces the default
    assert all(s["kept"] is False and s["rejected_by"][0].startswith("grounded: ") for s in out["samples"])
    assert [s["index"] for s in out["samples"]] == [0, 1, 2]
    always = {"name": "grounded", "params": {"max_height_m": 10.0}}
    out = client.post("/v1/samples", json=body | {"filters": [always]}).json()
    assert len(out["samples"]) == 2 and out["num_accepted"] == 2 and out["num_rejected"] == 0
    # opting out of the default filters: no filters, and without "trajectory" no F_post either
    bare = {"text": "a person waves", "length_s": 2.0, "default_filters": False, "return": ["keypoints"]}
    out = client.post("/v1/samples", json=bare).json()
    (s,) = out["samples"]
    assert out["filters"] == [] and s["kept"] is None and s["filters"] == []
    assert s["constraint_error_m"] is None and s["f_post_error_m"] is None


def test_replacement_draws_are_new_samples(client: TestClient) -> None:
    """Round 2 draws with seeds (seed, 2), (seed, 3): not the rejected ones again."""
    never = {"name": "grounded", "params": {"max_height_m": 1e-9, "min_share": 1.0}}
    body = {"text": "a person waves", "length_s": 2.0, "seed": 5, "filters": [never]}
    one = client.post("/v1/samples", json=body | {"num_samples": 4, "max_draws": 4}).json()
    two = client.post("/v1/samples", json=body | {"num_samples": 2, "max_draws": 4}).json()
    kp1 = np.asarray([s["keypoints"] for s in one["samples"]])
    kp2 = np.asarray([s["keypoints"] for s in two["samples"]])
    np.testing.assert_allclose(kp2, kp1, atol=1e-4)  # draws 0..3 either way


def _bad(**edit: Any) -> dict[str, Any]:
    return {"text": "a person waves", "length_s": 2.0, "return": ["keypoints"]} | edit


BAD = [
    ("empty text", _bad(text=""), "body.text"),
    ("blank text", _bad(text="   "), "body.text"),
    ("too long", _bad(length_s=10.5), "body.length_s"),
    ("zero length", _bad(length_s=0), "body.length_s"),
    ("too many samples", _bad(num_samples=17), "body.num_samples"),
    ("unknown keypoint", _bad(constraints=[PUNCH | {"keypoint": "nose"}]), "body.constraints.0.keypoint"),
    ("frame outside", _bad(constraints=[PUNCH | {"frames": [40]}]), "body.constraints.0.frames"),
    (
        "range outside",
        _bad(constraints=[{**PUNCH, "frames": None, "frame_range": [30, 45]}]),
        "body.constraints.0.frames",
    ),
    ("no frames", _bad(constraints=[{"keypoint": "pelvis", "xyz": [0, 0, 1]}]), "body.constraints.0"),
    (
        "xyz count",
        _bad(constraints=[PUNCH | {"frames": [1, 2, 3], "xyz": [[0, 0, 1]] * 2}]),
        "body.constraints.0",
    ),
    ("unknown preset", _bad(guidance="slow"), "body.guidance"),
    ("unknown model", _bad(model="nope"), "body.model"),
    ("task filter", _bad(filters=[{"name": "target_error"}]), "body.filters.0.name"),
    ("unknown filter", _bad(filters=[{"name": "vibes"}]), "body.filters.0.name"),
    (
        "filter param",
        _bad(filters=[{"name": "root_height", "params": {"min_height_m": "x"}}]),
        "body.filters.0.params.min_height_m",
    ),
    ("space", _bad(constraints=[PUNCH | {"space": "world"}]), "body.constraints.0.space"),
    ("extra field", _bad(temperature=2), "body.temperature"),
    ("draws below samples", _bad(num_samples=3, max_draws=2), "body.max_draws"),
    ("too many draws", _bad(max_draws=65), "body.max_draws"),
]


@pytest.mark.parametrize(("name", "body", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_422_naming_the_field(client: TestClient, name: str, body: dict, field: str) -> None:
    r = client.post("/v1/samples", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"].startswith(field), r.json()


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_422(client: TestClient, literal: str) -> None:
    text = '{"text": "a", "constraints": [{"keypoint": "pelvis", "frames": [1], "xyz": [0, 0, LIT]}]}'
    text = text.replace("LIT", literal)
    r = client.post("/v1/samples", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["field"].startswith("body.constraints.0.xyz")
    r = client.post(
        "/v1/samples",
        content='{"text": "a", "length_s": LIT}'.replace("LIT", literal),
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and r.json()["error"]["field"] == "body.length_s"


def test_concurrent_requests_share_one_pass_and_match_solo(tiny_checkpoint: Path, tmp_path: Path) -> None:
    app = create_app(settings_for(tmp_path, tiny_checkpoint, batch_window_ms=300))
    body = {
        "text": "a person walks",
        "length_s": 1.5,
        "num_samples": 2,
        "return": ["keypoints"],
        "default_filters": False,  # the sampler's batching alone
    }

    async def go() -> tuple[list[httpx.Response], httpx.Response, str]:
        async with running(app) as c:
            together = await asyncio.gather(
                *(c.post("/v1/samples", json=body | {"seed": s}) for s in (1, 2, 3))
            )
            solo = await c.post("/v1/samples", json=body | {"seed": 2})
            metrics = (await c.get("/metrics")).text
            return list(together), solo, metrics

    together, solo, metrics = asyncio.run(go())
    assert all(r.status_code == 200 for r in together), [r.text for r in together]
    assert [r.json()["timings"]["batch_requests"] for r in together] == [3, 3, 3]
    assert together[0].json()["timings"]["batch_samples"] == 6
    assert solo.json()["timings"]["batch_requests"] == 1
    np.testing.assert_allclose(
        np.asarray([s["keypoints"] for s in together[1].json()["samples"]]),
        np.asarray([s["keypoints"] for s in solo.json()["samples"]]),
        atol=1e-4,
    )
    assert "dreamctl_prior_batch_samples_sum 8.0" in metrics
    assert "dreamctl_prior_batch_requests_count 2.0" in metrics
    assert (
        'dreamctl_http_request_duration_seconds_count{method="POST",route="/v1/samples",status="200"} 4.0'
        in metrics
    )


def test_full_queue_answers_429_with_retry_after(tiny_checkpoint: Path, tmp_path: Path) -> None:
    app = create_app(
        settings_for(tmp_path, tiny_checkpoint, batch_window_ms=500, max_queue=1, retry_after_s=7)
    )
    body = {"text": "a person walks", "length_s": 1.0, "return": ["keypoints"], "default_filters": False}

    async def go() -> list[httpx.Response]:
        async with running(app) as c:
            return list(
                await asyncio.gather(*(c.post("/v1/samples", json=body | {"seed": s}) for s in range(3)))
            )

    codes = sorted(r.status_code for r in asyncio.run(go()))
    assert codes[0] == 200 and 429 in codes
    busy = next(r for r in asyncio.run(go()) if r.status_code == 429)
    assert busy.headers["retry-after"] == "7" and busy.json()["error"]["code"] == "too_many_requests"


def test_bearer_token_guards_post(tiny_checkpoint: Path, tmp_path: Path) -> None:
    app = create_app(settings_for(tmp_path, tiny_checkpoint, api_token=TOKEN, batch_window_ms=0))
    body = {"text": "a person walks", "length_s": 1.0, "return": ["keypoints"]}
    with TestClient(app) as c:
        assert c.post("/v1/samples", json=body).status_code == 401
        assert c.post("/v1/samples", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert (
            c.post("/v1/samples", json=body, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        )
        assert c.get("/v1/models").status_code == 200
