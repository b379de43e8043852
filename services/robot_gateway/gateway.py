"""The gateway's control loop: a state machine on an absolute-deadline 50 Hz scheduler.

Modes (``protos.robot.GatewayMode``)::

    idle ──start──► ramp_in ──(ramp_in_s)──► running ──stop / source done──► ramp_out
      │                │                        │                               │ (ramp_out_s)
      └──── e-stop, stale state, seq gap, tilt, policy NaN (from any active mode) ──► damping
                                   damping ──start (fresh state, not fallen)──► ramp_in

``idle`` sends nothing; ``damping`` sends the damping command (kp = 0, kd = ``damping_kd``)
every period. Leaving ``damping`` needs fresh state *and* a new start request. E-stop (Zenoh
or HTTP) publishes the damping command at once, from the caller's thread, passes the e-stop on
to the robot side (``estop`` key, source ``gw:<origin>``; one received with a ``gw:`` source is
not passed on again) and latches: every start is refused until an operator reset
(``POST /v1/control/reset`` or a :class:`~protos.robot.ResetMsg` on the ``reset`` key, which the
gateway ACL accepts only from ``operator``), which the gateway passes on to the robot side's
latch. No command, damping or not, clears a latch. The watchdog also
wakes the loop between periods at the instant the state goes stale, so damping follows a
dead stream within the watchdog threshold, not a period later.

Task commands (``protos.task_command``): a start may carry a :class:`TaskCommand` (HTTP body or
the Zenoh ``start`` key). It is validated against the loaded policy's ``task_command`` spec
before anything moves (a bad one is refused and the mode is unchanged); an accepted one is
published on ``dreamctl/robot/{id}/task`` (reliable) before the ramp-in, so the robot side places
the task's object while the robot ramps in, and the policy's episode clock restarts: t = 0 at the
first ``running`` tick, +1/control_hz per tick.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from pydantic import ValidationError

from protos.api_gateway import GatewayMode, GatewayStatus, PolicyInfo
from protos.embodiment import G1Embodiment, g1
from protos.errors import InvalidInput
from protos.robot import (
    CommandMsg,
    EStopMsg,
    MessageDecoder,
    ResetMsg,
    RobotKeys,
    StateMsg,
    decode_estop,
    decode_reset,
    decode_state,
    encode_command,
    encode_estop,
    encode_reset,
)
from protos.task_command import TaskCommand, TaskCommandSpec, validate_command
from services.robot_gateway import safety
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.policy_runner import load_policy
from services.robot_gateway.recording import KIND_COMMAND, KIND_ESTOP, KIND_STATE, Recorder
from services.robot_gateway.scheduler import DeadlineScheduler, PhaseLock, percentile_ms
from services.robot_gateway.sources import CommandSource, PolicySource, SourceOutput
from services.robot_gateway.zenoh_io import COMMAND_QOS, ESTOP_QOS, TASK_QOS, subscribe_bytes

__all__ = ["ACTIVE_MODES", "FORWARDED_PREFIX", "Gateway", "GatewayConflict"]

logger = logging.getLogger(__name__)

ACTIVE_MODES: frozenset[GatewayMode] = frozenset({"ramp_in", "running", "ramp_out"})
"""Modes in which the gateway sends non-damping commands."""
FORWARDED_PREFIX = "gw:"
"""Source prefix of an e-stop the gateway passed on (never passed on again: no e-stop ping-pong)."""


class GatewayConflict(Exception):
    """A request that the current mode does not allow (HTTP 409)."""


class Gateway:
    """Runs one command source on one robot over Zenoh, with the safety layer in between."""

    def __init__(
        self,
        settings: GatewaySettings,
        session: zenoh.Session,
        robot: G1Embodiment | None = None,
        recorder: Recorder | None = None,
    ) -> None:
        """Declare the Zenoh entities; the loop starts with :meth:`start_loop`.

        Args:
            settings: Gateway settings.
            session: An open Zenoh session (not closed by :meth:`close`).
            robot: The embodiment (default ``protos.embodiment.g1()``).
            recorder: Where to record states and commands, if anywhere.
        """
        self.settings = settings
        self.robot = robot or g1()
        self.keys = RobotKeys(settings.robot_id)
        self.recorder = recorder
        self.mode: GatewayMode = "idle"
        """Current mode."""
        self.source: CommandSource | None = None
        """What ``running`` executes."""
        self.policy_info: PolicyInfo | None = None
        """The loaded policy, if the source is one."""
        self.task_command: TaskCommand | None = None
        """The accepted task command of the current (or last) run, if the policy takes one."""
        self.start_refusals = 0
        """Zenoh start requests refused."""
        self.last_start_refusal: str | None = None
        """Reason of the newest refused Zenoh start request."""
        period = settings.period_s
        spin, window = settings.spin_us * 1e-6, settings.stats_window
        self.scheduler = DeadlineScheduler(period, spin_s=spin, window=window)
        self.watchdog = safety.Watchdog(round(settings.watchdog_periods * period * 1e9), settings.max_seq_gap)
        self.phase = PhaseLock(round(settings.phase_margin_us * 1e3))
        self.events = safety.SafetyLog()
        self.state_decoder = MessageDecoder("state", decode_state)
        self.estop_decoder = MessageDecoder("estop", decode_estop)
        self.reset_decoder = MessageDecoder("reset", decode_reset)
        self.estop_latched = False
        """Set by every e-stop; start is refused until :meth:`reset`."""
        self.soft_lower, self.soft_upper = safety.soft_limits(
            self.robot.pos_lower, self.robot.pos_upper, settings.soft_limit_factor
        )
        self.max_step = settings.max_target_speed_factor * self.robot.vel_limit * period
        self.tilt_limit = np.deg2rad(settings.tilt_limit_deg)
        self.commands_sent = 0
        self._latest: tuple[StateMsg, int] | None = None
        self._lock = threading.RLock()
        self._seq = 0
        self._mode_t0 = 0
        self._ramp: safety.Ramp | None = None
        self._last_cmd: CommandMsg | None = None
        self._ramp_from: CommandMsg | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._session = session
        self._cmd_pub = session.declare_publisher(self.keys.cmd, **COMMAND_QOS)
        self._status_pub = session.declare_publisher(self.keys.status)
        self._task_pub = session.declare_publisher(self.keys.task, **TASK_QOS)
        remote = zenoh.Locality.REMOTE  # to the robot side, never back into our own subscribers
        self._estop_pub = session.declare_publisher(self.keys.estop, allowed_destination=remote, **ESTOP_QOS)
        self._reset_pub = session.declare_publisher(self.keys.reset, allowed_destination=remote, **ESTOP_QOS)
        self._signal_seq = 0
        self._subs = [
            subscribe_bytes(session, self.keys.state, self._on_state),
            subscribe_bytes(session, self.keys.estop, self._on_estop),
            subscribe_bytes(session, self.keys.start, self._on_start),
            subscribe_bytes(session, self.keys.reset, self._on_reset),
        ]

    # ------------------------------------------------------------------ inputs (Zenoh threads)

    def _on_state(self, payload: bytes) -> None:
        rx = time.monotonic_ns()
        if self.recorder is not None:
            self.recorder.write(KIND_STATE, payload, rx)
        msg = self.state_decoder.decode(payload)
        if msg is None:
            return
        if not self.watchdog.on_state(msg.seq, rx):  # a lone seq outlier: counted, never used
            return
        self._latest = (msg, rx)

    def _on_estop(self, payload: bytes) -> None:
        if self.recorder is not None:
            self.recorder.write(KIND_ESTOP, payload)
        msg = self.estop_decoder.decode(payload)  # counted when malformed, but still a stop (fail-safe)
        source = msg.source if msg is not None else "malformed"
        self.estop(f"zenoh:{source}", forward=not source.startswith(FORWARDED_PREFIX))

    def _on_reset(self, payload: bytes) -> None:
        msg = self.reset_decoder.decode(payload)  # malformed: counted, and nothing is reset
        if msg is not None:
            self.reset(f"zenoh:{msg.source}")

    def _on_start(self, payload: bytes) -> None:
        """A start request on the Zenoh ``start`` key: a JSON TaskCommand, validated like HTTP's."""
        try:
            command = TaskCommand.model_validate_json(payload or b"{}")
        except ValidationError as exc:  # not JSON, or not a TaskCommand
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            self._refuse_start(f"command.{where}" if where else "command", first["msg"])
            return
        try:
            mode = self.start(command)
        except InvalidInput as exc:
            self._refuse_start(exc.field, exc.reason)
            return
        except GatewayConflict as exc:
            self._refuse_start("start", str(exc))
            return
        logger.info("started over zenoh (%s): %s", mode, command.model_dump_json())

    # ------------------------------------------------------------------ requests (any thread)

    def check_policy(self, path: Path) -> PolicyInfo:
        """Load and check a policy against the robot without selecting it.

        Raises:
            InvalidInput: The policy is invalid or does not match the robot.
        """
        return load_policy(path, self.robot, self.settings.control_hz).info

    def load_policy(self, path: Path) -> PolicyInfo:
        """Load, check and select a policy (only while idle or damping).

        Raises:
            GatewayConflict: The loop is active.
            InvalidInput: The policy is invalid or does not match the robot.
        """
        loaded = load_policy(path, self.robot, self.settings.control_hz)
        source = PolicySource(loaded)
        with self._lock:
            if self.mode in ACTIVE_MODES:
                raise GatewayConflict(f"cannot change the policy while {self.mode}; stop first")
            self.source, self.policy_info, self.task_command = source, loaded.info, None
        return loaded.info

    def set_source(self, source: CommandSource) -> None:
        """Select a non-policy source (replay); only while idle or damping."""
        with self._lock:
            if self.mode in ACTIVE_MODES:
                raise GatewayConflict(f"cannot change the source while {self.mode}; stop first")
            self.source, self.policy_info, self.task_command = source, None, None

    def task_spec(self) -> TaskCommandSpec | None:
        """The task interface of the selected policy (None: no policy, a replay, or none declared)."""
        source = self.source
        return source.policy.meta.task_command if isinstance(source, PolicySource) else None

    def start(self, command: TaskCommand | None = None) -> GatewayMode:
        """Begin ramp-in from the measured pose to the source's initial pose.

        Args:
            command: The task command of an autonomous policy (None: an empty one, for a policy
                without a target or a replay). Validated against the policy's ``task_command``
                spec; once accepted it is published on ``keys.task`` before the ramp-in.

        Raises:
            GatewayConflict: No source, already active, stale state, or the robot has fallen.
            InvalidInput: The command does not fit the policy (``command.target_pos`` named).
        """
        with self._lock:
            if self.estop_latched:
                raise GatewayConflict(
                    "e-stop latched: an operator must reset first "
                    "(POST /v1/control/reset, dreamctl gateway reset)"
                )
            if self.source is None:
                raise GatewayConflict("no policy loaded (POST /v1/policies first)")
            if self.mode in ACTIVE_MODES:
                raise GatewayConflict(f"already {self.mode}")
            spec = self.task_spec()
            accepted = validate_command(spec, command)  # before anything moves: refused ⇒ mode unchanged
            self.watchdog.rearm()
            now = time.monotonic_ns()
            trip, latest = self.watchdog.check(now), self._latest
            if trip is not None or latest is None:
                raise GatewayConflict(f"no fresh robot state: {trip.detail if trip else 'none received'}")
            state = latest[0]
            if safety.is_fallen(state.imu_quat, self.tilt_limit):
                raise GatewayConflict(f"robot tilted {np.rad2deg(safety.tilt_angle(state.imu_quat)):.0f}°")
            if spec is not None:  # the robot side places the task's object during the ramp-in
                self._task_pub.put(accepted.model_dump_json())
                logger.info("task command %s", accepted.model_dump_json())
            self.task_command = accepted if spec is not None else None
            self.source.reset()  # the episode clock restarts (again at the first running tick)
            start = np.clip(state.q, self.soft_lower, self.soft_upper)
            self._ramp = safety.Ramp(start, self.source.initial_pose.copy(), self.settings.ramp_in_s)
            self._last_cmd = None
            self._set_mode("ramp_in", now)
            return self.mode

    def stop(self) -> GatewayMode:
        """Ramp out of an active mode into damping (a no-op otherwise)."""
        with self._lock:
            if self.mode in ("ramp_in", "running") and self._last_cmd is not None:
                self._ramp_from = self._last_cmd
                self._set_mode("ramp_out", time.monotonic_ns())
            elif self.mode in ACTIVE_MODES:
                self._damp("stop", "stopped before the first command")
            return self.mode

    def estop(self, source: str, forward: bool = True) -> GatewayMode:
        """Damping now, from any mode, latched until :meth:`reset`.

        The damping command is published before returning, then (``forward``) the e-stop itself
        to the robot side, which latches its own damping mode.
        """
        with self._lock:
            self.estop_latched = True
            self._damp("estop", f"e-stop from {source}")
            self._publish(self._damping_command())
            if forward:
                self._signal_seq += 1
                origin = source.split(":", 1)[0]
                msg = EStopMsg(seq=self._signal_seq, source=f"{FORWARDED_PREFIX}{origin}")
                self._estop_pub.put(encode_estop(msg))
            return self.mode

    def reset(self, source: str) -> GatewayMode:
        """Clear the e-stop latch (an authenticated operator's reset) here and on the robot side.

        The mode stays ``damping``; the next start request may leave it. Reaching this method is
        the authorisation: HTTP needs the API token, Zenoh the ``operator`` identity (the gateway
        ACL drops a reset put by anyone else).
        """
        with self._lock:
            was = self.estop_latched
            self.estop_latched = False
            self._signal_seq += 1
            self._reset_pub.put(encode_reset(ResetMsg(seq=self._signal_seq, source="gateway")))
            detail = f"e-stop latch cleared by {source}" if was else f"reset by {source}"
            self.events.add("reset", detail, self.mode)
            return self.mode

    # ------------------------------------------------------------------ the loop

    def start_loop(self) -> None:
        """Start the control and status threads."""
        sys.setswitchinterval(self.settings.gil_switch_interval_us * 1e-6)
        gc.collect()
        gc.freeze()  # start-up objects (torch, pydantic, ...) leave the GC's view: no long full collections
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._run, name="gateway-loop", daemon=True),
            threading.Thread(target=self._status_loop, name="gateway-status", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session the gateway uses."""
        return self._session

    def alive(self) -> bool:
        """Whether the control and status threads are running."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    def close(self) -> None:
        """Stop the threads and undeclare the Zenoh entities (the session stays open)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for sub in self._subs:
            sub.undeclare()
        self._cmd_pub.undeclare()
        self._status_pub.undeclare()
        self._task_pub.undeclare()
        self._estop_pub.undeclare()
        self._reset_pub.undeclare()
        if self.recorder is not None:
            self.recorder.close()

    def _run(self) -> None:
        sched = self.scheduler
        sched.start()
        while not self._stop.is_set():
            expiry = self.watchdog.expiry_ns() if self.mode in ACTIVE_MODES else None
            if not sched.wait(interrupt_ns=expiry):
                self._check_inputs(time.monotonic_ns(), publish=True)  # woken at the watchdog expiry
                continue
            try:
                self._tick(sched.tick_deadline_ns)
            except Exception:  # never let the loop die with the robot under command
                logger.exception("control tick failed")
                with self._lock:
                    self._damp("internal_error", "exception in the control tick")
            sched.done()

    def _check_inputs(self, now: int, publish: bool = False) -> None:
        """Watchdog and tilt checks in active modes; ``publish`` sends the damping command now."""
        with self._lock:
            if self.mode not in ACTIVE_MODES:
                return
            trip = self.watchdog.check(now)
            if trip is not None:
                self._damp(trip.kind, trip.detail)
                if publish:
                    self._publish(self._damping_command())
                return
            latest = self._latest
            if latest is not None and safety.is_fallen(latest[0].imu_quat, self.tilt_limit):
                angle = np.rad2deg(safety.tilt_angle(latest[0].imu_quat))
                self._damp("tilt", f"pelvis tilted {angle:.0f}° (> {self.settings.tilt_limit_deg:g}°)")

    def _tick(self, deadline: int) -> None:
        now = time.monotonic_ns()
        latest = self._latest
        if self.settings.phase_lock and latest is not None and now - latest[1] < self.watchdog.max_age_ns:
            self.scheduler.shift(self.phase.update(now - latest[1]))
        self._check_inputs(now)
        with self._lock:
            mode = self.mode
            if mode == "idle":
                return
            if mode == "damping":
                self._publish(self._damping_command())
                return
            assert latest is not None and self.source is not None
            state, t = latest[0], (now - self._mode_t0) / 1e9
            if mode == "ramp_in":
                assert self._ramp is not None
                out = SourceOutput(self._ramp.at(t), np.zeros(2), self.source.kp, self.source.kd)
                if self._ramp.done(t):
                    self.source.reset()
                    self._set_mode("running", now)
            elif mode == "running":
                try:
                    step = self.source.step(state)
                except FloatingPointError as exc:
                    self._damp("policy_nan", str(exc))
                    self._publish(self._damping_command())
                    return
                if step is None:
                    self.stop()
                    mode = self.mode
                else:
                    out = step
            if mode == "ramp_out":
                assert self._ramp_from is not None
                t_out = (now - self._mode_t0) / 1e9  # the mode may have changed in this tick
                alpha = safety.smoothstep(t_out / self.settings.ramp_out_s)
                cmd = safety.blend_commands(self._ramp_from, self._damping_command(), alpha)
                if alpha >= 1.0:
                    self._set_mode("damping", now)
            elif self.mode in ("ramp_in", "running"):
                cmd = self._command(out)
            else:
                return
            cmd.state_seq = state.seq
            self._publish(cmd)

    def _command(self, out: SourceOutput) -> CommandMsg:
        """Apply the step clamp and the soft limits to a source output."""
        q = np.asarray(out.q, dtype=np.float64)
        if self._last_cmd is not None and self.mode == "running":
            q, clamped = safety.clamp_step(q, self._last_cmd.q, self.max_step)
            if clamped.any():
                self.events.add("action_clamp", f"{int(clamped.sum())} joints", self.mode, quiet=True)
        q, limited = safety.clamp_to_limits(q, self.soft_lower, self.soft_upper)
        if limited.any():
            self.events.add("soft_limit", f"{int(limited.sum())} joints", self.mode, quiet=True)
        zeros = np.zeros_like(q)
        return CommandMsg(q=q, dq=zeros, tau=zeros, kp=out.kp, kd=out.kd, hand_cmd=out.hand_cmd)

    def _damping_command(self) -> CommandMsg:
        latest = self._latest
        hold = latest[0].q if latest is not None else self.robot.default_pos
        cmd = safety.damping_command(hold, self.settings.damping_kd)
        cmd.state_seq = latest[0].seq if latest is not None else 0
        return cmd

    def _publish(self, cmd: CommandMsg) -> None:
        with self._lock:
            self._seq += 1
            cmd.seq = self._seq
            payload = encode_command(cmd)
            self._cmd_pub.put(payload)
            self.commands_sent += 1
            if not cmd.flags:
                self._last_cmd = cmd
        if self.recorder is not None:
            self.recorder.write(KIND_COMMAND, payload)

    def _refuse_start(self, field: str, reason: str) -> None:
        with self._lock:
            self.start_refusals += 1
            self.last_start_refusal = f"{field}: {reason}"
        logger.warning("zenoh start refused: %s: %s", field, reason)

    def _damp(self, kind: str, detail: str) -> None:
        self._set_mode("damping", time.monotonic_ns())
        self.events.add(kind, detail, "damping")

    def _set_mode(self, mode: GatewayMode, now: int) -> None:
        if mode != self.mode:
            logger.info("mode %s -> %s", self.mode, mode)
        self.mode, self._mode_t0 = mode, now

    # ------------------------------------------------------------------ status

    def status(self) -> GatewayStatus:
        """A snapshot of the loop's health and the recent safety events."""
        stats = self.scheduler.stats
        age = self.watchdog.age_ns(time.monotonic_ns())
        errors = {f"state.{k}": v for k, v in self.state_decoder.errors.items()}
        errors.update({f"estop.{k}": v for k, v in self.estop_decoder.errors.items()})
        errors.update({f"reset.{k}": v for k, v in self.reset_decoder.errors.items()})
        return GatewayStatus(
            robot_id=self.keys.robot_id,
            mode=self.mode,
            policy=self.source.name if self.source is not None else None,
            ticks=stats.ticks,
            loop_hz=round(stats.rate_hz(), 3),
            jitter_p50_ms=percentile_ms(stats.jitter_ns.copy(), 50),
            jitter_p99_ms=percentile_ms(stats.jitter_ns.copy(), 99),
            compute_p99_ms=percentile_ms(stats.compute_ns.copy(), 99),
            overruns=stats.overruns,
            last_state_age_ms=None if age is None else age / 1e6,
            last_state_seq=self.watchdog.last_seq,
            commands_sent=self.commands_sent,
            states_received=self.state_decoder.accepted,
            states_missed=self.watchdog.missed,
            state_outliers=self.watchdog.outliers,
            estop_latched=self.estop_latched,
            decode_errors=errors,
            safety_events=list(self.events.events)[-20:],
            safety_counts=dict(self.events.counts),
            task_command=self.task_command,
            episode_t_s=self._episode_t_s(),
            start_refusals=self.start_refusals,
            last_start_refusal=self.last_start_refusal,
        )

    def _episode_t_s(self) -> float | None:
        source = self.source
        if not isinstance(source, PolicySource) or source.builder.episode_s is None:
            return None
        return source.builder.t_s

    def _status_loop(self) -> None:
        period = 1.0 / self.settings.status_hz
        while not self._stop.wait(period):
            try:
                self._status_pub.put(self.status().model_dump_json())
            except Exception:
                logger.exception("status publish failed")
