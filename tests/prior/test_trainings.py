"""Training a prior through the prior server: the API over real Redis, in-process and real workers.

The dataset is a real robot-space dataset (windows of the demo G1 clip, the retarget service's
layout); trainings use the ``tiny`` preset for a few dozen steps. The server starts with no
checkpoint at all and serves the trained model by id without a restart.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pytest
from fastapi.testclient import TestClient

from protos.api_prior import TrainPresetName
from protos.trajectory import RobotTrajectory
from services.common.queue import Worker
from services.common.redis_server import ensure_embedded, stop_embedded
from services.prior.api.app import create_app
from services.prior.training.jobs import TrainingsService
from services.prior.training.loop import TRAIN_PRESETS
from services.prior.training.worker import TrainingHandler
from tests.api_checks import forbid_server_paths
from tests.prior.server_env import JAX_TEST_CACHE, settings_for, write_dataset

ROOT = Path(__file__).resolve().parents[2]
TINY = {"dataset": "g1demo", "preset": "tiny", "batch_size": 4}
"""A training request, less its model id: the tiny preset on the demo dataset."""


@pytest.fixture(scope="module")
def home(demo_g1_clip: RobotTrajectory, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    home = tmp_path_factory.mktemp("prior-trainings")
    write_dataset(home / "datasets" / "g1demo", demo_g1_clip, "a person lifts a box")
    broken = home / "datasets" / "broken"
    broken.mkdir(parents=True)
    (broken / "manifest.json").write_text(json.dumps({"schema": "something/else"}))
    ensure_embedded(home)
    yield home
    stop_embedded(home)


@pytest.fixture
def client(home: Path) -> Iterator[TestClient]:
    settings = settings_for(home, None, claim_idle_ms=1500, train_cancel_poll_s=0.05)
    with TestClient(create_app(settings)) as c:
        yield forbid_server_paths(c, home)


def _service(client: TestClient) -> TrainingsService:
    return client.app.state.trainings  # type: ignore[attr-defined,no-any-return]


def _worker(client: TestClient) -> Worker:
    service = _service(client)
    return Worker(service.queue, TrainingHandler(service), block_ms=50)


def _until(what: str, predicate: Any, timeout_s: float = 60.0, logs: Path | None = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.05)
    tail = logs.read_text(errors="replace")[-3000:] if logs is not None and logs.exists() else ""
    pytest.fail(f"timed out waiting for {what}\n{tail}")


def test_presets_match_the_training_presets() -> None:
    assert set(get_args(TrainPresetName)) == set(TRAIN_PRESETS)


def test_train_through_the_api_then_sample_and_batch_with_the_new_model(client: TestClient) -> None:
    assert client.get("/v1/models").json() == {"models": []}
    r = client.post("/v1/samples", json={"text": "a person waves", "length_s": 2.0})
    assert r.status_code == 422 and r.json()["error"]["field"] == "body.model", r.text
    assert "POST /v1/trainings" in r.json()["error"]["message"]

    body = TINY | {"model": "m1", "steps": 30}
    r = client.post("/v1/trainings", json=body)
    assert r.status_code == 202, r.text
    s = r.json()
    assert (s["id"], s["status"], s["model"], s["dataset"], s["step"], s["steps"]) == (
        "m1",
        "queued",
        "m1",
        "g1demo",
        0,
        30,
    )
    assert s["batch_size"] == 4 and s["losses"] == [] and s["loss"] is None
    again = client.post("/v1/trainings", json=body)
    assert again.status_code == 200 and again.json()["id"] == "m1"
    clash = client.post("/v1/trainings", json=body | {"steps": 31})
    assert clash.status_code == 409 and clash.json()["error"]["field"] == "body.model", clash.text

    def advanced() -> dict[str, Any] | None:
        x = client.get("/v1/trainings/m1").json()
        return x if x["step"] > 0 or x["status"] not in ("queued", "running") else None

    worker = threading.Thread(target=_worker(client).run_once, kwargs={"block_ms": 1000})
    worker.start()
    try:
        running = _until("progress", advanced)
    finally:
        worker.join(timeout=120)
    assert running["status"] == "running" and 0 < running["step"] < 30, running  # seen mid-way
    assert 0 <= running["progress"] < 1 and running["losses"] and running["message"]
    s = client.get("/v1/trainings/m1").json()
    assert s["status"] == "succeeded", s
    assert s["step"] == 30 and s["progress"] == 1.0 and s["attempts"] == 1
    steps = [p[0] for p in s["losses"]]
    assert steps == list(range(1, 31)) and s["loss"] == pytest.approx(s["losses"][-1][1])
    assert all(np.isfinite(p[1]) and p[1] > 0 for p in s["losses"])
    assert set(s["metrics"]) == {"loss_first", "loss_last", "steps_per_s"} and s["elapsed_s"] > 0
    assert s["metrics"]["loss_last"] == pytest.approx(s["loss"])

    # the committed checkpoint: weights, no optimiser state, the job's record
    home = Path(client.app.state.settings.home)  # type: ignore[attr-defined]
    model_dir = home / "checkpoints" / "m1"
    files = sorted(p.name for p in model_dir.iterdir())
    assert files == ["config.json", "model.safetensors", "stats.safetensors", "training.json"]
    assert json.loads((model_dir / "training.json").read_text())["job_id"] == "m1"
    assert not (home / "runs" / "prior-train-m1" / "checkpoint" / "model.safetensors").exists()

    # the running server serves it by id: listed, sampled, batched
    (m,) = client.get("/v1/models").json()["models"]
    assert (m["id"], m["step"], m["default"], m["path"]) == ("m1", 30, False, "checkpoints/m1")
    sample = {"text": "a person lifts a box", "length_s": 2.0, "num_samples": 2, "model": "m1"}
    r = client.post("/v1/samples", json=sample | {"return": ["trajectory"]})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["model"] == "m1" and len(out["samples"]) == 2
    assert np.asarray(out["samples"][0]["trajectory"]["joint_pos"]).shape == (40, 29)
    batch = client.post("/v1/batches", json={"task": "punch", "count": 1, "model": "m1"})
    assert batch.status_code == 201, batch.text
    assert client.get(f"/v1/batches/{batch.json()['id']}").json()["model"] == "m1"

    done = client.post("/v1/trainings", json=body)
    assert done.status_code == 200 and done.json()["status"] == "succeeded"
    other = client.post("/v1/trainings", json=body | {"job_id": "m1-again"})
    assert other.status_code == 409 and other.json()["error"]["field"] == "body.model"


def _spawn(home: Path, prefix: str, log: Path) -> subprocess.Popen[bytes]:
    variables = os.environ | {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_PRIOR_QUEUE_PREFIX": prefix,
        "DREAMCTL_PRIOR_CLAIM_IDLE_MS": "1500",
        "DREAMCTL_PRIOR_BLOCK_MS": "200",
        "DREAMCTL_PRIOR_JAX_CACHE_DIR": str(JAX_TEST_CACHE),
        "PYTHONPATH": str(ROOT),
    }
    variables.pop("REDIS_URL", None)
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", "prior", "train-worker", "--threads", "1"],
            cwd=ROOT,
            env=variables,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _saved_step(run: Path) -> int:
    try:
        return int(json.loads((run / "checkpoint" / "config.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def test_killed_worker_is_reclaimed_and_resumes_from_its_checkpoint(
    client: TestClient, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    body = TINY | {"model": "m2", "steps": 150, "checkpoint_every": 10}
    assert client.post("/v1/trainings", json=body).status_code == 202
    service = _service(client)
    run = service.run_dir("m2")
    log = tmp_path / "worker.log"
    proc = _spawn(Path(service.settings.home), service.settings.queue_prefix, log)
    try:
        _until("a first saved checkpoint", lambda: _saved_step(run) >= 10, timeout_s=120, logs=log)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    saved = _saved_step(run)
    before = client.get("/v1/trainings/m2").json()
    assert before["status"] == "running" and before["attempts"] == 1
    assert 10 <= saved < 150 and before["step"] >= saved, (saved, before["step"])

    worker = _worker(client)
    with caplog.at_level(logging.INFO, logger="services.prior.training.worker"):
        _until("the re-claim", lambda: worker.run_once(block_ms=200) == "m2", timeout_s=60)
    assert f"resuming at step {saved}" in caplog.text
    s = client.get("/v1/trainings/m2").json()
    assert s["status"] == "succeeded" and s["attempts"] == 2 and s["step"] == 150, s
    lines = service.progress("m2").read()
    assert [e["step"] for e in lines] == list(range(1, 151)), "each step once: resumed, not restarted"
    assert {e["attempt"] for e in lines if e["step"] <= saved} == {1}
    assert {e["attempt"] for e in lines if e["step"] > saved} == {2}
    elapsed = [e["elapsed_s"] for e in lines]
    assert elapsed == sorted(elapsed), "training time continues across attempts"


def test_cancel_saves_and_stops(client: TestClient) -> None:
    body = TINY | {"model": "m3", "steps": 100_000}
    assert client.post("/v1/trainings", json=body).status_code == 202
    worker = threading.Thread(target=_worker(client).run_once, kwargs={"block_ms": 1000})
    worker.start()
    try:
        _until("progress", lambda: client.get("/v1/trainings/m3").json()["step"] >= 3)
        r = client.delete("/v1/trainings/m3")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
    finally:
        worker.join(timeout=60)
    assert not worker.is_alive()
    s = client.get("/v1/trainings/m3").json()
    assert s["status"] == "cancelled" and 3 <= s["step"] < 100_000
    assert _saved_step(_service(client).run_dir("m3")) == s["step"], "stopped at a save"
    assert not (Path(client.app.state.settings.home) / "checkpoints" / "m3").exists()  # type: ignore[attr-defined]
    assert client.delete("/v1/trainings/m3").json()["status"] == "cancelled"  # cancelling again: no-op


def test_unreadable_dataset_fails_the_job_without_retry(client: TestClient) -> None:
    r = client.post("/v1/trainings", json=TINY | {"model": "m4", "dataset": "broken", "steps": 5})
    assert r.status_code == 202, r.text
    assert _worker(client).run_once(block_ms=1000) == "m4"
    s = client.get("/v1/trainings/m4").json()
    assert s["status"] == "failed" and s["attempts"] == 1, s
    assert "dataset" in s["error"] and "broken" in s["error"] and "schema" in s["error"]


BAD = [
    ("unknown dataset", {"dataset": "nope"}, 422, "body.dataset"),
    ("dataset path", {"dataset": "../g1demo"}, 422, "body.dataset"),
    ("unknown preset", {"preset": "huge"}, 422, "body.preset"),
    ("zero steps", {"steps": 0}, 422, "body.steps"),
    ("too many steps", {"steps": 1_000_001}, 422, "body.steps"),
    ("zero batch", {"batch_size": 0}, 422, "body.batch_size"),
    ("bad model id", {"model": "a/b"}, 422, "body.model"),
    ("hidden model id", {"model": ".m"}, 422, "body.model"),
    ("bad job id", {"job_id": "x y"}, 422, "body.job_id"),
    ("negative seed", {"seed": -1}, 422, "body.seed"),
    ("extra field", {"lr": 1.0}, 422, "body.lr"),
    ("no dataset", {"dataset": None}, 422, "body.dataset"),
]


@pytest.mark.parametrize(("name", "edit", "code", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_training_requests_name_the_field(
    client: TestClient, name: str, edit: dict[str, Any], code: int, field: str
) -> None:
    body = {k: v for k, v in (TINY | {"model": "bad"} | edit).items() if v is not None}
    r = client.post("/v1/trainings", json=body)
    assert r.status_code == code and r.json()["error"]["field"] == field, r.text


def test_existing_checkpoint_and_unknown_ids(client: TestClient) -> None:
    home = Path(client.app.state.settings.home)  # type: ignore[attr-defined]
    (home / "checkpoints" / "taken").mkdir(parents=True)
    r = client.post("/v1/trainings", json=TINY | {"model": "taken"})
    assert r.status_code == 409 and r.json()["error"]["field"] == "body.model", r.text
    for method in ("get", "delete"):
        r = getattr(client, method)("/v1/trainings/nope")
        assert r.status_code == 404 and r.json()["error"]["field"] == "job_id", r.text
    assert client.get("/v1/trainings/.hidden").status_code == 422
    # a checkpoint written by someone else after the submit: the job fails naming it, trains nothing
    assert client.post("/v1/trainings", json=TINY | {"model": "late"}).status_code == 202
    (home / "checkpoints" / "late").mkdir()
    assert _worker(client).run_once(block_ms=1000) == "late"
    s = client.get("/v1/trainings/late").json()
    assert s["status"] == "failed" and "'late' was written by someone else" in s["error"], s
    assert s["step"] == 0
    r = client.post("/v1/samples", json={"text": "a person waves", "model": "taken"})
    assert r.status_code == 422 and "unknown model 'taken'" in r.json()["error"]["message"]


def test_trainings_need_the_token_like_every_mutating_route(home: Path) -> None:
    token = "t" * 32
    with TestClient(create_app(settings_for(home, None, api_token=token))) as c:
        body = TINY | {"model": "guarded"}
        assert c.post("/v1/trainings", json=body).status_code == 401
        assert c.delete("/v1/trainings/guarded").status_code == 401
        assert c.get("/v1/trainings/guarded").status_code == 404  # reads stay open
        auth = {"Authorization": f"Bearer {token}"}
        assert c.post("/v1/trainings", json=body, headers=auth).status_code == 202
        assert c.delete("/v1/trainings/guarded", headers=auth).json()["status"] == "cancelled"
