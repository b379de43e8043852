"""The control loop in-process over real Zenoh, fed by a scripted state stream."""

from __future__ import annotations

import itertools
import math
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protos.embodiment import g1
from protos.policy import PolicyFormat
from protos.robot import (
    CMD_FLAG_DAMPING,
    STATE_DTYPE,
    CommandMsg,
    RobotKeys,
    StateMsg,
    decode_command,
    encode_state,
)
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.gateway import Gateway, GatewayConflict
from services.robot_gateway.zenoh_io import STATE_QOS, publish_estop, subscribe_bytes


class StateStream:
    """Publishes real state messages at 200 Hz; the test pauses it, skips seqs, tilts the robot."""

    def __init__(self, session: zenoh.Session, keys: RobotKeys) -> None:
        self.pub = session.declare_publisher(keys.state, **STATE_QOS)
        self.seq, self.paused, self.skip, self.tilt = 0, False, 0, 0.0
        self.q = g1().default_pos + 0.05
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            if self.paused:
                continue
            self.seq += 1 + self.skip
            self.skip = 0
            quat = np.array([math.cos(self.tilt / 2), 0.0, math.sin(self.tilt / 2), 0.0])
            self.pub.put(encode_state(StateMsg(seq=self.seq, q=self.q, imu_quat=quat)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.pub.undeclare()


class Commands:
    """Every command the gateway publishes, decoded, with its receive time."""

    def __init__(self, session: zenoh.Session, keys: RobotKeys) -> None:
        self.items: list[tuple[float, CommandMsg]] = []
        self.sub = subscribe_bytes(
            session, keys.cmd, lambda p: self.items.append((time.monotonic(), decode_command(p)))
        )

    def since(self, t: float) -> list[CommandMsg]:
        return [c for ts, c in list(self.items) if ts >= t]


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not reached in time")
        time.sleep(0.01)


@pytest.fixture
def rig(
    peers: Callable[..., zenoh.Session],
    robot_id: str,
    tmp_path: Path,
    exported_policy: dict[PolicyFormat, Path],
) -> Iterator[tuple[Gateway, StateStream, Commands, zenoh.Session]]:
    keys = RobotKeys(robot_id)
    robot_side = peers(listen=True)
    settings = GatewaySettings(robot_id=robot_id, ramp_in_s=0.2, ramp_out_s=0.2, home=tmp_path)
    gateway = Gateway(settings, peers())
    stream, commands = StateStream(robot_side, keys), Commands(robot_side, keys)
    gateway.start_loop()
    gateway.load_policy(exported_policy["torchscript"])
    wait_for(lambda: fresh(gateway))
    yield gateway, stream, commands, robot_side
    stream.close()
    commands.sub.undeclare()
    gateway.close()


def fresh(gateway: Gateway) -> bool:
    age = gateway.watchdog.age_ns(time.monotonic_ns())
    return age is not None and age < gateway.watchdog.max_age_ns


def start_running(gateway: Gateway) -> None:
    wait_for(lambda: fresh(gateway))
    assert gateway.start() == "ramp_in"
    wait_for(lambda: gateway.mode == "running")


def test_ramp_in_run_stop_into_damping(rig: tuple[Gateway, StateStream, Commands, zenoh.Session]) -> None:
    gateway, stream, commands, _ = rig
    t0 = time.monotonic()
    start_running(gateway)
    time.sleep(0.3)
    run = [c for c in commands.since(t0) if not c.flags]
    default = np.asarray(gateway.policy_info and gateway.source.initial_pose)  # type: ignore[union-attr]
    np.testing.assert_allclose(run[0].q, np.clip(stream.q, gateway.soft_lower, gateway.soft_upper), atol=0.02)
    assert len(run) >= 20 and all(c.state_seq > 0 for c in run)
    assert all(
        (c.q >= gateway.soft_lower - 1e-9).all() and (c.q <= gateway.soft_upper + 1e-9).all() for c in run
    )
    steps = [np.abs(b.q - a.q) for a, b in itertools.pairwise(run)]
    assert max(float((s - gateway.max_step).max()) for s in steps) <= 1e-9  # per-step clamp holds
    np.testing.assert_allclose(gateway.source.kp, g1().kp)  # type: ignore[union-attr]
    assert default.shape == (29,)
    t_stop = time.monotonic()
    assert gateway.stop() == "ramp_out"
    wait_for(lambda: gateway.mode == "damping")
    assert time.monotonic() - t_stop >= 0.2  # ramp_out_s
    blended = [c for c in commands.since(t_stop) if not c.flags]
    assert len(blended) >= 5 and blended[-1].kp.max() < blended[0].kp.max()  # gains fade out
    t1 = time.monotonic()
    time.sleep(0.1)
    damping = commands.since(t1)
    assert damping and all(c.flags & CMD_FLAG_DAMPING for c in damping)
    np.testing.assert_array_equal(damping[-1].kp, 0.0)
    np.testing.assert_array_equal(damping[-1].kd, 8.0)
    start_running(gateway)  # a new start from damping
    status = gateway.status()
    assert status.loop_hz > 0 and status.commands_sent > 0 and status.policy is not None


def _bad_state(**fields: object) -> bytes:
    rec = np.frombuffer(encode_state(StateMsg(seq=10**9)), dtype=STATE_DTYPE).copy()
    for name, value in fields.items():
        rec[name] = value
    raw = bytearray(rec.tobytes())
    raw[-4:] = zlib.crc32(raw[:-4]).to_bytes(4, "little")
    return bytes(raw)


def test_malformed_payloads_are_counted_and_ignored(
    rig: tuple[Gateway, StateStream, Commands, zenoh.Session],
) -> None:
    gateway, _stream, _, robot_side = rig
    start_running(gateway)
    keys = gateway.keys
    ticks = gateway.status().ticks
    good = encode_state(StateMsg(seq=1))
    for payload in (good[:100], good + b"x", b"NOPE" + good[4:], _bad_state(q=np.full(29, np.nan))):
        robot_side.put(keys.state, payload)
    robot_side.put(keys.state, _bad_state(gyro=[np.inf, 0, 0]))
    wait_for(lambda: sum(gateway.status().decode_errors.values()) >= 5)
    time.sleep(0.2)
    status = gateway.status()
    assert status.decode_errors == {"state.size": 2, "state.magic": 1, "state.non_finite": 2}
    assert status.mode == "running" and status.ticks > ticks + 5  # the loop never stopped
    assert status.states_missed == 0  # rejected payloads never reach the sequence check


def test_seq_gap_and_stale_state_damp_and_block_start(
    rig: tuple[Gateway, StateStream, Commands, zenoh.Session],
) -> None:
    gateway, stream, _, _ = rig
    start_running(gateway)
    stream.skip = 3
    wait_for(lambda: gateway.mode == "damping")
    assert gateway.status().safety_events[-1].kind == "seq_gap"
    start_running(gateway)  # fresh state + a new start request
    stream.paused = True
    wait_for(lambda: gateway.mode == "damping")
    event = gateway.status().safety_events[-1]
    assert event.kind == "stale_state"
    with pytest.raises(GatewayConflict, match="no fresh robot state"):
        gateway.start()
    stream.paused = False
    start_running(gateway)


def test_a_lone_forged_state_is_dropped_not_a_stop(
    rig: tuple[Gateway, StateStream, Commands, zenoh.Session],
) -> None:
    gateway, stream, _, robot_side = rig
    start_running(gateway)
    forged = StateMsg(seq=stream.seq + 1000, q=np.zeros(29))  # seq + 1000, and a pose far from the real one
    robot_side.put(gateway.keys.state, encode_state(forged))
    wait_for(lambda: gateway.status().state_outliers == 1)
    time.sleep(0.1)
    status = gateway.status()
    assert status.mode == "running" and status.states_missed == 0, status.safety_events
    assert status.last_state_seq < forged.seq  # never used as the latest state


def test_tilt_damps_and_refuses_start(rig: tuple[Gateway, StateStream, Commands, zenoh.Session]) -> None:
    gateway, stream, _, _ = rig
    start_running(gateway)
    stream.tilt = math.radians(80)
    wait_for(lambda: gateway.mode == "damping")
    assert gateway.status().safety_events[-1].kind == "tilt"
    with pytest.raises(GatewayConflict, match="tilted"):
        gateway.start()


def test_estop_over_zenoh_and_conflicts(
    rig: tuple[Gateway, StateStream, Commands, zenoh.Session], exported_policy: dict[PolicyFormat, Path]
) -> None:
    gateway, _, commands, robot_side = rig
    start_running(gateway)
    with pytest.raises(GatewayConflict, match="already running"):
        gateway.start()
    with pytest.raises(GatewayConflict, match="stop first"):
        gateway.load_policy(exported_policy["onnx"])
    t0 = time.monotonic()
    publish_estop(robot_side, gateway.keys, "test")
    wait_for(lambda: gateway.mode == "damping")
    assert gateway.status().safety_events[-1].detail == "e-stop from zenoh:test"
    wait_for(lambda: any(c.flags & CMD_FLAG_DAMPING for c in commands.since(t0)))
    gateway.load_policy(exported_policy["onnx"])  # allowed while damping
    with pytest.raises(GatewayConflict, match="e-stop latched"):
        gateway.start()
    assert gateway.status().estop_latched
    gateway.reset("test")
    start_running(gateway)
    robot_side.put(gateway.keys.estop, b"garbage")  # malformed, still a stop (fail-safe), and counted
    wait_for(lambda: gateway.mode == "damping")
    assert gateway.status().decode_errors == {"estop.size": 1}


def test_start_without_policy(peers: Callable[..., zenoh.Session], robot_id: str, tmp_path: Path) -> None:
    gateway = Gateway(GatewaySettings(robot_id=robot_id, home=tmp_path), peers())
    try:
        with pytest.raises(GatewayConflict, match="no policy"):
            gateway.start()
        assert gateway.estop("test") == "damping"
    finally:
        gateway.close()
