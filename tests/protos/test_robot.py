from __future__ import annotations

import numpy as np
import pytest

from protos.api_gateway import GatewayStatus
from protos.embodiment import NUM_JOINTS
from protos.errors import InvalidInput
from protos.robot import (
    COMMAND_SIZE,
    ESTOP_SIZE,
    HEADER_SIZE,
    PROTOCOL_VERSION,
    STATE_DTYPE,
    STATE_SIZE,
    CommandMsg,
    EStopMsg,
    MessageDecoder,
    MessageError,
    RobotKeys,
    StateMsg,
    check_robot_id,
    decode_command,
    decode_estop,
    decode_state,
    encode_command,
    encode_estop,
    encode_state,
)


def _state(seed: int = 0) -> StateMsg:
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=4)
    return StateMsg(
        seq=7,
        stamp_ns=123456789,
        flags=1,
        q=rng.normal(size=NUM_JOINTS),
        dq=rng.normal(size=NUM_JOINTS),
        tau_est=rng.normal(size=NUM_JOINTS),
        imu_quat=quat / np.linalg.norm(quat),
        gyro=rng.normal(size=3),
        accel=rng.normal(size=3),
        hand_state=np.array([0.0, 1.0]),
        object_pose=np.r_[rng.normal(size=3), 1.0, 0.0, 0.0, 0.0],
    )


def test_sizes_are_fixed() -> None:
    assert (HEADER_SIZE, STATE_SIZE, COMMAND_SIZE, ESTOP_SIZE) == (24, 452, 624, 44)
    assert len(encode_state(StateMsg())) == STATE_SIZE
    assert len(encode_command(CommandMsg())) == COMMAND_SIZE
    assert len(encode_estop(EStopMsg())) == ESTOP_SIZE


def test_state_round_trip() -> None:
    msg = _state()
    out = decode_state(encode_state(msg))
    assert (out.seq, out.stamp_ns, out.flags) == (7, 123456789, 1)
    for name in ("q", "dq", "tau_est", "imu_quat", "gyro", "accel", "hand_state", "object_pose"):
        np.testing.assert_allclose(getattr(out, name), getattr(msg, name), rtol=1e-6, atol=1e-6)


def test_command_and_estop_round_trip() -> None:
    cmd = CommandMsg(seq=3, state_seq=99, q=np.arange(29.0), kp=np.full(29, 40.0), hand_cmd=np.ones(2))
    out = decode_command(encode_command(cmd))
    assert (out.seq, out.state_seq) == (3, 99)
    np.testing.assert_allclose(out.q, cmd.q)
    np.testing.assert_allclose(out.kp, cmd.kp)
    stop = decode_estop(encode_estop(EStopMsg(seq=2, source="operator-console-7-long")))
    assert stop.seq == 2 and stop.source == "operator-console"


def _corrupt(raw: bytes, offset: int, value: bytes) -> bytes:
    return raw[:offset] + value + raw[offset + len(value) :]


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (encode_state(_state())[:-1], "size"),
        (encode_state(_state()) + b"\0", "size"),
        (b"", "size"),
        (_corrupt(encode_state(_state()), 0, b"XXXX"), "magic"),
        (encode_command(CommandMsg()).ljust(STATE_SIZE, b"\0")[:STATE_SIZE], "magic"),
        (_corrupt(encode_state(_state()), 10, b"\xff"), "crc"),
    ],
)
def test_decode_rejects(payload: bytes, code: str) -> None:
    with pytest.raises(MessageError) as info:
        decode_state(payload)
    assert info.value.code == code
    assert isinstance(info.value, InvalidInput)
    assert info.value.field == "state_payload"


def _reencode(rec: np.ndarray) -> bytes:
    import zlib

    raw = bytearray(rec.tobytes())
    raw[-4:] = zlib.crc32(raw[:-4]).to_bytes(4, "little")
    return bytes(raw)


def test_decode_rejects_version_and_nan_with_valid_crc() -> None:
    rec = np.frombuffer(encode_state(_state()), dtype=STATE_DTYPE).copy()
    rec["version"] = PROTOCOL_VERSION + 1
    with pytest.raises(MessageError, match="version") as info:
        decode_state(_reencode(rec))
    assert info.value.code == "version"
    rec["version"] = PROTOCOL_VERSION
    rec["q"][0, 4] = np.nan
    with pytest.raises(MessageError, match="'q'") as info:
        decode_state(_reencode(rec))
    assert info.value.code == "non_finite"


def test_decoder_counts_and_never_raises() -> None:
    decoder = MessageDecoder("state", decode_state)
    good = encode_state(_state())
    assert decoder.decode(good) is not None
    assert decoder.decode(b"short") is None
    assert decoder.decode(b"short") is None
    assert decoder.decode(_corrupt(good, 0, b"ABCD")) is None
    assert decoder.errors == {"size": 2, "magic": 1}
    assert (decoder.accepted, decoder.rejected) == (1, 3)


def test_keys_and_robot_ids() -> None:
    keys = RobotKeys("g1-lab.2")
    assert keys.state == "dreamctl/robot/g1-lab.2/state"
    assert keys.cmd.endswith("/cmd") and keys.estop.endswith("/estop") and keys.status.endswith("/status")
    for bad in ("", "a/b", "g1*", "x" * 65, "a$b", "with space"):
        with pytest.raises(InvalidInput):
            check_robot_id(bad)


def test_status_json_round_trip() -> None:
    status = GatewayStatus(robot_id="g1", mode="running", decode_errors={"state.size": 2})
    assert GatewayStatus.model_validate_json(status.model_dump_json()) == status
