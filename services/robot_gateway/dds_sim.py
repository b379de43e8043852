"""``dreamctl sim-robot --dds``: the MuJoCo sim robot speaking Unitree SDK2 DDS, like unitree_mujoco.

The same :class:`~services.robot_gateway.sim_robot.SimRobot` physics (PD at the physics rate,
damping without a fresh command), but its I/O is ``LowState_`` on ``rt/lowstate`` and
``LowCmd_`` on ``rt/lowcmd`` on a local DDS domain (and, with ``hands``, the Inspire hand topics),
so the chain gateway → Zenoh → bridge → DDS → MuJoCo runs without hardware.

Every command's CRC is checked the way the robot checks it (:func:`unitree_map.decode_lowcmd`);
a bad one is counted in ``crc_errors`` and dropped: it never reaches the motors. So is a command
for another ``mode_machine`` (``mode_machine_errors``). ``LowState_.tick`` counts states from 1.

Latency (for ``dreamctl bench bridge``): a bridge run with ``latency_tag`` writes the tick of the
state a command was computed from into ``LowCmd_.reserve[0]`` and the gateway's command ``seq``
into ``reserve[1]``; the first ``LowCmd_`` of each new ``seq`` gives receive time − send time of
that state, both on this process's monotonic clock, and gaps in ``seq`` count lost commands.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from unitree_dds_wrapper.idl.unitree_go.msg.dds_ import MotorCmds_, MotorState_, MotorStates_
from unitree_dds_wrapper.idl.unitree_hg.msg.dds_ import LowCmd_, LowState_

from protos.errors import InvalidInput
from protos.robot import CMD_FLAG_DAMPING, CommandMsg
from services.common.g1_scene import PHYSICS_HZ
from services.robot_gateway import unitree_map as um
from services.robot_gateway.dds_io import DdsLink
from services.robot_gateway.scheduler import DeadlineScheduler, percentile_ms
from services.robot_gateway.sim_robot import SimRobot

__all__ = ["DdsSimConfig", "DdsSimRobot"]

logger = logging.getLogger(__name__)

_RING = 4096


@dataclass(frozen=True)
class DdsSimConfig:
    """Options of ``dreamctl sim-robot --dds``.

    Attributes:
        task: Scene (``sim_robot.SCENES``).
        physics_hz: Physics and PD rate, Hz.
        state_hz: ``LowState_`` rate, Hz; must divide ``physics_hz`` (the G1: 500).
        damping_kd: kd of the robot's own damping mode.
        cmd_timeout_s: Commands older than this are ignored (damping).
        harness: Fix the pelvis in the world (bring-up gantry).
        hold_s: Hold the pelvis until this long after the first command (``SimRobot``).
        spin_us: Busy-wait before each physics deadline, µs.
        dds_domain: DDS domain id.
        dds_interface: Network interface for DDS (None: Cyclone's config).
        mode_machine: The model this robot reports in ``LowState_.mode_machine`` (and accepts).
        hands: Simulate Inspire hands on ``rt/inspire/cmd`` / ``rt/inspire/state``.
    """

    task: str = "none"
    physics_hz: float = PHYSICS_HZ
    state_hz: float = PHYSICS_HZ
    damping_kd: float = 8.0
    cmd_timeout_s: float = 0.1
    harness: bool = False
    hold_s: float | None = None
    spin_us: float = 100.0
    dds_domain: int = 0
    dds_interface: str | None = None
    mode_machine: int = um.MODE_MACHINE["g1_29dof_rev_1_0"]
    hands: bool = False


class DdsSimRobot:
    """The simulated G1 on a DDS domain."""

    def __init__(self, config: DdsSimConfig) -> None:
        """Build the simulation and join the DDS domain.

        Raises:
            InvalidInput: ``state_hz`` does not divide ``physics_hz``, a bad task or DDS setting.
        """
        ratio = config.physics_hz / config.state_hz if config.state_hz > 0 else 0.0
        if config.state_hz <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise InvalidInput(
                "state_hz", f"must divide physics_hz ({config.physics_hz}), got {config.state_hz}"
            )
        self.config = config
        self.sim = SimRobot(
            config.task,
            config.physics_hz,
            config.damping_kd,
            config.cmd_timeout_s,
            harness=config.harness,
            hold_s=config.hold_s,
        )
        self.every = round(ratio)
        self.scheduler = DeadlineScheduler(
            1.0 / config.physics_hz, spin_s=config.spin_us * 1e-6, window=20000
        )
        self.crc_errors = 0
        """Commands dropped for a CRC mismatch."""
        self.mode_machine_errors = 0
        """Commands dropped for naming another ``mode_machine``."""
        self.decode_errors = 0
        """Samples on ``rt/lowcmd`` that are not a ``LowCmd_`` encoding we read (size, header)."""
        self.commands_received = 0
        """``LowCmd_`` samples received (any)."""
        self.commands_applied = 0
        """``LowCmd_`` samples that reached the motors."""
        self.commands_missed = 0
        """Tagged gateway commands lost between gateway and here (gaps in ``reserve[1]``)."""
        self.tagged = 0
        """Distinct tagged gateway commands received."""
        self.hand_commands = 0
        self.states_sent = 0
        self.latency_ns: list[int] = []
        self._tx_tick = np.zeros(_RING, dtype=np.int64)
        self._tx_ns = np.zeros(_RING, dtype=np.int64)
        self._last_tag = 0
        self._first_rx_ns: int | None = None
        self._last_rx_ns: int | None = None
        self._hand_cmd = np.zeros(2)
        self._stop = threading.Event()
        self.link = DdsLink(config.dds_domain, config.dds_interface)
        self._state_writer = self.link.raw_writer(um.LOWSTATE_TOPIC, LowState_)
        self.link.raw_reader(um.LOWCMD_TOPIC, LowCmd_, self._on_lowcmd)
        self._hand_writer = None
        if config.hands:
            self._hand_writer = self.link.writer(um.INSPIRE_STATE_TOPIC, MotorStates_)
            self.link.reader(um.INSPIRE_CMD_TOPIC, MotorCmds_, self._on_hand_cmd)

    def _on_lowcmd(self, payload: bytes) -> None:
        rx = time.monotonic_ns()
        self.commands_received += 1
        try:
            msg = um.decode_lowcmd(payload)
        except ValueError as exc:
            self.decode_errors += 1
            logger.warning("LowCmd_ sample dropped: %s", exc)
            return
        targets = msg.targets
        if not msg.crc_ok:
            self.crc_errors += 1
            if self.crc_errors == 1 or self.crc_errors % 100 == 0:
                logger.warning("LowCmd_ #%d with a bad CRC dropped", self.crc_errors)
            return
        if msg.mode_machine != self.config.mode_machine:
            self.mode_machine_errors += 1
            if self.mode_machine_errors == 1:
                logger.warning(
                    "LowCmd_ for mode_machine %d dropped (this robot is %d)",
                    msg.mode_machine,
                    self.config.mode_machine,
                )
            return
        tick, tag = int(msg.reserve[0]), int(msg.reserve[1])
        if tag and tag != self._last_tag:
            if self._last_tag and tag > self._last_tag + 1:
                self.commands_missed += tag - self._last_tag - 1
            self._last_tag = tag
            self.tagged += 1
            slot = tick % _RING
            if tick and self._tx_tick[slot] == tick:
                self.latency_ns.append(rx - int(self._tx_ns[slot]))
        kp, kd = targets.body("kp"), targets.body("kd")
        damping = not kp.any() and bool(kd.any())
        cmd = CommandMsg(
            flags=CMD_FLAG_DAMPING if damping else 0,
            q=targets.body("q"),
            dq=targets.body("dq"),
            tau=targets.body("tau"),
            kp=kp,
            kd=kd,
            hand_cmd=self._hand_cmd.copy(),
        )
        self.sim.apply(cmd, rx)
        self.commands_applied += 1
        self._first_rx_ns = self._first_rx_ns or rx
        self._last_rx_ns = rx

    def _on_hand_cmd(self, msg: MotorCmds_) -> None:
        try:
            self._hand_cmd = um.hand_state(msg)
        except ValueError as exc:
            logger.warning("Inspire command refused: %s", exc)
            return
        self.hand_commands += 1

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Simulate in real time until :meth:`stop` or ``duration_s``; returns :meth:`stats`."""
        sched, sim, tick = self.scheduler, self.sim, 0
        sys.setswitchinterval(500e-6)
        gc.collect()
        gc.freeze()
        sched.start()
        end = None if duration_s is None else time.monotonic_ns() + round(duration_s * 1e9)
        logger.info(
            "DDS sim robot (%s, mode_machine %d) on domain %d at %g Hz",
            self.config.task,
            self.config.mode_machine,
            self.config.dds_domain,
            self.config.physics_hz,
        )
        while not self._stop.is_set() and (end is None or time.monotonic_ns() < end):
            sched.wait()
            sim.step(sched.tick_deadline_ns)
            if sched.stats.ticks % self.every == 0:
                tick += 1
                msg = um.encode_lowstate(sim.state(tick), tick, self.config.mode_machine)
                self._tx_tick[tick % _RING], self._tx_ns[tick % _RING] = tick, time.monotonic_ns()
                self._state_writer.write(msg)
                self.states_sent = tick
                if self._hand_writer is not None:
                    self._hand_writer.write(self._hand_state_msg())
            sched.done()
        return self.stats()

    def _hand_state_msg(self) -> MotorStates_:
        left, right = (float(1.0 - c) for c in self.sim.hand_state)
        states = [MotorState_() for _ in range(um.INSPIRE_MOTORS)]
        for i in um.INSPIRE_RIGHT:
            states[i].q = right
        for i in um.INSPIRE_LEFT:
            states[i].q = left
        return MotorStates_(states=states)

    def stats(self) -> dict[str, Any]:
        """What the robot measured: latency, rates, CRC errors, lost commands."""
        lat, st = self.latency_ns, self.scheduler.stats
        span = (self._last_rx_ns - self._first_rx_ns) / 1e9 if self._first_rx_ns and self._last_rx_ns else 0.0
        return {
            "states_sent": self.states_sent,
            "commands_received": self.commands_received,
            "commands_applied": self.commands_applied,
            "commands_missed": self.commands_missed,
            "crc_errors": self.crc_errors,
            "decode_errors": self.decode_errors,
            "mode_machine_errors": self.mode_machine_errors,
            "tagged_commands": self.tagged,
            "hand_commands": self.hand_commands,
            "lowcmd_rate_hz": round(self.commands_applied / span, 3) if span > 0 else 0.0,
            "tagged_rate_hz": round(self.tagged / span, 3) if span > 0 else 0.0,
            "latency_samples": len(lat),
            "latency_p50_ms": percentile_ms(lat, 50),
            "latency_p99_ms": percentile_ms(lat, 99),
            "latency_max_ms": max(lat) / 1e6 if lat else 0.0,
            "physics_jitter_p99_ms": percentile_ms(st.jitter_ns, 99),
            "physics_overruns": st.overruns,
        }

    def close(self) -> None:
        """Leave the DDS domain."""
        self.link.close()
