"""Fault injection on the job queue: Redis killed mid-job, workers stopped mid-unit (issue 13).

Real processes on loopback: the embedded ``redis-server`` run by the same :class:`Supervisor`
``dreamctl up`` uses (so a SIGKILL is followed by a restart from the AOF, no manual step), real
``dreamctl <service> worker`` processes, the real apps over Starlette's TestClient. Each test
asserts the counts: every item once (lost 0, duplicated 0), attempts unchanged by an outage, a
SIGTERMed worker gone within 5 s with its job back in the queue.

A worker SIGKILLed mid-job is covered per job kind by the service suites (``docs/reliability.md``):
``tests/retarget/test_worker.py``, ``tests/prior/test_batches.py``, ``tests/prior/test_trainings.py``
and ``tests/trainer/test_service.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from protos.jobs import JobState, JobStatus
from services.cli.supervisor import ServiceSpec, Supervisor, SupervisorOptions
from services.common.redis_server import answers, clear_supervised, connect, server_command

ROOT = Path(__file__).resolve().parents[2]
DEADLINE_S = 120.0
"""Liveness bound of every wait (each normally ends in seconds)."""
CLAIM_IDLE_MS = 1500
"""Re-claim idle time of the test workers (short, so a lost entry would be stolen during the test)."""
STOP_BOUND_S = 5.0
"""Issue 13: a worker exits within 5 s of SIGTERM."""
OUTAGE_S = 2 * CLAIM_IDLE_MS / 1000
"""How long Redis stays down in the outage tests: longer than the claim idle time."""
SUPERVISION = SupervisorOptions(backoff_s=OUTAGE_S, poll_s=0.1)
"""``dreamctl up``'s supervisor with its first restart delayed to ``OUTAGE_S``."""


@dataclass
class QueueRedis:
    """A supervised embedded Redis of ``home``; :meth:`kill` SIGKILLs it (the supervisor restarts it)."""

    home: Path
    supervisor: Supervisor
    held: threading.Event
    """While set, the supervisor does not restart the server (an outage of the test's length)."""

    def pid(self) -> int:
        pid = self.supervisor.states()["redis"].pid
        assert pid is not None, "redis is down"
        return pid

    def kill(self) -> float:
        """SIGKILL the server; returns when it answers again (restarted from its AOF): the outage, s."""
        t0 = time.monotonic()
        os.kill(self.pid(), signal.SIGKILL)
        _wait("redis to go down", lambda: not answers(self.home), [])
        _wait("the supervisor to restart redis", lambda: answers(self.home), [])
        return time.monotonic() - t0


@pytest.fixture
def queue_redis(tmp_path: Path) -> Iterator[QueueRedis]:
    """The embedded Redis of a fresh home, supervised as ``dreamctl up`` does (monitor thread)."""
    home = tmp_path / "home"
    spec = ServiceSpec("redis", ("redis-server",), command=tuple(server_command(home, os.getpid())))
    sup = Supervisor([spec], tmp_path / "logs", options=SUPERVISION)
    sup.start()
    stop = threading.Event()
    held = threading.Event()

    def monitor_loop() -> None:
        while not stop.wait(0.1):
            if not held.is_set():
                sup.poll()

    monitor = threading.Thread(target=monitor_loop)
    monitor.start()
    try:
        _wait("redis to answer", lambda: answers(home), [])
        yield QueueRedis(home, sup, held)
    finally:
        stop.set()
        monitor.join()
        sup.stop()
        clear_supervised(home)


def _wait(what: str, predicate: Callable[[], Any], logs: list[Path], timeout_s: float = DEADLINE_S) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.05)
    tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{tails}")


def _spawn(argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    variables = os.environ | {"PYTHONPATH": str(ROOT), "DREAMCTL_LOG_LEVEL": "INFO"} | env
    variables.pop("REDIS_URL", None)
    with log.open("ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", *argv], cwd=ROOT, env=variables, stdout=out, stderr=out
        )


