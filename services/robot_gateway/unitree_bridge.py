"""``dreamctl robot-bridge unitree``: a real (or DDS-simulated) G1 behind the gateway.

Toward the gateway the bridge *is* the robot: it publishes our state messages on
``dreamctl/robot/{id}/state`` and takes commands and e-stops on ``.../cmd`` and ``.../estop``
(``protos.robot``). Toward the robot it speaks Unitree SDK2 over Cyclone DDS: ``LowCmd_`` on
``rt/lowcmd`` at ``publish_hz`` (and at once on every accepted gateway command), ``LowState_``
from ``rt/lowstate`` forwarded as states, Inspire hand commands and states with ``hands``
(``unitree_map`` holds the message mapping).

Safety at the bridge, independent of the gateway's:

- **Deadline**: without an accepted gateway command for ``deadline_periods`` gateway periods
  the bridge publishes damping (kp = 0, kd = ``damping_kd``) itself — never the last position
  target — until the next command. Before the first command it publishes damping too.
- **E-stop**: any sample on the e-stop key latches damping, published at once, until a valid
  reset arrives on ``.../reset`` (an operator's, passed on by the gateway; the robot ACL accepts
  it only from ``gateway`` and ``operator``), as the sim robot does. No command clears it.
- **Limits**: a command with a position target outside the joint's range, a torque beyond the
  effort limit or a negative gain is rejected whole (counted in ``limit_rejections``, logged),
  never clipped; the previous command keeps its deadline.
- **Model check**: nothing is forwarded or published until a ``LowState_`` (with a valid CRC
  when ``check_state_crc``) reports the configured ``mode_machine``; a mismatch refuses the start.
- **Dry run**: everything but the DDS writes; what would be sent is logged once a second.
"""

from __future__ import annotations

import gc
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict
from unitree_dds_wrapper.idl.unitree_go.msg.dds_ import MotorCmds_, MotorStates_
from unitree_dds_wrapper.idl.unitree_hg.msg.dds_ import LowCmd_, LowState_

from protos.embodiment import G1Embodiment, g1
from protos.errors import InvalidInput
from protos.policy import CONTROL_HZ
from protos.robot import (
    CMD_FLAG_DAMPING,
    STATE_FLAG_DAMPING,
    CommandMsg,
    MessageDecoder,
    RobotKeys,
    check_robot_id,
    decode_command,
    decode_estop,
    decode_reset,
    encode_state,
)
from services.common.settings import CommonSettings
from services.robot_gateway import unitree_map as um
from services.robot_gateway.dds_io import MAX_DOMAIN_ID, DdsLink
from services.robot_gateway.scheduler import DeadlineScheduler
from services.robot_gateway.zenoh_io import STATE_QOS, subscribe_bytes

__all__ = ["BridgeSettings", "UnitreeBridge", "write_stats"]

logger = logging.getLogger(__name__)

_RING = 4096


