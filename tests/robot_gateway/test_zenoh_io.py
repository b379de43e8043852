"""Zenoh access control: only the authenticated gateway user may publish on ``cmd``."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from protos.robot import RobotKeys
from services.robot_gateway.zenoh_io import (
    COMMAND_QOS,
    TASK_QOS,
    publish_estop,
    robot_acl,
    subscribe_bytes,
)


def _wait(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_acl_rejects_an_unauthorised_command_publisher(
    peers: Callable[..., zenoh.Session], robot_id: str, tmp_path: Path
) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("gateway:gw-secret-0123\noperator:op-secret-0123\n")
    keys = RobotKeys(robot_id)
    robot = peers(listen=True, acl=robot_acl(), dictionary_file=dictionary, user="robot", password="x")
    commands: list[bytes] = []
    estops: list[bytes] = []
    tasks: list[bytes] = []
    subs = [
        subscribe_bytes(robot, keys.cmd, commands.append),
        subscribe_bytes(robot, keys.estop, estops.append),
        subscribe_bytes(robot, keys.task, tasks.append),
    ]
    gateway = peers(user="gateway", password="gw-secret-0123")
    operator = peers(user="operator", password="op-secret-0123")
    assert _wait(lambda: len(robot.info.peers_zid()) == 2)
    gw_pub = gateway.declare_publisher(keys.cmd, **COMMAND_QOS)
    op_pub = operator.declare_publisher(keys.cmd, **COMMAND_QOS)
    time.sleep(0.3)  # subscriber declarations reach the publishers
    for _ in range(10):
        gw_pub.put(b"from-gateway")
        op_pub.put(b"from-operator")
        time.sleep(0.01)
    publish_estop(operator, keys, "operator")  # e-stop stays open to every authenticated peer
    # moving the scene is the gateway's too
    operator.declare_publisher(keys.task, **TASK_QOS).put(b'{"target_pos": [9, 9, 9]}')
    gateway.declare_publisher(keys.task, **TASK_QOS).put(b'{"target_pos": [0.4, 0, 1]}')
    assert _wait(lambda: len(commands) >= 10 and len(estops) >= 1 and len(tasks) >= 1)
    time.sleep(0.2)
    assert set(commands) == {b"from-gateway"}  # the operator's puts were dropped by the ACL
    assert len(commands) == 10 and len(estops) == 1
    assert tasks == [b'{"target_pos": [0.4, 0, 1]}']
    for sub in subs:
        sub.undeclare()


def test_wrong_password_is_refused(peers: Callable[..., zenoh.Session], tmp_path: Path) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("gateway:gw-secret-0123\n")
    robot = peers(listen=True, acl=robot_acl(), dictionary_file=dictionary, user="robot", password="x")
    intruder = peers(user="gateway", password="guessed-wrong")
    time.sleep(1.0)
    assert list(robot.info.peers_zid()) == [] and list(intruder.info.peers_zid()) == []


def test_without_acl_anyone_can_command(peers: Callable[..., zenoh.Session], robot_id: str) -> None:
    """The control case: the rejection above is the ACL's doing, not the topology's."""
    keys = RobotKeys(robot_id)
    robot = peers(listen=True)
    commands: list[bytes] = []
    sub = subscribe_bytes(robot, keys.cmd, commands.append)
    operator = peers()
    assert _wait(lambda: len(robot.info.peers_zid()) == 1)
    pub = operator.declare_publisher(keys.cmd, **COMMAND_QOS)
    time.sleep(0.3)
    pub.put(b"from-operator")
    assert _wait(lambda: commands == [b"from-operator"])
    sub.undeclare()