def _sigterm(proc: subprocess.Popen[bytes]) -> float:
    """SIGTERM ``proc``; returns seconds until it exited (asserting exit code 0)."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=DEADLINE_S)
    elapsed = time.monotonic() - t0
    assert code == 0, f"exit code {code}"
    return elapsed


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=DEADLINE_S)


def _not_held(jobs: list[JobState]) -> None:
    """Nothing is left running by a stopped worker: each job finished or queued, attempts unused."""
    for j in jobs:
        assert j.status in (JobStatus.SUCCEEDED, JobStatus.QUEUED), (j.id, j.status, j.error)
        assert j.attempts == (1 if j.status == JobStatus.SUCCEEDED else 0), (j.id, j.attempts, j.message)


ITEMS = 8
"""Files of the dataset build: copies of one G1 clip (robot-space: no solver to compile)."""


def _g1_root(root: Path, demo: Path, n: int) -> Path:
    (root / "g1").mkdir(parents=True, exist_ok=True)
    clip = demo / "g1" / "whole_body_tracking" / "sub3_largebox_003_mj.npz"
    for i in range(n):
        shutil.copy(clip, root / "g1" / f"clip_{i:02d}.npz")
    return root


# --- the APIs during an outage ------------------------------------------------------------------


def test_apis_answer_503_with_retry_after_while_redis_is_down(
    queue_redis: QueueRedis, tmp_path: Path, demo_dir: Path, demo_g1_clip: Any
) -> None:
    from services.prior.api.app import create_app as prior_app
    from services.retarget.app import create_app as retarget_app
    from services.trainer.app import create_app as trainer_app
    from services.trainer.config import TrainerSettings
    from tests.prior.server_env import settings_for as prior_settings
    from tests.prior.server_env import write_dataset
    from tests.retarget.build_fixtures import settings_for as retarget_settings

    home, prefix = queue_redis.home, f"t{uuid.uuid4().hex[:8]}"
    root = _g1_root(tmp_path / "data", demo_dir, 1)
    write_dataset(home / "datasets" / "pd", demo_g1_clip, "a person lifts a box")
    apps = {
        "retarget": retarget_app(retarget_settings(home, root, prefix)),
        "prior": prior_app(prior_settings(home, None)),
        "trainer": trainer_app(TrainerSettings(home=home, data_roots=[root], queue_prefix=prefix)),
    }
    build = {"name": "d", "sources": [{"format": "g1", "path": "g1/*.npz"}]}
    reads = {"retarget": "/v1/datasets/d", "prior": "/v1/trainings/none", "trainer": "/v1/jobs/none"}
    writes = {
        "retarget": ("/v1/datasets", build | {"name": "e"}),
        "prior": ("/v1/trainings", {"dataset": "pd", "preset": "tiny", "model": "m", "steps": 1}),
        "trainer": ("/v1/jobs", {"task": "punch", "references": "g1", "iterations": 1, "num_envs": 1}),
    }
    clients = {name: TestClient(app) for name, app in apps.items()}
    assert clients["retarget"].post("/v1/datasets", json=build).status_code == 201
    for name, c in clients.items():  # up: the services work
        assert c.get("/healthz").status_code == 200, name
        assert c.get(reads[name]).status_code in (200, 404), name
    queue_redis.held.set()
    os.kill(queue_redis.pid(), signal.SIGKILL)
    _wait("redis to go down", lambda: not answers(home), [])
    latencies = []
    try:
        for name, c in clients.items():
            responses = []
            for method, url, body in [
                ("GET", "/healthz", None),
                ("GET", reads[name], None),
                ("POST", *writes[name]),
            ]:
                t0 = time.monotonic()
                responses.append(c.request(method, url, json=body))
                latencies.append(time.monotonic() - t0)
            for r in responses:
                assert r.status_code == 503, (name, r.request.url, r.status_code, r.text)
                assert int(r.headers["Retry-After"]) > 0, (name, r.headers)
            for r in responses[1:]:
                assert r.json()["error"]["code"] == "unavailable", (name, r.text)
    finally:
        queue_redis.held.clear()
        t0 = time.monotonic()
        _wait("the supervisor to restart redis", lambda: answers(home), [])
        restart_s = time.monotonic() - t0
    for name, c in clients.items():  # and recovered without a manual step
        assert c.get("/healthz").status_code == 200, name
        assert c.get(reads[name]).status_code in (200, 404), name
    assert clients["retarget"].get("/v1/datasets/d").json()["progress"]["total"] == 1, "kept by the AOF"
    print(
        f"\nFIGURE 503s: {len(latencies)} requests, slowest {max(latencies):.2f} s; restart {restart_s:.2f} s"
    )


# --- a dataset build ----------------------------------------------------------------------------


def test_redis_killed_during_a_dataset_build(queue_redis: QueueRedis, tmp_path: Path, demo_dir: Path) -> None:
    from services.common.artifacts import ArtifactStore
    from services.retarget.app import create_app
    from services.retarget.builds import DatasetsService
    from tests.retarget.build_fixtures import settings_for, worker_env

    home, root = queue_redis.home, _g1_root(tmp_path / "data", demo_dir, ITEMS)
    prefix = f"t{uuid.uuid4().hex[:8]}"
    settings = settings_for(home, root, prefix, claim_idle_ms=CLAIM_IDLE_MS)
    client = TestClient(create_app(settings))
    body: dict[str, Any] = {"name": "faults", "sources": [{"format": "g1", "path": "g1/*.npz"}]}
    body["options"] = {"processing": {"window_frames": 100, "overlap_frames": 20}}
    created = client.post("/v1/datasets", json=body)
    assert created.status_code == 201, created.text
    service = DatasetsService(settings, connect(None, home), ArtifactStore(home))
    log = tmp_path / "worker.log"
    env = worker_env(home, root, prefix, CLAIM_IDLE_MS)
    worker = _spawn(["retarget", "worker", "--concurrency", "1"], env, log)
    try:

        def status() -> dict[str, Any]:
            return dict(client.get("/v1/datasets/faults").json())

        _wait("a first item done", lambda: status()["progress"]["done"] >= 1, [log])
        assert status()["progress"]["done"] < ITEMS, "the build must still be running when Redis dies"
        outage_s = queue_redis.kill()
        final = _wait(
            "the build to finish", lambda: (s := status())["status"] in ("succeeded", "failed") and s, [log]
        )
        jobs = service.queue.list_jobs(limit=50)

        # SIGTERM mid-build: the worker is gone within 5 s, the running item goes back to the queue
        again = client.post("/v1/datasets", json=body | {"name": "stopped"})
        assert again.status_code == 201, again.text
        _wait(
            "a running item",
            lambda: any(j.status == JobStatus.RUNNING for j in service.queue.list_jobs()),
            [log],
        )
        stopped_s = _sigterm(worker)
    finally:
        _stop([worker])
    assert final["status"] == "succeeded" and final["progress"] == {"done": ITEMS, "total": ITEMS}, final
    assert final["counts"]["clips"] == ITEMS and final["counts"]["failed"] == 0, final["counts"]
    manifest = json.loads((home / "datasets" / "faults" / "manifest.json").read_text())
    sources = sorted(c["source_id"] for c in manifest["clips"])
    assert sources == sorted(f"g1:g1/clip_{i:02d}.npz" for i in range(ITEMS)), "every item once"
    assert len(jobs) == ITEMS + 1 and all(j.status == JobStatus.SUCCEEDED for j in jobs), jobs
    assert [j.attempts for j in jobs] == [1] * (ITEMS + 1), "the outage used no attempt"
    assert service.queue.dead_letters() == []
    assert stopped_s < STOP_BOUND_S, f"the retarget worker took {stopped_s:.2f} s to stop"
    _not_held([j for j in service.queue.list_jobs(limit=50) if j.payload["dataset"] == "stopped"])
    print(
        f"\nFIGURE dataset build: redis outage {outage_s:.2f} s; retarget worker stopped in {stopped_s:.2f} s"
    )


# --- a prior batch ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def queue_tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory, demo_dir: Path) -> Path:
    """A ``tiny`` prior trained 40 steps on the demo G1 clips (as ``tests/prior/conftest.py``'s)."""
    from protos.motion import feature_statistics
    from protos.trajectory_formats import from_mjlab_npz
    from services.common.motion_features import encode_trajectory
    from services.prior.training.data import MotionClip
    from services.prior.training.loop import TRAIN_PRESETS, train

    clips = []
    for path in sorted((demo_dir / "g1" / "whole_body_tracking").glob("*.npz")):
        feats = encode_trajectory(from_mjlab_npz(path)).features
        clips += [
            MotionClip(feats[s : s + 120], ("a person lifts a box",)) for s in range(0, len(feats) - 60, 40)
        ]
    mean, std = feature_statistics([c.features for c in clips])
    out = tmp_path_factory.mktemp("prior") / "ck"
    train(
        out, {"g1": clips}, {"g1": 1.0}, mean, std, replace(TRAIN_PRESETS["tiny"], steps=40), progress=False
    )
    return out


LOOSE = [
    {"name": "target_error", "params": {"max_error_m": 1.0}},
    {"name": "root_height", "params": {"min_height_m": 0.0}},
]
"""Filters the tiny model passes (as ``tests/prior/test_batches.py``)."""


def test_redis_killed_during_a_prior_batch(
    queue_redis: QueueRedis, queue_tiny_checkpoint: Path, tmp_path: Path
) -> None:
    from protos.trajectory import RobotTrajectory
    from services.prior.api.app import create_app
    from services.prior.batches.jobs import work_dir
    from tests.prior.server_env import JAX_TEST_CACHE, settings_for

    home = queue_redis.home
    shutil.copytree(queue_tiny_checkpoint, home / "checkpoints" / "tiny")
    settings = settings_for(home, "tiny", claim_idle_ms=CLAIM_IDLE_MS)
    env = {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_PRIOR_QUEUE_PREFIX": settings.queue_prefix,
        "DREAMCTL_PRIOR_CLAIM_IDLE_MS": str(CLAIM_IDLE_MS),
        "DREAMCTL_PRIOR_BLOCK_MS": "200",
        "DREAMCTL_PRIOR_JAX_CACHE_DIR": str(JAX_TEST_CACHE),
    }
    body = {"task": "drawer_open", "count": 5, "num_frames": 48, "round_size": 2, "seed": 9, "filters": LOOSE}
    log = tmp_path / "worker.log"
    with TestClient(create_app(settings)) as client:
        bid = client.post("/v1/batches", json=body).json()["id"]
        service = client.app.state.batches  # type: ignore[attr-defined]
        rounds = work_dir(service.store, bid) / "rounds"
        worker = _spawn(["prior", "worker", "--threads", "1"], env, log)
        try:
            _wait("a first stored round", lambda: (rounds / "00000" / "summary.json").is_file(), [log])
            outage_s = queue_redis.kill()
            final = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.DEAD)

            def done(job_id: str) -> bool:
                return (state := service.queue.get(job_id)) is not None and state.status in final

            _wait("the batch to finish", lambda: done(bid), [log])
            state = service.queue.get(bid)
            s = client.get(f"/v1/batches/{bid}").json()
            page = client.get(f"/v1/batches/{bid}/trajectories", params={"limit": 100}).json()

            # SIGTERM mid-round: gone within 5 s; the batch is queued again, its rounds kept
            big = client.post("/v1/batches", json=body | {"count": 1000, "seed": 10}).json()["id"]
            big_rounds = work_dir(service.store, big) / "rounds"
            _wait(
                "a round of the second batch",
                lambda: (big_rounds / "00000" / "summary.json").is_file(),
                [log],
            )
            stopped_s = _sigterm(worker)
            stopped = service.queue.get(big)
        finally:
            _stop([worker])
    assert state is not None and (state.status, state.attempts) == (JobStatus.SUCCEEDED, 1), state
    assert s["accepted"] == 5 and s["sampled"] == 2 * s["rounds"], s
    assert [i["index"] for i in page["items"]] == [0, 1, 2, 3, 4], "every trajectory once"
    art = home / "batches" / bid
    metas = [RobotTrajectory.load(p).meta["batch"] for p in sorted((art / "trajectories").glob("*.npz"))]
    keys = [(m["round"], m["row"]) for m in metas]
    assert len(keys) == 5 and keys == sorted(set(keys)), "each accepted row once, in round order"
    assert stopped_s < STOP_BOUND_S, f"the prior worker took {stopped_s:.2f} s to stop"
    assert stopped is not None and (stopped.status, stopped.attempts) == (JobStatus.QUEUED, 0), stopped
    assert (big_rounds / "00000" / "summary.json").is_file(), "the rounds done are kept for the next worker"
    print(f"\nFIGURE prior batch: redis outage {outage_s:.2f} s; prior worker stopped in {stopped_s:.2f} s")


