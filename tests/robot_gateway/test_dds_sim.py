"""Unitree DDS messages through real Cyclone DDS participants on loopback, the CRC, the DDS sim robot."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from unitree_dds_wrapper.idl.unitree_go.msg.dds_ import MotorCmds_, MotorStates_
from unitree_dds_wrapper.idl.unitree_hg.msg.dds_ import LowCmd_, LowState_
from unitree_dds_wrapper.utils.crc import crc32 as wrapper_crc32

from protos.embodiment import JOINT_NAMES
from protos.robot import CommandMsg, StateMsg
from services.robot_gateway import unitree_map as um
from services.robot_gateway.dds_io import DdsLink

from .dds_fixtures import dds_domain, dds_sim, observer, wait_for  # noqa: F401


def reference_crc32_core(words: list[int]) -> int:
    """unitree_sdk2 ``crc32_core(uint32_t* ptr, uint32_t len)``, transcribed from its C source.

    Source: Unitree's ``motor_crc.h`` / ``crc.hpp`` (e.g. unitreerobotics/unitree_ros2
    ``example/src/src/common/motor_crc.cpp`` calls it as ``crc32_core((uint32_t*)&raw,
    (sizeof(LowCmd) >> 2) - 1)``): CRC32 = 0xFFFFFFFF, polynomial 0x04c11db7, for each word test
    bits MSB first: shift left (xor the polynomial if the top bit was set), then xor the polynomial
    if the data bit is set.
    """
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for data in words:
        xbit = 1 << 31
        for _ in range(32):
            top = crc & 0x80000000
            crc = (crc << 1) & 0xFFFFFFFF
            if top:
                crc ^= poly
            if data & xbit:
                crc ^= poly
            xbit >>= 1
    return crc


def reference_lowcmd_words(msg: LowCmd_) -> list[int]:
    """unitree_sdk2's C struct ``LowCmd`` (``motor_crc_hg.h``) packed by hand: 32-bit words, crc excluded."""
    values: list[float | int] = [msg.mode_pr, msg.mode_machine]
    for m in msg.motor_cmd:
        values += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, m.reserve]
    values += [*msg.reserve, msg.crc]
    raw = struct.pack("<2B2x" + "B3x5fI" * 35 + "5I", *values)
    return list(struct.unpack(f"<{len(raw) // 4}I", raw))[:-1]


def test_crc_matches_known_message() -> None:
    # a known message: damping on the 29 body motors (mode 1, kd 8), G1 29-DoF rev 1.0
    msg = um.build_lowcmd(um.damping_targets(8.0), mode_machine=5)
    words = reference_lowcmd_words(msg)
    assert len(words) == (um.LOWCMD_DTYPE.itemsize >> 2) - 1 == 250
    expected = reference_crc32_core(words)
    assert msg.crc == expected == wrapper_crc32(words) == 3860371154
    # a second message with every field in use, and the value changes with one motor's kp
    rng = np.random.default_rng(3)
    t = um.MotorTargets(
        mode=np.ones(35, dtype=np.uint8),
        q=rng.normal(size=35),
        dq=rng.normal(size=35),
        tau=rng.normal(size=35),
        kp=rng.uniform(0, 100, 35),
        kd=rng.uniform(0, 5, 35),
    )
    busy = um.build_lowcmd(t, 6, reserve=(1, 2, 3, 4))
    assert busy.crc == reference_crc32_core(reference_lowcmd_words(busy)) == um.lowcmd_crc(busy)
    busy.motor_cmd[7].kp += 1.0
    assert um.lowcmd_crc(busy) != busy.crc
    # LowState_: the same rule over its struct
    state = um.build_lowstate(StateMsg(q=np.linspace(-1, 1, 29)), tick=42, mode_machine=5)
    assert um.LOWSTATE_DTYPE.itemsize == 2092 and um.lowstate_crc(state) == state.crc
    state.motor_state[3].q += 0.1
    assert um.lowstate_crc(state) != state.crc


def test_message_types_round_trip_through_dds(dds_domain: int) -> None:  # noqa: F811
    a, b = DdsLink(dds_domain, "lo"), DdsLink(dds_domain, "lo")
    got: dict[str, list[object]] = {"cmd": [], "state": [], "hand": [], "hand_state": []}
    b.reader(um.LOWCMD_TOPIC, LowCmd_, got["cmd"].append)
    b.reader(um.LOWSTATE_TOPIC, LowState_, got["state"].append)
    b.reader(um.INSPIRE_CMD_TOPIC, MotorCmds_, got["hand"].append)
    b.reader(um.INSPIRE_STATE_TOPIC, MotorStates_, got["hand_state"].append)
    writers = {
        "cmd": a.writer(um.LOWCMD_TOPIC, LowCmd_),
        "state": a.writer(um.LOWSTATE_TOPIC, LowState_),
        "hand": a.writer(um.INSPIRE_CMD_TOPIC, MotorCmds_),
    }
    targets = um.MotorTargets(mode=np.ones(35, dtype=np.uint8), q=np.arange(35) * 0.01, kp=np.full(35, 40.0))
    cmd = um.build_lowcmd(targets, 5, reserve=(7, 8, 0, 0))
    sent_state = StateMsg(q=np.linspace(-0.5, 0.5, 29), imu_quat=np.array([0.9, 0.1, 0.0, 0.0]))
    state = um.build_lowstate(sent_state, tick=9, mode_machine=5)
    hand = um.hand_command(np.array([1.0, 0.25]))
    end = time.monotonic() + 20.0
    while not all(got[k] for k in writers) and time.monotonic() < end:  # discovery takes a moment
        writers["cmd"].write(cmd)
        writers["state"].write(state)
        writers["hand"].write(hand)
        time.sleep(0.05)
    assert all(got[k] for k in writers), {k: len(v) for k, v in got.items()}
    rx_cmd = got["cmd"][-1]
    assert isinstance(rx_cmd, LowCmd_) and rx_cmd == cmd
    assert um.lowcmd_crc(rx_cmd) == rx_cmd.crc
    np.testing.assert_allclose(um.lowcmd_targets(rx_cmd).q, targets.q, atol=1e-6)
    rx_state = got["state"][-1]
    assert isinstance(rx_state, LowState_) and rx_state.tick == 9 and um.lowstate_crc(rx_state) == state.crc
    ours = um.lowstate_to_state(rx_state, seq=1, hands=np.zeros(2))
    np.testing.assert_allclose(ours.q, sent_state.q, atol=1e-6)
    np.testing.assert_allclose(ours.imu_quat, sent_state.imu_quat, atol=1e-6)
    rx_hand = got["hand"][-1]
    assert isinstance(rx_hand, MotorCmds_) and len(rx_hand.cmds) == um.INSPIRE_MOTORS
    np.testing.assert_allclose(um.hand_state(rx_hand), [1.0, 0.25], atol=1e-6)
    a.close()
    b.close()


