"""Run several ``dreamctl`` service processes on one machine and keep them running (``dreamctl up``).

Each :class:`ServiceSpec` is one child process, ``python -m services.cli <argv…>``, in its own
process group with its output appended to ``<log_dir>/<name>.log``. The :class:`Supervisor`:

* starts every child, then waits for those with a health URL to answer ``GET /healthz``;
* restarts a child that exits (crash, OOM kill, ``kill -9``) after a back-off that doubles from
  :attr:`SupervisorOptions.backoff_s` up to :attr:`SupervisorOptions.max_backoff_s`, and resets
  once the child has stayed up for :attr:`SupervisorOptions.healthy_after_s`; every exit and
  restart is logged;
* on :meth:`stop` (``dreamctl up`` calls it on Ctrl-C / SIGTERM) sends SIGTERM to every group,
  waits up to :attr:`SupervisorOptions.stop_timeout_s`, then SIGKILLs what is left.

Work is never held by a child: jobs live in Redis streams (``docs/queue.md``), so a worker that is
killed mid-job has its job re-claimed by a sibling or by its own restarted process.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

__all__ = ["ChildState", "ServiceSpec", "Supervisor", "SupervisorOptions"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceSpec:
    """One supervised process.

    Attributes:
        name: Unique name (log file stem, e.g. ``retarget-worker-1``).
        argv: ``dreamctl`` arguments, e.g. ``("serve", "retarget", "--port", "8101")``.
        url: Base URL of its HTTP API, or None for a process without one (workers).
        env: Extra environment variables for this child.
        command: A whole command line to run instead of ``dreamctl argv…`` (the embedded
            ``redis-server``); ``argv`` is then only its description.
    """

    name: str
    argv: tuple[str, ...]
    url: str | None = None
    env: Mapping[str, str] = field(default_factory=dict)
    command: tuple[str, ...] | None = None


@dataclass(frozen=True)
class SupervisorOptions:
    """Restart and shutdown timing."""

    backoff_s: float = 1.0
    """Wait before the first restart of a child that exited."""
    max_backoff_s: float = 30.0
    """Longest wait between restarts of a child that keeps failing."""
    healthy_after_s: float = 60.0
    """A child up this long has its back-off reset."""
    stop_timeout_s: float = 15.0
    """Grace period between SIGTERM and SIGKILL on stop."""
    poll_s: float = 0.2
    """Period of the monitor loop."""


@dataclass
class ChildState:
    """Book-keeping of one child (read it through :meth:`Supervisor.states`)."""

    spec: ServiceSpec
    process: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    restart_at: float | None = None
    last_exit: int | None = None

    @property
    def pid(self) -> int | None:
        """Pid of the running process, or None while it is down."""
        p = self.process
        return p.pid if p is not None and p.poll() is None else None


class Supervisor:
    """Starts, watches and stops a set of service processes (module doc)."""

    def __init__(
        self,
        specs: Sequence[ServiceSpec],
        log_dir: Path,
        env: Mapping[str, str] | None = None,
        options: SupervisorOptions | None = None,
    ) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"service names must be unique, got {names}")
        self.options = options or SupervisorOptions()
        self.log_dir = Path(log_dir)
        self._env = dict(os.environ if env is None else env)
        self._children = {s.name: ChildState(s, backoff_s=self.options.backoff_s) for s in specs}
        self._logs: dict[str, IO[bytes]] = {}
        self._lock = threading.Lock()
        self._stopping = threading.Event()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start every child (does not wait for health; see :meth:`wait_healthy`)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            for child in self._children.values():
                self._spawn(child)

    def _spawn(self, child: ChildState) -> None:
        spec = child.spec
        log = self._logs.get(spec.name)
        if log is None:
            log = open(self.log_dir / f"{spec.name}.log", "ab")  # noqa: SIM115 - closed in stop()
            self._logs[spec.name] = log
        env = {**self._env, **spec.env}
        cmd = list(spec.command) if spec.command else [sys.executable, "-m", "services.cli", *spec.argv]
        child.process = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,  # own process group: signals reach the child's helpers too
        )
        child.started_at = time.monotonic()
        child.restart_at = None
        what = " ".join(spec.command) if spec.command else f"dreamctl {' '.join(spec.argv)}"
        logger.info("started %s (pid %d): %s", spec.name, child.process.pid, what)

    def poll(self) -> None:
        """One monitor pass: notice exits, schedule and perform restarts."""
        now = time.monotonic()
        with self._lock:
            if self._stopping.is_set():
                return
            for child in self._children.values():
                p = child.process
                if p is not None and p.poll() is None:
                    if now - child.started_at >= self.options.healthy_after_s:
                        child.backoff_s = self.options.backoff_s
                    continue
                if child.restart_at is None:
                    child.last_exit = None if p is None else p.returncode
                    child.restart_at = now + child.backoff_s
                    logger.warning(
                        "%s exited with code %s; restarting in %.1f s (see %s)",
                        child.spec.name,
                        child.last_exit,
                        child.backoff_s,
                        self.log_dir / f"{child.spec.name}.log",
                    )
                    child.backoff_s = min(child.backoff_s * 2, self.options.max_backoff_s)
                elif now >= child.restart_at:
                    child.restarts += 1
                    self._spawn(child)

    def run_forever(self) -> None:
        """Monitor until :meth:`stop` is called (from a signal handler or another thread)."""
        while not self._stopping.wait(self.options.poll_s):
            self.poll()

    def request_stop(self) -> None:
        """Make :meth:`run_forever` return (safe from a signal handler); then call :meth:`stop`."""
        self._stopping.set()

    def stop(self) -> dict[str, int | None]:
        """Stop every child (SIGTERM, then SIGKILL after the grace period); returns exit codes."""
        self._stopping.set()
        with self._lock:
            running = [c for c in self._children.values() if c.pid is not None]
            for child in running:
                _signal_group(child.process, signal.SIGTERM)  # type: ignore[arg-type]
            deadline = time.monotonic() + self.options.stop_timeout_s
            for child in running:
                p = child.process
                assert p is not None
                try:
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    grace = self.options.stop_timeout_s
                    logger.warning("%s did not stop in %.0f s; killing it", child.spec.name, grace)
                    _signal_group(p, signal.SIGKILL)
                    p.wait()
            for log in self._logs.values():
                log.close()
            self._logs.clear()
            return {n: (c.process.returncode if c.process else None) for n, c in self._children.items()}

    # ------------------------------------------------------------------ queries

    def states(self) -> dict[str, ChildState]:
        """The children by name (live objects; read-only use)."""
        return dict(self._children)

    def wait_healthy(self, timeout_s: float = 120.0, also_poll: Sequence[Supervisor] = ()) -> list[str]:
        """Poll ``/healthz`` of every child with a URL (restarting crashed ones meanwhile).

        Args:
            timeout_s: How long to wait.
            also_poll: Other supervisors to keep monitoring meanwhile (``dreamctl up``'s Redis:
                a Redis that dies while the services start is restarted at once, not after).

        Returns:
            Names that did not answer 200 within ``timeout_s`` (empty when all are up).
        """
        pending = {n for n, c in self._children.items() if c.spec.url}
        deadline = time.monotonic() + timeout_s
        while pending and time.monotonic() < deadline and not self._stopping.is_set():
            for other in also_poll:
                other.poll()
            self.poll()
            for name in sorted(pending):
                if healthy(self._children[name].spec.url or ""):
                    pending.discard(name)
            if pending:
                time.sleep(self.options.poll_s)
        return sorted(pending)


def healthy(url: str, timeout_s: float = 1.0) -> bool:
    """Whether ``GET {url}/healthz`` answers 200."""
    try:
        with urllib.request.urlopen(f"{url.rstrip('/')}/healthz", timeout=timeout_s) as r:
            return int(r.status) == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _signal_group(p: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(p.pid, sig)
