"""A job queue on Redis Streams: at-least-once delivery, retries, dead letters, progress events.

One stream per job kind, ``{prefix}:jobs:{kind}``, whose entries carry only a job id; consumer
group ``workers``. Each job's state is a hash, ``{prefix}:job:{kind}:{id}``; every status change
goes through one Lua script (below), so transitions are atomic and guarded: a finished job is
never overwritten by a late duplicate execution, and only the current attempt may fail or report
progress. Other keys: ``…:jobs:{kind}:index`` (zset of ids by submit time), ``…:jobs:{kind}:counts``
(hash: jobs per status), ``{prefix}:dead:{kind}`` (dead-letter stream). Events are published on
``{prefix}:events:{kind}`` and ``{prefix}:events:{kind}:{id}``.

A worker reads with ``XREADGROUP``, and first re-claims entries idle longer than ``claim_idle_ms``
with ``XAUTOCLAIM`` (their worker died). While a handler runs, a heartbeat thread re-claims the
entry to itself (``XCLAIM … JUSTID``, only while it still owns it), so a live worker's long job is
never stolen. An attempt that raises is re-queued at once as a new entry; an attempt whose worker
died is retried when re-claimed. Both count against ``max_attempts``; the last one dead-letters the
job. Acknowledged entries are deleted, so the stream holds only the backlog.

Neither an outage nor a stop uses an attempt. A worker rides out a Redis outage (retries with a
back-off; progress reports are dropped meanwhile), and re-claims stale entries only once Redis
has been reachable for ``claim_idle_ms`` (server uptime and its own view), so an owner that kept
working heartbeats its entry again first. A handler that fails because Redis is unreachable, or
returns after ``ctx.cancelled()`` told it the worker is stopping, has its job given back
(``RELEASE``: re-queued as a new entry, the attempt un-counted); :func:`run_until_signalled`
releases what is still running ``STOP_GRACE_S`` after SIGTERM and exits.
"""

from __future__ import annotations

import faulthandler
import json
import logging
import math
import os
import re
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any, ClassVar, cast

import redis

from protos.errors import InvalidInput
from protos.jobs import (
    ACTIVE_STATUSES,
    TERMINAL_STATUSES,
    DeadLetter,
    JobEvent,
    JobState,
    JobStats,
    JobStatus,
)
from services.common import queue_scripts as lua

__all__ = [
    "GROUP",
    "OUTAGE_ERRORS",
    "STOP_GRACE_S",
    "JobContext",
    "JobHandler",
    "JobQueue",
    "JobService",
    "Worker",
    "run_until_signalled",
]

logger = logging.getLogger(__name__)