# --- training jobs: SIGTERM mid-training --------------------------------------------------------


def test_sigterm_stops_a_prior_train_worker_with_a_checkpoint(
    queue_redis: QueueRedis, tmp_path: Path, demo_g1_clip: Any
) -> None:
    from services.prior.api.app import create_app
    from tests.prior.server_env import settings_for, write_dataset

    home = queue_redis.home
    write_dataset(home / "datasets" / "demo", demo_g1_clip, "a person lifts a box")
    settings = settings_for(home, None, claim_idle_ms=CLAIM_IDLE_MS)
    env = {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_PRIOR_QUEUE_PREFIX": settings.queue_prefix,
        "DREAMCTL_PRIOR_CLAIM_IDLE_MS": str(CLAIM_IDLE_MS),
        "DREAMCTL_PRIOR_BLOCK_MS": "200",
        "DREAMCTL_PRIOR_TRAIN_SAVE_EVERY_S": "1000",
    }
    body = {"dataset": "demo", "preset": "tiny", "model": "stopped", "steps": 100_000, "batch_size": 4}
    log = tmp_path / "worker.log"
    with TestClient(create_app(settings)) as client:
        created = client.post("/v1/trainings", json=body)
        assert created.status_code in (200, 201, 202), created.text
        job_id = created.json()["id"]
        service = client.app.state.trainings  # type: ignore[attr-defined]
        worker = _spawn(["prior", "train-worker", "--threads", "1"], env, log)
        try:
            _wait("training steps", lambda: (j := service.queue.get(job_id)) and "loss" in j.message, [log])
            stopped_s = _sigterm(worker)
        finally:
            _stop([worker])
        state = service.queue.get(job_id)
        config = json.loads((service.run_dir(job_id) / "checkpoint" / "config.json").read_text())
    assert stopped_s < STOP_BOUND_S, f"the prior train worker took {stopped_s:.2f} s to stop"
    assert state is not None and (state.status, state.attempts) == (JobStatus.QUEUED, 0), state
    assert config["step"] > 0, "saved on the stop, so the next worker resumes from it"
    print(f"\nFIGURE prior train worker stopped in {stopped_s:.2f} s at step {config['step']}")


