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
from services.robot_gateway.zenoh_io import open_session, zenoh_config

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
