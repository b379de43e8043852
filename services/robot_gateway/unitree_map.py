"""Translation between our robot protocol (``protos.robot``) and Unitree SDK2's G1 DDS messages.

The DDS types are Unitree's own, from the PyPI package ``unitree-dds-wrapper`` (Apache-2.0;
DESIGN.md "Real G1 link"): ``unitree_hg.msg.dds_.LowCmd_`` / ``LowState_`` / ``MotorCmd_`` /
``MotorState_`` / ``IMUState_`` on ``rt/lowcmd`` / ``rt/lowstate``, and ``unitree_go.msg.dds_``
``MotorCmds_`` / ``MotorStates_`` on the Inspire hand topics ``rt/inspire/cmd`` /
``rt/inspire/state``. Importing this module creates no DDS participant.

Joint order: ``protos.embodiment.JOINT_NAMES`` is the G1 SDK motor order (``JointIndex`` of
``unitree_dds_wrapper.robots.g1``: 0-5 left leg, 6-11 right leg, 12-14 waist yaw/roll/pitch,
15-21 left arm, 22-28 right arm), so joint ``i`` drives motor slot ``MOTOR_INDEX[i] = i``; slots
29-34 of the 35 are unused (mode 0, all zeros).

CRC: the robot drops a ``LowCmd_`` whose ``crc`` is not ``crc32_core`` (unitree_sdk2
``crc32_core``, as in unitreerobotics/unitree_ros2 ``example/src/src/common/motor_crc.cpp``)
over the C struct of the message (natural alignment, little-endian) read as 32-bit words, all
but the last (the ``crc`` itself). :func:`crc32_core` computes the same value as the package's
``unitree_dds_wrapper.utils.crc.crc32(words)`` (tests check both against an independent
transcription of the C code) through zlib, ~100× faster: the package's pure-Python loop costs
~1 ms per message, more than half a core at the robot's 500 Hz.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from unitree_dds_wrapper.idl.unitree_go.msg.dds_ import MotorCmd_ as GoMotorCmd_
from unitree_dds_wrapper.idl.unitree_go.msg.dds_ import MotorCmds_, MotorStates_
from unitree_dds_wrapper.idl.unitree_hg.msg.dds_ import (
    IMUState_,
    LowCmd_,
    LowState_,
    MotorCmd_,
    MotorState_,
)

from protos.embodiment import JOINT_NAMES, LOCKED_WAIST_JOINTS, NUM_JOINTS, G1Embodiment
from protos.robot import CMD_FLAG_DAMPING, CommandMsg, StateMsg

__all__ = [
    "INSPIRE_CMD_TOPIC",
    "INSPIRE_LEFT",
    "INSPIRE_MOTORS",
    "INSPIRE_RIGHT",
    "INSPIRE_STATE_TOPIC",
    "LOCKED_JOINTS",
    "LOCKED_KD",
    "LOCKED_KP",
    "LOWCMD_DTYPE",
    "LOWCMD_TOPIC",
    "LOWSTATE_DTYPE",
    "LOWSTATE_TOPIC",
    "MODE_MACHINE",
    "MODE_PR",
    "MOTOR_INDEX",
    "MOTOR_MODE_ENABLE",
    "MOTOR_SLOTS",
    "MotorTargets",
    "build_lowcmd",
    "build_lowstate",
    "command_targets",
    "crc32_core",
    "damping_targets",
    "hand_command",
    "hand_state",
    "limit_violations",
    "lowcmd_crc",
    "lowcmd_targets",
    "lowstate_crc",
    "lowstate_to_state",
    "struct_crc",
]

LOWCMD_TOPIC = "rt/lowcmd"
"""DDS topic of ``LowCmd_`` (controller → robot), as in unitree_sdk2 and unitree_rl_gym ``deploy_real``."""
LOWSTATE_TOPIC = "rt/lowstate"
"""DDS topic of ``LowState_`` (robot → controller)."""
INSPIRE_CMD_TOPIC = "rt/inspire/cmd"
"""Inspire hand command topic, ``unitree_go MotorCmds_`` with 12 entries (unitreerobotics/xr_teleoperate
``teleop/robot_control/robot_hand_inspire.py``: ``kTopicInspireCommand``)."""
INSPIRE_STATE_TOPIC = "rt/inspire/state"
"""Inspire hand state topic, ``unitree_go MotorStates_`` (same source: ``kTopicInspireState``)."""
INSPIRE_MOTORS = 12
"""Entries of an Inspire ``MotorCmds_``: 6 per hand (pinky, ring, middle, index, thumb bend, rotation)."""
INSPIRE_RIGHT = tuple(range(0, 6))
"""Entries of the right hand (xr_teleoperate ``Inspire_Right_Hand_JointIndex``: 0-5)."""
INSPIRE_LEFT = tuple(range(6, 12))
"""Entries of the left hand (``Inspire_Left_Hand_JointIndex``: 6-11). ``q``: 1 = open, 0 = closed."""

MOTOR_SLOTS = 35
"""Motor slots in ``LowCmd_`` / ``LowState_`` (the IDL arrays)."""
MOTOR_INDEX: tuple[int, ...] = tuple(range(NUM_JOINTS))
"""Motor slot of each joint of ``JOINT_NAMES`` (the SDK order is ours: the identity)."""
MOTOR_MODE_ENABLE = 1
"""``MotorCmd_.mode`` of a driven motor (unitree_rl_gym ``deploy_real``: 1 = enable, 0 = disable)."""
MODE_PR = 0
"""``LowCmd_.mode_pr``: 0 = ankle pitch/roll joint control (unitree_rl_gym ``MotorMode.PR``)."""
MODE_MACHINE: dict[str, int] = {"g1_29dof_rev_1_0": 5, "g1_29dof_lock_waist_rev_1_0": 6}
"""``LowState_.mode_machine`` of the G1 models this bridge drives (unitreerobotics/unitree_ros
``robots/g1_description/README.md`` table; our MJCF is ``g1_29dof_rev_1_0``)."""
LOCKED_JOINTS: tuple[int, ...] = tuple(JOINT_NAMES.index(n) for n in LOCKED_WAIST_JOINTS)
"""Joint (= motor) indices of waist roll and pitch, held at 0 in the 27-DoF mode."""
LOCKED_KP = 300.0
"""kp that holds a locked waist joint, N·m/rad (unitree_rl_gym ``deploy/deploy_real/configs/g1.yaml``
``arm_waist_kps``: 300 for the waist motors its 12-DoF policy holds fixed)."""
LOCKED_KD = 3.0
"""kd of a locked waist joint, N·m·s/rad (same file, ``arm_waist_kds``: 3)."""

_MOTOR_CMD = [("mode", "u1"), ("q", "<f4"), ("dq", "<f4"), ("tau", "<f4"), ("kp", "<f4"), ("kd", "<f4")]
LOWCMD_DTYPE = np.dtype(
    [
        ("mode_pr", "u1"),
        ("mode_machine", "u1"),
        ("motor_cmd", np.dtype([*_MOTOR_CMD, ("reserve", "<u4")], align=True), (MOTOR_SLOTS,)),
        ("reserve", "<u4", (4,)),
        ("crc", "<u4"),
    ],
    align=True,
)
"""The C struct ``LowCmd`` the CRC runs over (unitree_sdk2 ``motor_crc_hg.h``): 1004 bytes."""
_MOTOR_STATE = np.dtype(
    [
        ("mode", "u1"),
        ("q", "<f4"),
        ("dq", "<f4"),
        ("ddq", "<f4"),
        ("tau_est", "<f4"),
        ("temperature", "<i2", (2,)),
        ("vol", "<f4"),
        ("sensor", "<u4", (2,)),
        ("motorstate", "<u4"),
        ("reserve", "<u4", (4,)),
    ],
    align=True,
)
_IMU = np.dtype(
    [
        ("quaternion", "<f4", (4,)),
        ("gyroscope", "<f4", (3,)),
        ("accelerometer", "<f4", (3,)),
        ("rpy", "<f4", (3,)),
        ("temperature", "<i2"),
    ],
    align=True,
)
LOWSTATE_DTYPE = np.dtype(
    [
        ("version", "<u4", (2,)),
        ("mode_pr", "u1"),
        ("mode_machine", "u1"),
        ("tick", "<u4"),
        ("imu_state", _IMU),
        ("motor_state", _MOTOR_STATE, (MOTOR_SLOTS,)),
        ("wireless_remote", "u1", (40,)),
        ("reserve", "<u4", (4,)),
        ("crc", "<u4"),
    ],
    align=True,
)
"""``LowState_`` as a naturally aligned C struct, the same rule applied to the state: 2092 bytes."""

_REVERSE_BITS = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def crc32_core(words: np.ndarray) -> int:
    """Unitree's ``crc32_core(ptr, len)`` over the uint32 ``words``.

    ``crc32_core`` is the MSB-first CRC-32 (polynomial 0x04C11DB7, initial value 0xFFFFFFFF, no
    final xor) of the words, each fed most significant bit first. That is zlib's reflected CRC-32
    on the bit-reversed big-endian bytes, bit-reversed back (with zlib's own initial/final
    inversions cancelled).
    """
    data = np.ascontiguousarray(words, dtype=">u4").tobytes().translate(_REVERSE_BITS)
    reflected = ~zlib.crc32(data, 0) & 0xFFFFFFFF
    return int(f"{reflected:032b}"[::-1], 2)


def struct_crc(record: np.ndarray) -> int:
    """``crc32_core`` of a packed C-struct record, all words but the trailing ``crc``."""
    raw = record.tobytes()
    return crc32_core(np.frombuffer(raw, dtype="<u4", count=len(raw) // 4 - 1))


@dataclass
class MotorTargets:
    """The per-slot fields of a ``LowCmd_`` as arrays over the 35 motor slots."""

    mode: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS, dtype=np.uint8))
    """``MotorCmd_.mode`` (1 enable, 0 off)."""
    q: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS))
    """Target positions, rad."""
    dq: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS))
    """Target velocities, rad/s."""
    tau: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS))
    """Feed-forward torques, N·m."""
    kp: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS))
    """Position gains, N·m/rad."""
    kd: np.ndarray = field(default_factory=lambda: np.zeros(MOTOR_SLOTS))
    """Velocity gains, N·m·s/rad."""

    def body(self, name: str) -> np.ndarray:
        """The 29 body joints of field ``name``, in ``JOINT_NAMES`` order."""
        return np.asarray(getattr(self, name))[list(MOTOR_INDEX)]


def command_targets(cmd: CommandMsg, lock_waist: bool) -> MotorTargets:
    """The motor targets of one gateway command (joint ``i`` → slot ``MOTOR_INDEX[i]``).

    With ``lock_waist`` (the 27-DoF mode) waist roll and pitch are held at their lock position 0
    with :data:`LOCKED_KP` / :data:`LOCKED_KD`, whatever the command says. A damping command
    (``CMD_FLAG_DAMPING``) is passed through as is: kp 0 everywhere, the waist included.
    """
    out = MotorTargets()
    idx = list(MOTOR_INDEX)
    out.mode[idx] = MOTOR_MODE_ENABLE
    for name in ("q", "dq", "tau", "kp", "kd"):
        getattr(out, name)[idx] = getattr(cmd, name)
    if lock_waist and not cmd.flags & CMD_FLAG_DAMPING:
        locked = [MOTOR_INDEX[j] for j in LOCKED_JOINTS]
        out.q[locked], out.dq[locked], out.tau[locked] = 0.0, 0.0, 0.0
        out.kp[locked], out.kd[locked] = LOCKED_KP, LOCKED_KD
    return out


def damping_targets(kd: float, q_hold: np.ndarray | None = None) -> MotorTargets:
    """Damping of every body motor: kp 0, ``kd`` > 0, zero torque (``q_hold`` only fills ``q``)."""
    out = MotorTargets()
    idx = list(MOTOR_INDEX)
    out.mode[idx] = MOTOR_MODE_ENABLE
    out.kd[idx] = kd
    if q_hold is not None:
        out.q[idx] = q_hold
    return out


def limit_violations(cmd: CommandMsg, robot: G1Embodiment, tol: float = 1e-5) -> list[str]:
    """Why ``cmd`` may not reach the motors (empty: it may).

    A position target outside the joint's MJCF range (on a joint with kp > 0), a feed-forward
    torque beyond its effort limit, or a negative gain. ``tol`` absorbs the float32 wire format.
    Damping commands are checked too (their torque and gains), not their ignored ``q``.
    """
    out: list[str] = []
    kp_on = cmd.kp > 0.0
    low = kp_on & (cmd.q < robot.pos_lower - tol)
    high = kp_on & (cmd.q > robot.pos_upper + tol)
    for j in np.flatnonzero(low | high):
        lo, hi = robot.pos_lower[j], robot.pos_upper[j]
        out.append(f"{JOINT_NAMES[j]}: q {cmd.q[j]:.4f} outside [{lo:.4f}, {hi:.4f}]")
    for j in np.flatnonzero(np.abs(cmd.tau) > robot.effort_limit + tol):
        out.append(f"{JOINT_NAMES[j]}: tau {cmd.tau[j]:.2f} beyond ±{robot.effort_limit[j]:.1f}")
    for j in np.flatnonzero((cmd.kp < 0) | (cmd.kd < 0)):
        out.append(f"{JOINT_NAMES[j]}: negative gain kp {cmd.kp[j]:.2f} kd {cmd.kd[j]:.2f}")
    return out


def _lowcmd_record(mode_pr: int, mode_machine: int, t: MotorTargets, reserve: np.ndarray) -> np.ndarray:
    rec = np.zeros((), dtype=LOWCMD_DTYPE)
    rec["mode_pr"], rec["mode_machine"] = mode_pr, mode_machine
    motors = rec["motor_cmd"]
    for name in ("mode", "q", "dq", "tau", "kp", "kd"):
        motors[name] = getattr(t, name)
    rec["reserve"] = reserve
    return rec


def build_lowcmd(
    targets: MotorTargets, mode_machine: int, mode_pr: int = MODE_PR, reserve: tuple[int, ...] = (0, 0, 0, 0)
) -> LowCmd_:
    """A ``LowCmd_`` carrying ``targets`` with its CRC filled in (values rounded to float32 first)."""
    rec = _lowcmd_record(mode_pr, mode_machine, targets, np.asarray(reserve, dtype=np.uint32))
    m = rec["motor_cmd"]
    mode, q, dq, tau = m["mode"].tolist(), m["q"].tolist(), m["dq"].tolist(), m["tau"].tolist()
    kp, kd = m["kp"].tolist(), m["kd"].tolist()
    motors = [
        MotorCmd_(mode=mode[i], q=q[i], dq=dq[i], tau=tau[i], kp=kp[i], kd=kd[i], reserve=0)
        for i in range(MOTOR_SLOTS)
    ]
    return LowCmd_(
        mode_pr=mode_pr,
        mode_machine=mode_machine,
        motor_cmd=motors,
        reserve=[int(r) for r in reserve],
        crc=struct_crc(rec),
    )


def lowcmd_targets(msg: LowCmd_) -> MotorTargets:
    """The motor targets a received ``LowCmd_`` carries."""
    cmds = msg.motor_cmd
    return MotorTargets(
        mode=np.array([c.mode for c in cmds], dtype=np.uint8),
        q=np.array([c.q for c in cmds]),
        dq=np.array([c.dq for c in cmds]),
        tau=np.array([c.tau for c in cmds]),
        kp=np.array([c.kp for c in cmds]),
        kd=np.array([c.kd for c in cmds]),
    )


def lowcmd_crc(msg: LowCmd_, targets: MotorTargets | None = None) -> int:
    """The CRC the robot computes for ``msg`` (compare with ``msg.crc``)."""
    t = targets if targets is not None else lowcmd_targets(msg)
    rec = _lowcmd_record(msg.mode_pr, msg.mode_machine, t, np.asarray(msg.reserve, dtype=np.uint32))
    rec["motor_cmd"]["reserve"] = [c.reserve for c in msg.motor_cmd]
    return struct_crc(rec)


def build_lowstate(state: StateMsg, tick: int, mode_machine: int, mode_pr: int = MODE_PR) -> LowState_:
    """A ``LowState_`` of a (simulated) robot in ``state``, CRC filled in (the DDS sim robot's)."""
    rec = np.zeros((), dtype=LOWSTATE_DTYPE)
    rec["mode_pr"], rec["mode_machine"], rec["tick"] = mode_pr, mode_machine, tick
    imu = rec["imu_state"]
    imu["quaternion"], imu["gyroscope"], imu["accelerometer"] = state.imu_quat, state.gyro, state.accel
    ms = rec["motor_state"]
    idx = list(MOTOR_INDEX)
    ms["mode"][idx] = MOTOR_MODE_ENABLE
    ms["q"][idx], ms["dq"][idx], ms["tau_est"][idx] = state.q, state.dq, state.tau_est
    mode, q, dq, tau = ms["mode"].tolist(), ms["q"].tolist(), ms["dq"].tolist(), ms["tau_est"].tolist()
    motors = [
        MotorState_(
            mode=mode[i],
            q=q[i],
            dq=dq[i],
            ddq=0.0,
            tau_est=tau[i],
            temperature=[0, 0],
            vol=0.0,
            sensor=[0, 0],
            motorstate=0,
            reserve=[0, 0, 0, 0],
        )
        for i in range(MOTOR_SLOTS)
    ]
    return LowState_(
        version=[0, 0],
        mode_pr=mode_pr,
        mode_machine=mode_machine,
        tick=tick,
        imu_state=IMUState_(
            quaternion=imu["quaternion"].tolist(),
            gyroscope=imu["gyroscope"].tolist(),
            accelerometer=imu["accelerometer"].tolist(),
            rpy=[0.0, 0.0, 0.0],
            temperature=0,
        ),
        motor_state=motors,
        wireless_remote=[0] * 40,
        reserve=[0, 0, 0, 0],
        crc=struct_crc(rec),
    )


def lowstate_crc(msg: LowState_) -> int:
    """The CRC of a received ``LowState_`` by the same struct rule (compare with ``msg.crc``)."""
    rec = np.zeros((), dtype=LOWSTATE_DTYPE)
    rec["version"], rec["mode_pr"], rec["mode_machine"] = msg.version, msg.mode_pr, msg.mode_machine
    rec["tick"] = msg.tick
    i, imu = msg.imu_state, rec["imu_state"]
    imu["quaternion"], imu["gyroscope"], imu["accelerometer"] = i.quaternion, i.gyroscope, i.accelerometer
    imu["rpy"], imu["temperature"] = i.rpy, i.temperature
    ms = rec["motor_state"]
    for name in ("mode", "q", "dq", "ddq", "tau_est", "vol", "motorstate"):
        ms[name] = [getattr(m, name) for m in msg.motor_state]
    for name in ("temperature", "sensor", "reserve"):
        ms[name] = [getattr(m, name) for m in msg.motor_state]
    remote = msg.wireless_remote  # a uint8 array arrives as bytes
    rec["wireless_remote"] = np.frombuffer(bytes(remote), np.uint8) if isinstance(remote, bytes) else remote
    rec["reserve"] = msg.reserve
    return struct_crc(rec)


def lowstate_to_state(msg: LowState_, seq: int, hands: np.ndarray, flags: int = 0) -> StateMsg:
    """Our state message from a ``LowState_``: motor q/dq/tau_est, IMU quaternion (w x y z), gyro, accel.

    The object pose stays invalid (the real robot measures none); ``hands`` (2,) is the hand
    closure, 0 open .. 1 closed.
    """
    motors = [msg.motor_state[i] for i in MOTOR_INDEX]
    imu = msg.imu_state
    return StateMsg(
        seq=seq,
        flags=flags,
        q=np.array([m.q for m in motors]),
        dq=np.array([m.dq for m in motors]),
        tau_est=np.array([m.tau_est for m in motors]),
        imu_quat=np.array(imu.quaternion, dtype=np.float64),
        gyro=np.array(imu.gyroscope, dtype=np.float64),
        accel=np.array(imu.accelerometer, dtype=np.float64),
        hand_state=np.asarray(hands, dtype=np.float64).copy(),
    )


def hand_command(closure: np.ndarray) -> MotorCmds_:
    """The Inspire ``MotorCmds_`` for our ``hand_cmd`` (left, right; 0 open .. 1 closed).

    Every finger of a hand gets ``q = 1 − closure`` (Inspire: 1 open, 0 closed), clipped to [0, 1]
    (the message range; the gateway already bounds ``hand_cmd``).
    """
    left, right = (float(np.clip(1.0 - c, 0.0, 1.0)) for c in closure)
    cmds = [GoMotorCmd_(mode=1, q=0.0, dq=0.0, tau=0.0, kp=0.0, kd=0.0, reserve=[0, 0, 0]) for _ in range(12)]
    for i in INSPIRE_RIGHT:
        cmds[i].q = right
    for i in INSPIRE_LEFT:
        cmds[i].q = left
    return MotorCmds_(cmds=cmds)


def hand_state(msg: MotorStates_ | MotorCmds_) -> np.ndarray:
    """(2,) closure of the left and right hand from an Inspire state (mean over the six fingers)."""
    entries = msg.states if isinstance(msg, MotorStates_) else msg.cmds
    if len(entries) < INSPIRE_MOTORS:
        raise ValueError(f"an Inspire message has {INSPIRE_MOTORS} entries, got {len(entries)}")
    q = np.array([e.q for e in entries[:INSPIRE_MOTORS]], dtype=np.float64)
    return np.clip(1.0 - np.array([q[list(INSPIRE_LEFT)].mean(), q[list(INSPIRE_RIGHT)].mean()]), 0.0, 1.0)


# ---------------------------------------------------------------------- raw CDR codec (the hot path)
#
# cyclonedds' Python serializer costs ~0.3-1 ms per LowCmd_/LowState_ (35 structs of fields), more
# than the whole 2 ms period on a loaded machine. Both types are @final and fixed-size, so their
# XCDR1 little-endian encoding is a fixed layout: the 4-byte encapsulation header 00 01 00 00,
# then every field at its natural alignment counted from the end of the header (so, unlike the C
# struct, a motor's uint8 ``mode`` packs right after the preceding field). The offsets below are
# that rule applied to the IDL; tests check the bytes against the types' own ``serialize()``.

CDR_HEADER = b"\x00\x01\x00\x00"
"""XCDR1, little-endian encapsulation of every sample we write."""
_H = len(CDR_HEADER)
LOWCMD_CDR_SIZE = _H + 1000
"""Serialised ``LowCmd_``: 1004 bytes."""
LOWSTATE_CDR_SIZE = _H + 2088
"""Serialised ``LowState_``: 2092 bytes."""
_CMD_STRIDE, _STATE_STRIDE = 28, 56
_CMD_MODE = np.array([_H + (2 if k == 0 else _CMD_STRIDE * k) for k in range(MOTOR_SLOTS)])
_CMD_FLOAT = {name: _H + 4 + 4 * i for i, name in enumerate(("q", "dq", "tau", "kp", "kd"))}
_CMD_MOTOR_RESERVE, _CMD_RESERVE, _CMD_CRC = _H + 24, _H + 980, _H + 996
_ST_MODE = np.array([_H + (70 if k == 0 else 68 + _STATE_STRIDE * k) for k in range(MOTOR_SLOTS)])
_ST_FLOAT = {name: _H + 72 + 4 * i for i, name in enumerate(("q", "dq", "ddq", "tau_est"))}
_ST_OFFSETS = {"version": 0, "mode_pr": 8, "mode_machine": 9, "tick": 12, "quaternion": 16, "gyroscope": 32}
_ST_OFFSETS |= {"accelerometer": 44, "rpy": 56, "imu_temperature": 68, "wireless_remote": 2028}
_ST_OFFSETS |= {"reserve": 2068, "crc": 2084}
_ST_MOTOR = {"temperature": 88, "vol": 92, "sensor": 96, "motorstate": 104, "reserve": 108}


def _strided(
    buf: bytearray | bytes, offset: int, stride: int, dtype: str, count: int = MOTOR_SLOTS
) -> np.ndarray:
    return np.ndarray((count,), dtype=dtype, buffer=buf, offset=offset, strides=(stride,))


@dataclass
class LowCmdView:
    """A decoded ``LowCmd_`` payload."""

    mode_pr: int
    mode_machine: int
    targets: MotorTargets
    motor_reserve: np.ndarray
    reserve: np.ndarray
    crc: int

    @property
    def crc_ok(self) -> bool:
        """Whether ``crc`` is the CRC the robot computes for the rest of the message."""
        rec = _lowcmd_record(self.mode_pr, self.mode_machine, self.targets, self.reserve)
        rec["motor_cmd"]["reserve"] = self.motor_reserve
        return struct_crc(rec) == self.crc


def encode_lowcmd(
    targets: MotorTargets, mode_machine: int, mode_pr: int = MODE_PR, reserve: tuple[int, ...] = (0, 0, 0, 0)
) -> bytes:
    """The serialised ``LowCmd_`` (the bytes ``build_lowcmd(...).serialize()`` gives), CRC filled in."""
    res = np.asarray(reserve, dtype=np.uint32)
    rec = _lowcmd_record(mode_pr, mode_machine, targets, res)
    buf = bytearray(LOWCMD_CDR_SIZE)
    buf[:_H] = CDR_HEADER
    buf[_H], buf[_H + 1] = mode_pr, mode_machine
    modes = rec["motor_cmd"]["mode"]
    for k in range(MOTOR_SLOTS):
        buf[_CMD_MODE[k]] = int(modes[k])
    for name, offset in _CMD_FLOAT.items():
        _strided(buf, offset, _CMD_STRIDE, "<f4")[:] = rec["motor_cmd"][name]
    np.ndarray((4,), "<u4", buf, _CMD_RESERVE)[:] = res
    np.ndarray((1,), "<u4", buf, _CMD_CRC)[0] = struct_crc(rec)
    return bytes(buf)


def decode_lowcmd(payload: bytes) -> LowCmdView:
    """Parse a serialised ``LowCmd_``.

    Raises:
        ValueError: Not a little-endian XCDR1 ``LowCmd_`` of the right size.
    """
    if len(payload) != LOWCMD_CDR_SIZE or payload[:_H] != CDR_HEADER:
        raise ValueError(f"not a LowCmd_ sample ({len(payload)} bytes, header {payload[:_H].hex()})")
    t = MotorTargets(mode=np.frombuffer(payload, np.uint8)[_CMD_MODE].copy())
    for name, offset in _CMD_FLOAT.items():
        setattr(t, name, _strided(payload, offset, _CMD_STRIDE, "<f4").astype(np.float64))
    return LowCmdView(
        mode_pr=payload[_H],
        mode_machine=payload[_H + 1],
        targets=t,
        motor_reserve=_strided(payload, _CMD_MOTOR_RESERVE, _CMD_STRIDE, "<u4").copy(),
        reserve=np.ndarray((4,), "<u4", payload, _CMD_RESERVE).copy(),
        crc=int(np.ndarray((1,), "<u4", payload, _CMD_CRC)[0]),
    )


@dataclass
class LowStateView:
    """A decoded ``LowState_`` payload: the parts the bridge uses, and its CRC check."""

    mode_machine: int
    tick: int
    q: np.ndarray
    dq: np.ndarray
    tau_est: np.ndarray
    quaternion: np.ndarray
    gyroscope: np.ndarray
    accelerometer: np.ndarray
    crc: int
    crc_ok: bool

    def to_state(self, seq: int, hands: np.ndarray, flags: int = 0) -> StateMsg:
        """Our state message (see :func:`lowstate_to_state`, the object version)."""
        idx = list(MOTOR_INDEX)
        return StateMsg(
            seq=seq,
            flags=flags,
            q=self.q[idx],
            dq=self.dq[idx],
            tau_est=self.tau_est[idx],
            imu_quat=self.quaternion.copy(),
            gyro=self.gyroscope.copy(),
            accel=self.accelerometer.copy(),
            hand_state=np.asarray(hands, dtype=np.float64).copy(),
        )


def encode_lowstate(state: StateMsg, tick: int, mode_machine: int, mode_pr: int = MODE_PR) -> bytes:
    """The serialised ``LowState_`` of :func:`build_lowstate`, CRC filled in (the DDS sim robot's)."""
    rec = np.zeros((), dtype=LOWSTATE_DTYPE)
    rec["mode_pr"], rec["mode_machine"], rec["tick"] = mode_pr, mode_machine, tick
    imu = rec["imu_state"]
    imu["quaternion"], imu["gyroscope"], imu["accelerometer"] = state.imu_quat, state.gyro, state.accel
    ms = rec["motor_state"]
    idx = list(MOTOR_INDEX)
    ms["mode"][idx] = MOTOR_MODE_ENABLE
    ms["q"][idx], ms["dq"][idx], ms["tau_est"][idx] = state.q, state.dq, state.tau_est
    buf = bytearray(LOWSTATE_CDR_SIZE)
    buf[:_H] = CDR_HEADER
    o = {k: _H + v for k, v in _ST_OFFSETS.items()}
    buf[o["mode_pr"]], buf[o["mode_machine"]] = mode_pr, mode_machine
    np.ndarray((1,), "<u4", buf, o["tick"])[0] = tick
    for name in ("quaternion", "gyroscope", "accelerometer"):
        np.ndarray((len(imu[name]),), "<f4", buf, o[name])[:] = imu[name]
    for k in range(MOTOR_SLOTS):
        buf[_ST_MODE[k]] = int(ms["mode"][k])
    for name, offset in _ST_FLOAT.items():
        _strided(buf, offset, _STATE_STRIDE, "<f4")[:] = ms[name]
    np.ndarray((1,), "<u4", buf, o["crc"])[0] = struct_crc(rec)
    return bytes(buf)


def decode_lowstate(payload: bytes, check_crc: bool = True) -> LowStateView:
    """Parse a serialised ``LowState_`` (and check its CRC when ``check_crc``).

    Raises:
        ValueError: Not a little-endian XCDR1 ``LowState_`` of the right size.
    """
    if len(payload) != LOWSTATE_CDR_SIZE or payload[:_H] != CDR_HEADER:
        raise ValueError(f"not a LowState_ sample ({len(payload)} bytes, header {payload[:_H].hex()})")
    o = {k: _H + v for k, v in _ST_OFFSETS.items()}
    u4 = lambda off, n=1: np.ndarray((n,), "<u4", payload, off)  # noqa: E731
    f4 = lambda off, n: np.ndarray((n,), "<f4", payload, off).astype(np.float64)  # noqa: E731
    floats = {
        name: _strided(payload, off, _STATE_STRIDE, "<f4").astype(np.float64)
        for name, off in _ST_FLOAT.items()
    }
    crc = int(u4(o["crc"])[0])
    ok = True
    if check_crc:
        rec = np.zeros((), dtype=LOWSTATE_DTYPE)
        rec["version"], rec["mode_pr"], rec["mode_machine"] = (
            u4(o["version"], 2),
            payload[o["mode_pr"]],
            payload[o["mode_machine"]],
        )
        rec["tick"] = u4(o["tick"])[0]
        imu = rec["imu_state"]
        for name, n in (("quaternion", 4), ("gyroscope", 3), ("accelerometer", 3), ("rpy", 3)):
            imu[name] = np.ndarray((n,), "<f4", payload, o[name])
        imu["temperature"] = np.ndarray((1,), "<i2", payload, o["imu_temperature"])[0]
        ms = rec["motor_state"]
        ms["mode"] = np.frombuffer(payload, np.uint8)[_ST_MODE]
        for name, off in _ST_FLOAT.items():
            ms[name] = _strided(payload, off, _STATE_STRIDE, "<f4")
        for name, dtype, n in (("temperature", "<i2", 2), ("vol", "<f4", 1), ("sensor", "<u4", 2)):
            view = np.ndarray(
                (MOTOR_SLOTS, n),
                dtype,
                payload,
                _H + _ST_MOTOR[name],
                (_STATE_STRIDE, np.dtype(dtype).itemsize),
            )
            ms[name] = view if n > 1 else view[:, 0]
        ms["motorstate"] = _strided(payload, _H + _ST_MOTOR["motorstate"], _STATE_STRIDE, "<u4")
        ms["reserve"] = np.ndarray(
            (MOTOR_SLOTS, 4), "<u4", payload, _H + _ST_MOTOR["reserve"], (_STATE_STRIDE, 4)
        )
        rec["wireless_remote"] = np.frombuffer(payload, np.uint8, 40, o["wireless_remote"])
        rec["reserve"] = u4(o["reserve"], 4)
        ok = struct_crc(rec) == crc
    return LowStateView(
        mode_machine=payload[o["mode_machine"]],
        tick=int(u4(o["tick"])[0]),
        q=floats["q"],
        dq=floats["dq"],
        tau_est=floats["tau_est"],
        quaternion=f4(o["quaternion"], 4),
        gyroscope=f4(o["gyroscope"], 3),
        accelerometer=f4(o["accelerometer"], 3),
        crc=crc,
        crc_ok=ok,
    )
