"""An autonomous policy run from a task command: HTTP and Zenoh starts, the real MuJoCo sim robot.

The gateway app runs in-process (ASGI client) with its own Zenoh session; the sim robot node
(real MuJoCo, punch scene, harness) runs on a thread with another session; they meet over
loopback TCP. The policy observes no reference and has no ``reference.npz``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from pydantic import SecretStr

from protos.embodiment import g1
from protos.policy import AUTONOMOUS_OBSERVATION, REFERENCE_FILE, PolicyMetadata, default_metadata
from protos.task_command import TaskCommandSpec
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor
from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir
from services.robot_gateway.app import create_gateway_app
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.gateway import Gateway
from services.robot_gateway.sim_node import SimNodeConfig, SimRobotNode
from services.robot_gateway.sources import PolicySource
from services.robot_gateway.zenoh_io import TASK_QOS, link_config, open_session

from .conftest import free_port

TOKEN = "task-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SPEC = TaskCommandSpec(
    episode_s=1.0,
    hold_s=0.5,
    goal_time_s=0.6,
    target_object="target",
    target_lower=[0.25, -0.35, 0.8],
    target_upper=[0.55, 0.15, 1.2],
    default_target=[0.4, -0.1, 1.0],
)
"""A Punch-like task interface (a short episode: the clock reaches 1 within the test)."""
HARNESS_PELVIS = np.array([0.0, 0.0, 0.85])
"""Pelvis position of the harnessed sim robot (``sim_robot.HARNESS_HEIGHT``), facing +x."""


def wait_for(predicate: Callable[[], bool], timeout_s: float = 20.0, what: str = "condition") -> None:
    """Poll ``predicate``; generous timeouts (a loaded 2-core box runs the loop far below 50 Hz)."""
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def autonomous_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh rsl-rl actor with the paper's observation (no reference) and a Punch task command."""
    base = default_metadata(g1(), task="punch").model_dump(by_alias=True)
    raw = base | {
        "observation": [t.model_dump() for t in AUTONOMOUS_OBSERVATION],
        "task_command": SPEC.model_dump(),
    }
    meta = PolicyMetadata.parse(raw)  # validated as the trainer's export would be
    assert meta.autonomous and meta.action_offset == "default_pose"
    out = tmp_path_factory.mktemp("autonomous")
    return export_rsl_rl_actor(build_rsl_rl_actor(meta, seed=3), meta, out, formats=("torchscript",))[
        "torchscript"
    ]


@dataclass
class Rig:
    client: TestClient
    gateway: Gateway
    node: SimRobotNode
    operator: zenoh.Session

    def status(self) -> dict[str, object]:
        response = self.client.get("/v1/status")
        assert response.status_code == 200
        return dict(response.json())

    def mode(self) -> str:
        return str(self.status()["mode"])


@pytest.fixture
def rig(robot_id: str, tmp_path: Path, autonomous_policy: Path) -> Iterator[Rig]:
    sim_ep, op_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    credentials = ensure_credentials(zenoh_credentials_dir(tmp_path / "home"))  # the gateway's too
    sim_session = open_session(link_config("robot", credentials, listen=[sim_ep]))
    operator = open_session(link_config("operator", credentials, listen=[op_ep]))  # for the Zenoh start
    config = SimNodeConfig(robot_id=robot_id, task="punch", physics_hz=200.0, state_hz=200.0, harness=True)
    node = SimRobotNode(config, sim_session)
    thread = threading.Thread(target=node.run, name="sim-robot", daemon=True)
    thread.start()
    settings = GatewaySettings(
        robot_id=robot_id,
        home=tmp_path / "home",
        data_roots=[autonomous_policy.parent],
        api_token=SecretStr(TOKEN),
        zenoh_connect=[sim_ep, op_ep],
        ramp_in_s=1.0,
        ramp_out_s=0.2,
        watchdog_periods=10.0,  # safety trips are tested elsewhere; a loaded CI box must not trip here
    )
    try:
        with TestClient(create_gateway_app(settings)) as client:
            gateway: Gateway = client.app.state.gateway  # type: ignore[attr-defined]
            rig = Rig(client, gateway, node, operator)
            wait_for(lambda: rig.status()["last_state_age_ms"] is not None, 30.0, "sim robot state")
            response = client.post("/v1/policies", json={"path": str(autonomous_policy)}, headers=AUTH)
            assert response.status_code == 200, response.text
            yield rig
    finally:
        node.stop()
        thread.join(timeout=5.0)
        node.close()
        operator.close()
        sim_session.close()


