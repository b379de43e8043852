"""DDS test fixtures: a loopback DDS domain per test, the DDS sim robot, the bridge, a test gateway."""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import zenoh
from unitree_dds_wrapper.idl.unitree_hg.msg.dds_ import LowCmd_

from protos.embodiment import g1
from protos.robot import CommandMsg, MessageDecoder, RobotKeys, StateMsg, decode_state, encode_command
from services.robot_gateway import unitree_map as um
from services.robot_gateway.dds_io import MAX_DOMAIN_ID, DdsLink, dds_config_xml
from services.robot_gateway.dds_sim import DdsSimConfig, DdsSimRobot
from services.robot_gateway.unitree_bridge import BridgeSettings, UnitreeBridge
from services.robot_gateway.zenoh_io import COMMAND_QOS, subscribe_bytes

PERIOD_S = 0.02
"""The gateway's control period (50 Hz)."""


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def dds_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A random DDS domain id on loopback only (``CYCLONEDDS_URI`` too, for subprocesses)."""
    monkeypatch.setenv("CYCLONEDDS_URI", dds_config_xml("lo"))
    return random.SystemRandom().randint(1, MAX_DOMAIN_ID)


@dataclass
class Observer:
    """A third DDS participant recording every ``LowCmd_`` on ``rt/lowcmd`` with its receive time."""

    link: DdsLink
    samples: list[tuple[float, LowCmd_]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.link.reader(um.LOWCMD_TOPIC, LowCmd_, lambda m: self.samples.append((time.monotonic(), m)), 64)


@pytest.fixture
def observer(dds_domain: int) -> Iterator[Observer]:
    obs = Observer(DdsLink(dds_domain, "lo"))
    yield obs
    obs.link.close()


@pytest.fixture
def dds_sim(dds_domain: int) -> Iterator[Callable[..., DdsSimRobot]]:
    """Start DDS sim robots (harnessed, 200 Hz) in threads: ``dds_sim(**config_overrides)``."""
    started: list[tuple[DdsSimRobot, threading.Thread]] = []

    def make(**overrides: Any) -> DdsSimRobot:
        options: dict[str, Any] = {
            "physics_hz": 200.0,
            "state_hz": 200.0,
            "harness": True,
            "dds_domain": dds_domain,
            "dds_interface": "lo",
        }
        robot = DdsSimRobot(DdsSimConfig(**(options | overrides)))
        thread = threading.Thread(target=robot.run, daemon=True)
        thread.start()
        started.append((robot, thread))
        return robot

    yield make
    for robot, thread in started:
        robot.stop()
        thread.join(timeout=5.0)
        robot.close()


@pytest.fixture
def bridge(
    dds_domain: int, robot_id: str, peers: Callable[..., zenoh.Session]
) -> Iterator[Callable[..., UnitreeBridge]]:
    """Bridges on the test's DDS domain, their Zenoh session listening (the test gateway connects)."""
    made: list[UnitreeBridge] = []

    def make(**overrides: Any) -> UnitreeBridge:
        options: dict[str, Any] = {
            "robot_id": robot_id,
            "dds_domain": dds_domain,
            "dds_interface": "lo",
            "publish_hz": 200.0,
            "start_timeout_s": 20.0,
        }
        b = UnitreeBridge(BridgeSettings(**(options | overrides)), peers(listen=True))
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


class TestGateway:
    """The test's stand-in for the gateway: real Zenoh, real command messages, sent at 50 Hz on demand."""

    __test__ = False

    def __init__(self, session: zenoh.Session, robot_id: str) -> None:
        self.keys = RobotKeys(robot_id)
        self.states: list[tuple[float, StateMsg]] = []
        self.decoder = MessageDecoder("state", decode_state)
        self._pub = session.declare_publisher(self.keys.cmd, **COMMAND_QOS)
        self._sub = subscribe_bytes(session, self.keys.state, self._on_state)
        self.session = session
        self.seq = 0
        self.sent: list[tuple[float, CommandMsg]] = []
        self.q = g1().lock_waist(g1().default_pos)
        self.hand_cmd = np.zeros(2)

    def _on_state(self, payload: bytes) -> None:
        msg = self.decoder.decode(payload)
        if msg is not None:
            self.states.append((time.monotonic(), msg))

    def command(self, **fields: Any) -> CommandMsg:
        robot = g1()
        values: dict[str, Any] = {"q": self.q, "kp": robot.kp, "kd": robot.kd, "hand_cmd": self.hand_cmd}
        return CommandMsg(**(values | fields))

    def send(self, cmd: CommandMsg | None = None) -> CommandMsg:
        cmd = cmd or self.command()
        self.seq += 1
        cmd.seq = self.seq
        cmd.state_seq = self.states[-1][1].seq if self.states else 0
        self._pub.put(encode_command(cmd))
        self.sent.append((time.monotonic(), cmd))
        return cmd

    def stream(self, duration_s: float, make: Callable[[], CommandMsg] | None = None) -> None:
        """Send a command every period for ``duration_s``."""
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.send(make() if make else None)
            time.sleep(PERIOD_S)

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


@pytest.fixture
def test_gateway(robot_id: str, peers: Callable[..., zenoh.Session]) -> Iterator[Callable[[], TestGateway]]:
    made: list[TestGateway] = []

    def make() -> TestGateway:
        gw = TestGateway(peers(), robot_id)
        made.append(gw)
        return gw

    yield make
    for gw in made:
        gw.close()


def is_damping(msg: LowCmd_) -> bool:
    """kp 0 on every body motor and kd > 0."""
    body = [msg.motor_cmd[i] for i in um.MOTOR_INDEX]
    return all(m.kp == 0.0 for m in body) and all(m.kd > 0.0 for m in body)