@pytest.fixture(scope="module")
def queue_reference_dir(tmp_path_factory: pytest.TempPathFactory, demo_g1_clip: Any) -> Path:
    """Two reference trajectories: the demo clip's halves (as ``tests/trainer/conftest.py``'s)."""
    from protos.trajectory import RobotTrajectory

    out, clip, n = tmp_path_factory.mktemp("references"), demo_g1_clip, demo_g1_clip.num_frames
    for i, (a, b) in enumerate(((0, n // 2 + 40), (n // 2 - 40, n))):
        RobotTrajectory(
            fps=clip.fps,
            root_pos=clip.root_pos[a:b] - [*clip.root_pos[a, :2], 0.0],
            root_quat=clip.root_quat[a:b],
            joint_pos=clip.joint_pos[a:b],
            text="demo box lift",
            source=f"{clip.source}[{a}:{b}]",
        ).save(out / f"clip_{i}.npz")
    return out


def test_sigterm_stops_a_trainer_worker_mid_training(
    queue_redis: QueueRedis, tmp_path: Path, queue_reference_dir: Path
) -> None:
    from services.trainer.app import create_app
    from services.trainer.config import TrainerSettings

    home, root, prefix = queue_redis.home, tmp_path / "data", f"t{uuid.uuid4().hex[:8]}"
    shutil.copytree(queue_reference_dir, root / "refs")
    settings = TrainerSettings(home=home, data_roots=[root], queue_prefix=prefix, claim_idle_ms=CLAIM_IDLE_MS)
    client = TestClient(create_app(settings))
    env = {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_DATA_ROOTS": str(root),
        "DREAMCTL_TRAINER_QUEUE_PREFIX": prefix,
        "DREAMCTL_TRAINER_CLAIM_IDLE_MS": str(CLAIM_IDLE_MS),
        "DREAMCTL_TRAINER_BLOCK_MS": "200",
        "DREAMCTL_TRAINER_SAVE_INTERVAL": "1000",
        "DREAMCTL_TRAINER_STEPS_PER_ENV": "4",
        "DREAMCTL_TRAINER_THREADS": "1",
    }
    body = {"task": "punch", "references": "refs", "iterations": 1000, "num_envs": 4, "job_id": "stopped"}
    assert client.post("/v1/jobs", json=body).status_code == 202
    log = tmp_path / "worker.log"
    worker = _spawn(["trainer", "worker"], env, log)
    try:
        _wait(
            "training iterations",
            lambda: (client.get("/v1/jobs/stopped").json().get("iteration") or 0) >= 1,
            [log],
        )
        stopped_s = _sigterm(worker)
    finally:
        _stop([worker])
    job = client.get("/v1/jobs/stopped").json()
    assert stopped_s < STOP_BOUND_S, f"the trainer worker took {stopped_s:.2f} s to stop"
    assert (job["status"], job["attempts"]) == ("queued", 0), job
    assert list((home / "runs" / "stopped").glob("model_*.pt")), "saved on the stop"
    print(f"\nFIGURE trainer worker stopped in {stopped_s:.2f} s")