GROUP = "workers"
"""Consumer group of every job stream."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
"""Job ids and kinds: safe in Redis keys and in file names (handlers derive artifact paths from ids)."""

_SUBSCRIBE_TRIES = 10
"""Reads (of ``poll_s`` each) waiting for a SUBSCRIBE confirmation; after that, polling covers."""

_ERROR_MAX_CHARS = 4000
"""Longest error text stored; longer messages are cut (the full traceback is in the worker log)."""


OUTAGE_ERRORS: tuple[type[Exception], ...] = (redis.ConnectionError, redis.TimeoutError)
"""What a Redis outage raises (``BusyLoadingError``, a server replaying its AOF, is a ``ConnectionError``)."""

RETRY_MIN_S = 0.1
"""First wait before retrying Redis after an outage error; doubles up to :data:`RETRY_MAX_S`."""

RETRY_MAX_S = 2.0
"""Longest wait between retries while Redis is unreachable (bounds the recovery delay)."""

STOP_GRACE_S = 3.0
"""How long :func:`run_until_signalled` lets running handlers finish after SIGTERM before it gives
their jobs back and exits: with the release (bounded by :data:`RELEASE_TIMEOUT_S`) a worker exits
within 5 s of SIGTERM (issue 13)."""

RELEASE_TIMEOUT_S = 1.0
"""Longest wait for the releases of unfinished jobs on a forced exit."""

STOP_DEADLINE_S = 4.5
"""Backstop after a stop signal: ``faulthandler`` dumps the threads' stacks and kills the process
(exit code 1) if it is still alive this long after the signal (under the 5 s promise)."""


def _text(value: Any) -> str:
    """A Redis reply as ``str`` (clients may or may not decode responses)."""
    return value.decode() if isinstance(value, bytes) else str(value)


def _time(value: str | None) -> datetime | None:
    """Unix seconds (as stored) to an aware UTC datetime; None if absent."""
    return None if not value else datetime.fromtimestamp(float(value), UTC)


def _stamp(value: str) -> datetime:
    """Unix seconds (as stored) to an aware UTC datetime."""
    return datetime.fromtimestamp(float(value), UTC)


def _state(flat: Mapping[Any, Any]) -> JobState:
    """Parse a job hash into :class:`JobState`."""
    f = {_text(k): _text(v) for k, v in flat.items()}
    return JobState(
        id=f["id"],
        kind=f["kind"],
        status=JobStatus(f["status"]),
        payload=json.loads(f["payload"]),
        attempts=int(f["attempts"]),
        max_attempts=int(f["max_attempts"]),
        progress=float(f["progress"]),
        message=f.get("message", ""),
        result=json.loads(f["result"]) if "result" in f else None,
        error=f.get("error") or None,
        worker=f.get("worker") or None,
        created_at=_stamp(f["created_at"]),
        updated_at=_stamp(f["updated_at"]),
        started_at=_time(f.get("started_at")),
        finished_at=_time(f.get("finished_at")),
    )


def _snapshot(state: JobState) -> JobEvent:
    """The event that describes ``state`` as it is now."""
    return JobEvent(
        job_id=state.id,
        kind=state.kind,
        status=state.status,
        progress=state.progress,
        message=state.message,
        attempts=state.attempts,
        time=state.updated_at,
    )


class JobQueue:
    """Submit, inspect and cancel jobs of one kind; :class:`Worker` runs them.

    Args:
        client: Redis client (see ``services.common.redis_server.connect``), RESP2.
        kind: job kind, e.g. ``"retarget"``; names the stream.
        prefix: key prefix shared by all dreamctl keys in this Redis.
        max_attempts: attempts before a job is dead-lettered; stored per job at submit time.
        claim_idle_ms: an entry unacknowledged and not heart-beaten for this long, in ms, is
            re-claimed by another worker; workers heartbeat well inside it.
    """

    def __init__(
        self,
        client: redis.Redis,
        kind: str,
        *,
        prefix: str = "dreamctl",
        max_attempts: int = 3,
        claim_idle_ms: int = 30_000,
    ) -> None:
        if not _NAME.match(kind):
            raise InvalidInput("kind", f"{kind!r} must match {_NAME.pattern}")
        if max_attempts < 1:
            raise InvalidInput("max_attempts", f"must be >= 1, got {max_attempts}")
        if claim_idle_ms < 100:
            raise InvalidInput("claim_idle_ms", f"must be >= 100 ms, got {claim_idle_ms}")
        self.redis = client
        """The Redis client."""
        self.kind = kind
        """Job kind."""
        self.max_attempts = max_attempts
        """Attempts allowed for jobs submitted through this queue."""
        self.claim_idle_ms = claim_idle_ms
        """Idle time, in ms, after which a delivered entry is re-claimed."""
        self.stream = f"{prefix}:jobs:{kind}"
        """Job stream key."""
        self.dead_stream = f"{prefix}:dead:{kind}"
        """Dead-letter stream key."""
        self._key_prefix = f"{prefix}:job:{kind}:"
        self._counts = f"{self.stream}:counts"
        self._index = f"{self.stream}:index"
        self._channel = f"{prefix}:events:{kind}"
        scripts = {"submit": lua.SUBMIT, "start": lua.START, "succeed": lua.SUCCEED, "fail": lua.FAIL}
        scripts |= {"progress": lua.PROGRESS, "cancel": lua.CANCEL, "release": lua.RELEASE}
        self._scripts = {name: client.register_script(lua.PRELUDE + src) for name, src in scripts.items()}
        self._heartbeat = client.register_script(lua.HEARTBEAT)
        self._reclaim = client.register_script(lua.RECLAIM)
        try:
            self.ensure_group()
        except OUTAGE_ERRORS as exc:  # a service starts during an outage; workers create it later
            logger.warning("%s queue: redis unreachable (%s); the consumer group is created later", kind, exc)

    def ensure_group(self) -> None:
        """Create the stream and its consumer group if missing (from the start, so nothing is skipped)."""
        try:
            self.redis.xgroup_create(self.stream, GROUP, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    def channel(self, job_id: str | None = None) -> str:
        """Pub/sub channel of one job's events, or of all events of this kind if ``job_id`` is None."""
        return self._channel if job_id is None else f"{self._channel}:{job_id}"

    def submit(self, payload: Mapping[str, Any], job_id: str | None = None) -> str:
        """Queue a job; with a known ``job_id`` nothing is queued and the existing job stands.

        Args:
            payload: JSON-serialisable object, the handler's input.
            job_id: idempotency key chosen by the submitter (``[A-Za-z0-9][A-Za-z0-9._-]{0,127}``);
                a random id if None.

        Returns:
            The job id.
        """
        job_id = uuid.uuid4().hex if job_id is None else job_id
        if not _NAME.match(job_id):
            raise InvalidInput("job_id", f"{job_id!r} must match {_NAME.pattern}")
        if not isinstance(payload, Mapping):
            raise InvalidInput("payload", f"must be a JSON object, got {type(payload).__name__}")
        try:
            text = json.dumps(dict(payload), allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise InvalidInput("payload", f"not JSON-serialisable: {exc}") from exc
        if self._call("submit", job_id, job_id, self.kind, text, self.max_attempts):
            logger.debug("submitted %s job %s", self.kind, job_id)
        else:
            existing = self.get(job_id)
            if existing is not None and existing.payload != json.loads(text):
                logger.warning("job %s exists with a different payload; keeping the first", job_id)
        return job_id

    def get(self, job_id: str) -> JobState | None:
        """The state of ``job_id``, or None if no such job."""
        flat = self.redis.hgetall(self._key_prefix + job_id)
        return _state(flat) if flat else None

    def list_jobs(self, limit: int = 50, status: JobStatus | None = None) -> list[JobState]:
        """Up to ``limit`` jobs, newest first, optionally only those in ``status``."""
        found: list[JobState] = []
        start, page = 0, max(limit, 100)
        while len(found) < limit:
            ids = self.redis.zrevrange(self._index, start, start + page - 1)
            if not ids:
                break
            pipe = self.redis.pipeline(transaction=False)
            for job_id in ids:
                pipe.hgetall(self._key_prefix + _text(job_id))
            states = [_state(flat) for flat in pipe.execute() if flat]
            found += [s for s in states if status is None or s.status == status]
            start += page
        return found[:limit]

    def cancel(self, job_id: str) -> bool:
        """Cancel a queued or running job; a running handler sees ``ctx.cancelled()``, its result is dropped.

        Returns:
            True if the job was active and is now cancelled; False if unknown or already final.
        """
        return bool(self._call("cancel", job_id))

    def dead_letters(self, limit: int = 50) -> list[DeadLetter]:
        """Up to ``limit`` dead-letter entries, newest first."""
        letters = []
        for entry_id, raw in cast(Any, self.redis.xrevrange(self.dead_stream, count=limit)):
            f = {_text(k): _text(v) for k, v in raw.items()}
            entry = _text(entry_id)
            letters.append(
                DeadLetter(
                    entry_id=entry,
                    job_id=f["job"],
                    kind=f["kind"],
                    attempts=int(f["attempts"]),
                    error=f["error"],
                    payload=json.loads(f["payload"]),
                    time=datetime.fromtimestamp(int(entry.split("-")[0]) / 1000, UTC),
                )
            )
        return letters

    def stats(self) -> JobStats:
        """Job counts per status, stream backlog, pending entries and dead letters."""
        pipe = self.redis.pipeline(transaction=False)
        pipe.hgetall(self._counts)
        pipe.xlen(self.stream)
        pipe.xpending(self.stream, GROUP)
        pipe.xlen(self.dead_stream)
        pipe.xinfo_groups(self.stream)
        counts, backlog, pending, dead, groups = pipe.execute()
        by_status = {s: 0 for s in JobStatus} | {JobStatus(_text(k)): int(v) for k, v in counts.items()}
        group = next((g for g in groups if _text(g["name"]) == GROUP), {"consumers": 0})
        return JobStats(
            kind=self.kind,
            by_status=by_status,
            backlog=backlog,
            pending=pending["pending"],
            dead_letters=dead,
            consumers=group["consumers"],
        )

    def events(
        self, job_id: str, *, timeout_s: float | None = None, poll_s: float = 1.0
    ) -> Iterator[JobEvent]:
        """Yield the job's current state, then each change, until it is final or ``timeout_s`` passes.

        Subscribes before reading the state, so no change is missed; if pub/sub is silent for
        ``poll_s`` seconds the hash is re-read, so a lost message delays an event but never loses
        the final one. Consecutive identical events are dropped. Yields nothing for an unknown id.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        pubsub = self.redis.pubsub()
        try:
            pubsub.subscribe(self.channel(job_id))
            for _ in range(_SUBSCRIBE_TRIES):  # wait for the confirmation, so no event is missed
                confirm = pubsub.get_message(timeout=poll_s)
                if confirm is not None and confirm["type"] == "subscribe":
                    break
            state = self.get(job_id)
            event = None if state is None else _snapshot(state)
            last: tuple[object, ...] | None = None
            while event is not None:
                key = (event.status, event.progress, event.message, event.attempts)
                if key != last:
                    last = key
                    yield event
                remaining = None if deadline is None else deadline - time.monotonic()
                if event.status in TERMINAL_STATUSES or (remaining is not None and remaining <= 0):
                    return
                wait_s = poll_s if remaining is None else min(poll_s, remaining)
                message = pubsub.get_message(ignore_subscribe_messages=True, timeout=wait_s)
                if message is not None and message["type"] == "message":
                    event = JobEvent.model_validate_json(message["data"])
                elif (state := self.get(job_id)) is not None:
                    event = _snapshot(state)
        finally:
            pubsub.close()

    def wait(self, job_id: str, timeout_s: float) -> JobState:
        """Block until the job is final; returns its state.

        Raises:
            KeyError: no such job.
            TimeoutError: still active after ``timeout_s`` seconds.
        """
        for _ in self.events(job_id, timeout_s=timeout_s):
            pass
        state = self.get(job_id)
        if state is None:
            raise KeyError(job_id)
        if state.status in ACTIVE_STATUSES:
            raise TimeoutError(f"job {job_id} still {state.status} after {timeout_s} s")
        return state

    def _call(self, script: str, job_id: str, *args: Any) -> Any:
        """Run a job-state script on ``job_id``."""
        keys = [self._key_prefix + job_id, self._counts, self.stream, self.dead_stream, self._index]
        return self._scripts[script](keys=keys, args=[self._channel, GROUP, f"{time.time():.6f}", *args])


JobHandler = Callable[[JobState, "JobContext"], Mapping[str, Any]]
"""``handler(job, ctx) -> result``: idempotent (same job id, same artifact path); result is a JSON object."""


class JobContext:
    """What a running handler can do besides its work: report progress, check for cancellation.

    Both stay quiet through a Redis outage: a progress report that cannot be sent is dropped
    (the next one carries the news), and a cancellation that cannot be read is not assumed.
    """

    def __init__(
        self,
        queue: JobQueue,
        job: JobState,
        consumer: str,
        owned: threading.Event,
        stopping: threading.Event | None = None,
    ) -> None:
        self.queue = queue
        """Queue the job came from."""
        self.job_id = job.id
        """Job being run."""
        self.attempt = job.attempts
        """Number of this attempt, from 1."""
        self.consumer = consumer
        """Name of the worker running it."""
        self._owned = owned
        self._stopping = stopping or threading.Event()
        self.stop_seen = False
        """Whether :meth:`cancelled` told the handler to stop because the worker is stopping."""

    def progress(self, fraction: float, message: str = "") -> None:
        """Record progress of this attempt and publish an event (ignored once the attempt is stale).

        Args:
            fraction: fraction done, 0..1.
            message: short human-readable status.
        """
        if not 0.0 <= fraction <= 1.0:
            raise InvalidInput("fraction", f"must be in [0, 1], got {fraction}")
        try:
            self.queue._call("progress", self.job_id, self.attempt, repr(float(fraction)), message)
        except OUTAGE_ERRORS as exc:
            logger.warning(
                "%s job %s: progress not recorded, redis unreachable (%s)", self.queue.kind, self.job_id, exc
            )

    def cancelled(self) -> bool:
        """Whether to stop: the job was cancelled, this attempt was taken over, or the worker is stopping.

        A handler that stops because the worker is stopping (SIGTERM) should save what it has
        (a checkpoint, the rounds done) and return; the worker then gives the job back to the
        queue without counting the attempt (:attr:`stop_seen`). One round trip to Redis.
        """
        if self._stopping.is_set():
            self.stop_seen = True
            return True
        try:
            status, attempts = self.queue.redis.hmget(
                self.queue._key_prefix + self.job_id, "status", "attempts"
            )
        except OUTAGE_ERRORS:
            return not self._owned.is_set()  # unknown: keep going unless the heartbeat lost the entry
        current = status is not None and _text(status) == "running" and int(attempts or 0) == self.attempt
        return not (current and self._owned.is_set())


class Worker:
    """Takes jobs of one kind from a :class:`JobQueue` and runs ``handler`` on them, one at a time.

    Redis outages are ridden out: every call is retried with a back-off (:data:`RETRY_MIN_S` to
    :data:`RETRY_MAX_S`); a handler that raises an outage error, or stops because the worker is
    stopping, has its job given back to the queue without counting the attempt (``RELEASE``);
    and stale entries are re-claimed only once Redis has been reachable for ``claim_idle_ms``
    (both the server's uptime and this worker's own view), so a worker that lost Redis but kept
    running has the time to heartbeat its entry again before anyone takes it over.

    Args:
        queue: the queue to serve.
        handler: ``handler(job, ctx) -> dict``, see :data:`JobHandler`.
        consumer: unique worker name; default ``host:pid:random``.
        block_ms: how long one read waits for a new entry, in ms (also the stop latency of ``run``).
        heartbeat_s: period of the heartbeat that keeps a running job claimed, in seconds; default a
            third of ``queue.claim_idle_ms``; must be at most half of it.
        permanent_errors: exceptions that fail a job at once (status ``failed``) without retry.
    """

    def __init__(
        self,
        queue: JobQueue,
        handler: JobHandler,
        *,
        consumer: str | None = None,
        block_ms: int = 2000,
        heartbeat_s: float | None = None,
        permanent_errors: tuple[type[BaseException], ...] = (InvalidInput,),
    ) -> None:
        self.heartbeat_s = queue.claim_idle_ms / 3000 if heartbeat_s is None else heartbeat_s
        """Heartbeat period, in seconds."""
        if not 0 < self.heartbeat_s * 1000 <= queue.claim_idle_ms / 2:
            raise InvalidInput("heartbeat_s", f"must be in (0, claim_idle_ms / 2000], got {self.heartbeat_s}")
        self.queue = queue
        """Queue served."""
        self.handler = handler
        """Job handler."""
        self.consumer = consumer or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        """Consumer name in the group."""
        self.block_ms = block_ms
        """Read timeout, in ms."""
        self.permanent_errors = permanent_errors
        """Exceptions that are not retried."""
        self.stopping = threading.Event()
        """Set to stop: ``run`` returns after the current job; a running handler sees ``ctx.cancelled()``."""
        self._joined = False
        self._up_since: float | None = -math.inf  # when Redis answered again after our last error

        self._current: tuple[str, JobState] | None = None
        self._current_lock = threading.Lock()

    def run(self, stop_event: threading.Event | None = None, max_jobs: int | None = None) -> int:
        """Run jobs until ``stop_event`` is set or ``max_jobs`` handlers have run; survives Redis outages.

        Returns:
            Number of handler runs.
        """
        if stop_event is not None:
            self.stopping = stop_event
        done, wait_s = 0, RETRY_MIN_S
        try:
            while not self.stopping.is_set() and (max_jobs is None or done < max_jobs):
                try:
                    if not self._joined:
                        self.queue.ensure_group()
                        self.queue.redis.xgroup_createconsumer(self.queue.stream, GROUP, self.consumer)
                        self._joined = True  # visible in stats
                    done += self.run_once() is not None
                    wait_s = RETRY_MIN_S
                except OUTAGE_ERRORS as exc:
                    self._outage()
                    logger.warning(
                        "worker %s: redis unreachable (%s); retrying in %.1f s", self.consumer, exc, wait_s
                    )
                    self.stopping.wait(wait_s)
                    wait_s = min(2 * wait_s, RETRY_MAX_S)
        finally:
            self.close()
        return done

    def run_once(self, block_ms: int | None = None) -> str | None:
        """Take one entry (a stale one first, else a new one, waiting up to ``block_ms``) and handle it.

        Returns:
            The id of the job whose handler ran, or None if there was nothing to run.
        """
        q = self.queue
        try:
            claimed = None
            if self._may_reclaim():
                claimed = q._reclaim(keys=[q.stream], args=[GROUP, self.consumer, q.claim_idle_ms, 1])
            entry = (_text(claimed[0][0]), _text(claimed[0][1])) if claimed else self._read(block_ms)
        except redis.ResponseError as exc:
            if "NOGROUP" not in str(exc):
                raise
            q.ensure_group()  # the stream was deleted (e.g. FLUSHALL)
            return None
        if entry is None:
            return None
        msg_id, job_id = entry
        if self.stopping.is_set():  # delivered as we were told to stop: give it back unstarted
            self._settle("release", job_id, msg_id, 0, "worker stopping; not started")
            return None
        reply = q._call("start", job_id, msg_id, self.consumer)
        if _text(reply[0]) != "run":
            logger.info("%s job %s: %s, not run", q.kind, job_id, _text(reply[0]))
            return None
        job = _state(dict(zip(reply[1][::2], reply[1][1::2], strict=True)))
        owned = threading.Event()
        owned.set()
        stop = threading.Event()
        beat = threading.Thread(target=self._beat, args=(msg_id, job, owned, stop), daemon=True)
        beat.start()
        error: BaseException | None = None
        ctx = JobContext(q, job, self.consumer, owned, self.stopping)
        with self._current_lock:
            self._current = (msg_id, job)
        try:
            result = self.handler(job, ctx)
            if not isinstance(result, Mapping):
                raise TypeError(f"handler returned {type(result).__name__}, not a dict")
            text = json.dumps(dict(result), allow_nan=False)
        except Exception as exc:
            error = exc
            if not isinstance(exc, OUTAGE_ERRORS):
                logger.exception("%s job %s attempt %d failed", q.kind, job_id, job.attempts)
        finally:
            stop.set()
            beat.join()
        try:
            if ctx.stop_seen or isinstance(error, OUTAGE_ERRORS):
                why = "worker stopping" if ctx.stop_seen else f"redis unreachable: {error}"
                released = self._settle("release", job_id, msg_id, job.attempts, f"released ({why})")
                logger.info(
                    "%s job %s attempt %d: given back (%s): %s", q.kind, job_id, job.attempts, why, released
                )
            elif error is None:
                self._settle("succeed", job_id, msg_id, job.attempts, text)
            else:
                permanent = "1" if isinstance(error, self.permanent_errors) else "0"
                message = f"{type(error).__name__}: {error}"[:_ERROR_MAX_CHARS]
                outcome = self._settle("fail", job_id, msg_id, job.attempts, message, permanent)
                logger.info("%s job %s attempt %d: %s", q.kind, job_id, job.attempts, _text(outcome))
        finally:
            with self._current_lock:
                self._current = None
        return job_id

    def release_current(self, reason: str = "worker stopping") -> bool:
        """Give the running job back to the queue without counting its attempt (thread-safe, one try).

        For a forced exit (:func:`run_until_signalled` after its grace period): the handler's late
        result, if any, is then refused as stale.

        Returns:
            True if a job was released.
        """
        with self._current_lock:
            current = self._current
        if current is None:
            return False
        msg_id, job = current
        try:
            ok = bool(self.queue._call("release", job.id, msg_id, job.attempts, f"released ({reason})"))
        except redis.RedisError as exc:
            logger.warning(
                "%s job %s: could not release (%s); it is re-claimed later", self.queue.kind, job.id, exc
            )
            return False
        logger.info("%s job %s attempt %d: released (%s)", self.queue.kind, job.id, job.attempts, reason)
        return ok

    def close(self) -> None:
        """Remove this consumer from the group if it holds no entries."""
        q = self.queue
        try:  # deleting a consumer drops its pending entries, so only an idle one goes
            if not q.redis.xpending_range(q.stream, GROUP, "-", "+", 1, consumername=self.consumer):
                q.redis.xgroup_delconsumer(q.stream, GROUP, self.consumer)
        except redis.RedisError as exc:
            logger.warning("worker %s: could not leave the group: %s", self.consumer, exc)

    def _outage(self) -> None:
        """Note that Redis just failed us: re-claiming waits until it has answered for ``claim_idle_ms``."""
        self._up_since = None

    def _may_reclaim(self) -> bool:
        """Whether stale entries may be taken over now (module doc: outages do not burn attempts).

        Only once Redis has been reachable for ``claim_idle_ms``: the server up that long (a
        restarted server reloads entries whose idle time ran on through the outage), and this
        worker connected that long since its last error (a network cut hides a live owner too).
        """
        idle_s = self.queue.claim_idle_ms / 1000
        now = time.monotonic()
        uptime_s = float(cast(Any, self.queue.redis.info("server"))["uptime_in_seconds"])
        if self._up_since is None:  # the first answer since our last error
            self._up_since = now
        return uptime_s >= idle_s and now - self._up_since >= idle_s

    def _settle(self, script: str, job_id: str, *args: Any) -> Any:
        """Run a final job-state script, retrying through an outage until it lands or we are stopping.

        An attempt whose outcome could not be written stays pending: the heartbeat has stopped, so
        it is re-claimed (and run again) once Redis is back for ``claim_idle_ms``.
        """
        wait_s = RETRY_MIN_S
        while True:
            try:
                return self.queue._call(script, job_id, *args)
            except OUTAGE_ERRORS as exc:
                self._outage()
                if self.stopping.is_set() and script != "release":
                    raise
                logger.warning(
                    "%s job %s: cannot record %s, redis unreachable (%s); retrying in %.1f s",
                    self.queue.kind,
                    job_id,
                    script,
                    exc,
                    wait_s,
                )
                if self.stopping.wait(wait_s) and script == "release":
                    raise
                wait_s = min(2 * wait_s, RETRY_MAX_S, self.heartbeat_s)  # lands before a re-claim may

    def _read(self, block_ms: int | None) -> tuple[str, str] | None:
        """Read one new entry for this consumer; ``(entry id, job id)`` or None."""
        block = self.block_ms if block_ms is None else block_ms
        q = self.queue
        reply: Any = q.redis.xreadgroup(GROUP, self.consumer, {q.stream: ">"}, count=1, block=block or None)
        for _stream, entries in reply or []:
            for msg_id, fields in entries:
                job_id = fields.get(b"job", fields.get("job"))
                if job_id is None:
                    logger.error("malformed entry %s in %s; dropping", msg_id, q.stream)
                    q.redis.xack(q.stream, GROUP, msg_id)
                    continue
                return _text(msg_id), _text(job_id)
        return None

    def _beat(self, msg_id: str, job: JobState, owned: threading.Event, stop: threading.Event) -> None:
        """Heartbeat thread: keep ``msg_id`` claimed while we own it; clear ``owned`` if we lose it."""
        q = self.queue
        while not stop.wait(self.heartbeat_s):
            try:
                ok = q._heartbeat(
                    keys=[q.stream, q._key_prefix + job.id], args=[GROUP, self.consumer, msg_id, job.attempts]
                )
            except redis.RedisError as exc:
                logger.warning("heartbeat for %s job %s failed: %s", q.kind, job.id, exc)
                continue
            if not ok and owned.is_set():
                logger.warning("%s job %s attempt %d: cancelled or taken over", q.kind, job.id, job.attempts)
                owned.clear()


def run_until_signalled(
    workers: Worker | Sequence[Worker],
    signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
    grace_s: float = STOP_GRACE_S,
) -> int:
    """Run ``workers`` (each on its own thread) until one of ``signals``; then exit within 5 s.

    On the signal every worker stops taking jobs and every running handler sees
    ``ctx.cancelled()``: one that saves its state and returns has its job given back to the queue
    with the attempt uncounted. A handler still running after ``grace_s`` has its job released
    the same way (:meth:`Worker.release_current`). Then the process exits at once
    (``os._exit(0)``, every job's state being in Redis and every artifact written atomically), so
    that neither a long unit (a retargeting solve, a sampling round) nor the interpreter's
    teardown (thread pools, accelerator runtimes) holds up a shutdown; ``faulthandler`` kills it
    with a traceback dump if even that takes past :data:`STOP_DEADLINE_S`.

    Call from the main thread (signal handlers are process-wide). Returns the number of handler
    runs only when the workers end by themselves (``max_jobs``); after a signal it does not return.
    """
    pool = [workers] if isinstance(workers, Worker) else list(workers)
    stop = threading.Event()
    for w in pool:
        w.stopping = stop
    counts = [0] * len(pool)
    signalled_at: list[float] = []

    def serve(k: int) -> None:
        counts[k] = pool[k].run(stop_event=stop)

    def on_signal(signum: int, _frame: Any) -> None:
        if not signalled_at:
            signalled_at.append(time.monotonic())
            faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True)  # a C thread: no GIL needed
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in signals}
    threads = [
        threading.Thread(target=serve, args=(k,), name=f"worker-{k}", daemon=True) for k in range(len(pool))
    ]
    try:
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads) and not stop.wait(0.2):
            pass
        if not signalled_at:
            for t in threads:
                t.join()
            return sum(counts)
        deadline = signalled_at[0] + grace_s
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        busy = [w for w, t in zip(pool, threads, strict=True) if t.is_alive()]
        if busy:
            logger.warning(
                "handlers still running %.1f s after the stop signal; releasing their jobs", grace_s
            )
            _release_all(busy)
        logger.info(
            "stopped %.2f s after the signal (%d job(s) run)", time.monotonic() - signalled_at[0], sum(counts)
        )
        logging.shutdown()
        os._exit(0)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _release_all(pool: Sequence[Worker]) -> None:
    """Release the jobs of ``pool``'s running handlers, waiting at most :data:`RELEASE_TIMEOUT_S`."""
    releasers = [threading.Thread(target=w.release_current, daemon=True) for w in pool]
    for t in releasers:
        t.start()
    deadline = time.monotonic() + RELEASE_TIMEOUT_S
    for t in releasers:
        t.join(timeout=max(0.0, deadline - time.monotonic()))


class JobService:
    """The one base of every service's job bookkeeping: its stream, settings and artifact store.

    Subclasses set :attr:`KIND` (the stream, DESIGN.md: one per job kind) and add what their jobs
    need (submit, status, artifact paths); the queue is built here, once, from the settings'
    shared fields (``settings.JobQueueSettings``).
    """

    KIND: ClassVar[str]
    """The job stream's kind."""
    settings: Any
    """Service settings (a subclass of ``settings.JobQueueSettings``; subclasses narrow the type)."""

    def __init__(self, settings: Any, client: redis.Redis, store: Any) -> None:
        """Bind the settings (a ``JobQueueSettings``), the Redis client and the artifact store."""
        self.settings = settings
        self.store = store
        """Artifact store (``services.common.artifacts.ArtifactStore``)."""
        self.queue = JobQueue(
            client,
            self.KIND,
            prefix=settings.queue_prefix,
            max_attempts=settings.max_attempts,
            claim_idle_ms=settings.claim_idle_ms,
        )
        """The job stream."""

    @classmethod
    def serve(
        cls,
        settings: Any,
        make_handler: Callable[[Any], JobHandler],
        *,
        max_jobs: int | None = None,
        threads: int = 1,
        **worker_options: Any,
    ) -> int:
        """Run one worker of this stream: connect, build the service and its handler, serve.

        The one worker loop of every service (``prior worker``, ``prior train-worker``,
        ``trainer worker``, ``retarget worker``): until SIGTERM/SIGINT (:func:`run_until_signalled`:
        it stops within 5 s, releasing an unfinished job) or ``max_jobs`` jobs.

        Args:
            settings: The service's settings (``settings.JobQueueSettings``).
            make_handler: ``service -> handler(job, ctx)``.
            max_jobs: Stop after this many jobs (tests, one thread); None: until a signal.
            threads: Worker threads sharing the one handler (and what it holds, e.g. a compiled pool).
            worker_options: Extra :class:`Worker` options (``permanent_errors``, ...).

        Returns:
            The number of jobs run.
        """
        from services.common.artifacts import ArtifactStore
        from services.common.redis_server import connect

        service = cls(
            settings, connect(settings.redis_url, settings.home), ArtifactStore.from_settings(settings)
        )
        handler = make_handler(service)
        workers = [
            Worker(service.queue, handler, block_ms=settings.block_ms, **worker_options)
            for _ in range(threads)
        ]
        logger.info("%s worker: %d thread(s) on %s", cls.KIND, threads, service.queue.stream)
        if max_jobs is not None:
            return workers[0].run(max_jobs=max_jobs)
        return run_until_signalled(workers)  # stops within 5 s of SIGTERM (an unfinished job is released)
