"""The trainer service end to end: HTTP API over real Redis, real worker processes, one SIGKILLed.

A job submitted over HTTP runs in a ``dreamctl trainer worker`` process, reports progress, is
killed mid-training (SIGKILL), is re-claimed by a second worker that resumes from the last
checkpoint, and yields a policy that downloads as a zip the gateway loads.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

from protos.embodiment import g1
from protos.jobs import JobStatus
from services.common.redis_server import ensure_embedded, stop_embedded
from services.robot_gateway.policy_runner import load_policy
from services.trainer.app import create_app
from services.trainer.config import TrainerSettings
from tests.api_checks import forbid_server_paths

ROOT = Path(__file__).resolve().parents[2]
CLAIM_IDLE_MS = 1500
DEADLINE_S = 240.0  # liveness bound only
FINAL = ("succeeded", "failed", "dead")


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory, reference_dir: Path) -> Iterator[dict[str, Any]]:
    base = tmp_path_factory.mktemp("trainer-service")
    root = base / "data"
    shutil.copytree(reference_dir, root / "refs")
    home = base / "home"
    ensure_embedded(home)
    yield {"home": home, "root": root, "prefix": f"t{uuid.uuid4().hex[:8]}"}
    stop_embedded(home)


@pytest.fixture
def client(env: dict[str, Any]) -> TestClient:
    settings = TrainerSettings(home=env["home"], data_roots=[env["root"]], queue_prefix=env["prefix"])
    return forbid_server_paths(TestClient(create_app(settings)), env["home"], env["root"])


def spawn_worker(env: dict[str, Any], log: Path) -> subprocess.Popen[bytes]:
    variables = os.environ | {
        "DREAMCTL_HOME": str(env["home"]),
        "DREAMCTL_DATA_ROOTS": str(env["root"]),
        "DREAMCTL_TRAINER_QUEUE_PREFIX": env["prefix"],
        "DREAMCTL_TRAINER_CLAIM_IDLE_MS": str(CLAIM_IDLE_MS),
        "DREAMCTL_TRAINER_BLOCK_MS": "200",
        "DREAMCTL_TRAINER_SAVE_INTERVAL": "5",
        "DREAMCTL_TRAINER_STEPS_PER_ENV": "4",
        "DREAMCTL_TRAINER_THREADS": "1",
        "PYTHONPATH": str(ROOT),
    }
    variables.pop("REDIS_URL", None)
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", "trainer", "worker"],
            cwd=ROOT,
            env=variables,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def wait_for(what: str, predicate: Any, logs: list[Path]) -> Any:
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{tails}")


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"references": "refs"}, "body.task"),
        ({"task": "juggle", "references": "refs"}, "body.task"),
        ({"task": "punch"}, "body"),
        ({"task": "punch", "references": "refs", "batch_id": "b1"}, "body"),
        ({"task": "punch", "references": "refs", "iterations": 0}, "body.iterations"),
        ({"task": "punch", "references": "refs", "num_envs": -1}, "body.num_envs"),
        ({"task": "punch", "references": "/etc"}, "references"),
        ({"task": "punch", "references": "missing"}, "references"),
        ({"task": "punch", "references": "refs", "video": True}, "body"),
        ({"task": "punch", "references": "refs", "goal_focus": 1.5}, "body.goal_focus"),
        ({"task": "punch", "references": "refs", "goal_lead_s": [2.0, 1.0]}, "body.goal_lead_s"),
        ({"task": "punch", "references": "refs", "eval_envs": -1}, "body.eval_envs"),
        ({"task": "punch", "references": "refs", "push_ramp_steps": -1}, "body.push_ramp_steps"),
        (
            {"task": "punch", "references": "refs", "step_clamp_ramp_steps": [9, 3]},
            "body.step_clamp_ramp_steps",
        ),
        (
            {"task": "punch", "references": "refs", "step_clamp_ramp_steps": [-1, 3]},
            "body.step_clamp_ramp_steps.0",
        ),
        ({"task": "punch", "references": "refs", "root_cutoff_hz": 0}, "body.root_cutoff_hz"),
        ({"task": "punch", "references": "refs", "mode": "dance"}, "body.mode"),
        ({"task": "punch", "references": "refs", "backend": "bullet"}, "body.backend"),
        ({"task": "punch", "references": "refs", "device": "tpu"}, "body.device"),
        ({"task": "none", "references": "refs", "eval_envs": 2, "eval_start_lead_s": 1.0}, "body"),
    ],
)
def test_bad_requests_get_4xx_naming_the_field(client: TestClient, body: dict[str, Any], field: str) -> None:
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 422, resp.text
    assert resp.json()["error"]["field"] == field


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_a_cuda_device_without_cuda_is_422_naming_device(client: TestClient) -> None:
    resp = client.post("/v1/jobs", json={"task": "punch", "references": "refs", "device": "cuda:0"})
    assert resp.status_code == 422, resp.text
    assert resp.json()["error"]["field"] == "device" and "no CUDA" in resp.json()["error"]["message"]


def test_unknown_jobs(client: TestClient) -> None:
    assert client.get("/v1/jobs/nope").status_code == 404
    assert client.get("/v1/jobs/nope/policy").status_code == 404
    assert client.get("/v1/jobs/nope/curve").status_code == 404
    assert client.get("/v1/jobs/nope/video").status_code == 404
    assert client.delete("/v1/jobs/nope").status_code == 404
    assert client.get("/v1/jobs/..%2Fetc").status_code in (404, 422)


def test_cancel_a_queued_job(client: TestClient) -> None:
    job = client.post("/v1/jobs", json={"task": "punch", "references": "refs", "job_id": "to-cancel"}).json()
    assert job["status"] == "queued"
    assert client.delete("/v1/jobs/to-cancel").json()["status"] == "cancelled"
    assert client.get("/v1/jobs/to-cancel/policy").status_code == 409


def test_job_survives_a_killed_worker_and_yields_a_policy(
    client: TestClient, env: dict[str, Any], tmp_path: Path
) -> None:
    body = {"task": "punch", "references": "refs", "iterations": 40, "num_envs": 4, "job_id": "punch-1"}
    body |= {
        "goal_focus": 1.0,
        "goal_lead_s": [0.6, 1.2],
        "push_ramp_steps": 100,
        "step_clamp_ramp_steps": [100, 200],
        "root_cutoff_hz": 3.0,
        "eval_envs": 3,
        "eval_start_lead_s": 1.0,
        "video": True,
    }
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 202, resp.text
    assert client.post("/v1/jobs", json=body).json()["id"] == "punch-1"  # idempotent
    logs = [tmp_path / "worker-a.log", tmp_path / "worker-b.log"]
    first = spawn_worker(env, logs[0])
    second = None
    try:
        running = wait_for(
            "training progress past the first checkpoint",
            lambda: (
                (s := client.get("/v1/jobs/punch-1").json())["iteration"] is not None
                and s["iteration"] >= 7
                and s
            ),
            logs,
        )
        assert running["status"] == "running" and running["env_steps"] > 0
        assert "iteration" in running["message"]
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
        second = spawn_worker(env, logs[1])
        done = wait_for(
            "the job to finish in the second worker",
            lambda: (s := client.get("/v1/jobs/punch-1").json())["status"] in FINAL and s,
            logs,
        )
        # a running job is cancelled at its next iteration; the worker stays up
        client.post("/v1/jobs", json=body | {"job_id": "punch-2", "iterations": 1000, "video": False})
        wait_for(
            "the second job to run",
            lambda: (client.get("/v1/jobs/punch-2").json()["iteration"] or 0) >= 1,
            logs,
        )
        assert client.delete("/v1/jobs/punch-2").json()["status"] == "cancelled"
        wait_for("the cancelled job to stop", lambda: "job punch-2 cancelled" in logs[1].read_text(), logs)
        assert second.poll() is None
        assert client.get("/v1/jobs/punch-2").json()["status"] == "cancelled"
        assert client.get("/v1/jobs/punch-2/policy").status_code == 409
    finally:
        for proc in (first, second):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=60)
    assert done["status"] == JobStatus.SUCCEEDED, done
    assert done["attempts"] == 2 and done["iteration"] == 39 and done["env_steps"] == 40 * 4 * 4
    assert "resumed" in logs[1].read_text()
    run = env["home"] / "runs" / "punch-1"
    iterations = [json.loads(x)["iteration"] for x in (run / "progress.jsonl").read_text().splitlines()]
    assert iterations == list(range(40))  # the killed attempt's lines past its checkpoint were dropped

    resp = client.get(done["policy_url"])
    assert resp.status_code == 200 and resp.headers["content-type"] == "application/zip"
    out = tmp_path / "policy"
    zipfile.ZipFile(io.BytesIO(resp.content)).extractall(out)
    files = {p.name for p in out.iterdir()}
    assert {"policy.pt", "policy.pt.json", "policy.onnx", "policy.onnx.json"} <= files
    assert "reference.npz" not in files  # autonomous: the gateway runs it from a task command
    loaded = load_policy(out, g1(), 50.0)
    assert loaded.meta.task == "punch" and loaded.meta.meta["job_id"] == "punch-1"
    assert loaded.meta.autonomous and loaded.meta.action_offset == "default_pose"
    assert loaded.meta.task_command is not None and loaded.meta.task_command.target_object == "target"
    assert loaded.reference is None

    evaluation = done["evaluation"]
    assert evaluation["episodes"] == 3 and evaluation["start_lead_s"] == 1.0
    assert 0.0 <= evaluation["success_ratio"] <= 1.0
    gif = client.get(done["video_url"])
    assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
    assert gif.content[:6] in (b"GIF87a", b"GIF89a")
    curve = client.get("/v1/jobs/punch-1/curve", params={"max_points": 10}).json()
    assert curve["iterations"] == 40 and len(curve["points"]) == 10
    assert curve["points"][0]["iteration"] == 0 and curve["points"][-1]["iteration"] == 39
    assert all(p["env_steps"] > 0 and math.isfinite(p["mean_reward"]) for p in curve["points"])
    assert client.get("/v1/jobs/punch-1/curve", params={"max_points": 1}).status_code == 422
    assert client.get("/v1/jobs/punch-2/video").status_code == 409
