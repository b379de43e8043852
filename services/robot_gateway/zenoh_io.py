"""Zenoh sessions, QoS and access control for the robot protocol (``protos.robot``).

Both ends use peer mode on explicit endpoints with multicast scouting off by default, so
nothing is discovered by accident; in compose both connect to the Zenoh router instead.

QoS (DESIGN.md "Zenoh"): commands are published with priority ``REAL_TIME``, ``express`` (no
batching) and congestion control ``DROP`` (a stale command is worthless; the next follows within
a period, and the robot ignores commands older than its timeout). State uses ``REAL_TIME`` and
``express`` too but ``BLOCK``: the gateway damps on any gap in the state ``seq``, and ``DROP``
loses about one sample in 5000 on a loaded 2-core machine even on loopback (measured), which
would trip it for nothing; 450 bytes at 500 Hz never congests a real link. E-stop is
``RELIABLE`` with ``BLOCK`` so it is never dropped; so are the task command (gateway → robot
side, once per start) and the Zenoh start request (operator → gateway).

Access control: :func:`robot_acl` is the ACL the robot side (or the router) enforces: only an
authenticated ``gateway`` user may put on ``cmd``, ``task`` and ``start`` (whatever moves the
robot or its scene); docs/gateway.md shows it as JSON5.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from protos.robot import EStopMsg, RobotKeys, encode_estop

__all__ = [
    "COMMAND_QOS",
    "ESTOP_QOS",
    "STATE_QOS",
    "TASK_QOS",
    "RobotACL",
    "open_session",
    "publish_estop",
    "robot_acl",
    "subscribe_bytes",
    "zenoh_config",
]

logger = logging.getLogger(__name__)

COMMAND_QOS: dict[str, Any] = {
    "priority": zenoh.Priority.REAL_TIME,
    "congestion_control": zenoh.CongestionControl.DROP,
    "express": True,
}
"""Publisher options for commands (and the benchmark's ping-pong)."""
STATE_QOS: dict[str, Any] = {
    "priority": zenoh.Priority.REAL_TIME,
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "express": True,
}
"""Publisher options for robot state."""
ESTOP_QOS: dict[str, Any] = {
    "priority": zenoh.Priority.REAL_TIME,
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "express": True,
    "reliability": zenoh.Reliability.RELIABLE,
}
"""Publisher options for e-stop: never dropped."""
TASK_QOS: dict[str, Any] = {
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "reliability": zenoh.Reliability.RELIABLE,
}
"""Publisher options for task commands and Zenoh start requests: rare, never dropped."""

RobotACL = dict[str, Any]
"""A Zenoh ``access_control`` config section."""

_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def robot_acl(gateway_users: Sequence[str] = ("gateway",), robot_ids: str = "*") -> RobotACL:
    """The access-control section that lets only ``gateway_users`` publish commands.

    Default deny; everyone may exchange state, status and e-stop and declare subscribers
    (including on ``cmd``, ``task`` and ``start``, so their subscribers are visible), but a
    ``put`` or ``delete`` on ``dreamctl/robot/{robot_ids}/cmd`` (joint commands), ``.../task``
    (the scene's task command) or ``.../start`` (a start request) arriving over the network is
    allowed only from a transport authenticated as one of ``gateway_users``. Enforced by the instance that
    holds this config (the robot, or the router every client goes through).

    Args:
        gateway_users: User names (Zenoh user/password auth) allowed to command.
        robot_ids: Robot-id chunk of the key expressions, ``*`` for every robot.
    """
    prefix = f"dreamctl/robot/{robot_ids}"
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "robot-telemetry",
                "permission": "allow",
                "messages": _ALL_MESSAGES,
                "key_exprs": [f"{prefix}/state", f"{prefix}/status", f"{prefix}/estop"],
            },
            {
                "id": "cmd-subscribe",
                "permission": "allow",
                "messages": ["declare_subscriber"],
                "key_exprs": [f"{prefix}/cmd", f"{prefix}/task", f"{prefix}/start"],
            },
            {
                "id": "cmd-publish",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [f"{prefix}/cmd", f"{prefix}/task", f"{prefix}/start"],
            },
        ],
        "subjects": [{"id": "anyone"}, {"id": "gateways", "usernames": list(gateway_users)}],
        "policies": [
            {"id": "telemetry", "rules": ["robot-telemetry", "cmd-subscribe"], "subjects": ["anyone"]},
            {"id": "commanders", "rules": ["cmd-publish"], "subjects": ["gateways"]},
        ],
    }


def zenoh_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    base_file: Path | None = None,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: Path | None = None,
    acl: RobotACL | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """Build a peer-mode Zenoh config.

    Args:
        listen: Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: Endpoints to connect to.
        base_file: JSON5 config to start from (TLS, router mode, ...); the arguments override it.
        user: User name presented to peers (user/password authentication).
        password: Its password.
        dictionary_file: ``user:password`` lines accepted from connecting peers.
        acl: ``access_control`` section to enforce (see :func:`robot_acl`).
        multicast: Enable multicast scouting (off: only the given endpoints).
    """
    config = zenoh.Config.from_file(str(base_file)) if base_file else zenoh.Config()
    if base_file is None:
        config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    config.insert_json5("scouting/gossip/enabled", json.dumps(multicast))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    auth: dict[str, str] = {}
    if user is not None and password is not None:
        auth.update(user=user, password=password)
    if dictionary_file is not None:
        auth["dictionary_file"] = str(dictionary_file)
    if auth:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if acl is not None:
        config.insert_json5("access_control", json.dumps(acl))
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session (raises ``zenoh.ZError`` on a bad config)."""
    session = zenoh.open(config)
    logger.info("zenoh session %s open", session.zid())
    return session


def publish_estop(session: zenoh.Session, keys: RobotKeys, source: str, seq: int = 1) -> None:
    """Send one e-stop request on ``keys.estop`` (reliable, blocking, real-time priority)."""
    publisher = session.declare_publisher(keys.estop, **ESTOP_QOS)
    try:
        publisher.put(encode_estop(EStopMsg(seq=seq, source=source)))
    finally:
        publisher.undeclare()


def subscribe_bytes(
    session: zenoh.Session, key: str, handler: Callable[[bytes], None]
) -> zenoh.Subscriber[None]:
    """Subscribe ``handler(payload_bytes)``; exceptions in it are logged, never propagated."""

    def callback(sample: zenoh.Sample) -> None:
        try:
            handler(sample.payload.to_bytes())
        except Exception:  # a bad sample must never kill Zenoh's callback thread
            logger.exception("handler for %s failed", key)

    return session.declare_subscriber(key, callback)
