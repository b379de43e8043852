"""Fault injection on the robot link: real sim robot and gateway processes, real Zenoh on loopback.

One stack for the module, as ``dreamctl up`` runs it (authenticated, ACLs on): the gateway
listens, the sim robot (harness) connects to it as ``robot`` and also listens (so that an
intruder can try it directly); the test's observer listens as ``operator`` and both processes
connect to it, so it sees every state and command on the wire. The tests run in file order on
that stack (the last one kills the sim robot). Each prints its measured figure
(``pytest -s``); docs/reliability.md quotes them.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from protos.embodiment import JOINT_NAMES, NUM_JOINTS, g1
from protos.policy import default_metadata
from protos.robot import (
    CMD_FLAG_DAMPING,
    STATE_FLAG_DAMPING,
    CommandMsg,
    RobotKeys,
    StateMsg,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor
from services.common.zenoh_auth import Credentials, ensure_credentials, zenoh_credentials_dir
from services.robot_gateway.safety import damping_command
from services.robot_gateway.zenoh_io import (
    COMMAND_QOS,
    STATE_QOS,
    link_config,
    open_session,
    publish_estop,
    publish_reset,
    subscribe_bytes,
    zenoh_config,
)
from tests.robot_gateway.conftest import free_port

TOKEN = "robot-faults-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PERIOD_S = 0.02
"""The gateway's control period (50 Hz)."""
ELBOW = JOINT_NAMES.index("left_elbow_joint")
"""The joint the forged commands target (the issue's: ``left_elbow`` +0.74 rad)."""
FORGED_STEP = 0.74
"""How far the forged PD command asks the elbow to move, rad (issue 13)."""
CLI = [sys.executable, "-m", "services.cli"]


