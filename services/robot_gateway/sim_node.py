"""Run a :class:`~services.robot_gateway.sim_robot.SimRobot` in real time on Zenoh.

Physics runs on an absolute-deadline scheduler at ``physics_hz``; the state is published every
``physics_hz / state_hz`` steps right after the step. Commands arriving on ``cmd`` replace the
latest command; any sample on ``estop`` latches the robot's damping mode until a valid
:class:`~protos.robot.ResetMsg` arrives on ``reset`` (never cleared by a command); a task command on
``task`` (JSON ``TaskCommand``, sent by the gateway at each accepted start) places the scene's
task object at its ``target_pos`` (start frame = the sim world). The node also
measures what the robot sees: state→command latency (receive time of a command minus the send
time of the state it names in ``state_seq``, both on this process's monotonic clock) and
commands lost in transit (gaps in the command ``seq``).
"""

from __future__ import annotations

import gc
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protos.errors import InvalidInput
from protos.robot import MessageDecoder, RobotKeys, decode_command, decode_estop, decode_reset, encode_state
from protos.task_command import TaskCommand
from services.common.g1_scene import PHYSICS_HZ
from services.robot_gateway.scheduler import DeadlineScheduler, percentile_ms
from services.robot_gateway.sim_robot import SimRobot, VideoRecorder
from services.robot_gateway.zenoh_io import STATE_QOS, subscribe_bytes

__all__ = ["SimNodeConfig", "SimRobotNode"]

logger = logging.getLogger(__name__)

_RING = 4096


@dataclass(frozen=True)
class SimNodeConfig:
    """Options of ``dreamctl sim-robot``.

    Attributes:
        robot_id: Keys ``dreamctl/robot/{robot_id}/*``.
        task: Scene (``sim_robot.SCENES``).
        physics_hz: Physics and PD rate, Hz (default: the trainer's, ``g1_scene.PHYSICS_HZ``).
        state_hz: State publication rate, Hz; must divide ``physics_hz``.
        damping_kd: kd of the robot's damping mode.
        cmd_timeout_s: Commands older than this are ignored (damping).
        harness: Fix the pelvis in the world (bring-up gantry).
        spin_us: Busy-wait before each physics deadline, µs.
        video: Optional ``.gif`` to render the commanded part of the run into (from the first
            command received on).
        video_fps: Frame rate of that GIF.
        hold_s: Hold the pelvis until this long after the first command (``SimRobot``).
    """

    robot_id: str = "g1"
    task: str = "none"
    physics_hz: float = PHYSICS_HZ
    state_hz: float = PHYSICS_HZ
    damping_kd: float = 8.0
    cmd_timeout_s: float = 0.1
    harness: bool = False
    spin_us: float = 100.0
    video: Path | None = None
    video_fps: float = 25.0
    hold_s: float | None = None


