"""Fixtures of the robot gateway tests: an exported rsl-rl policy, Zenoh peers on free ports."""

from __future__ import annotations

import itertools
import os
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from protos.embodiment import g1
from protos.policy import PolicyFormat, default_metadata
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor
from services.common.zenoh_auth import Credentials, ensure_credentials
from services.robot_gateway.zenoh_io import link_config, open_session, zenoh_config

_ids = itertools.count()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="session")
def exported_policy(tmp_path_factory: pytest.TempPathFactory) -> dict[PolicyFormat, Path]:
    """A freshly initialised rsl-rl actor exported as TorchScript and ONNX (metadata path by format)."""
    meta = default_metadata(g1())
    out = tmp_path_factory.mktemp("policy")
    return export_rsl_rl_actor(build_rsl_rl_actor(meta, seed=1), meta, out)


@pytest.fixture
def robot_id() -> str:
    """A robot id unique to the test (parallel tests never share keys)."""
    return f"t{os.getpid()}-{next(_ids)}"


@pytest.fixture
def credentials(tmp_path: Path) -> Credentials:
    """A fresh credentials directory (gateway, robot, operator) for the test."""
    return ensure_credentials(tmp_path / "zenoh")


@pytest.fixture
def linked(credentials: Credentials) -> Iterator[Callable[..., zenoh.Session]]:
    """Open authenticated loopback sessions of the robot link: ``linked("robot", listen=True)``.

    Each session presents its identity (``link_config``) and enforces that identity's ACL; one
    that listens gets a free port, every later one connects to all earlier listeners.
    ``insecure=True`` opens one without credentials, ``password=`` presents a wrong one.
    """
    sessions: list[zenoh.Session] = []
    listeners: list[str] = []

    def make(
        identity: str, listen: bool = False, insecure: bool = False, password: str | None = None
    ) -> zenoh.Session:
        endpoint = f"tcp/127.0.0.1:{free_port()}" if listen else None
        config = link_config(
            identity,  # type: ignore[arg-type]
            None if insecure else credentials,
            listen=[endpoint] if endpoint else [],
            connect=list(listeners),
            user=identity if password else None,
            password=password,
        )
        session = open_session(config)
        sessions.append(session)
        if endpoint:
            listeners.append(endpoint)
        return session

    yield make
    for session in reversed(sessions):
        session.close()


@pytest.fixture
def peers() -> Iterator[Callable[..., zenoh.Session]]:
    """Open loopback peer sessions; ``peers(listen=True)`` listens, others connect to the listeners."""
    sessions: list[zenoh.Session] = []
    listeners: list[str] = []

    def make(listen: bool = False, **kwargs: object) -> zenoh.Session:
        endpoint = f"tcp/127.0.0.1:{free_port()}" if listen else None
        config = zenoh_config(
            listen=[endpoint] if endpoint else [],
            connect=list(listeners),
            **kwargs,  # type: ignore[arg-type]
        )
        session = open_session(config)
        sessions.append(session)
        if endpoint:
            listeners.append(endpoint)
        return session

    yield make
    for session in reversed(sessions):
        session.close()
