"""The robot wire protocol: Zenoh key expressions and the fixed-size binary state/command messages.

Keys (DESIGN.md "Zenoh"; ``{id}`` checked by :func:`check_robot_id`), all real-time priority:
``dreamctl/robot/{id}/state`` (StateMsg, robot → gateway, express, block), ``.../cmd``
(CommandMsg, gateway → robot, express, drop if congested), ``.../estop`` (EStopMsg, operator or
gateway, reliable, block), ``.../status`` (JSON :class:`GatewayStatus`, gateway → anyone, ~2 Hz),
``.../task`` (JSON :class:`protos.task_command.TaskCommand`, gateway → robot side, reliable: the
accepted task command of an autonomous policy, for whoever places the task's object),
``.../start`` (JSON :class:`protos.task_command.TaskCommand`, operator → gateway, reliable: the
Zenoh twin of ``POST /v1/control/start``; a refused one is reported in the status) and
``.../reset`` (ResetMsg, operator → gateway → robot, reliable: the only message that clears an
e-stop latch; a command never does). Who may put on each key is enforced by the ACLs of
``services.robot_gateway.zenoh_io`` (docs/gateway.md "Zenoh access control").

Every binary message is little-endian, packed, fixed size, and starts with the same 24-byte
header; fields follow Unitree's ``LowState_`` / ``LowCmd_`` (per motor ``q, dq, tau_est`` and
``q, dq, tau, kp, kd``; IMU quaternion, gyroscope, accelerometer), plus the two hand
states/commands and the task observation (object pose in the root frame). Motor arrays are in
``protos.embodiment.JOINT_NAMES`` order (29 motors; in the 27-DoF mode the locked waist joints
are commanded like any other joint). A CRC-32 (zlib) of all preceding bytes ends each message.

Header (24 bytes): ``magic`` 4 s | ``version`` u16 | ``flags`` u16 | ``seq`` u64 | ``stamp_ns`` i64.
``seq`` counts messages of one sender and kind from 1 without gaps; ``stamp_ns`` is the sender's
``time.time_ns()`` at send (for logs and cross-host latency; receivers judge freshness by their
own receive clock, never by it).

============ ====== ===============================================================================
message      bytes  body after the header
============ ====== ===============================================================================
StateMsg     452    q, dq, tau_est (29 f32 each), imu_quat (4 f32, w x y z), gyro (3 f32, rad/s,
                    IMU frame), accel (3 f32, m/s², IMU frame), hand_state (2 f32, 0 open .. 1
                    closed), object_pose (7 f32: xyz m, quat w x y z, in the pelvis frame), crc u32
CommandMsg   624    state_seq u64 (the state the command was computed from, 0 = none), q, dq,
                    tau, kp, kd (29 f32 each), hand_cmd (2 f32), crc u32
EStopMsg     44     source (16 bytes ASCII, NUL-padded), crc u32
ResetMsg     44     source (16 bytes ASCII, NUL-padded), crc u32 (the e-stop layout, magic ``DCRS``)
============ ====== ===============================================================================

Decoders check size, magic, version, CRC and that every float is finite, and raise
:class:`MessageError` with a stable ``code``; :class:`MessageDecoder` counts rejections per code so
a control loop can ignore bad payloads without crashing.
"""

from __future__ import annotations

import logging
import re
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from protos.embodiment import NUM_JOINTS
from protos.errors import InvalidInput

__all__ = [
    "CMD_FLAG_DAMPING",
    "COMMAND_DTYPE",
    "COMMAND_MAGIC",
    "COMMAND_SIZE",
    "ESTOP_DTYPE",
    "ESTOP_MAGIC",
    "ESTOP_SIZE",
    "HEADER_SIZE",
    "KEY_PREFIX",
    "PROTOCOL_VERSION",
    "RESET_MAGIC",
    "STATE_DTYPE",
    "STATE_FLAG_DAMPING",
    "STATE_FLAG_OBJECT_VALID",
    "STATE_MAGIC",
    "STATE_SIZE",
    "CommandMsg",
    "EStopMsg",
    "MessageDecoder",
    "MessageError",
    "ResetMsg",
    "RobotKeys",
    "StateMsg",
    "check_robot_id",
    "decode_command",
    "decode_estop",
    "decode_reset",
    "decode_state",
    "encode_command",
    "encode_estop",
    "encode_reset",
    "encode_state",
]