class SimRobotNode:
    """The simulated robot on the network."""

    def __init__(self, config: SimNodeConfig, session: zenoh.Session) -> None:
        """Build the simulation and declare the Zenoh entities.

        Raises:
            InvalidInput: ``state_hz`` does not divide ``physics_hz``, or a bad task.
        """
        ratio = config.physics_hz / config.state_hz
        if config.state_hz <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise InvalidInput(
                "state_hz", f"must divide physics_hz ({config.physics_hz}), got {config.state_hz}"
            )
        self.config = config
        self.keys = RobotKeys(config.robot_id)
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
        self.cmd_decoder = MessageDecoder("command", decode_command)
        self.estop_decoder = MessageDecoder("estop", decode_estop)
        self.reset_decoder = MessageDecoder("reset", decode_reset)
        self.estops = 0
        self.resets = 0
        """Valid reset messages received (each clears the e-stop latch)."""
        self.tasks_placed = 0
        """Task commands whose target was placed."""
        self.task_errors = 0
        """Task commands refused (malformed, or a target for a scene without a movable object)."""
        self.states_sent = 0
        self.commands_missed = 0
        self.latency_ns: list[int] = []
        self._tx_seq = np.zeros(_RING, dtype=np.int64)
        self._tx_ns = np.zeros(_RING, dtype=np.int64)
        self._last_cmd_seq = 0
        self._stop = threading.Event()
        self._pub = session.declare_publisher(self.keys.state, **STATE_QOS)
        self._subs = [
            subscribe_bytes(session, self.keys.cmd, self._on_cmd),
            subscribe_bytes(session, self.keys.estop, self._on_estop),
            subscribe_bytes(session, self.keys.task, self._on_task),
            subscribe_bytes(session, self.keys.reset, self._on_reset),
        ]
        self.video = VideoRecorder(self.sim, config.video, fps=config.video_fps) if config.video else None

    def _on_cmd(self, payload: bytes) -> None:
        rx = time.monotonic_ns()
        msg = self.cmd_decoder.decode(payload)
        if msg is None:
            return
        if self._last_cmd_seq and msg.seq > self._last_cmd_seq + 1:
            self.commands_missed += msg.seq - self._last_cmd_seq - 1
        self._last_cmd_seq = msg.seq
        slot = msg.state_seq % _RING
        if msg.state_seq and self._tx_seq[slot] == msg.state_seq:
            self.latency_ns.append(rx - int(self._tx_ns[slot]))
        self.sim.apply(msg, rx)

    def _on_estop(self, payload: bytes) -> None:
        self.estop_decoder.decode(payload)  # malformed or not, a sample here is a stop
        self.estops += 1
        self.sim.estop()
        logger.warning("e-stop received: damping until an operator reset")

    def _on_reset(self, payload: bytes) -> None:
        msg = self.reset_decoder.decode(payload)
        if msg is None:  # malformed: counted; the latch holds
            return
        self.resets += 1
        self.sim.clear_estop()
        logger.warning("reset from %s: e-stop latch cleared", msg.source)

    def _on_task(self, payload: bytes) -> None:
        try:
            command = TaskCommand.model_validate_json(payload)
            if command.target_pos is not None:
                self.sim.place_target(np.asarray(command.target_pos))
        except ValueError as exc:  # pydantic's ValidationError and InvalidInput are ValueErrors
            self.task_errors += 1
            logger.warning("task command refused: %s", exc)
            return
        if command.target_pos is not None:
            self.tasks_placed += 1
            logger.info("task object placed at %s (start frame)", command.target_pos)

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Simulate in real time until :meth:`stop` or ``duration_s``; returns :meth:`stats`."""
        sched, sim, seq = self.scheduler, self.sim, 0
        sys.setswitchinterval(500e-6)  # the Zenoh callback thread must not delay a step by 5 ms
        gc.collect()
        gc.freeze()  # keep full collections of start-up objects out of the physics loop
        sched.start()
        end = None if duration_s is None else time.monotonic_ns() + round(duration_s * 1e9)
        logger.info(
            "sim robot %s (%s) running at %g Hz", self.keys.robot_id, self.config.task, self.config.physics_hz
        )
        while not self._stop.is_set() and (end is None or time.monotonic_ns() < end):
            sched.wait()
            sim.step(sched.tick_deadline_ns)
            if self.video is not None and self._last_cmd_seq:  # the commanded part of the run
                self.video.capture(sched.tick_deadline_ns)
            if sched.stats.ticks % self.every == 0:
                seq += 1
                payload = encode_state(sim.state(seq))
                tx = time.monotonic_ns()
                self._tx_seq[seq % _RING], self._tx_ns[seq % _RING] = seq, tx
                self._pub.put(payload)
                self.states_sent = seq
            sched.done()
        if self.video is not None:
            self.video.close()
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """What the robot measured: latency, loop timing, counts."""
        st = self.scheduler.stats
        lat = self.latency_ns
        return {
            "states_sent": self.states_sent,
            "commands_received": self.cmd_decoder.accepted,
            "commands_missed": self.commands_missed,
            "command_decode_errors": dict(self.cmd_decoder.errors),
            "estops": self.estops,
            "resets": self.resets,
            "estopped": self.sim.estopped,
            "reset_decode_errors": dict(self.reset_decoder.errors),
            "tasks_placed": self.tasks_placed,
            "task_errors": self.task_errors,
            "latency_samples": len(lat),
            "latency_p50_ms": percentile_ms(lat, 50),
            "latency_p99_ms": percentile_ms(lat, 99),
            "latency_max_ms": max(lat) / 1e6 if lat else 0.0,
            "physics_jitter_p99_ms": percentile_ms(st.jitter_ns, 99),
            "physics_overruns": st.overruns,
        }

    def close(self) -> None:
        """Undeclare the Zenoh entities."""
        for sub in self._subs:
            sub.undeclare()
        self._pub.undeclare()


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Write the stats as JSON (for the benchmark)."""
    path.write_text(json.dumps(stats, indent=2) + "\n")