class BridgeSettings(CommonSettings):
    """Settings of ``dreamctl robot-bridge unitree``; each reads ``DREAMCTL_BRIDGE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="DREAMCTL_BRIDGE_")

    robot_id: str = "g1"
    """Zenoh keys ``dreamctl/robot/{robot_id}/*`` the bridge serves as the robot."""
    dds_domain: int = Field(default=0, ge=0, le=MAX_DOMAIN_ID)
    """DDS domain of the robot (Unitree SDK2: 0 on the robot's network)."""
    dds_interface: str | None = None
    """Network interface on the robot's network (192.168.123.0/24), e.g. ``enp3s0``; None: Cyclone's
    config (``CYCLONEDDS_URI``)."""
    mode_machine: int = Field(default=um.MODE_MACHINE["g1_29dof_rev_1_0"], ge=0, le=255)
    """The model the robot must report in ``LowState_.mode_machine`` before anything is sent
    (5: ``g1_29dof_rev_1_0``, the model our policies are trained on; 6: lock-waist)."""
    lock_waist: bool = True
    """27-DoF mode: hold waist roll/pitch at 0 with ``LOCKED_KP``/``LOCKED_KD`` (paper §III-C)."""
    publish_hz: float = Field(default=500.0, gt=0, le=2000)
    """``LowCmd_`` rate, Hz: the G1's low-level rate (unitree_sdk2 G1 examples: 2 ms)."""
    gateway_hz: float = Field(default=CONTROL_HZ, gt=0, le=1000)
    """Rate the gateway commands at, Hz (its control rate)."""
    deadline_periods: float = Field(default=3.0, gt=0)
    """Gateway periods without an accepted command before the bridge damps (the gateway's
    watchdog default: 3)."""
    damping_kd: float = Field(default=8.0, gt=0)
    """kd of the bridge's damping command, N·m·s/rad (unitree_rl_gym ``create_damping_cmd``: 8)."""
    hands: Literal["none", "inspire"] = "none"
    """Hands to drive: ``inspire`` on ``rt/inspire/cmd``/``rt/inspire/state``; ``none`` (the
    G1's rubber hands): the hand state echoes the last hand command."""
    check_state_crc: bool = True
    """Drop a ``LowState_`` whose CRC (same struct rule as the command's) does not match."""
    dry_run: bool = False
    """Log what would be sent instead of publishing on DDS."""
    latency_tag: bool = False
    """Write the state tick and command seq into ``LowCmd_.reserve[0:2]`` (sim and benchmark only)."""
    start_timeout_s: float = Field(default=10.0, gt=0)
    """How long the start waits for a valid ``LowState_``, s."""

    @field_validator("robot_id")
    @classmethod
    def _robot_id(cls, value: str) -> str:
        return check_robot_id(value)

    @property
    def deadline_ns(self) -> int:
        """Command age that triggers damping, ns."""
        return round(self.deadline_periods / self.gateway_hz * 1e9)


class UnitreeBridge:
    """Gateway protocol on Zenoh ↔ Unitree SDK2 on DDS, with its own safety layer."""

    def __init__(
        self,
        settings: BridgeSettings,
        session: zenoh.Session,
        robot: G1Embodiment | None = None,
        link: DdsLink | None = None,
    ) -> None:
        """Join the DDS domain and declare the Zenoh entities; :meth:`start` checks the robot.

        Args:
            settings: Bridge settings.
            session: An open Zenoh session (not closed by :meth:`close`).
            robot: The embodiment whose limits are enforced (default ``g1()``).
            link: A DDS participant to use (default: one on ``settings.dds_domain``).
        """
        self.settings = settings
        self.robot = robot or g1()
        self.keys = RobotKeys(settings.robot_id)
        self.link = link or DdsLink(settings.dds_domain, settings.dds_interface)
        self.ready = False
        """The robot's model was checked; states flow and commands are published."""
        self.model_fault = False
        """The robot reported another ``mode_machine`` after the start: damping until restarted."""
        self.mode_machine_seen: int | None = None
        self.lowstates = 0
        self.state_crc_errors = 0
        self.state_decode_errors = 0
        """``LowState_`` samples that are not the expected encoding (size, header)."""
        self.mode_machine_errors = 0
        self.tick_gaps = 0
        """``LowState_`` lost, from gaps in ``tick`` (meaningful where tick counts states, as in the sim)."""
        self.states_forwarded = 0
        self.limit_rejections = 0
        self.last_rejection: str | None = None
        self.commands_accepted = 0
        self.commands_missed = 0
        """Gateway commands lost on Zenoh (gaps in their ``seq``)."""
        self.lowcmds_sent = 0
        self.damping_sent = 0
        self.deadline_trips = 0
        """Times the bridge went to damping because the gateway's commands stopped."""
        self.estops = 0
        self.hand_commands_sent = 0
        self.dry_run_logged = 0
        self.cmd_decoder = MessageDecoder("command", decode_command)
        self.estop_decoder = MessageDecoder("estop", decode_estop)
        self.reset_decoder = MessageDecoder("reset", decode_reset)
        self.resets = 0
        """Valid resets received (each clears the e-stop latch)."""
        self._lock = threading.RLock()
        self._cmd: tuple[CommandMsg, int] | None = None
        self._estopped = False
        self._damping = True
        self._last_seq = 0
        self._last_tick: int | None = None
        self._q_meas: np.ndarray | None = None
        self._hands = np.zeros(2)
        self._seq_tick = np.zeros((_RING, 2), dtype=np.int64)
        self._seq = 0
        self._next_dry_log = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.scheduler = DeadlineScheduler(1.0 / settings.publish_hz, spin_s=100e-6, window=20000)
        dry = settings.dry_run
        self._lowcmd_writer = None if dry else self.link.raw_writer(um.LOWCMD_TOPIC, LowCmd_)
        self._hand_writer = None
        if settings.hands == "inspire":
            self._hand_writer = None if dry else self.link.writer(um.INSPIRE_CMD_TOPIC, MotorCmds_)
            self.link.reader(um.INSPIRE_STATE_TOPIC, MotorStates_, self._on_hand_state)
        self.link.raw_reader(um.LOWSTATE_TOPIC, LowState_, self._on_lowstate)
        self._session = session
        self._pub_lock = threading.Lock()
        """Held around every state put and by ``close``: the DDS listener thread must not put while
        the publisher is undeclared (zenoh raises ``Already borrowed``)."""
        self._closed = False
        self._state_pub = session.declare_publisher(self.keys.state, **STATE_QOS)
        self._subs = [
            subscribe_bytes(session, self.keys.cmd, self._on_cmd),
            subscribe_bytes(session, self.keys.estop, self._on_estop),
            subscribe_bytes(session, self.keys.reset, self._on_reset),
        ]

    # ------------------------------------------------------------------ DDS side (listener thread)

    def _on_lowstate(self, payload: bytes) -> None:
        try:
            msg = um.decode_lowstate(payload, self.settings.check_state_crc)
        except ValueError as exc:
            self.state_decode_errors += 1
            if self.state_decode_errors == 1:
                logger.warning("LowState_ sample dropped: %s", exc)
            return
        if not msg.crc_ok:
            self.state_crc_errors += 1
            if self.state_crc_errors == 1 or self.state_crc_errors % 500 == 0:
                logger.warning("LowState_ #%d with a bad CRC dropped", self.state_crc_errors)
            return
        self.lowstates += 1
        self.mode_machine_seen = int(msg.mode_machine)
        if msg.mode_machine != self.settings.mode_machine:
            self.mode_machine_errors += 1
            if self.ready and not self.model_fault:  # the model changed under us: damping for good
                logger.error("robot now reports mode_machine %d: damping until restarted", msg.mode_machine)
                with self._lock:
                    self.model_fault = True
                    self._send(time.monotonic_ns())
            return
        tick = int(msg.tick)
        if self._last_tick is not None and tick > self._last_tick + 1:
            self.tick_gaps += tick - self._last_tick - 1
        self._last_tick = tick
        if not self.ready:
            return
        state = msg.to_state(0, self._hands, STATE_FLAG_DAMPING if self._damping else 0)
        with self._lock:
            self._seq += 1
            state.seq = self._seq
            self._seq_tick[self._seq % _RING] = (self._seq, tick)
            self._q_meas = state.q
        with self._pub_lock:
            if self._closed:
                return
            self._state_pub.put(encode_state(state))
        self.states_forwarded += 1

    def _on_hand_state(self, msg: MotorStates_) -> None:
        try:
            self._hands = um.hand_state(msg)
        except ValueError as exc:
            logger.warning("Inspire state ignored: %s", exc)

    # ------------------------------------------------------------------ Zenoh side

    def _on_cmd(self, payload: bytes) -> None:
        rx = time.monotonic_ns()
        cmd = self.cmd_decoder.decode(payload)
        if cmd is None:
            return
        if self._last_seq and cmd.seq > self._last_seq + 1:
            self.commands_missed += cmd.seq - self._last_seq - 1
        self._last_seq = cmd.seq
        violations = um.limit_violations(cmd, self.robot)
        if violations:
            self.limit_rejections += 1
            self.last_rejection = "; ".join(violations[:3])
            if self.limit_rejections == 1 or self.limit_rejections % 50 == 0:
                logger.warning(
                    "command %d rejected (#%d): %s", cmd.seq, self.limit_rejections, self.last_rejection
                )
            return
        with self._lock:
            self._cmd = (cmd, rx)
            self.commands_accepted += 1
            if self.ready:
                self._send(rx)
        if self.settings.hands == "none":
            self._hands = np.clip(cmd.hand_cmd, 0.0, 1.0)
        elif self.ready:
            self._send_hands(cmd.hand_cmd)

    def _on_estop(self, payload: bytes) -> None:
        self.estop_decoder.decode(payload)  # malformed or not, a sample here is a stop
        with self._lock:
            self.estops += 1
            self._estopped = True
            if self.ready:
                self._send(time.monotonic_ns())
        logger.warning("e-stop: damping until an operator reset")

    def _on_reset(self, payload: bytes) -> None:
        msg = self.reset_decoder.decode(payload)
        if msg is None:  # malformed: counted; the latch holds
            return
        with self._lock:
            self.resets += 1
            self._estopped = False
        logger.warning("reset from %s: e-stop latch cleared", msg.source)

    # ------------------------------------------------------------------ publishing

    def _send(self, now_ns: int) -> None:
        """Publish the ``LowCmd_`` due now: the fresh gateway command, else damping."""
        s = self.settings
        with self._lock:
            cmd = self._cmd
            fresh = cmd is not None and now_ns - cmd[1] <= s.deadline_ns
            reserve = (0, 0, 0, 0)
            if fresh and not self._estopped and not self.model_fault:
                assert cmd is not None
                targets = um.command_targets(cmd[0], s.lock_waist)
                damping = bool(cmd[0].flags & CMD_FLAG_DAMPING)
                if s.latency_tag:
                    seq, tick = self._seq_tick[cmd[0].state_seq % _RING]
                    reserve = (int(tick) if seq == cmd[0].state_seq else 0, cmd[0].seq, 0, 0)
            else:
                if cmd is not None and not self._damping and not self._estopped and not self.model_fault:
                    self.deadline_trips += 1
                    age = (now_ns - cmd[1]) / 1e6
                    logger.warning("no gateway command for %.1f ms: damping", age)
                targets = um.damping_targets(s.damping_kd, self._q_meas)
                damping = True
            self._damping = damping
            msg = um.encode_lowcmd(targets, s.mode_machine, reserve=reserve)
            self.lowcmds_sent += 1
            self.damping_sent += damping
            if self._lowcmd_writer is not None:
                self._lowcmd_writer.write(msg)
            elif now_ns >= self._next_dry_log:
                self._next_dry_log = now_ns + 1_000_000_000
                self.dry_run_logged += 1
                logger.info(
                    "dry run: would send LowCmd_ %s q=%s kp=%s kd=%s",
                    "damping" if damping else "command",
                    np.round(targets.body("q"), 3).tolist(),
                    np.round(targets.body("kp"), 1).tolist(),
                    np.round(targets.body("kd"), 2).tolist(),
                )

    def _send_hands(self, closure: np.ndarray) -> None:
        msg = um.hand_command(closure)
        self.hand_commands_sent += 1
        if self._hand_writer is not None:
            self._hand_writer.write(msg)

    # ------------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float | None = None) -> int:
        """Wait for the robot's state, check its model, then start publishing (damping first).

        Returns:
            The ``mode_machine`` the robot reported.

        Raises:
            InvalidInput: No valid ``LowState_`` within the timeout (``dds``), or a robot of
                another model (``mode_machine``).
        """
        timeout = self.settings.start_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while self.mode_machine_seen is None:
            if time.monotonic() > deadline:
                crc = f" ({self.state_crc_errors} failed the CRC)" if self.state_crc_errors else ""
                raise InvalidInput(
                    "dds",
                    f"no valid LowState_ on {um.LOWSTATE_TOPIC} within {timeout:g} s{crc}: check the "
                    f"network interface and DDS domain {self.settings.dds_domain}",
                )
            time.sleep(0.01)
        seen = self.mode_machine_seen
        if seen != self.settings.mode_machine:
            raise InvalidInput(
                "mode_machine",
                f"robot reports {seen}, configured {self.settings.mode_machine}: refusing to start",
            )
        self.ready = True
        logger.info("robot mode_machine %d matches; publishing %s", seen, um.LOWCMD_TOPIC)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="bridge-lowcmd", daemon=True)
        self._thread.start()
        return seen

    def _run(self) -> None:
        sys.setswitchinterval(500e-6)
        gc.collect()
        gc.freeze()
        sched = self.scheduler
        sched.start()
        while not self._stop.is_set():
            sched.wait()
            try:
                self._send(time.monotonic_ns())
            except Exception:  # keep publishing: the next period sends damping if this one failed
                logger.exception("LowCmd_ publish failed")
            sched.done()

    def stop(self) -> None:
        """Stop the publishing loop (the robot's own timeout then takes over)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def close(self) -> None:
        """Stop, undeclare the Zenoh entities, leave the DDS domain (the session stays open)."""
        self.stop()
        with self._pub_lock:  # no state put is in flight after this, and none starts
            self._closed = True
        for sub in self._subs:
            sub.undeclare()
        self._state_pub.undeclare()
        self.link.close()

    def stats(self) -> dict[str, Any]:
        """Counters of both sides and of the safety layer."""
        return {
            "mode_machine": self.mode_machine_seen,
            "lowstates": self.lowstates,
            "state_crc_errors": self.state_crc_errors,
            "state_decode_errors": self.state_decode_errors,
            "mode_machine_errors": self.mode_machine_errors,
            "model_fault": self.model_fault,
            "tick_gaps": self.tick_gaps,
            "states_forwarded": self.states_forwarded,
            "commands_accepted": self.commands_accepted,
            "commands_missed": self.commands_missed,
            "command_decode_errors": dict(self.cmd_decoder.errors),
            "limit_rejections": self.limit_rejections,
            "last_rejection": self.last_rejection,
            "lowcmds_sent": self.lowcmds_sent,
            "damping_sent": self.damping_sent,
            "deadline_trips": self.deadline_trips,
            "estops": self.estops,
            "resets": self.resets,
            "hand_commands_sent": self.hand_commands_sent,
            "dry_run": self.settings.dry_run,
            "publish_overruns": self.scheduler.stats.overruns,
        }


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Write the stats as JSON (for the benchmark)."""
    path.write_text(json.dumps(stats, indent=2) + "\n")
