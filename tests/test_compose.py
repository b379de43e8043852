"""compose.yaml and deploy/: structure, every command exists in the CLI, every env var is read."""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic_settings import BaseSettings

from services.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())
SERVICES: dict[str, dict[str, Any]] = COMPOSE["services"]
DREAMCTL = {n: s for n, s in SERVICES.items() if "build" in s}
"""Services built from this repository's Dockerfiles: each runs a ``dreamctl`` command."""
SERVICE_KEYS = {
    "build", "image", "command", "env_file", "environment", "volumes", "ports", "depends_on",
    "healthcheck", "deploy", "restart", "profiles",
}  # fmt: skip


def _settings_env_names() -> set[str]:
    """Every environment variable some settings class of the code base reads."""
    for path in ROOT.glob("services/**/*.py"):
        if path.stem in ("settings", "config", "service_config"):
            importlib.import_module(".".join(path.relative_to(ROOT).with_suffix("").parts))
    names: set[str] = set()
    todo = list(BaseSettings.__subclasses__())
    while todo:
        cls = todo.pop()
        todo.extend(cls.__subclasses__())
        if not cls.__module__.startswith("services."):
            continue
        prefix = str(cls.model_config.get("env_prefix", ""))
        for name, info in cls.model_fields.items():
            alias = info.validation_alias
            choices = getattr(alias, "choices", None)
            if choices:
                names.update(str(c) for c in choices)
            else:
                names.add((prefix + name).upper())
    return names


def test_top_level_and_service_keys_are_the_compose_spec_subset_we_use() -> None:
    extensions = {k for k in COMPOSE if k.startswith("x-")}
    assert set(COMPOSE) <= {"name", "services", "volumes", "networks"} | extensions
    for name, svc in SERVICES.items():
        assert set(svc) <= SERVICE_KEYS, f"{name}: unexpected keys {set(svc) - SERVICE_KEYS}"
        assert ("image" in svc) != ("build" in svc), f"{name}: exactly one of image/build"
        for dep in svc.get("depends_on", []):
            assert dep in SERVICES, f"{name} depends on unknown service {dep}"
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if not src.startswith((".", "/")):
                assert src in COMPOSE.get("volumes", {}), f"{name}: undeclared volume {src}"
            elif src.startswith("./") and not src.endswith("users.txt"):  # users.txt is made from the example
                assert (ROOT / src).exists(), f"{name}: missing {src}"


def test_redis_persists_with_aof() -> None:
    cmd = SERVICES["redis"]["command"]
    assert "--appendonly" in cmd and cmd[cmd.index("--appendonly") + 1] == "yes"


@pytest.mark.parametrize("name", sorted(DREAMCTL))
def test_every_dreamctl_command_exists_and_parses(name: str) -> None:
    svc = DREAMCTL[name]
    assert (ROOT / svc["build"]["dockerfile"]).exists()
    args = build_parser().parse_args(svc["command"])  # SystemExit (a failure) if it does not parse
    assert callable(args.func)
    assert "deploy/.env" in svc["env_file"], f"{name} must read the token from the env file"


@pytest.mark.parametrize("name", sorted(n for n, s in DREAMCTL.items() if s.get("ports")))
def test_http_services_have_a_healthz_healthcheck_on_their_port(name: str) -> None:
    svc = DREAMCTL[name]
    port = svc["ports"][0].split(":")[-1]
    assert port in svc["command"], f"{name}: published port {port} is not the one it serves"
    test = " ".join(svc["healthcheck"]["test"])
    assert f"127.0.0.1:{port}/healthz" in test


def test_every_environment_variable_is_read_by_a_settings_class() -> None:
    known = _settings_env_names()
    env_lines = (ROOT / "deploy" / "env.example").read_text().splitlines()
    used = {m.group(1) for line in env_lines if (m := re.match(r"^([A-Z_][A-Z0-9_]*)=", line))}
    for svc in SERVICES.values():
        env = svc.get("environment", {})
        used.update(env if isinstance(env, dict) else (e.split("=")[0] for e in env))
    assert "DREAMCTL_API_TOKEN" in used
    assert used - known == set(), f"not read by any settings class: {sorted(used - known)}"


def test_the_router_acl_lets_each_identity_put_only_its_keys(tmp_path: Path) -> None:
    """deploy/zenoh-router.json5 on a real Zenoh router (eclipse-zenoh, router mode) on loopback."""
    import socket
    import time

    import zenoh

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    users = {"gateway": "gw-0123456789", "robot": "robot-0123456789", "operator": "op-0123456789"}
    (tmp_path / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    text = (ROOT / "deploy" / "zenoh-router.json5").read_text()
    text = text.replace("tcp/0.0.0.0:7447", endpoint).replace(
        "/etc/zenoh/users.txt", str(tmp_path / "users.txt")
    )
    (tmp_path / "router.json5").write_text(text)
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json5")))
    clients: dict[str, zenoh.Session] = {}
    got: set[tuple[str, str, str]] = set()  # (receiver, key, sender)
    keys = ("cmd", "task", "state", "estop", "reset", "start")
    try:
        for who in (*users, "intruder"):
            config = zenoh.Config()
            config.insert_json5("mode", '"client"')
            config.insert_json5("connect/endpoints", f'["{endpoint}"]')
            config.insert_json5("scouting/multicast/enabled", "false")
            if who not in users:  # no credentials: the router refuses the session
                with pytest.raises(zenoh.ZError, match="Unable to connect"):
                    zenoh.open(config)
                continue
            usrpwd = f'{{"user": "{who}", "password": "{users[who]}"}}'
            config.insert_json5("transport/auth/usrpwd", usrpwd)
            clients[who] = zenoh.open(config)
        for who in ("gateway", "robot"):
            for key in keys:
                clients[who].declare_subscriber(
                    f"dreamctl/robot/g1/{key}",
                    lambda s, w=who, k=key: got.add((w, k, s.payload.to_bytes().decode())),
                )
        time.sleep(1.0)
        for who, session in clients.items():
            for key in keys:
                session.put(f"dreamctl/robot/g1/{key}", who)
        time.sleep(1.0)
    finally:
        for session in clients.values():
            session.close()
        router.close()
    remote = {(r, k, s) for r, k, s in got if r != s}  # a client's own puts also reach it locally
    assert {(k, s) for r, k, s in remote if r == "robot"} == {
        ("cmd", "gateway"), ("task", "gateway"), ("estop", "gateway"), ("estop", "operator"),
        ("reset", "gateway"), ("reset", "operator"), ("start", "operator"),
    }  # fmt: skip
    assert {(k, s) for r, k, s in remote if r == "gateway"} == {
        ("state", "robot"), ("estop", "operator"), ("reset", "operator"), ("start", "operator"),
    }  # fmt: skip
