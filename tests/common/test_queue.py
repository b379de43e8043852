"""The Redis Streams job queue against a real redis-server (``REDIS_URL`` if set, else embedded)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis

from protos.errors import InvalidInput
from protos.jobs import JobState, JobStatus
from services.common.queue import GROUP, JobContext, JobQueue, Worker
from services.common.redis_server import (
    answers,
    clear_supervised,
    connect,
    ensure_embedded,
    redis_dir,
    server_command,
    socket_path,
    stop_embedded,
)
from tests.common.queue_worker_proc import CLAIM_IDLE_MS, executions_key

ROOT = Path(__file__).resolve().parents[2]
KIND = "retarget"
DEADLINE_S = 30.0  # liveness bound only: every wait below normally ends in well under a second


def wait_for(predicate: Callable[[], Any], what: str, timeout_s: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    if os.environ.get("REDIS_URL"):
        yield os.environ["REDIS_URL"]
        return
    home = tmp_path_factory.mktemp("home")
    yield ensure_embedded(home)
    stop_embedded(home)


@pytest.fixture
def prefix() -> str:
    return f"test{uuid.uuid4().hex[:10]}"  # isolates tests sharing one server


@pytest.fixture
def client(redis_url: str, prefix: str) -> Iterator[redis.Redis]:
    c = redis.Redis.from_url(redis_url)
    yield c
    for key in c.scan_iter(match=f"{prefix}:*"):
        c.delete(key)
    c.close()


@pytest.fixture
def queue(client: redis.Redis, prefix: str) -> JobQueue:
    return JobQueue(client, KIND, prefix=prefix, claim_idle_ms=CLAIM_IDLE_MS)


@pytest.fixture
def artifacts(tmp_path: Path) -> Path:
    path = tmp_path / "artifacts"
    path.mkdir()
    return path


@pytest.fixture
def spawn(redis_url: str, prefix: str, artifacts: Path) -> Iterator[Callable[..., subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []

    def start(
        consumer: str, max_jobs: int | None = None, claim_idle_ms: int = CLAIM_IDLE_MS
    ) -> subprocess.Popen[str]:
        cmd = [sys.executable, "-m", "tests.common.queue_worker_proc", "worker"]
        cmd += [redis_url, prefix, KIND, consumer, str(artifacts), "--claim-idle-ms", str(claim_idle_ms)]
        cmd += [] if max_jobs is None else ["--max-jobs", str(max_jobs)]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, text=True))
        return procs[-1]

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def executions(client: redis.Redis, prefix: str) -> list[str]:
    return [e.decode() for e in client.lrange(executions_key(prefix), 0, -1)]


def drain(worker: Worker, queue: JobQueue, job_id: str, until: set[JobStatus]) -> JobState:
    """Run ``worker`` in this thread until the job reaches one of ``until``."""
    deadline = time.monotonic() + DEADLINE_S
    while (state := queue.get(job_id)) is None or state.status not in until:
        assert time.monotonic() < deadline, f"job stuck in {state}"
        worker.run_once(block_ms=50)
    return state


def test_sigkilled_worker_job_is_reclaimed_and_completed_once(
    client: redis.Redis, prefix: str, queue: JobQueue, artifacts: Path, spawn: Callable[..., Any]
) -> None:
    job_id = queue.submit({"n": 21, "hang_first": True}, job_id="kill-me")
    a = spawn("a")
    wait_for(lambda: (s := queue.get(job_id)) is not None and s.message == "hanging", "attempt 1 to hang")
    a.send_signal(signal.SIGKILL)
    a.wait()
    assert queue.get(job_id).status == JobStatus.RUNNING  # nobody has noticed yet
    b = spawn("b", max_jobs=1)
    assert b.wait(timeout=DEADLINE_S) == 0

    state = queue.get(job_id)
    assert state.status == JobStatus.SUCCEEDED
    assert state.attempts == 2
    assert state.worker == "b" and state.result == {"by": "b", "artifact": "kill-me.json", "n2": 42}
    assert "worker a stopped heartbeating during attempt 1" in state.error
    assert executions(client, prefix) == ["kill-me:1:a", "kill-me:2:b"]
    assert sorted(p.name for p in artifacts.glob("*.json")) == ["kill-me.json"]
    assert json.loads((artifacts / "kill-me.json").read_text()) == {"job": "kill-me", "n2": 42}
    stats = queue.stats()
    assert (stats.backlog, stats.pending, stats.by_status[JobStatus.SUCCEEDED]) == (0, 0, 1)


def test_late_duplicate_execution_does_not_overwrite_finished_job(
    client: redis.Redis, prefix: str, queue: JobQueue, artifacts: Path, spawn: Callable[..., Any]
) -> None:
    job_id = queue.submit({"n": 5, "hang_first": True}, job_id="paused")
    a = spawn("a", max_jobs=1)
    wait_for(lambda: (s := queue.get(job_id)) is not None and s.message == "hanging", "attempt 1 to hang")
    a.send_signal(signal.SIGSTOP)  # a hung worker: no heartbeats, but it will come back
    b = spawn("b", max_jobs=1)
    assert b.wait(timeout=DEADLINE_S) == 0
    (artifacts / "paused.release").touch()
    a.send_signal(signal.SIGCONT)
    assert a.wait(timeout=DEADLINE_S) == 0  # a finished its stale attempt and reported it

    assert executions(client, prefix) == ["paused:1:a", "paused:2:b"]
    state = queue.get(job_id)
    assert (state.status, state.attempts, state.worker, state.result["by"]) == (
        JobStatus.SUCCEEDED,
        2,
        "b",
        "b",
    )
    assert queue.stats().pending == 0


def test_heartbeat_keeps_a_long_job_on_a_live_worker(
    client: redis.Redis, prefix: str, queue: JobQueue
) -> None:
    runs: list[int] = []

    def slow(job: JobState, ctx: JobContext) -> dict[str, Any]:
        runs.append(ctx.attempt)
        time.sleep(3 * CLAIM_IDLE_MS / 1000)  # three idle timeouts: stolen without heartbeats
        return {"slept": True}

    job_id = queue.submit({})
    owner = threading.Thread(target=Worker(queue, slow, consumer="owner").run_once)
    owner.start()
    wait_for(lambda: queue.get(job_id).status == JobStatus.RUNNING, "owner to start")
    thief = Worker(queue, slow, consumer="thief")
    while owner.is_alive():
        assert thief.run_once(block_ms=50) is None
    owner.join()
    state = queue.get(job_id)
    assert (state.status, state.attempts, state.worker, runs) == (JobStatus.SUCCEEDED, 1, "owner", [1])


def test_poison_job_is_dead_lettered_with_its_last_error(queue: JobQueue) -> None:
    attempts: list[int] = []

    def poison(job: JobState, ctx: JobContext) -> dict[str, Any]:
        attempts.append(ctx.attempt)
        raise RuntimeError(f"boom on attempt {ctx.attempt}")

    job_id = queue.submit({"x": 1})
    state = drain(Worker(queue, poison), queue, job_id, {JobStatus.DEAD})
    assert attempts == [1, 2, 3]
    assert (state.attempts, state.error) == (3, "RuntimeError: boom on attempt 3")
    [letter] = queue.dead_letters()
    assert (letter.job_id, letter.attempts, letter.payload) == (job_id, 3, {"x": 1})
    assert letter.error == "RuntimeError: boom on attempt 3"
    stats = queue.stats()
    assert (stats.dead_letters, stats.by_status[JobStatus.DEAD], stats.backlog, stats.pending) == (1, 1, 0, 0)


def test_worker_lost_on_last_attempt_dead_letters_the_job(client: redis.Redis, prefix: str) -> None:
    queue = JobQueue(client, KIND, prefix=prefix, max_attempts=1, claim_idle_ms=CLAIM_IDLE_MS)

    def dies(job: JobState, ctx: JobContext) -> dict[str, Any]:
        raise SystemExit("worker process exits mid-job")  # not an Exception: nothing is recorded

    job_id = queue.submit({})
    with pytest.raises(SystemExit):
        Worker(queue, dies, consumer="dying").run_once(block_ms=50)
    assert queue.get(job_id).status == JobStatus.RUNNING
    state = drain(Worker(queue, dies), queue, job_id, {JobStatus.DEAD})
    assert state.attempts == 1 and "worker dying stopped heartbeating" in state.error
    assert queue.dead_letters()[0].error == state.error


def test_invalid_input_fails_without_retry(queue: JobQueue) -> None:
    def picky(job: JobState, ctx: JobContext) -> dict[str, Any]:
        raise InvalidInput("payload.n", "must be positive")

    job_id = queue.submit({"n": -1})
    state = drain(Worker(queue, picky), queue, job_id, {JobStatus.FAILED})
    assert (state.attempts, state.error) == (1, "InvalidInput: payload.n: must be positive")
    assert queue.dead_letters() == []


def test_thousand_jobs_across_four_worker_processes_run_exactly_once(
    client: redis.Redis, prefix: str, queue: JobQueue, spawn: Callable[..., Any]
) -> None:
    names = {f"w{i}" for i in range(4)}
    procs = [spawn(name, claim_idle_ms=5000) for name in sorted(names)]  # nobody dies: no need to hurry
    wait_for(
        lambda: {c["name"].decode() for c in client.xinfo_consumers(queue.stream, GROUP)} >= names, "workers"
    )
    ids = [queue.submit({"n": i}, job_id=f"job-{i:04d}") for i in range(1000)]
    wait_for(lambda: queue.stats().by_status[JobStatus.SUCCEEDED] == 1000, "1000 jobs", timeout_s=60)
    for proc in procs:
        proc.send_signal(signal.SIGTERM)
    assert [proc.wait(timeout=DEADLINE_S) for proc in procs] == [0, 0, 0, 0]

    ran = Counter(e.split(":")[0] for e in executions(client, prefix))
    assert set(ran) == set(ids) and set(ran.values()) == {1}
    states = queue.list_jobs(limit=2000)
    assert sorted(s.id for s in states) == ids
    assert all(s.status == JobStatus.SUCCEEDED and s.attempts == 1 for s in states)
    assert sorted(s.result["n2"] for s in states) == [2 * i for i in range(1000)]
    assert len({s.worker for s in states}) >= 2 and {s.worker for s in states} <= names
    stats = queue.stats()
    assert (stats.backlog, stats.pending, stats.consumers) == (0, 0, 0)  # clean exits leave the group


def test_duplicate_submit_is_a_no_op(client: redis.Redis, queue: JobQueue) -> None:
    assert queue.submit({"n": 1}, job_id="same") == "same"
    assert queue.submit({"n": 2}, job_id="same") == "same"
    assert client.xlen(queue.stream) == 1
    assert queue.get("same").payload == {"n": 1}
    runs: list[str] = []
    drain(Worker(queue, lambda job, ctx: runs.append(job.id) or {}), queue, "same", {JobStatus.SUCCEEDED})
    assert queue.submit({"n": 1}, job_id="same") == "same"  # also after it finished
    assert Worker(queue, lambda job, ctx: runs.append(job.id) or {}).run_once(block_ms=50) is None
    assert runs == ["same"]


def test_bad_submissions_are_rejected(queue: JobQueue) -> None:
    with pytest.raises(InvalidInput, match="job_id"):
        queue.submit({}, job_id="../etc/passwd")
    with pytest.raises(InvalidInput, match="payload"):
        queue.submit({"x": float("nan")})


def test_cancelled_before_run_is_never_executed(queue: JobQueue) -> None:
    runs: list[str] = []
    job_id = queue.submit({})
    assert queue.cancel(job_id) is True
    assert queue.cancel(job_id) is False
    assert Worker(queue, lambda job, ctx: runs.append(job.id) or {}).run_once(block_ms=50) is None
    assert runs == [] and queue.get(job_id).status == JobStatus.CANCELLED
    assert queue.stats().backlog == 0


def test_cancel_while_running_is_seen_by_the_handler_and_drops_the_result(queue: JobQueue) -> None:
    seen: list[bool] = []

    def cooperative(job: JobState, ctx: JobContext) -> dict[str, Any]:
        seen.append(ctx.cancelled())
        assert queue.cancel(job.id)
        seen.append(ctx.cancelled())
        ctx.progress(0.9, "ignored")
        return {"partial": True}

    job_id = queue.submit({})
    Worker(queue, cooperative).run_once(block_ms=50)
    state = queue.get(job_id)
    assert seen == [False, True]
    assert (state.status, state.result, state.message) == (JobStatus.CANCELLED, None, "")
    assert queue.stats().pending == 0


def test_progress_events_reach_a_subscriber(queue: JobQueue) -> None:
    def stepwise(job: JobState, ctx: JobContext) -> dict[str, Any]:
        ctx.progress(0.5, "half")
        with pytest.raises(InvalidInput, match="fraction"):
            ctx.progress(1.5)
        return {"ok": True}

    job_id = queue.submit({})
    events = queue.events(job_id, timeout_s=DEADLINE_S)
    assert next(events).status == JobStatus.QUEUED  # subscribed now; the rest is buffered
    Worker(queue, stepwise).run_once(block_ms=50)
    seen = [(e.status, e.progress, e.message) for e in events]
    assert seen == [
        (JobStatus.RUNNING, 0.0, ""),
        (JobStatus.RUNNING, 0.5, "half"),
        (JobStatus.SUCCEEDED, 1.0, "half"),
    ]
    assert queue.wait(job_id, timeout_s=1).result == {"ok": True}


def test_embedded_server_is_shared_by_processes_and_persists(tmp_path: Path) -> None:
    home = tmp_path / "home"
    go = tmp_path / "go"
    cmd = [sys.executable, "-m", "tests.common.queue_worker_proc", "connect", str(home), str(go)]
    racers = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True) for _ in range(4)]
    assert [proc.stdout.readline() for proc in racers] == ["ready\n"] * 4
    go.touch()  # all four race to start the server now
    run_ids = {proc.communicate(timeout=DEADLINE_S)[0].strip() for proc in racers}
    try:
        first, second = connect(None, home), connect(None, home)
        assert run_ids == {first.info("server")["run_id"]}  # one server for every process
        log = (redis_dir(home) / "redis.log").read_text()
        assert log.count("ready to accept connections") == 1
        first.set("shared", "yes")
        assert second.get("shared") == b"yes"
        assert stop_embedded(home) is True
        assert stop_embedded(home) is False  # nothing left running
        assert connect(None, home).get("shared") == b"yes"  # restarted from its AOF
    finally:
        stop_embedded(home)


def test_overlong_home_gets_a_short_socket(tmp_path: Path) -> None:
    home = tmp_path / ("h" * 120)
    assert len(str(socket_path(home))) <= 100 and socket_path(home) == socket_path(home)
    try:
        assert connect(None, home).ping()
    finally:
        stop_embedded(home)


# --- outages and stops: neither uses an attempt -------------------------------------------------

STOP_BOUND_S = 5.0
"""Issue 13: a worker exits within 5 s of SIGTERM (``STOP_GRACE_S`` + the release)."""


@pytest.fixture
def killable(tmp_path: Path) -> Iterator[tuple[Path, Callable[[], subprocess.Popen[bytes]]]]:
    """A home whose embedded redis-server runs in the foreground here: ``start()`` (re)starts it."""
    home = tmp_path / "home"
    cmd = server_command(home, os.getpid())  # marked supervised: clients never start their own
    procs: list[subprocess.Popen[bytes]] = []

    def start() -> subprocess.Popen[bytes]:
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_for(lambda: answers(home), "redis to answer")
        return procs[-1]

    yield home, start
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=DEADLINE_S)
    clear_supervised(home)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=DEADLINE_S)


def test_outage_longer_than_the_claim_idle_time_uses_no_attempt(
    killable: tuple[Path, Callable[[], subprocess.Popen[bytes]]], prefix: str
) -> None:
    home, start = killable
    server = start()
    client = connect(None, home)
    queue = JobQueue(client, KIND, prefix=prefix, claim_idle_ms=CLAIM_IDLE_MS)
    go, stop = threading.Event(), threading.Event()
    runs: list[tuple[str, int, str]] = []

    def handler(job: JobState, ctx: JobContext) -> dict[str, Any]:
        runs.append((job.id, ctx.attempt, ctx.consumer))
        ctx.progress(0.5, "working")
        if job.payload.get("block"):
            go.wait(DEADLINE_S)
        return {"by": ctx.consumer}

    long_job = queue.submit({"block": True}, job_id="long")
    owner = threading.Thread(target=Worker(queue, handler, consumer="owner", block_ms=50).run, args=(stop,))
    owner.start()
    thief = threading.Thread(target=Worker(queue, handler, consumer="thief", block_ms=50).run, args=(stop,))
    try:
        wait_for(lambda: queue.get(long_job).message == "working", "the long job to start")
        queued = queue.submit({}, job_id="queued")  # nobody free to take it: it waits in the stream
        _kill(server)
        thief.start()  # a worker started during the outage waits for Redis
        time.sleep(3 * CLAIM_IDLE_MS / 1000)  # the entry's idle time runs on
        start()  # from the AOF
        wait_for(lambda: (s := queue.get(queued)) is not None and s.status == JobStatus.SUCCEEDED, "queued")
        time.sleep(3 * CLAIM_IDLE_MS / 1000)  # the thief could steal the long job now, were it stale
        go.set()
        wait_for(lambda: queue.get(long_job).status == JobStatus.SUCCEEDED, "the long job to finish")
    finally:
        go.set()
        stop.set()
        owner.join(timeout=DEADLINE_S)
        if thief.is_alive():
            thief.join(timeout=DEADLINE_S)
    long_state, queued_state = queue.get(long_job), queue.get(queued)
    assert (long_state.attempts, long_state.worker, long_state.error) == (1, "owner", None)
    assert (queued_state.attempts, queued_state.worker) == (1, "thief")
    assert sorted(runs) == [("long", 1, "owner"), ("queued", 1, "thief")]
    assert queue.stats().pending == 0 and queue.dead_letters() == []


def test_handler_that_loses_redis_is_released_without_using_an_attempt(
    killable: tuple[Path, Callable[[], subprocess.Popen[bytes]]], prefix: str
) -> None:
    home, start = killable
    server = start()
    client = connect(None, home)
    queue = JobQueue(client, KIND, prefix=prefix, claim_idle_ms=CLAIM_IDLE_MS)
    go, stop = threading.Event(), threading.Event()
    runs: list[int] = []

    def handler(job: JobState, ctx: JobContext) -> dict[str, Any]:
        runs.append(ctx.attempt)
        ctx.progress(0.5, "working")
        go.wait(DEADLINE_S)
        return {"count": int(client.incr(f"{prefix}:count"))}  # bookkeeping in Redis, like item_done

    job_id = queue.submit({})
    worker = threading.Thread(target=Worker(queue, handler, consumer="w", block_ms=50).run, args=(stop,))
    worker.start()
    try:
        wait_for(lambda: queue.get(job_id).message == "working", "the job to start")
        _kill(server)
        go.set()  # the handler now fails on Redis: the worker keeps the job to release it
        time.sleep(3 * CLAIM_IDLE_MS / 1000)
        start()
        wait_for(lambda: queue.get(job_id).status == JobStatus.SUCCEEDED, "the job to finish")
    finally:
        go.set()
        stop.set()
        worker.join(timeout=DEADLINE_S)
    state = queue.get(job_id)
    assert (state.attempts, state.result, runs) == (1, {"count": 1}, [1, 1]), "released, run again"
    assert queue.stats().pending == 0


def test_a_stopping_worker_gives_a_cooperative_job_back(queue: JobQueue) -> None:
    stop = threading.Event()
    seen: list[int] = []

    def cooperative(job: JobState, ctx: JobContext) -> dict[str, Any]:
        seen.append(ctx.attempt)
        ctx.progress(0.3, "checkpointed")
        while not ctx.cancelled():
            time.sleep(0.01)
        return {"partial": True}

    job_id = queue.submit({})
    worker = threading.Thread(target=Worker(queue, cooperative, block_ms=50).run, args=(stop,))
    worker.start()
    wait_for(lambda: queue.get(job_id).message == "checkpointed", "the job to start")
    stop.set()
    worker.join(timeout=DEADLINE_S)
    state = queue.get(job_id)
    assert (state.status, state.attempts, state.result) == (JobStatus.QUEUED, 0, None)
    assert state.message == "released (worker stopping)"
    assert Worker(queue, lambda job, ctx: {"attempt": ctx.attempt}).run_once(block_ms=50) == job_id
    state = queue.get(job_id)
    assert (state.status, state.attempts, state.result, seen) == (JobStatus.SUCCEEDED, 1, {"attempt": 1}, [1])


def test_sigterm_stops_a_worker_within_five_seconds_and_releases_its_job(
    client: redis.Redis, prefix: str, queue: JobQueue, artifacts: Path, spawn: Callable[..., Any]
) -> None:
    job_id = queue.submit({"n": 4, "hang_first": True}, job_id="stuck")  # never checks ctx.cancelled()
    a = spawn("a")
    wait_for(lambda: (s := queue.get(job_id)) is not None and s.message == "hanging", "attempt 1 to hang")
    t0 = time.monotonic()
    a.send_signal(signal.SIGTERM)
    code = a.wait(timeout=DEADLINE_S)
    stopped_s = time.monotonic() - t0
    assert code == 0 and stopped_s < STOP_BOUND_S, f"exit {code} after {stopped_s:.2f} s"
    print(f"\nFIGURE queue worker (handler ignores the stop) exited {stopped_s:.2f} s after SIGTERM")
    state = queue.get(job_id)
    assert (state.status, state.attempts) == (JobStatus.QUEUED, 0), "given back, the attempt uncounted"
    (artifacts / "stuck.release").touch()
    b = spawn("b", max_jobs=1)
    assert b.wait(timeout=DEADLINE_S) == 0
    state = queue.get(job_id)
    assert (state.status, state.attempts, state.worker) == (JobStatus.SUCCEEDED, 1, "b")
    assert executions(client, prefix) == ["stuck:1:a", "stuck:1:b"]