def test_bad_crc_and_wrong_model_never_reach_the_motors(dds_sim, dds_domain: int) -> None:  # noqa: F811
    robot = dds_sim()
    knee = JOINT_NAMES.index("left_knee_joint")
    q0 = robot.sim.q[knee]
    link = DdsLink(dds_domain, "lo")
    writer = link.writer(um.LOWCMD_TOPIC, LowCmd_)
    targets = um.command_targets(
        CommandMsg(
            q=np.where(np.arange(29) == knee, q0 + 0.8, robot.sim.q),
            kp=np.full(29, 150.0),
            kd=np.full(29, 4.0),
        ),
        lock_waist=True,
    )
    bad = um.build_lowcmd(targets, 5)
    bad.crc ^= 1  # one bit off
    other_model = um.build_lowcmd(targets, 6)
    end = time.monotonic() + 20.0
    while robot.crc_errors < 20 and time.monotonic() < end:
        writer.write(bad)
        writer.write(other_model)
        time.sleep(0.01)
    assert robot.crc_errors >= 20 and robot.mode_machine_errors >= 10
    assert robot.commands_applied == 0 and robot.sim.damping
    assert robot.sim.q[knee] - q0 < 0.05  # the knee never moved toward its +0.8 rad target (it sags)
    good = um.build_lowcmd(targets, 5)  # the same targets with a correct CRC do drive it
    end = time.monotonic() + 10.0
    while robot.sim.q[knee] - q0 < 0.4 and time.monotonic() < end:
        writer.write(good)
        time.sleep(0.01)
    assert robot.commands_applied > 0 and robot.sim.q[knee] - q0 >= 0.4
    link.close()


def test_raw_cdr_codec_is_the_types_own_serialisation() -> None:
    rng = np.random.default_rng(5)
    t = um.MotorTargets(
        mode=rng.integers(0, 2, 35).astype(np.uint8),
        q=rng.normal(size=35),
        dq=rng.normal(size=35),
        tau=rng.normal(size=35),
        kp=rng.uniform(0, 100, 35),
        kd=rng.uniform(0, 5, 35),
    )
    raw = um.encode_lowcmd(t, 5, reserve=(9, 8, 7, 6))
    obj = um.build_lowcmd(t, 5, reserve=(9, 8, 7, 6))
    assert raw == obj.serialize() and LowCmd_.deserialize(raw) == obj
    view = um.decode_lowcmd(obj.serialize())
    assert (
        view.crc_ok
        and view.crc == obj.crc
        and view.mode_machine == 5
        and view.reserve.tolist() == [9, 8, 7, 6]
    )
    np.testing.assert_allclose(view.targets.kp, t.kp, rtol=1e-6)
    assert (view.targets.mode == t.mode).all()
    obj.motor_cmd[20].kd += 0.5  # tampered after the CRC was computed
    assert not um.decode_lowcmd(obj.serialize()).crc_ok
    state = StateMsg(
        q=rng.normal(size=29),
        dq=rng.normal(size=29),
        tau_est=rng.normal(size=29),
        imu_quat=np.array([0.9, 0.1, -0.2, 0.3]),
        gyro=np.array([0.1, 0.2, 0.3]),
        accel=np.array([0.0, 0.1, 9.8]),
    )
    raw_state = um.encode_lowstate(state, tick=123, mode_machine=5)
    obj_state = um.build_lowstate(state, tick=123, mode_machine=5)
    assert raw_state == obj_state.serialize()
    obj_state.wireless_remote = bytes(range(40))  # fields we never write still count in the CRC
    obj_state.crc = um.lowstate_crc(obj_state)
    sview = um.decode_lowstate(obj_state.serialize())
    assert sview.crc_ok and sview.tick == 123 and sview.mode_machine == 5
    back = sview.to_state(seq=4, hands=np.array([0.5, 0.0]))
    np.testing.assert_allclose(back.q, state.q, atol=1e-6)
    np.testing.assert_allclose(back.accel, state.accel, atol=1e-6)
    obj_state.motor_state[28].tau_est += 1.0
    assert not um.decode_lowstate(obj_state.serialize()).crc_ok
    with pytest.raises(ValueError, match="not a LowCmd_"):
        um.decode_lowcmd(raw[:-4])
