"""``dreamctl bench gateway``: sim robot + gateway on loopback, against a bare Zenoh ping-pong.

Three processes: the sim robot (``dreamctl sim-robot --harness``, 500 Hz state), an echo
process (returns every ping), and this one (the gateway running a freshly initialised rsl-rl
policy, plus a 50 Hz pinger). Measured, in the same run:

- state→command latency at the robot: command receive time − send time of the state named by
  its ``state_seq`` (one clock, the robot's), so it holds both transports, the wait for the
  tick (phase-locked to ~``phase_margin_us``) and observation + inference + encoding;
- scheduler jitter (wake-up lateness) and overruns of the gateway loop while running;
- dropped messages: states missing at the gateway + commands missing at the robot;
- the reference: round trip of a 624-byte ping through the echo process with the command QoS.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import default_metadata
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor
from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.gateway import GatewayConflict
from services.robot_gateway.scheduler import DeadlineScheduler, percentile_ms
from services.robot_gateway.service import open_gateway
from services.robot_gateway.zenoh_io import COMMAND_QOS, link_config, open_session, subscribe_bytes

__all__ = ["free_port", "run_benchmark", "run_echo"]

logger = logging.getLogger(__name__)

MIN_DURATION_S = 60.0
"""Issue 7: the benchmark runs the loop for at least 60 s."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def run_echo(listen: str, prefix: str, duration_s: float, credentials: str | None = None) -> None:
    """Echo every sample on ``{prefix}/ping`` to ``{prefix}/pong`` (the reference's far end).

    ``credentials``: the robot link's credentials directory (the echo listens like any peer of
    the authenticated link, so the gateway's session can reach it); None: unauthenticated.
    """
    creds = ensure_credentials(Path(credentials)) if credentials else None
    session = open_session(link_config("operator", creds, listen=[listen]))
    publisher = session.declare_publisher(f"{prefix}/pong", **COMMAND_QOS)
    sub = subscribe_bytes(session, f"{prefix}/ping", publisher.put)
    time.sleep(duration_s)
    sub.undeclare()
    session.close()


