"""Zenoh authentication and the two ACLs of the robot link, on real loopback sessions.

What eclipse-zenoh 1.10.2 does (measured here): a listener with a user/password dictionary
opens no transport to a peer without credentials or with a wrong password (neither side lists
the other, and nothing either puts arrives); usrpwd authenticates the connecting peer to the
listener only, so the listener's ACL is the one that knows who is talking.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import pytest
import zenoh

from protos.robot import EStopMsg, RobotKeys, encode_estop
from services.robot_gateway.zenoh_io import (
    COMMAND_QOS,
    TASK_QOS,
    gateway_acl,
    publish_estop,
    publish_reset,
    robot_acl,
    subscribe_bytes,
    zenoh_config,
)


def _wait(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _collect(session: zenoh.Session, keys: RobotKeys, names: list[str]) -> dict[str, list[bytes]]:
    got: dict[str, list[bytes]] = {name: [] for name in names}
    for name in names:
        subscribe_bytes(session, getattr(keys, name), got[name].append)
    return got


def _put(session: zenoh.Session, key: str, payload: bytes) -> None:
    publisher = session.declare_publisher(key, **TASK_QOS)
    publisher.put(payload)
    publisher.undeclare()


@pytest.mark.parametrize("how", ["no credentials", "wrong password"])
def test_a_peer_without_valid_credentials_gets_no_session(
    linked: Callable[..., zenoh.Session], robot_id: str, how: str
) -> None:
    keys = RobotKeys(robot_id)
    robot = linked("robot", listen=True)
    got = _collect(robot, keys, ["cmd", "estop"])
    if how == "no credentials":
        intruder = linked("gateway", insecure=True)
    else:
        intruder = linked("gateway", password="guessed-wrong-0123")
    time.sleep(1.0)
    assert list(robot.info.peers_zid()) == [] and list(intruder.info.peers_zid()) == []
    intruder.declare_publisher(keys.cmd, **COMMAND_QOS).put(b"forged")
    publish_estop(intruder, keys, "intruder")
    time.sleep(0.3)
    assert got == {"cmd": [], "estop": []}
    operator = linked("operator")  # the control case: the right credentials connect
    assert _wait(lambda: list(operator.info.peers_zid()) == [robot.zid()])


def test_robot_acl_only_the_gateway_moves_the_robot(
    linked: Callable[..., zenoh.Session], robot_id: str
) -> None:
    keys = RobotKeys(robot_id)
    robot = linked("robot", listen=True)
    got = _collect(robot, keys, ["cmd", "task", "start", "estop", "reset"])
    peers = {who: linked(who) for who in ("gateway", "operator", "robot")}  # "robot": a stolen robot login
    assert _wait(lambda: len(robot.info.peers_zid()) == 3)
    time.sleep(0.3)  # subscriber declarations reach the publishers
    for who, session in peers.items():
        for name in ("cmd", "task", "start"):
            _put(session, getattr(keys, name), who.encode())
        publish_estop(session, keys, who)
        publish_reset(session, keys, who)
    assert _wait(lambda: len(got["reset"]) >= 2 and len(got["cmd"]) >= 1)
    time.sleep(0.3)
    assert got["cmd"] == got["task"] == got["start"] == [b"gateway"]
    assert len(got["estop"]) == 2 and len(got["reset"]) == 2  # gateway and operator, never "robot"


def test_gateway_acl_state_only_from_the_robot(linked: Callable[..., zenoh.Session], robot_id: str) -> None:
    keys = RobotKeys(robot_id)
    gateway = linked("gateway", listen=True)
    got = _collect(gateway, keys, ["state", "estop", "reset", "start"])
    peers = {who: linked(who) for who in ("robot", "operator", "gateway")}
    assert _wait(lambda: len(gateway.info.peers_zid()) == 3)
    time.sleep(0.3)
    for who, session in peers.items():
        _put(session, keys.state, who.encode())
        _put(session, keys.start, who.encode())
        _put(session, keys.estop, encode_estop(EStopMsg(source=who)))
        publish_reset(session, keys, who)
    assert _wait(lambda: len(got["estop"]) >= 2 and bool(got["reset"]) and bool(got["state"]))
    time.sleep(0.3)
    assert got["state"] == [b"robot"] and got["start"] == [b"operator"]
    assert len(got["estop"]) == 2 and len(got["reset"]) == 1  # estop: operator + gateway; reset: operator


def test_the_connecting_side_accepts_the_listener_it_chose(
    linked: Callable[..., zenoh.Session], robot_id: str
) -> None:
    """``dreamctl up``: the gateway listens, the robot connects; its ACL lets the gateway's cmd in."""
    keys = RobotKeys(robot_id)
    gateway = linked("gateway", listen=True)
    robot = linked("robot")
    got = _collect(robot, keys, ["cmd"])
    assert _wait(lambda: len(gateway.info.peers_zid()) == 1)
    time.sleep(0.3)
    gateway.declare_publisher(keys.cmd, **COMMAND_QOS).put(b"from-gateway")
    assert _wait(lambda: got["cmd"] == [b"from-gateway"])


def test_acls_deny_every_dictionary_user_the_table_does_not_list() -> None:
    acl = robot_acl(["gateway", "robot", "operator", "extra"])
    denied = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert denied["not-cmd"] == ["extra", "operator", "robot"]
    assert denied["not-reset"] == ["extra", "robot"]
    assert acl["default_permission"] == "allow"
    denied = {s["id"]: s["usernames"] for s in gateway_acl(["gateway", "robot", "operator"])["subjects"]}
    assert denied["not-state"] == ["gateway", "operator"] and denied["not-cmd"] == [
        "gateway",
        "operator",
        "robot",
    ]


def test_insecure_anyone_can_command(linked: Callable[..., zenoh.Session], robot_id: str) -> None:
    """The control case: without credentials and ACL (``--insecure``) every put is delivered."""
    keys = RobotKeys(robot_id)
    robot = linked("robot", listen=True, insecure=True)
    got = _collect(robot, keys, ["cmd"])
    stranger = linked("operator", insecure=True)
    assert _wait(lambda: len(robot.info.peers_zid()) == 1)
    pub = stranger.declare_publisher(keys.cmd, **COMMAND_QOS)
    time.sleep(0.3)
    pub.put(b"from-anyone")
    assert _wait(lambda: got["cmd"] == [b"from-anyone"])


def test_a_session_listens_only_where_asked() -> None:
    """Zenoh's own default for a peer is tcp/[::]:0 (every interface); ours is no listener at all."""
    assert json.loads(zenoh_config(connect=["tcp/127.0.0.1:7"]).get_json("listen/endpoints")) == []
    assert json.loads(zenoh.Config().get_json("listen/endpoints"))["peer"] == ["tcp/[::]:0"]
    assert json.loads(zenoh_config(listen=["tcp/127.0.0.1:7"]).get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:7"
    ]