logger = logging.getLogger(__name__)

KEY_PREFIX = "dreamctl/robot"
"""Every robot key expression starts with ``dreamctl/robot/{id}/``."""
PROTOCOL_VERSION = 1
"""Version in the header of every binary message; decoders reject any other."""
STATE_MAGIC, COMMAND_MAGIC, ESTOP_MAGIC = b"DCST", b"DCCM", b"DCES"
"""Magic bytes that open a state, command and e-stop message."""
RESET_MAGIC = b"DCRS"
"""Magic bytes that open a reset message (same layout as the e-stop)."""

STATE_FLAG_OBJECT_VALID = 1
"""State flag: ``object_pose`` holds a measured pose (else it is zeros with an identity quaternion)."""
STATE_FLAG_DAMPING = 2
"""State flag: the robot is in its own damping mode (no fresh command)."""
CMD_FLAG_DAMPING = 1
"""Command flag: a damping command (kp = 0, kd high) sent by the safety layer."""

_F4, _J = "<f4", (NUM_JOINTS,)
_HEADER = [("magic", "S4"), ("version", "<u2"), ("flags", "<u2"), ("seq", "<u8"), ("stamp_ns", "<i8")]
STATE_DTYPE = np.dtype(
    [
        *_HEADER,
        ("q", _F4, _J),
        ("dq", _F4, _J),
        ("tau_est", _F4, _J),
        ("imu_quat", _F4, (4,)),
        ("gyro", _F4, (3,)),
        ("accel", _F4, (3,)),
        ("hand_state", _F4, (2,)),
        ("object_pose", _F4, (7,)),
        ("crc", "<u4"),
    ]
)
"""Packed little-endian layout of :class:`StateMsg` on the wire."""
COMMAND_DTYPE = np.dtype(
    [
        *_HEADER,
        ("state_seq", "<u8"),
        ("q", _F4, _J),
        ("dq", _F4, _J),
        ("tau", _F4, _J),
        ("kp", _F4, _J),
        ("kd", _F4, _J),
        ("hand_cmd", _F4, (2,)),
        ("crc", "<u4"),
    ]
)
"""Packed little-endian layout of :class:`CommandMsg` on the wire."""
ESTOP_DTYPE = np.dtype([*_HEADER, ("source", "S16"), ("crc", "<u4")])
"""Packed little-endian layout of :class:`EStopMsg` on the wire."""
HEADER_SIZE = np.dtype(_HEADER).itemsize
"""Bytes of the common header (24)."""
STATE_SIZE, COMMAND_SIZE, ESTOP_SIZE = STATE_DTYPE.itemsize, COMMAND_DTYPE.itemsize, ESTOP_DTYPE.itemsize
"""Wire sizes in bytes: 452, 624 and 44."""

_ROBOT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def check_robot_id(robot_id: str) -> str:
    """Return ``robot_id`` if it is a safe single key-expression chunk, else raise.

    Raises:
        InvalidInput: Empty, longer than 64 characters, or holding characters other than
            letters, digits, ``_ . -`` (so no ``/``, ``*``, ``$``, ``?``, ``#``).
    """
    if not isinstance(robot_id, str) or not _ROBOT_ID.match(robot_id):
        raise InvalidInput("robot_id", f"{robot_id!r} must be 1-64 characters of [A-Za-z0-9_.-]")
    return robot_id