class _Pinger:
    """Send 624-byte pings at 50 Hz on an absolute-deadline loop; record round trips."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.rtt_ns: list[int] = []
        self.sent = 0
        self._pub = session.declare_publisher(f"{prefix}/ping", **COMMAND_QOS)
        self._sub = subscribe_bytes(session, f"{prefix}/pong", self._on_pong)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pinger", daemon=True)

    def _on_pong(self, payload: bytes) -> None:
        self.rtt_ns.append(time.monotonic_ns() - int.from_bytes(payload[:8], "little"))

    def _run(self) -> None:
        sched = DeadlineScheduler(0.02)
        sched.start()
        while not self._stop.is_set():
            sched.wait()
            self._pub.put(time.monotonic_ns().to_bytes(8, "little") + bytes(616))
            self.sent += 1
            sched.done()

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sub.undeclare()
        self._pub.undeclare()


def _wait_start(gateway: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            gateway.start()
            return
        except GatewayConflict:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def run_benchmark(
    duration_s: float = MIN_DURATION_S, physics_hz: float = 500.0, realtime_priority: int | None = None
) -> tuple[dict[str, Any], list[str]]:
    """Run the benchmark (``realtime_priority``: SCHED_FIFO for the sim robot and the gateway).

    Returns:
        The result (the JSON object the CLI prints last) and the human-readable report lines.

    Raises:
        InvalidInput: ``duration_s`` below :data:`MIN_DURATION_S`.
    """
    if duration_s < MIN_DURATION_S:
        raise InvalidInput("duration", f"must be >= {MIN_DURATION_S:g} s, got {duration_s:g}")
    robot_id = f"bench-{os.getpid()}"
    sim_port, echo_port = free_port(), free_port()
    prefix = f"dreamctl/bench/{robot_id}"
    ramp_in_s, margin_s = 1.0, 4.0
    with tempfile.TemporaryDirectory(prefix="dreamctl-bench-") as tmp:
        meta = default_metadata(g1())
        paths = export_rsl_rl_actor(build_rsl_rl_actor(meta), meta, tmp, formats=("torchscript",))
        stats_path = Path(tmp) / "sim.json"
        total = duration_s + ramp_in_s + margin_s
        cli = [sys.executable, "-m", "services.cli"]
        sim = subprocess.Popen(
            [
                *cli,
                *("sim-robot", "--robot-id", robot_id, "--listen", f"tcp/127.0.0.1:{sim_port}", "--harness"),
                *("--physics-hz", str(physics_hz), "--state-hz", str(physics_hz)),
                *("--duration", str(total), "--stats-out", str(stats_path)),
                *(("--realtime-priority", str(realtime_priority)) if realtime_priority else ()),
            ],
            env=os.environ | {"DREAMCTL_HOME": tmp},  # the same credentials as the gateway's
        )
        echo_code = (
            "import sys; from services.robot_gateway.bench import run_echo; "
            "run_echo(sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4])"
        )
        creds = str(zenoh_credentials_dir(Path(tmp)))
        echo = subprocess.Popen(
            [sys.executable, "-c", echo_code, f"tcp/127.0.0.1:{echo_port}", prefix, str(total + 5), creds]
        )
        settings = GatewaySettings(
            robot_id=robot_id,
            zenoh_connect=[f"tcp/127.0.0.1:{sim_port}", f"tcp/127.0.0.1:{echo_port}"],
            ramp_in_s=ramp_in_s,
            stats_window=round(total * 60),
            realtime_priority=realtime_priority,
            home=Path(tmp),
        )
        try:
            with open_gateway(settings) as gateway:
                gateway.load_policy(paths["torchscript"])
                _wait_start(gateway)
                time.sleep(ramp_in_s + 0.5)
                pinger = _Pinger(gateway.session, prefix)
                pinger.start()
                gateway.scheduler.stats.reset()
                missed0 = gateway.watchdog.missed
                load0 = os.getloadavg()[0]
                time.sleep(duration_s)
                status, stats = gateway.status(), gateway.scheduler.stats
                jitter, compute = list(stats.jitter_ns), list(stats.compute_ns)
                states_missed = gateway.watchdog.missed - missed0
                load1 = os.getloadavg()[0]
                pinger.close()
            sim.wait(timeout=total + 30)
        finally:
            for proc in (sim, echo):
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait(timeout=10)
        robot = json.loads(stats_path.read_text())
    rtt = pinger.rtt_ns
    result = {
        "latency_p50_ms": round(float(robot["latency_p50_ms"]), 4),
        "latency_p99_ms": round(float(robot["latency_p99_ms"]), 4),
        "jitter_p99_ms": round(percentile_ms(jitter, 99), 4),
        "overruns": int(stats.overruns),
        "dropped": int(states_missed + robot["commands_missed"] + (pinger.sent - len(rtt))),
        "zenoh_pingpong_p99_ms": round(percentile_ms(rtt, 99), 4),
    }
    rows = [
        ("state->command latency p50 / p99 / max (ms)", robot["latency_p50_ms"], robot["latency_p99_ms"]),
        ("bare zenoh ping-pong RTT p50 / p99 (ms)", percentile_ms(rtt, 50), percentile_ms(rtt, 99)),
        ("scheduler jitter p50 / p99 (ms)", percentile_ms(jitter, 50), percentile_ms(jitter, 99)),
        ("tick work p50 / p99 (ms)", percentile_ms(compute, 50), percentile_ms(compute, 99)),
    ]
    rate = f"{stats.ticks} ticks at {stats.rate_hz(None):.3f} Hz"
    report = [f"gateway benchmark: {duration_s:g} s running, {rate}"]
    report += [f"  {label:<46} {p50:8.3f} {p99:8.3f}" for label, p50, p99 in rows]
    lost = pinger.sent - len(rtt)
    report.append(
        f"  overruns {stats.overruns}, states missed {states_missed}, commands missed "
        f"{robot['commands_missed']}, pings lost {lost}, final mode {status.mode}"
    )
    ratio = result["latency_p99_ms"] / max(result["zenoh_pingpong_p99_ms"], 1e-9)
    report.append(f"  latency p99 / ping-pong p99: {ratio:.2f}; max latency {robot['latency_max_ms']:.3f} ms")
    policy = f"SCHED_FIFO {realtime_priority}" if realtime_priority else "SCHED_OTHER"
    report.append(f"  machine: {os.cpu_count()} CPUs, load average {load0:.2f} -> {load1:.2f}, {policy}")
    if status.mode != "running":
        report.append(f"  WARNING: the gateway left running ({status.mode}): {status.safety_events[-1:]}")
    return result, report


if __name__ == "__main__":  # pragma: no cover
    logging.basicConfig(level=logging.INFO)
    metrics, lines = run_benchmark(float(sys.argv[1]) if len(sys.argv) > 1 else MIN_DURATION_S)
    print("\n".join(lines))
    print(json.dumps(metrics))