def _wait(predicate: Callable[[], object], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@dataclass
class Wire:
    """Everything the observer saw: (monotonic time, message)."""

    states: list[tuple[float, StateMsg]] = field(default_factory=list)
    commands: list[tuple[float, CommandMsg]] = field(default_factory=list)

    def elbow_since(self, t0: float) -> np.ndarray:
        return np.array([s.q[ELBOW] for t, s in list(self.states) if t >= t0])


@dataclass
class Stack:
    keys: RobotKeys
    credentials: Credentials
    home: Path
    gw_ep: str
    sim_ep: str
    observer: zenoh.Session
    wire: Wire
    http: httpx.Client
    sim: subprocess.Popen[bytes]
    sessions: list[zenoh.Session] = field(default_factory=list)

    def peer(self, identity: str | None, *endpoints: str) -> zenoh.Session:
        """A session connecting to ``endpoints``: as ``identity``, or with no credentials (None)."""
        if identity is None:
            config = zenoh_config(connect=list(endpoints))
        else:
            config = link_config(identity, self.credentials, connect=list(endpoints))  # type: ignore[arg-type]
        session = open_session(config)
        self.sessions.append(session)
        return session

    def status(self) -> dict[str, object]:
        response = self.http.get("/v1/status")
        assert response.status_code == 200
        return dict(response.json())

    def start(self) -> None:
        def started() -> bool:
            response = self.http.post("/v1/control/start", headers=AUTH)
            assert response.status_code in (200, 409), response.text
            return response.status_code == 200

        _wait(started, 20.0, "start accepted")
        _wait(lambda: self.status()["mode"] == "running", 10.0, "running")

    def elbow(self) -> float:
        return float(self.wire.states[-1][1].q[ELBOW])

    def drift(self, seconds: float) -> float:
        """Max |Δq| of the elbow over the last ``seconds`` (the damped arm's own sag)."""
        window = self.wire.elbow_since(time.monotonic() - seconds)
        return float(np.abs(window - window[0]).max())


def _forged_commands(q_now: float, seconds: float, *publishers: zenoh.Publisher) -> None:
    """The issue's attack: a damping command (the old un-latch), then PD commands at 100 Hz."""
    target = q_now + FORGED_STEP if q_now < 0.5 else q_now - FORGED_STEP
    q = np.zeros(NUM_JOINTS)
    q[ELBOW] = target
    kp, kd = np.zeros(NUM_JOINTS), np.full(NUM_JOINTS, 8.0)
    kp[ELBOW], kd[ELBOW] = 60.0, 2.0
    for pub in publishers:
        pub.put(encode_command(damping_command(g1().default_pos, 8.0)))
    end, seq = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        seq += 1
        payload = encode_command(CommandMsg(seq=seq, q=q, kp=kp, kd=kd))
        for pub in publishers:
            pub.put(payload)
        time.sleep(0.01)


@pytest.fixture(scope="module")
def robot_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The gateway (with a fresh policy loaded) and the sim robot as processes, authenticated."""
    tmp = tmp_path_factory.mktemp("robot-faults")
    home = tmp / "home"
    credentials = ensure_credentials(zenoh_credentials_dir(home))
    meta = default_metadata(g1())
    policy = export_rsl_rl_actor(
        build_rsl_rl_actor(meta, seed=1), meta, tmp / "policy", formats=("torchscript",)
    )
    keys = RobotKeys(f"faults-{os.getpid()}")
    obs_ep, gw_ep, sim_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    http_port = free_port()
    observer = open_session(link_config("operator", credentials, listen=[obs_ep]))
    wire = Wire()
    subs = [
        subscribe_bytes(
            observer, keys.state, lambda p: wire.states.append((time.monotonic(), decode_state(p)))
        ),
        subscribe_bytes(
            observer, keys.cmd, lambda p: wire.commands.append((time.monotonic(), decode_command(p)))
        ),
    ]
    env = os.environ | {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_API_TOKEN": TOKEN,
        "DREAMCTL_GATEWAY_RAMP_IN_S": "0.5",
        "DREAMCTL_GATEWAY_RAMP_OUT_S": "0.3",
    }
    logs = {name: (tmp / f"{name}.log").open("wb") for name in ("gateway", "sim")}
    gw_argv = ["gateway", "run", "--robot-id", keys.robot_id, "--listen", gw_ep, "--connect", obs_ep]
    gw_argv += ["--host", "127.0.0.1", "--port", str(http_port), "--policy", str(policy["torchscript"])]
    gateway = subprocess.Popen([*CLI, *gw_argv], env=env, stdout=logs["gateway"], stderr=subprocess.STDOUT)
    sim_argv = ["sim-robot", "--robot-id", keys.robot_id, "--listen", sim_ep, "--harness"]
    sim_argv += ["--connect", gw_ep, "--connect", obs_ep]
    sim = subprocess.Popen([*CLI, *sim_argv], env=env, stdout=logs["sim"], stderr=subprocess.STDOUT)
    http = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10.0)

    def healthy() -> bool:
        try:
            return (
                http.get("/healthz").status_code == 200
                and int(http.get("/v1/status").json()["states_received"]) > 10
            )
        except httpx.TransportError:
            return False

    stack = Stack(keys, credentials, home, gw_ep, sim_ep, observer, wire, http, sim)
    try:
        _wait(healthy, 90.0, "gateway healthy with sim robot state")
        _wait(lambda: len(wire.states) > 10, 30.0, "sim robot state at the observer")
        yield stack
    finally:
        for sub in subs:
            sub.undeclare()
        for session in stack.sessions:
            session.close()
        for proc in (gateway, sim):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        http.close()
        observer.close()
        for f in logs.values():
            f.close()


def test_unauthenticated_commands_move_no_joint(robot_stack: Stack) -> None:
    """(a) An intruder without credentials (and an operator login) drive the elbow: it does not move."""
    s = robot_stack
    assert s.status()["mode"] == "idle"  # the gateway itself sends nothing
    intruder = s.peer(None, s.sim_ep, s.gw_ep)
    operator = s.peer("operator", s.sim_ep)  # authenticated, but not the gateway: the robot ACL drops it
    _wait(lambda: len(operator.info.peers_zid()) == 1, 10.0, "operator connected to the robot")
    time.sleep(0.5)
    assert list(intruder.info.peers_zid()) == []  # no session: the handshake was refused
    time.sleep(0.8)
    baseline, q0 = s.drift(0.8), s.elbow()  # the damped arm's own sag over a window as long
    pubs = [
        intruder.declare_publisher(s.keys.cmd, **COMMAND_QOS),
        operator.declare_publisher(s.keys.cmd, **COMMAND_QOS),
    ]
    t0 = time.monotonic()
    _forged_commands(q0, 0.6, *pubs)
    time.sleep(0.2)
    moved = float(np.abs(s.wire.elbow_since(t0) - q0).max())
    accepted = sum(not st.flags & STATE_FLAG_DAMPING for t, st in list(s.wire.states) if t >= t0)
    time.sleep(0.3)
    # the control: the same commands from the gateway identity do move it
    gateway = s.peer("gateway", s.sim_ep)
    _wait(lambda: len(gateway.info.peers_zid()) == 1, 10.0, "gateway identity connected")
    gw_pub = gateway.declare_publisher(s.keys.cmd, **COMMAND_QOS)
    time.sleep(0.3)
    t1 = time.monotonic()
    _forged_commands(q0, 0.6, gw_pub)
    control = float(np.abs(s.wire.elbow_since(t1) - q0).max())
    print(
        f"\n[fault a] unauthenticated + operator commands: left_elbow max |Δq| {moved:.4f} rad (own damped "
        f"sag over as long before: {baseline:.4f}; states with a command taken: {accepted}); "
        f"the same commands as gateway: {control:.3f} rad"
    )
    assert accepted == 0  # every state of the window in the robot's own damping: no command taken
    assert moved <= baseline + 0.01 and moved < 0.05
    assert control > 0.3


def test_forged_state_with_a_seq_jump_does_not_damp(robot_stack: Stack) -> None:
    """(b) seq + 1000 from an intruder and an operator never arrive; from a robot login it is dropped."""
    s = robot_stack
    s.start()
    before = s.status()
    forged = encode_state(StateMsg(seq=int(before["last_state_seq"]) + 1000, q=np.zeros(NUM_JOINTS)))  # type: ignore[call-overload]
    sessions = {who: s.peer(who, s.gw_ep) for who in (None, "operator", "robot")}
    _wait(lambda: len(sessions["robot"].info.peers_zid()) == 1, 10.0, "robot login connected")
    _wait(lambda: len(sessions["operator"].info.peers_zid()) == 1, 10.0, "operator connected")
    time.sleep(0.3)
    for who in (None, "operator"):
        sessions[who].declare_publisher(s.keys.state, **STATE_QOS).put(forged)
    time.sleep(0.3)
    status = s.status()
    assert status["state_outliers"] == 0 and status["mode"] == "running"  # neither arrived
    sessions["robot"].declare_publisher(s.keys.state, **STATE_QOS).put(forged)  # a stolen robot login
    _wait(lambda: s.status()["state_outliers"] == 1, 5.0, "the lone outlier counted")
    time.sleep(0.3)
    status = s.status()
    print(
        f"\n[fault b] forged seq+1000: mode {status['mode']}, outliers dropped {status['state_outliers']}, "
        f"seq_gap events {dict(status['safety_counts']).get('seq_gap', 0)}"
    )  # type: ignore[call-overload]
    assert status["mode"] == "running", status["safety_events"]
    assert "seq_gap" not in status["safety_counts"]  # type: ignore[operator]


def test_malformed_payloads_are_counted_and_the_loop_lives(robot_stack: Stack) -> None:
    """(c) 90 malformed states and resets from authenticated peers: all counted, still running."""
    s = robot_stack
    robot = s.peer("robot", s.gw_ep)
    operator = s.peer("operator", s.gw_ep)
    _wait(lambda: len(robot.info.peers_zid()) == 1 and len(operator.info.peers_zid()) == 1, 10.0, "peers")
    time.sleep(0.3)
    ticks = int(s.status()["ticks"])  # type: ignore[call-overload]
    good = encode_state(StateMsg(seq=1))
    bad_states = [good[:100], good + b"x", b"NOPE" + good[4:], good[:-1] + bytes([good[-1] ^ 1])] * 15
    state_pub = robot.declare_publisher(s.keys.state, **STATE_QOS)
    reset_pub = operator.declare_publisher(s.keys.reset, **STATE_QOS)
    for payload in bad_states:
        state_pub.put(payload)
    for i in range(30):
        reset_pub.put(b"garbage" * (i + 1))
    _wait(lambda: sum(dict(s.status()["decode_errors"]).values()) >= 90, 10.0, "90 rejections")  # type: ignore[call-overload]
    time.sleep(0.3)
    status = s.status()
    errors = dict(status["decode_errors"])  # type: ignore[call-overload]
    print(f"\n[fault c] malformed: {errors}, ticks +{int(status['ticks']) - ticks}, mode {status['mode']}")  # type: ignore[call-overload]
    assert errors == {"state.size": 30, "state.magic": 15, "state.crc": 15, "reset.size": 30}
    assert status["mode"] == "running"
    _wait(lambda: int(s.status()["ticks"]) > ticks + 25, 10.0, "the loop ticking on")  # type: ignore[call-overload]
    assert status["state_outliers"] == 1  # only test b's: rejected payloads never reach the seq check


def test_estop_then_forged_reset_stays_latched(robot_stack: Stack) -> None:
    """(d) After an e-stop, no forged reset or command unlatches; the operator's reset does."""
    s = robot_stack
    publish_estop(s.observer, s.keys, "operator")
    _wait(lambda: s.status()["mode"] == "damping", 5.0, "damping after the e-stop")
    assert s.status()["estop_latched"]
    intruder = s.peer(None, s.sim_ep, s.gw_ep)
    robot = s.peer("robot", s.sim_ep, s.gw_ep)  # a robot login may not reset either side
    gateway_login = s.peer("gateway", s.gw_ep)  # nor the gateway identity, at the gateway
    _wait(
        lambda: len(robot.info.peers_zid()) == 2 and len(gateway_login.info.peers_zid()) == 1, 10.0, "peers"
    )
    time.sleep(0.3)
    for session in (intruder, robot, gateway_login):
        publish_reset(session, s.keys, "forged")
    # the un-latch: damping then PD commands, from the real gateway identity, to the robot
    gateway = s.peer("gateway", s.sim_ep)
    _wait(lambda: len(gateway.info.peers_zid()) == 1, 10.0, "gateway identity connected")
    time.sleep(0.8)
    baseline, q0 = s.drift(0.8), s.elbow()
    t0 = time.monotonic()
    _forged_commands(q0, 0.6, gateway.declare_publisher(s.keys.cmd, **COMMAND_QOS))
    moved = float(np.abs(s.wire.elbow_since(t0) - q0).max())
    status = s.status()
    assert status["estop_latched"] and status["mode"] == "damping"
    assert s.http.post("/v1/control/start", headers=AUTH).status_code == 409
    assert all(st.flags & STATE_FLAG_DAMPING for t, st in list(s.wire.states) if t >= t0)
    # the operator's reset, from the CLI, through the gateway to the robot
    out = subprocess.run(
        [*CLI, "gateway", "reset", "--robot-id", s.keys.robot_id, "--connect", s.gw_ep],
        env=os.environ | {"DREAMCTL_HOME": str(s.home)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    _wait(lambda: not s.status()["estop_latched"], 5.0, "latch cleared")
    s.start()
    t1 = time.monotonic()
    _wait(
        lambda: any(not st.flags & STATE_FLAG_DAMPING for t, st in list(s.wire.states) if t > t1),
        5.0,
        "the robot follows the gateway again",
    )
    print(
        f"\n[fault d] latched: 3 forged resets ignored; forged commands moved left_elbow {moved:.4f} rad "
        f"(own damped sag before: {baseline:.4f}); operator reset (CLI) -> running"
    )
    assert moved <= baseline + 0.01 and moved < 0.05


def test_sim_robot_sigkill_damps_within_n_periods(robot_stack: Stack) -> None:
    """(e) SIGKILL of the sim robot while running: damping commands on the wire within N periods."""
    s = robot_stack
    assert s.status()["mode"] == "running"
    s.sim.send_signal(signal.SIGKILL)
    s.sim.wait(timeout=10)
    _wait(lambda: s.status()["mode"] == "damping", 5.0, "damping after the sim robot died")
    last_state = s.wire.states[-1][0]
    first_damping = next(t for t, c in list(s.wire.commands) if t > last_state and c.flags & CMD_FLAG_DAMPING)
    event = s.status()["safety_events"][-1]  # type: ignore[index]
    assert event["kind"] == "stale_state"
    age_ms = float(re.search(r"state is ([\d.]+) ms old", event["detail"]).group(1))  # type: ignore[union-attr]
    periods = (first_damping - last_state) / PERIOD_S
    print(
        f"\n[fault e] sim robot SIGKILL: first damping command {1e3 * (first_damping - last_state):.1f} ms "
        f"= {periods:.2f} periods after the last state (watchdog saw {age_ms:.1f} ms)"
    )
    assert periods <= 10.0  # threshold 3 periods; the bound leaves room for a loaded 2-core CI box
