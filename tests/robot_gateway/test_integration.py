"""End to end: sim robot and gateway in separate processes over Zenoh, driven over HTTP."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from protos.policy import PolicyFormat
from protos.robot import CMD_FLAG_DAMPING, RobotKeys, decode_command
from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir
from services.robot_gateway.zenoh_io import link_config, open_session, publish_estop, subscribe_bytes

from .conftest import free_port

TOKEN = "integration-token-0123456789"
PERIOD_S = 0.02


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def system(
    robot_id: str,
    tmp_path: Path,
    exported_policy: dict[PolicyFormat, Path],
) -> Iterator[tuple[subprocess.Popen[bytes], httpx.Client, zenoh.Session, list[tuple[float, object]]]]:
    home = tmp_path / "home"
    credentials = ensure_credentials(zenoh_credentials_dir(home))  # what sim robot and gateway use
    observer_ep = f"tcp/127.0.0.1:{free_port()}"
    # the test's own view of the network, as the operator (the sim robot connects to it as robot)
    observer = open_session(link_config("operator", credentials, listen=[observer_ep]))
    sim_ep, http_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    log = tmp_path / "logs"
    log.mkdir()
    cli = [sys.executable, "-m", "services.cli"]
    sim = subprocess.Popen(
        [
            *cli,
            "sim-robot",
            "--robot-id",
            robot_id,
            "--listen",
            sim_ep,
            "--connect",
            observer_ep,
            "--harness",
        ],
        env=os.environ | {"DREAMCTL_HOME": str(home)},
        stdout=open(log / "sim.out", "wb"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
    )
    env = os.environ | {
        "DREAMCTL_API_TOKEN": TOKEN,
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_DATA_ROOTS": str(exported_policy["torchscript"].parent),
        "DREAMCTL_GATEWAY_ROBOT_ID": robot_id,
        "DREAMCTL_GATEWAY_ZENOH_CONNECT": f"{sim_ep},{observer_ep}",
        "DREAMCTL_GATEWAY_RAMP_IN_S": "0.5",
        "DREAMCTL_GATEWAY_RAMP_OUT_S": "0.3",
    }
    gateway = subprocess.Popen(
        [*cli, "serve", "gateway", "--port", str(http_port)],
        env=env,
        stdout=open(log / "gateway.out", "wb"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
    )
    commands: list[tuple[float, object]] = []
    states: list[float] = []
    keys = RobotKeys(robot_id)
    subs = [
        subscribe_bytes(observer, keys.cmd, lambda p: commands.append((time.monotonic(), decode_command(p)))),
        subscribe_bytes(observer, keys.state, lambda p: states.append(time.monotonic())),
    ]
    client = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10.0)

    def healthy() -> bool:
        try:
            return client.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    try:
        _wait(healthy, 60.0, "gateway /healthz")
        _wait(lambda: len(states) > 10, 30.0, "sim robot state")
        client.states = states  # type: ignore[attr-defined]
        yield sim, client, observer, commands
    finally:
        for sub in subs:
            sub.undeclare()
        for proc in (gateway, sim):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        client.close()
        observer.close()


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _status(client: httpx.Client) -> dict[str, object]:
    response = client.get("/v1/status")
    assert response.status_code == 200
    return dict(response.json())


def _start(client: httpx.Client) -> None:
    def started() -> bool:
        response = client.post("/v1/control/start", headers=AUTH)
        assert response.status_code in (200, 409), response.text
        return response.status_code == 200

    _wait(started, 10.0, "start accepted")
    _wait(lambda: _status(client)["mode"] == "running", 5.0, "running")


def test_policy_over_zenoh_with_safety(
    system: tuple[subprocess.Popen[bytes], httpx.Client, zenoh.Session, list[tuple[float, object]]],
    exported_policy: dict[PolicyFormat, Path],
    robot_id: str,
) -> None:
    sim, client, observer, commands = system
    # unauthenticated control is refused
    for route in ("/v1/control/start", "/v1/control/estop", "/v1/policies"):
        assert client.post(route).status_code == 401
    assert (
        client.post("/v1/control/start", headers={"Authorization": "Bearer wrong-token-0123456"}).status_code
        == 401
    )
    body = {"path": str(exported_policy["torchscript"])}
    response = client.post("/v1/policies", json=body, headers=AUTH)
    assert response.status_code == 200, response.text
    assert response.json()["runtime"] == "torchscript"

    # the policy runs for >= 5 s at 50 Hz
    _start(client)
    t0 = time.monotonic()
    time.sleep(5.2)
    ran = [c for t, c in list(commands) if t >= t0 and not c.flags]  # type: ignore[attr-defined]
    status = _status(client)
    assert status["mode"] == "running", status["safety_events"]
    assert len(ran) >= 5.0 / PERIOD_S * 0.95
    assert 49.0 < float(status["loop_hz"]) < 51.0  # type: ignore[arg-type]
    assert all(np.isfinite(c.q).all() for c in ran)  # type: ignore[attr-defined]

    # e-stop over HTTP: damping before the response returns
    response = client.post("/v1/control/estop", headers=AUTH)
    assert response.status_code == 200 and response.json()["mode"] == "damping"
    last = [c for _, c in list(commands)[-3:]]
    _wait(lambda: commands[-1][1].flags & CMD_FLAG_DAMPING, 1.0, "damping command")  # type: ignore[attr-defined]
    assert last
    # latched: no start until an operator reset (which needs the token too)
    response = client.post("/v1/control/start", headers=AUTH)
    assert response.status_code == 409 and "reset" in response.text and _status(client)["estop_latched"]
    assert client.post("/v1/control/reset").status_code == 401
    assert client.post("/v1/control/reset", headers=AUTH).json() == {"mode": "damping"}
    assert not _status(client)["estop_latched"]

    # e-stop over Zenoh
    _start(client)
    publish_estop(observer, RobotKeys(robot_id), "integration")
    _wait(lambda: _status(client)["mode"] == "damping", 2.0, "damping after Zenoh e-stop")
    events = _status(client)["safety_events"]
    assert events[-1]["detail"] == "e-stop from zenoh:integration"  # type: ignore[index]
    assert client.post("/v1/control/reset", headers=AUTH).status_code == 200

    # killing the state stream: damping within the watchdog threshold (3 periods)
    _start(client)
    sim.kill()
    sim.wait()
    last_state = client.states[-1]  # type: ignore[attr-defined]
    _wait(lambda: _status(client)["mode"] == "damping", 2.0, "damping after the sim robot died")
    first_damping = next(t for t, c in list(commands) if t > last_state and c.flags & CMD_FLAG_DAMPING)  # type: ignore[attr-defined]
    event = _status(client)["safety_events"][-1]  # type: ignore[index]
    assert event["kind"] == "stale_state"
    age_ms = float(re.search(r"state is ([\d.]+) ms old", event["detail"]).group(1))  # type: ignore[union-attr]
    assert age_ms <= 3 * PERIOD_S * 1e3 + 10.0  # detected at the threshold, not a period later
    assert first_damping - last_state <= 4 * PERIOD_S + 0.02  # observed on the wire
    # no policy output until a new start (and fresh state): start is refused now
    assert client.post("/v1/control/start", headers=AUTH).status_code == 409