@dataclass(frozen=True)
class RobotKeys:
    """The Zenoh key expressions of one robot."""

    robot_id: str
    """The robot id, checked by :func:`check_robot_id`."""

    def __post_init__(self) -> None:
        check_robot_id(self.robot_id)

    @property
    def state(self) -> str:
        """``dreamctl/robot/{id}/state``."""
        return f"{KEY_PREFIX}/{self.robot_id}/state"

    @property
    def cmd(self) -> str:
        """``dreamctl/robot/{id}/cmd``."""
        return f"{KEY_PREFIX}/{self.robot_id}/cmd"

    @property
    def estop(self) -> str:
        """``dreamctl/robot/{id}/estop``."""
        return f"{KEY_PREFIX}/{self.robot_id}/estop"

    @property
    def status(self) -> str:
        """``dreamctl/robot/{id}/status``."""
        return f"{KEY_PREFIX}/{self.robot_id}/status"

    @property
    def task(self) -> str:
        """``dreamctl/robot/{id}/task``."""
        return f"{KEY_PREFIX}/{self.robot_id}/task"

    @property
    def start(self) -> str:
        """``dreamctl/robot/{id}/start``: a JSON ``TaskCommand`` that starts the loaded policy.

        The same validated start as ``POST /v1/control/start`` with body ``{"command": ...}``
        (``{}`` for a policy without a task command); a malformed, invalid or untimely request is
        refused and counted in :attr:`GatewayStatus.start_refusals`, with its reason in
        :attr:`GatewayStatus.last_start_refusal`.
        """
        return f"{KEY_PREFIX}/{self.robot_id}/start"

    @property
    def reset(self) -> str:
        """``dreamctl/robot/{id}/reset``: a :class:`ResetMsg` that clears an e-stop latch.

        Put by an operator (to the gateway) or the gateway (to the robot side); the ACLs of
        ``services.robot_gateway.zenoh_io`` refuse it from any other identity.
        """
        return f"{KEY_PREFIX}/{self.robot_id}/reset"


def _zeros() -> np.ndarray:
    return np.zeros(NUM_JOINTS)


@dataclass
class StateMsg:
    """One robot state sample (Unitree ``LowState_``-like); arrays are float64 on the host side."""

    seq: int = 0
    """Sender sequence number (1, 2, ...)."""
    stamp_ns: int = 0
    """Sender wall-clock time at send, ns since the epoch."""
    flags: int = 0
    """Bit set of ``STATE_FLAG_*``."""
    q: np.ndarray = field(default_factory=_zeros)
    """(29,) joint positions, rad."""
    dq: np.ndarray = field(default_factory=_zeros)
    """(29,) joint velocities, rad/s."""
    tau_est: np.ndarray = field(default_factory=_zeros)
    """(29,) estimated joint torques, N·m."""
    imu_quat: np.ndarray = field(default_factory=lambda: _IDENTITY.copy())
    """(4,) pelvis IMU orientation in the world, w x y z."""
    gyro: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) angular velocity in the IMU frame, rad/s."""
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) specific force in the IMU frame, m/s²."""
    hand_state: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """(2,) left, right hand closure, 0 = open, 1 = closed."""
    object_pose: np.ndarray = field(default_factory=lambda: np.r_[np.zeros(3), _IDENTITY])
    """(7,) task object position (m) and quaternion (w x y z) in the pelvis (root) frame."""


@dataclass
class CommandMsg:
    """One motor command (Unitree ``LowCmd_``-like): ``tau = tau + kp (q - q_meas) + kd (dq - dq_meas)``."""

    seq: int = 0
    """Sender sequence number."""
    stamp_ns: int = 0
    """Sender wall-clock time at send, ns since the epoch."""
    flags: int = 0
    """Bit set of ``CMD_FLAG_*``."""
    state_seq: int = 0
    """``seq`` of the state the command was computed from (0 = none), for latency measurement."""
    q: np.ndarray = field(default_factory=_zeros)
    """(29,) target joint positions, rad."""
    dq: np.ndarray = field(default_factory=_zeros)
    """(29,) target joint velocities, rad/s."""
    tau: np.ndarray = field(default_factory=_zeros)
    """(29,) feed-forward torques, N·m."""
    kp: np.ndarray = field(default_factory=_zeros)
    """(29,) position gains, N·m/rad."""
    kd: np.ndarray = field(default_factory=_zeros)
    """(29,) velocity gains, N·m·s/rad."""
    hand_cmd: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """(2,) left, right hand command, 0 = open, 1 = closed."""


