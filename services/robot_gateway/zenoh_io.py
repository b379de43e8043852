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

Authentication and access control (docs/operations.md "Zenoh security"): by default every
session presents a user/password of ``services.common.zenoh_auth`` and checks connecting peers
against its dictionary; a peer without valid credentials never gets a session (measured with
eclipse-zenoh 1.10.2: no transport opens, so nothing it puts arrives). Zenoh's usrpwd
authenticates the *connecting* peer to the *listening* one only, so an ACL subject by user name
is enforced by the listener on its ingress: :func:`robot_acl` on the robot side (``cmd``,
``task``, ``start`` only from ``gateway``; ``reset`` and ``estop`` from ``gateway`` and
``operator``), :func:`gateway_acl` on the gateway side (``state`` only from ``robot``;
``estop`` from ``operator`` and ``gateway``; ``reset`` and ``start`` from ``operator``). Both
are "allow by default, deny every other named user": a link this process opened itself (to the
endpoint it was told to connect to) carries no user name and is allowed, and every link a peer
opened to our listener carries the user it authenticated as. Peers do not forward other peers'
samples (peer-to-peer routing), so a put reaches a process only over a link it accepted (ACL'd)
or opened (trusted endpoint). :func:`link_config` assembles all of it; ``credentials=None`` is
``--insecure`` and is logged at WARNING.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from protos.robot import EStopMsg, ResetMsg, RobotKeys, encode_estop, encode_reset
from services.common.zenoh_auth import Credentials, Identity, dictionary_users

__all__ = [
    "COMMAND_QOS",
    "ESTOP_QOS",
    "GATEWAY_PUTTERS",
    "ROBOT_PUTTERS",
    "STATE_QOS",
    "TASK_QOS",
    "RobotACL",
    "gateway_acl",
    "link_config",
    "open_session",
    "publish_estop",
    "publish_reset",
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

ROBOT_PUTTERS: dict[str, tuple[str, ...]] = {
    "cmd": ("gateway",),
    "task": ("gateway",),
    "start": ("gateway",),
    "reset": ("gateway", "operator"),
    "estop": ("gateway", "operator"),
    "state": ("robot",),
    "status": ("gateway",),
}
"""Robot side: who may put on each ``dreamctl/robot/{id}/<key>`` (what moves the robot: gateway)."""
GATEWAY_PUTTERS: dict[str, tuple[str, ...]] = {
    "cmd": (),
    "task": (),
    "start": ("operator",),
    "reset": ("operator",),
    "estop": ("operator", "gateway"),
    "state": ("robot",),
    "status": (),
}
"""Gateway side: who may put on each key (the gateway's own puts are local, never ingress)."""


def _deny_acl(putters: dict[str, tuple[str, ...]], users: Sequence[str], robot_ids: str) -> RobotACL:
    rules, subjects, policies = [], [], []
    for key, allowed in putters.items():
        denied = sorted(set(users) - set(allowed))
        if not denied:
            continue
        rules.append(
            {
                "id": f"put-{key}",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [f"dreamctl/robot/{robot_ids}/{key}"],
            }
        )
        subjects.append({"id": f"not-{key}", "usernames": denied})
        policies.append({"id": f"deny-{key}", "rules": [f"put-{key}"], "subjects": [f"not-{key}"]})
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def robot_acl(users: Sequence[str] = ("gateway", "robot", "operator"), robot_ids: str = "*") -> RobotACL:
    """The robot side's ACL: only ``gateway`` moves the robot or its scene (:data:`ROBOT_PUTTERS`).

    Allow by default; a ``put``/``delete`` arriving (ingress) from any of ``users`` (the user
    names of the dictionary in use) that :data:`ROBOT_PUTTERS` does not list for that key is
    dropped. Subscriptions and queries stay open to every authenticated peer.

    Args:
        users: Every user name a connecting peer can authenticate as (the dictionary's).
        robot_ids: Robot-id chunk of the key expressions, ``*`` for every robot.
    """
    return _deny_acl(ROBOT_PUTTERS, users, robot_ids)


def gateway_acl(users: Sequence[str] = ("gateway", "robot", "operator"), robot_ids: str = "*") -> RobotACL:
    """The gateway side's ACL: state only from ``robot``, e-stop from operators (:data:`GATEWAY_PUTTERS`).

    Args:
        users: Every user name a connecting peer can authenticate as (the dictionary's).
        robot_ids: Robot-id chunk of the key expressions, ``*`` for every robot.
    """
    return _deny_acl(GATEWAY_PUTTERS, users, robot_ids)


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

    A peer listens only on ``listen``: without it Zenoh's default is ``tcp/[::]:0``, a random port
    on every interface (measured with 1.10.2), which the sim robot of ``dreamctl up`` opened to the
    whole network before issue 13.

    Args:
        listen: Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447`` (none: no listener).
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
    if listen or base_file is None:  # none asked for: none at all (Zenoh's default is tcp/[::]:0)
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


def link_config(
    identity: Identity,
    credentials: Credentials | None,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    base_file: Path | None = None,
    multicast: bool = False,
    user: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """The Zenoh config of one process of the robot link: authenticated and ACL'd unless insecure.

    Args:
        identity: Who this process is; ``robot`` enforces :func:`robot_acl`, ``gateway``
            :func:`gateway_acl`, ``operator`` none (it only puts e-stops and resets).
        credentials: The credentials directory (``services.common.zenoh_auth``); None runs
            without authentication or ACL (``--insecure``), logged at WARNING.
        listen: Endpoints to listen on.
        connect: Endpoints to connect to.
        base_file: JSON5 config to start from (TLS: docs/operations.md).
        multicast: Multicast scouting.
        user: Present this user instead of ``identity`` (compose: the router's dictionary).
        password: Its password (with ``user``).
    """
    if credentials is None:
        logger.warning(
            "ZENOH AUTHENTICATION AND ACL ARE OFF (--insecure): any peer that reaches %s can "
            "command the robot, forge its state and clear an e-stop",
            ", ".join([*listen, *connect]) or "this process",
        )
        return zenoh_config(listen=listen, connect=connect, base_file=base_file, multicast=multicast)
    users = dictionary_users(credentials.dictionary)
    acl = {"robot": robot_acl, "gateway": gateway_acl}.get(identity)
    return zenoh_config(
        listen=listen,
        connect=connect,
        base_file=base_file,
        user=user or identity,
        password=password if user else credentials.password(identity),
        dictionary_file=credentials.dictionary,
        acl=acl(users) if acl is not None else None,
        multicast=multicast,
    )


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


def publish_reset(session: zenoh.Session, keys: RobotKeys, source: str, seq: int = 1) -> None:
    """Send one reset on ``keys.reset`` to the other peers (reliable, blocking)."""
    publisher = session.declare_publisher(keys.reset, allowed_destination=zenoh.Locality.REMOTE, **ESTOP_QOS)
    try:
        publisher.put(encode_reset(ResetMsg(seq=seq, source=source)))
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
