"""Reference batches end to end: the API over real Redis, in-process and real worker processes.

The checkpoint is the ``tiny`` one of ``conftest``, registered by id from the store. Its motions
are poor, so most tests pass their own, looser filters (the batch API's ``filters`` override);
the per-filter counts are checked either way.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from protos.api_prior import decode_page_npz
from protos.jobs import JobStatus
from protos.trajectory import RobotTrajectory
from services.common.queue import Worker
from services.common.redis_server import ensure_embedded, stop_embedded
from services.prior.api.app import create_app
from services.prior.batches.jobs import work_dir
from services.prior.batches.worker import BatchHandler
from tests.api_checks import forbid_server_paths
from tests.prior.server_env import JAX_TEST_CACHE, settings_for

ROOT = Path(__file__).resolve().parents[2]
LOOSE = [
    {"name": "target_error", "params": {"max_error_m": 1.0}},
    {"name": "root_height", "params": {"min_height_m": 0.0}},
]
"""Filters the tiny model passes (the template's own are checked in ``test_template_filters``)."""


@pytest.fixture(scope="module")
def env(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    home = tmp_path_factory.mktemp("prior-batches")
    shutil.copytree(tiny_checkpoint, home / "checkpoints" / "tiny")
    ensure_embedded(home)
    yield {"home": home}
    stop_embedded(home)


@pytest.fixture
def client(env: dict[str, Any]) -> Iterator[TestClient]:
    with TestClient(create_app(settings_for(env["home"], "tiny", claim_idle_ms=1500))) as c:
        yield forbid_server_paths(c, env["home"])


def _drain(client: TestClient, max_runs: int = 3) -> None:
    service = client.app.state.batches  # type: ignore[attr-defined]
    worker = Worker(service.queue, BatchHandler(service), block_ms=50)
    for _ in range(max_runs):
        if worker.run_once(block_ms=50) is None:
            return


def test_batch_through_the_api_with_an_in_process_worker(client: TestClient) -> None:
    body = {"task": "drawer_open", "count": 3, "num_frames": 48, "round_size": 2, "seed": 5, "filters": LOOSE}
    r = client.post("/v1/batches", json=body)
    assert r.status_code == 201, r.text
    bid = r.json()["id"]
    again = client.post("/v1/batches", json=body)
    assert again.status_code == 200 and again.json() == {"id": bid, "status": "queued", "created": False}
    status = client.get(f"/v1/batches/{bid}").json()
    assert (status["status"], status["accepted"], status["sampled"], status["model"]) == (
        "queued",
        0,
        0,
        "tiny",
    )
    assert client.get(f"/v1/batches/{bid}/trajectories").status_code == 409

    _drain(client)
    s = client.get(f"/v1/batches/{bid}").json()
    assert s["status"] == "succeeded" and s["complete"], s
    assert s["accepted"] == 3 and s["sampled"] == 2 * s["rounds"] and s["sampled"] >= 4
    assert 0 < s["acceptance_rate"] <= 1 and set(s["rejections"]) <= {"target_error", "root_height"}
    assert s["measured"]["target_error"]["n"] == s["sampled"]  # every clip was judged

    page = client.get(f"/v1/batches/{bid}/trajectories", params={"limit": 2}).json()
    assert (page["total"], page["next_offset"], len(page["items"])) == (3, 2, 2)
    item = page["items"][0]
    assert np.asarray(item["trajectory"]["joint_pos"]).shape == (48, 29)
    assert np.asarray(item["trajectory"]["hand_state"]).shape == (48, 2)
    assert item["instance"]["task"] == "drawer_open" and all(f["passed"] for f in item["filters"])
    last = client.get(f"/v1/batches/{bid}/trajectories", params={"offset": 2}).json()
    assert last["next_offset"] is None and [i["index"] for i in last["items"]] == [2]

    raw = client.get(f"/v1/batches/{bid}/trajectories", headers={"Accept": "application/x-npz"}).content
    z = np.load(io.BytesIO(raw))
    assert str(z["schema"]) == "dreamctl.prior_batch_page/1" and z["joint_pos"].shape == (3, 48, 29)
    np.testing.assert_allclose(z["joint_pos"][0], item["trajectory"]["joint_pos"], atol=1e-12)
    assert json.loads(str(z["page"]))["total"] == 3
    info, trajs = decode_page_npz(raw)  # what the trainer reads: typed by protos
    assert (info.batch, info.total, info.next_offset) == (bid, 3, None) and len(trajs) == 3
    assert trajs[0].meta["task"]["task"] == "drawer_open" and trajs[0].source == "prior batch item 0"

    # the artifact the trainer pulls: manifest + RobotTrajectory files, immutable
    home = Path(client.app.state.settings.home)  # type: ignore[attr-defined]
    art = home / "batches" / bid
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["counts"]["stored"] == 3 and manifest["schema"] == "dreamctl.prior_batch/1"
    assert RobotTrajectory.load(art / manifest["trajectories"][0]).meta["task"]["task"] == "drawer_open"
    assert not work_dir(client.app.state.batches.store, bid).exists()  # type: ignore[attr-defined]
    assert client.post("/v1/batches", json=body).json()["created"] is False


def test_template_filters_and_budget(client: TestClient) -> None:
    body = {"task": "drawer_open", "count": 50, "num_frames": 48, "round_size": 3, "max_samples": 3}
    bid = client.post("/v1/batches", json=body).json()["id"]
    _drain(client)
    s = client.get(f"/v1/batches/{bid}").json()
    assert s["status"] == "succeeded" and s["sampled"] == 3 and s["budget"] == 3
    assert s["complete"] is False  # 50 cannot be reached in 3 samples
    rejected = 3 - round(s["acceptance_rate"] * 3)
    assert max(s["rejections"].values(), default=0) <= rejected
    assert set(s["rejections"]) <= {"target_error", "root_height", "foot_slip", "foot_stability"}


def test_the_dynamics_filter_is_counted_in_the_batch_status(client: TestClient) -> None:
    dyn = {"name": "dynamics", "params": {"min_share": 0.9}}
    body = {"task": "drawer_open", "count": 2, "num_frames": 48, "round_size": 2, "max_samples": 2}
    bid = client.post("/v1/batches", json=body | {"filters": [*LOOSE, dyn]}).json()["id"]
    _drain(client)
    s = client.get(f"/v1/batches/{bid}").json()
    assert s["status"] == "succeeded" and s["sampled"] == 2
    m = s["measured"]["dynamics"]
    assert m["n"] == 2 and 0.0 <= m["min"] <= m["median"] <= m["max"] <= 1.0
    assert (s["rejections"].get("dynamics", 0) > 0) == (m["min"] < 0.9)
    assert (s["rejections"].get("dynamics", 0) == 2) == (m["max"] < 0.9)


BAD = [
    ({"task": "juggle", "count": 1}, "body.task"),
    ({"task": "punch", "count": 0}, "body.count"),
    ({"task": "punch", "count": 1, "num_frames": 50}, "body.num_frames"),
    ({"task": "punch", "count": 1, "model": "nope"}, "body.model"),
    ({"task": "punch", "count": 1, "filters": [{"name": "vibes"}]}, "body.filters.0.name"),
    (
        {"task": "punch", "count": 1, "filters": [{"name": "dynamics", "params": {"margin_m": -1}}]},
        "body.filters.0.params.margin_m",
    ),
    ({"task": "punch", "count": 1, "guidance": "slow"}, "body.guidance"),
]


@pytest.mark.parametrize(("body", "field"), BAD)
def test_bad_batch_requests_are_422(client: TestClient, body: dict[str, Any], field: str) -> None:
    r = client.post("/v1/batches", json=body)
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text


def test_unknown_and_invalid_batch_ids(client: TestClient) -> None:
    assert client.get("/v1/batches/nope").status_code == 404
    assert client.get("/v1/batches/nope/trajectories").status_code == 404
    assert client.get("/v1/batches/.hidden").status_code == 422
    assert client.get("/v1/batches/x/trajectories", params={"limit": 0}).status_code == 422


def _spawn(env: dict[str, Any], prefix: str, log: Path) -> subprocess.Popen[bytes]:
    variables = os.environ | {
        "DREAMCTL_HOME": str(env["home"]),
        "DREAMCTL_PRIOR_QUEUE_PREFIX": prefix,
        "DREAMCTL_PRIOR_CLAIM_IDLE_MS": "1500",
        "DREAMCTL_PRIOR_BLOCK_MS": "200",
        "DREAMCTL_PRIOR_JAX_CACHE_DIR": str(JAX_TEST_CACHE),
        "PYTHONPATH": str(ROOT),
    }
    variables.pop("REDIS_URL", None)
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", "prior", "worker", "--threads", "1"],
            cwd=ROOT,
            env=variables,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _wait(what: str, predicate: Any, logs: list[Path], timeout_s: float = 180.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.2)
    tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{tails}")


def test_killed_worker_loses_and_duplicates_nothing(env: dict[str, Any], tmp_path: Path) -> None:
    settings = settings_for(env["home"], "tiny", claim_idle_ms=1500)
    with TestClient(create_app(settings)) as client:
        body = {
            "task": "drawer_open",
            "count": 5,
            "num_frames": 48,
            "round_size": 2,
            "seed": 9,
            "filters": LOOSE,
        }
        bid = client.post("/v1/batches", json=body).json()["id"]
        service = client.app.state.batches  # type: ignore[attr-defined]
        rounds = work_dir(service.store, bid) / "rounds"
        logs = [tmp_path / "w1.log", tmp_path / "w2.log"]
        first = _spawn(env, settings.queue_prefix, logs[0])
        try:
            _wait("a first stored round", lambda: (rounds / "00000" / "summary.json").is_file(), logs)
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=30)
            stored = sorted(p.name for p in rounds.iterdir() if not p.name.startswith("."))
            second = _spawn(env, settings.queue_prefix, logs[1])
            try:
                state = _wait(
                    "the batch to finish",
                    lambda: (
                        (j := service.queue.get(bid)) is not None and j.status == JobStatus.SUCCEEDED and j
                    ),
                    logs,
                )
            finally:
                second.terminate()
                second.wait(timeout=30)
        finally:
            if first.poll() is None:
                first.kill()
        assert state.attempts == 2, "the killed attempt was re-claimed"
        assert "resuming after" in logs[1].read_text()
        s = client.get(f"/v1/batches/{bid}").json()
        assert s["accepted"] == 5 and s["sampled"] == 2 * s["rounds"] and s["rounds"] > len(stored) > 0
        page = client.get(f"/v1/batches/{bid}/trajectories", params={"limit": 100}).json()
        assert [i["index"] for i in page["items"]] == [0, 1, 2, 3, 4]
    art = Path(settings.home) / "batches" / bid
    metas = [RobotTrajectory.load(p).meta["batch"] for p in sorted((art / "trajectories").glob("*.npz"))]
    keys = [(m["round"], m["row"]) for m in metas]
    assert keys == sorted(set(keys)), "each accepted row once, in round order"


def test_batch_id_follows_the_request_the_model_and_the_template(monkeypatch: pytest.MonkeyPatch) -> None:
    """Same request → same id; a changed task template (e.g. its stance) → a new id."""
    import dataclasses

    from protos.api_prior import CreateBatchRequest
    from services.prior import tasks as task_registry
    from services.prior.batches.jobs import batch_id

    req = CreateBatchRequest(task="punch", count=2, seed=0)
    first = batch_id(req, "m")
    assert batch_id(req, "m") == first and batch_id(req, "other") != first
    changed = dict(task_registry.TASKS)
    changed["punch"] = dataclasses.replace(changed["punch"], feet=None)
    monkeypatch.setattr(task_registry, "TASKS", changed)
    assert batch_id(req, "m") != first