@dataclass
class EStopMsg:
    """An emergency-stop request. Receivers treat *any* sample on the e-stop key as a stop."""

    seq: int = 0
    """Sender sequence number."""
    stamp_ns: int = 0
    """Sender wall-clock time, ns since the epoch."""
    source: str = ""
    """Who pressed it (up to 16 ASCII characters), for the safety log."""


@dataclass
class ResetMsg:
    """An operator's reset: clears the e-stop latch (gateway and robot). Nothing else does."""

    seq: int = 0
    """Sender sequence number."""
    stamp_ns: int = 0
    """Sender wall-clock time, ns since the epoch."""
    source: str = ""
    """Who reset (up to 16 ASCII characters), for the safety log."""


class MessageError(InvalidInput):
    """A payload that is not a valid message of its kind.

    ``code`` is one of ``size``, ``magic``, ``version``, ``crc``, ``non_finite``.
    """

    def __init__(self, kind: str, code: str, reason: str) -> None:
        super().__init__(f"{kind}_payload", reason)
        self.code = code


def _pack(dtype: np.dtype, magic: bytes, seq: int, stamp_ns: int, flags: int, **fields: object) -> bytes:
    rec = np.zeros((), dtype=dtype)
    rec["magic"], rec["version"], rec["flags"] = magic, PROTOCOL_VERSION, flags
    rec["seq"], rec["stamp_ns"] = seq, stamp_ns or time.time_ns()
    for name, value in fields.items():
        rec[name] = value
    raw = bytearray(rec.tobytes())
    raw[-4:] = zlib.crc32(raw[:-4]).to_bytes(4, "little")
    return bytes(raw)


def _unpack(kind: str, dtype: np.dtype, magic: bytes, payload: bytes | bytearray | memoryview) -> np.ndarray:
    buf = bytes(payload)
    if len(buf) != dtype.itemsize:
        raise MessageError(kind, "size", f"{kind} message must be {dtype.itemsize} bytes, got {len(buf)}")
    if buf[:4] != magic:
        raise MessageError(kind, "magic", f"{kind} message must start with {magic!r}, got {buf[:4]!r}")
    rec = np.frombuffer(buf, dtype=dtype, count=1)[0]
    if int(rec["version"]) != PROTOCOL_VERSION:
        raise MessageError(
            kind, "version", f"{kind} message version {int(rec['version'])}, expected {PROTOCOL_VERSION}"
        )
    if zlib.crc32(buf[:-4]) != int(rec["crc"]):
        raise MessageError(kind, "crc", f"{kind} message CRC mismatch (corrupted payload)")
    return rec


