"""The Unitree bridge: mapping, safety layer, hands; a policy through gateway → bridge → DDS sim robot."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from protos.embodiment import JOINT_NAMES, g1
from protos.errors import InvalidInput
from protos.policy import PolicyFormat
from protos.robot import CMD_FLAG_DAMPING, CommandMsg
from services.robot_gateway import unitree_map as um
from services.robot_gateway.zenoh_io import publish_estop, publish_reset

from .conftest import free_port
from .dds_fixtures import (  # noqa: F401
    PERIOD_S,
    TestGateway,
    bridge,
    dds_domain,
    dds_sim,
    is_damping,
    observer,
    test_gateway,
    wait_for,
)


def test_joint_order_is_unitree_motor_order() -> None:
    # read unitree_dds_wrapper.robots.g1.JointIndex from its source (importing it opens a DDS participant)
    spec = importlib.util.find_spec("unitree_dds_wrapper")
    assert spec is not None and spec.submodule_search_locations
    source = Path(next(iter(spec.submodule_search_locations))) / "robots" / "g1" / "__init__.py"
    tree = ast.parse(source.read_text())
    enum = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "JointIndex")
    index = {}
    for node in enum.body:
        if isinstance(node, ast.Assign):
            name = node.targets[0].id  # type: ignore[attr-defined]
            value = ast.literal_eval(node.value)
            index[re.sub(r"(?<!^)([A-Z])", r"_\1", name).lower() + "_joint"] = int(
                value[0] if isinstance(value, tuple) else value
            )
    assert [index[n] for n in JOINT_NAMES] == list(um.MOTOR_INDEX) == list(range(29))


def test_command_targets_lock_waist_and_limits() -> None:
    robot = g1()
    cmd = CommandMsg(q=robot.default_pos + 0.01, kp=robot.kp, kd=robot.kd)
    locked = um.command_targets(cmd, lock_waist=True)
    free = um.command_targets(cmd, lock_waist=False)
    for j in um.LOCKED_JOINTS:
        assert locked.q[j] == 0.0 and locked.kp[j] == um.LOCKED_KP and locked.kd[j] == um.LOCKED_KD
        assert free.q[j] == pytest.approx(cmd.q[j]) and free.kp[j] == pytest.approx(robot.kp[j])
    np.testing.assert_allclose(locked.body("q")[:12], cmd.q[:12])
    assert (locked.mode[:29] == 1).all() and (locked.mode[29:] == 0).all() and not locked.kp[29:].any()
    damping = um.command_targets(CommandMsg(flags=CMD_FLAG_DAMPING, kd=np.full(29, 8.0)), lock_waist=True)
    assert not damping.kp.any() and (damping.kd[:29] == 8.0).all()
    assert um.limit_violations(cmd, robot) == []
    knee = JOINT_NAMES.index("left_knee_joint")
    bad = CommandMsg(
        q=np.where(np.arange(29) == knee, robot.pos_upper[knee] + 0.1, cmd.q), kp=robot.kp.copy()
    )
    assert [v.split(":")[0] for v in um.limit_violations(bad, robot)] == ["left_knee_joint"]
    bad.kp[knee] = 0.0  # a target without stiffness moves nothing: allowed
    assert um.limit_violations(bad, robot) == []
    assert um.limit_violations(CommandMsg(tau=robot.effort_limit * 1.5), robot)


def test_bridge_refuses_another_model(dds_sim, bridge, observer) -> None:  # noqa: F811
    dds_sim(mode_machine=6)  # a lock-waist G1; the bridge is configured for the 29-DoF one
    b = bridge(start_timeout_s=20.0)
    with pytest.raises(InvalidInput) as exc:
        b.start()
    assert exc.value.field == "mode_machine" and "reports 6, configured 5" in exc.value.reason
    time.sleep(0.2)
    assert not b.ready and b.lowcmds_sent == 0 and b.states_forwarded == 0 and observer.samples == []


def test_a_model_change_while_running_damps_for_good(
    dds_sim,  # noqa: F811
    bridge,  # noqa: F811
    test_gateway,  # noqa: F811
    observer,  # noqa: F811
) -> None:
    robot = dds_sim()
    b = bridge()
    gw = test_gateway()
    b.start()
    wait_for(lambda: len(gw.states) > 5, 20.0, "states")
    gw.stream(0.3)
    assert not is_damping(observer.samples[-1][1])
    robot.config = dataclasses.replace(robot.config, mode_machine=6)  # the robot now reports another model
    wait_for(lambda: b.model_fault, 5.0, "the model fault")
    t0 = time.monotonic()
    gw.stream(0.4)  # position commands keep coming (and so would a damping acknowledgement)
    gw.send(gw.command(flags=CMD_FLAG_DAMPING, kp=np.zeros(29), kd=np.full(29, 8.0)))
    gw.stream(0.2)
    assert all(is_damping(m) for t, m in list(observer.samples) if t > t0)
    assert b.stats()["model_fault"] and b.mode_machine_errors > 0


def test_bridge_damps_within_three_periods_when_the_gateway_stops(
    dds_sim,  # noqa: F811
    bridge,  # noqa: F811
    test_gateway,  # noqa: F811
    observer,  # noqa: F811
) -> None:
    robot = dds_sim()
    b = bridge()
    gw = test_gateway()
    assert b.start() == 5
    wait_for(lambda: len(gw.states) > 20, 20.0, "states through the bridge")
    # before any command the bridge sends damping
    wait_for(lambda: observer.samples, 10.0, "LowCmd_ on the wire")
    assert all(is_damping(m) for _, m in observer.samples)
    gw.stream(1.0)
    wait_for(lambda: robot.commands_applied > 0 and not robot.sim.damping, 5.0, "commands applied")
    last_sent = gw.sent[-1][0]  # the gateway stops here
    wait_for(lambda: b.deadline_trips == 1, 2.0, "the bridge's deadline")
    time.sleep(0.3)
    after = [(t, m) for t, m in list(observer.samples) if t > last_sent]
    first_damping = next(t for t, m in after if is_damping(m))
    assert first_damping - last_sent <= 3 * PERIOD_S + 0.02, first_damping - last_sent
    # from then on only damping: never the last position target again
    assert all(is_damping(m) for t, m in after if t >= first_damping)
    assert robot.sim.damping and b.deadline_trips == 1 and b.limit_rejections == 0
    # the gateway comes back: commands flow again
    gw.stream(0.3)
    wait_for(lambda: not is_damping(observer.samples[-1][1]), 2.0, "commands after the pause")


def test_out_of_range_target_is_counted_and_never_reaches_the_motors(
    dds_sim,  # noqa: F811
    bridge,  # noqa: F811
    test_gateway,  # noqa: F811
    observer,  # noqa: F811
) -> None:
    robot = dds_sim()
    b = bridge()
    gw = test_gateway()
    b.start()
    wait_for(lambda: len(gw.states) > 5, 20.0, "states")
    gw.stream(0.4)
    wait_for(lambda: robot.commands_applied > 0, 5.0, "commands applied")
    knee = JOINT_NAMES.index("left_knee_joint")
    bad_q = g1().pos_upper[knee] + 0.3
    for _ in range(3):  # Zenoh may drop a command under load (congestion control DROP): send a few
        gw.send(gw.command(q=np.where(np.arange(29) == knee, bad_q, gw.q)))
        time.sleep(PERIOD_S)
    gw.stream(0.2)
    wait_for(lambda: b.limit_rejections >= 1, 2.0, "the rejection")
    time.sleep(0.1)
    assert "left_knee_joint" in (b.last_rejection or "")
    seen = [m.motor_cmd[knee].q for _, m in list(observer.samples)]
    assert seen and max(seen) < g1().pos_upper[knee]  # not even clipped to the limit
    assert b.commands_accepted + b.limit_rejections + b.commands_missed == len(gw.sent)
    assert b.limit_rejections == 3 - b.commands_missed and robot.crc_errors == 0


def test_estop_latches_damping_until_an_operator_reset(
    dds_sim,  # noqa: F811
    bridge,  # noqa: F811
    test_gateway,  # noqa: F811
    observer,  # noqa: F811
) -> None:
    dds_sim()
    b = bridge()
    gw = test_gateway()
    b.start()
    wait_for(lambda: len(gw.states) > 5, 20.0, "states")
    gw.stream(0.3)
    t0 = time.monotonic()
    publish_estop(gw.session, gw.keys, "test")
    wait_for(lambda: b.estops == 1, 2.0, "e-stop at the bridge")
    gw.stream(0.3)  # position commands after the e-stop: ignored
    assert all(is_damping(m) for t, m in list(observer.samples) if t > t0 + 0.05)
    gw.send(gw.command(flags=CMD_FLAG_DAMPING, kp=np.zeros(29), kd=np.full(29, 8.0)))  # no longer unlatches
    t1 = time.monotonic()
    gw.stream(0.3)
    assert all(is_damping(m) for t, m in list(observer.samples) if t > t1)
    publish_reset(gw.session, gw.keys, "operator")
    wait_for(lambda: b.resets == 1, 2.0, "reset at the bridge")
    gw.stream(0.3)
    wait_for(lambda: not is_damping(observer.samples[-1][1]), 2.0, "commands after the reset")


def test_dry_run_publishes_nothing(dds_sim, bridge, test_gateway, observer, caplog) -> None:  # noqa: F811
    robot = dds_sim()
    b = bridge(dry_run=True)
    gw = test_gateway()
    caplog.set_level("INFO", logger="services.robot_gateway.unitree_bridge")
    b.start()
    wait_for(lambda: len(gw.states) > 5, 20.0, "states")
    gw.stream(1.2)
    assert b.lowcmds_sent > 50 and b.commands_accepted > 0
    assert observer.samples == [] and robot.commands_received == 0
    assert any("dry run: would send LowCmd_ command" in r.message for r in caplog.records)


def test_inspire_hands_follow_the_hand_command(dds_sim, bridge, test_gateway) -> None:  # noqa: F811
    robot = dds_sim(hands=True)
    b = bridge(hands="inspire")
    gw = test_gateway()
    b.start()
    wait_for(lambda: len(gw.states) > 5, 20.0, "states")
    gw.hand_cmd = np.array([1.0, 0.0])  # close the left hand
    gw.stream(1.5)
    assert robot.hand_commands > 0 and b.hand_commands_sent > 0
    np.testing.assert_allclose(robot.sim.hand_state, [1.0, 0.0], atol=0.05)
    np.testing.assert_allclose(gw.states[-1][1].hand_state, [1.0, 0.0], atol=0.05)


TOKEN = "bridge-integration-token-0123456789"


def test_policy_through_gateway_bridge_and_dds_sim_robot(
    dds_domain: int,  # noqa: F811
    robot_id: str,
    tmp_path: Path,
    exported_policy: dict[PolicyFormat, Path],
) -> None:
    cli = [sys.executable, "-m", "services.cli"]
    bridge_ep, http_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    dds = ("--dds-domain", str(dds_domain), "--dds-interface", "lo")
    logs = {name: open(tmp_path / f"{name}.log", "wb") for name in ("sim", "bridge", "gateway")}  # noqa: SIM115
    sim_stats, bridge_stats = tmp_path / "sim.json", tmp_path / "bridge.json"
    home = tmp_path / "home"  # bridge and gateway share its Zenoh credentials
    procs = [
        subprocess.Popen(
            [
                *cli,
                "sim-robot",
                "--dds",
                *dds,
                "--harness",
                *("--physics-hz", "200", "--state-hz", "100"),
                "--stats-out",
                str(sim_stats),
            ],
            stdout=logs["sim"],
            stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            [
                *cli,
                "robot-bridge",
                "unitree",
                "--robot-id",
                robot_id,
                "--listen",
                bridge_ep,
                *dds,
                "--publish-hz",
                "200",
                "--stats-out",
                str(bridge_stats),
            ],
            env=os.environ
            | {"DREAMCTL_BRIDGE_START_TIMEOUT_S": "60", "DREAMCTL_HOME": str(tmp_path / "home")},
            stdout=logs["bridge"],
            stderr=subprocess.STDOUT,
        ),
    ]
    env = os.environ | {
        "DREAMCTL_API_TOKEN": TOKEN,
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_DATA_ROOTS": str(exported_policy["torchscript"].parent),
        "DREAMCTL_GATEWAY_ROBOT_ID": robot_id,
        "DREAMCTL_GATEWAY_ZENOH_CONNECT": bridge_ep,
        "DREAMCTL_GATEWAY_RAMP_IN_S": "0.5",
    }
    procs.append(
        subprocess.Popen(
            [*cli, "serve", "gateway", "--port", str(http_port)],
            env=env,
            stdout=logs["gateway"],
            stderr=subprocess.STDOUT,
        )
    )
    client = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10.0)
    auth = {"Authorization": f"Bearer {TOKEN}"}

    def status() -> dict[str, object]:
        return dict(client.get("/v1/status").json())

    def healthy() -> bool:
        try:
            return client.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    def started() -> bool:
        return client.post("/v1/control/start", headers=auth).status_code == 200

    try:
        wait_for(healthy, 60.0, "gateway /healthz")
        response = client.post(
            "/v1/policies", json={"path": str(exported_policy["torchscript"])}, headers=auth
        )
        assert response.status_code == 200, response.text
        wait_for(started, 30.0, "start accepted (state through the bridge)")
        wait_for(lambda: status()["mode"] == "running", 5.0, "running")
        time.sleep(3.0)
        st = status()
        assert st["mode"] == "running", st["safety_events"]
        assert int(st["commands_sent"]) > 50 and st["states_missed"] == 0, json.dumps(st)  # type: ignore[call-overload]
        assert client.post("/v1/control/estop", headers=auth).json()["mode"] == "damping"
        time.sleep(0.3)
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
        client.close()
        for f in logs.values():
            f.close()
    sim = json.loads(sim_stats.read_text())
    br = json.loads(bridge_stats.read_text())
    assert sim["crc_errors"] == 0 and sim["mode_machine_errors"] == 0
    assert sim["commands_applied"] > 3.0 * 100 * 0.5  # the bridge's 100 Hz stream reached the motors
    assert br["commands_accepted"] > 50 and br["limit_rejections"] == 0
    assert br["estops"] == 1 and br["states_forwarded"] > 0  # the gateway passed the HTTP e-stop on


@pytest.mark.parametrize(
    ("argv", "env", "field"),
    [
        (["--dds-domain", "999"], {}, "dds_domain"),
        ([], {"DREAMCTL_BRIDGE_HANDS": "paws"}, "hands"),
        (["--publish-hz", "0"], {}, "publish_hz"),
    ],
)
def test_bad_bridge_settings_exit_2_naming_the_field(
    argv: list[str], env: dict[str, str], field: str
) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "robot-bridge", "unitree", *argv],
        env=os.environ | env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"dreamctl: error: {field}:" in proc.stderr