def _placed(node: SimRobotNode) -> np.ndarray:
    pos = node.sim.object_pos
    assert pos is not None
    return pos


def _clock(gateway: Gateway) -> tuple[float, float, float]:
    source = gateway.source
    assert isinstance(source, PolicySource)
    vec = source.last_obs[dict(source.builder.layout)["clock"]]
    return float(vec[0]), float(vec[1]), float(vec[2])


def _object_b(gateway: Gateway) -> np.ndarray:
    source = gateway.source
    assert isinstance(source, PolicySource)
    return np.asarray(source.last_obs[dict(source.builder.layout)["object_pose_b"]][:3], dtype=np.float64)


def test_an_autonomous_policy_runs_from_an_http_task_command(rig: Rig, autonomous_policy: Path) -> None:
    assert not (autonomous_policy.parent / REFERENCE_FILE).exists()
    client, gateway, node = rig.client, rig.gateway, rig.node
    start_xyz = np.array([0.45, 0.0, 1.0])  # the punch scene's target before any command
    np.testing.assert_allclose(_placed(node), start_xyz)

    # bad commands: 422 naming the field, nothing published, the gateway stays idle
    bad: list[tuple[dict[str, object] | None, str, str]] = [
        (None, "command.target_pos", "needs a target"),  # bodiless: this policy needs a target
        ({"command": {}}, "command.target_pos", "needs a target"),
        ({"command": {"target_pos": [0.9, 0.0, 1.0]}}, "command.target_pos", "x = 0.900 m is outside"),
        ({"command": {"target_pos": [0.4, 0.0, 0.3]}}, "command.target_pos", "z = 0.300 m is outside"),
        ({"command": {"target_pos": [0.4, 0.0]}}, "body.command.target_pos", "at least 3 items"),
        ({"command": {"target_pos": [0.4, 0.0, "up"]}}, "body.command.target_pos.2", "number"),
        ({"command": {"target": [0.4, 0.0, 1.0]}}, "body.command.target", "Extra inputs"),
    ]
    for body, field, message in bad:
        response = client.post("/v1/control/start", json=body, headers=AUTH)
        assert response.status_code == 422, (body, response.text)
        error = response.json()["error"]
        assert error["field"] == field and message in error["message"], (body, error)
        assert rig.mode() == "idle"
    response = client.post(
        "/v1/control/start", content=b"{not json", headers=AUTH | {"content-type": "application/json"}
    )
    assert response.status_code == 422 and response.json()["error"]["field"] == "body"
    time.sleep(0.2)
    assert rig.mode() == "idle" and node.tasks_placed == 0 and rig.status()["task_command"] is None
    np.testing.assert_allclose(_placed(node), start_xyz)

    # a good command: published to the sim robot before the ramp-in, the target moves there
    target = [0.35, -0.15, 0.95]
    response = client.post("/v1/control/start", json={"command": {"target_pos": target}}, headers=AUTH)
    assert response.status_code == 200, response.text
    assert response.json() == {"mode": "ramp_in"}
    assert rig.status()["task_command"] == {"target_pos": target}
    wait_for(lambda: np.allclose(_placed(node), target), what="target placed")
    # the robot reports it in its state (pelvis frame), and the policy observes it
    expected_b = np.asarray(target) - HARNESS_PELVIS
    wait_for(lambda: rig.mode() == "running", what="running")
    latest = gateway._latest
    assert latest is not None
    np.testing.assert_allclose(latest[0].object_pose[:3], expected_b, atol=1e-3)
    wait_for(lambda: np.allclose(_object_b(gateway), expected_b, atol=1e-3), what="observed target")

    # the episode clock: t = k / 50 from the first running tick, phase t / T, held at 1 after T
    p1 = _clock(gateway)
    wait_for(lambda: _clock(gateway)[0] > p1[0], what="clock advancing")
    p2 = _clock(gateway)
    assert 0.0 <= p1[0] < p2[0] < 1.0, (p1, p2)
    for p, s, c in (p1, p2):
        k = p * SPEC.episode_s * 50.0
        assert abs(k - round(k)) < 1e-3  # a whole number of control periods
        np.testing.assert_allclose([s, c], [np.sin(2 * np.pi * p), np.cos(2 * np.pi * p)], atol=1e-5)
    t_status = float(rig.status()["episode_t_s"])  # type: ignore[arg-type]
    assert t_status >= p2[0] * SPEC.episode_s
    wait_for(lambda: _clock(gateway)[0] == 1.0, 60.0, "clock at 1")
    assert rig.mode() == "running", rig.status()["safety_events"]
    np.testing.assert_allclose(_clock(gateway), [1.0, 0.0, 1.0], atol=1e-6)

    # stop, and a new start restarts the clock
    assert client.post("/v1/control/stop", headers=AUTH).json() == {"mode": "ramp_out"}
    wait_for(lambda: rig.mode() == "damping", what="damping")
    assert float(rig.status()["episode_t_s"]) >= SPEC.episode_s  # type: ignore[arg-type]
    target2 = [0.5, 0.1, 1.1]
    response = client.post("/v1/control/start", json={"command": {"target_pos": target2}}, headers=AUTH)
    assert response.status_code == 200, response.text
    source = gateway.source
    assert isinstance(source, PolicySource) and source.builder.t_s < 0.5  # reset by the start
    wait_for(lambda: rig.mode() == "running", what="running again")
    wait_for(lambda: np.allclose(_placed(node), target2), what="second target placed")
    assert node.tasks_placed == 2 and node.task_errors == 0