def _finite(kind: str, rec: np.ndarray, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    out = {}
    for name in names:
        arr = np.asarray(rec[name], dtype=np.float64)
        if not np.isfinite(arr).all():
            raise MessageError(kind, "non_finite", f"{kind} message field {name!r} holds NaN or infinity")
        out[name] = arr
    return out


_STATE_ARRAYS = ("q", "dq", "tau_est", "imu_quat", "gyro", "accel", "hand_state", "object_pose")
_CMD_ARRAYS = ("q", "dq", "tau", "kp", "kd", "hand_cmd")


def encode_state(msg: StateMsg) -> bytes:
    """Serialise a state (``stamp_ns`` 0 ⇒ now) to its 452-byte wire form."""
    arrays = {name: getattr(msg, name) for name in _STATE_ARRAYS}
    return _pack(STATE_DTYPE, STATE_MAGIC, msg.seq, msg.stamp_ns, msg.flags, **arrays)


def decode_state(payload: bytes | bytearray | memoryview) -> StateMsg:
    """Parse and check a state payload.

    Raises:
        MessageError: Wrong size, magic, version or CRC, or a non-finite value.
    """
    rec = _unpack("state", STATE_DTYPE, STATE_MAGIC, payload)
    arrays = _finite("state", rec, _STATE_ARRAYS)
    return StateMsg(seq=int(rec["seq"]), stamp_ns=int(rec["stamp_ns"]), flags=int(rec["flags"]), **arrays)


def encode_command(msg: CommandMsg) -> bytes:
    """Serialise a command (``stamp_ns`` 0 ⇒ now) to its 624-byte wire form."""
    arrays = {name: getattr(msg, name) for name in _CMD_ARRAYS}
    return _pack(
        COMMAND_DTYPE, COMMAND_MAGIC, msg.seq, msg.stamp_ns, msg.flags, state_seq=msg.state_seq, **arrays
    )


def decode_command(payload: bytes | bytearray | memoryview) -> CommandMsg:
    """Parse and check a command payload.

    Raises:
        MessageError: Wrong size, magic, version or CRC, or a non-finite value.
    """
    rec = _unpack("command", COMMAND_DTYPE, COMMAND_MAGIC, payload)
    arrays = _finite("command", rec, _CMD_ARRAYS)
    return CommandMsg(
        seq=int(rec["seq"]),
        stamp_ns=int(rec["stamp_ns"]),
        flags=int(rec["flags"]),
        state_seq=int(rec["state_seq"]),
        **arrays,
    )


def encode_estop(msg: EStopMsg) -> bytes:
    """Serialise an e-stop request to its 44-byte wire form (``source`` truncated to 16 bytes)."""
    source = msg.source.encode("ascii", "replace")[:16]
    return _pack(ESTOP_DTYPE, ESTOP_MAGIC, msg.seq, msg.stamp_ns, 0, source=source)


def decode_estop(payload: bytes | bytearray | memoryview) -> EStopMsg:
    """Parse and check an e-stop payload.

    Raises:
        MessageError: Wrong size, magic, version or CRC.
    """
    rec = _unpack("estop", ESTOP_DTYPE, ESTOP_MAGIC, payload)
    source = bytes(rec["source"]).rstrip(b"\0").decode("ascii", "replace")
    return EStopMsg(seq=int(rec["seq"]), stamp_ns=int(rec["stamp_ns"]), source=source)


def encode_reset(msg: ResetMsg) -> bytes:
    """Serialise a reset to its 44-byte wire form (``source`` truncated to 16 bytes)."""
    source = msg.source.encode("ascii", "replace")[:16]
    return _pack(ESTOP_DTYPE, RESET_MAGIC, msg.seq, msg.stamp_ns, 0, source=source)


def decode_reset(payload: bytes | bytearray | memoryview) -> ResetMsg:
    """Parse and check a reset payload.

    Raises:
        MessageError: Wrong size, magic, version or CRC.
    """
    rec = _unpack("reset", ESTOP_DTYPE, RESET_MAGIC, payload)
    source = bytes(rec["source"]).rstrip(b"\0").decode("ascii", "replace")
    return ResetMsg(seq=int(rec["seq"]), stamp_ns=int(rec["stamp_ns"]), source=source)


_M = TypeVar("_M")


class MessageDecoder(Generic[_M]):
    """Decode payloads of one kind, counting and logging rejections instead of raising.

    Example::

        states = MessageDecoder("state", decode_state)
        msg = states.decode(sample.payload.to_bytes())  # None when rejected; states.errors counts it
    """

    def __init__(self, kind: str, decode: Callable[[bytes], _M], log_every: int = 100) -> None:
        """Create a decoder.

        Args:
            kind: Name used in logs (``"state"``, ``"command"``, ``"estop"``).
            decode: One of :func:`decode_state`, :func:`decode_command`, :func:`decode_estop`.
            log_every: Log the first rejection of each code, then one in ``log_every``.
        """
        self.kind = kind
        self._decode = decode
        self.log_every = log_every
        self.errors: dict[str, int] = {}
        """Rejections so far, by :class:`MessageError` code."""
        self.accepted = 0
        """Payloads decoded successfully."""

    @property
    def rejected(self) -> int:
        """Total rejections."""
        return sum(self.errors.values())

    def decode(self, payload: bytes | bytearray | memoryview) -> _M | None:
        """Return the message, or ``None`` after counting (and maybe logging) the rejection."""
        try:
            msg = self._decode(bytes(payload))
        except MessageError as exc:
            count = self.errors.get(exc.code, 0) + 1
            self.errors[exc.code] = count
            if count == 1 or count % self.log_every == 0:
                logger.warning("rejected %s payload #%d (%s): %s", self.kind, count, exc.code, exc.reason)
            return None
        self.accepted += 1
        return msg