def test_the_zenoh_start_key_runs_the_same_validated_start(rig: Rig) -> None:
    gateway, node, keys = rig.gateway, rig.node, rig.gateway.keys
    publisher = rig.operator.declare_publisher(keys.start, **TASK_QOS)
    wait_for(lambda: len(list(rig.operator.info.peers_zid())) >= 1, what="the gateway linked to the operator")
    time.sleep(0.5)  # the gateway's subscriber declaration reaches the operator
    refusals: list[tuple[bytes, str]] = [
        (b"{not json", "command: Invalid JSON"),
        (b'{"target_pos": [0.4, 0.0]}', "command.target_pos: List should have at least 3 items"),
        (b'{"target_pos": [0.4, 0.9, 1.0]}', "command.target_pos: y = 0.900 m is outside"),
        (b"{}", "command.target_pos: this policy needs a target"),
    ]
    for n, (payload, reason) in enumerate(refusals, start=1):
        publisher.put(payload)
        wait_for(lambda n=n: rig.status()["start_refusals"] == n, what=f"refusal of {payload!r}")  # type: ignore[misc]
        assert str(rig.status()["last_start_refusal"]).startswith(reason), rig.status()["last_start_refusal"]
        assert rig.mode() == "idle" and gateway.alive()
    assert node.tasks_placed == 0

    target = [0.3, 0.05, 0.9]
    publisher.put(f'{{"target_pos": {target}}}'.encode())
    wait_for(lambda: rig.mode() == "running", what="running from a Zenoh start")
    assert rig.status()["task_command"] == {"target_pos": target}
    wait_for(lambda: np.allclose(_placed(node), target), what="target placed")
    assert rig.status()["start_refusals"] == 4
    publisher.put(f'{{"target_pos": {target}}}'.encode())  # while running: a conflict, refused
    wait_for(lambda: rig.status()["start_refusals"] == 5, what="conflict refused")
    assert rig.status()["last_start_refusal"] == "start: already running"
    assert rig.mode() == "running"
    publisher.undeclare()
