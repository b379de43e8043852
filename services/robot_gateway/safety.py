"""The gateway's safety behaviours, each a small unit (tests/robot_gateway/test_safety.py).

- :class:`Ramp`: smooth move from the measured pose to a target pose (ramp-in) and the blend
  from the last command into damping (ramp-out).
- :func:`soft_limits` / :func:`clamp_to_limits`: per-joint soft position limits.
- :func:`clamp_step`: per-step change of the position target.
- :class:`Watchdog`: stale state or a gap in sequence numbers.
- :func:`tilt_angle` / :func:`is_fallen`: pelvis tilt from upright.
- :func:`damping_command`: kp = 0, kd high, hands open.
- :class:`SafetyLog`: bounded log of safety events.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from protos.api_gateway import GatewayMode, SafetyEventInfo
from protos.embodiment import NUM_JOINTS
from protos.robot import CMD_FLAG_DAMPING, CommandMsg

__all__ = [
    "Ramp",
    "SafetyLog",
    "Watchdog",
    "WatchdogTrip",
    "blend_commands",
    "clamp_step",
    "clamp_to_limits",
    "damping_command",
    "is_fallen",
    "smoothstep",
    "soft_limits",
    "tilt_angle",
]

logger = logging.getLogger(__name__)


def smoothstep(s: float) -> float:
    """``3s² − 2s³`` on [0, 1] (zero velocity at both ends); clipped outside."""
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


@dataclass(frozen=True)
class Ramp:
    """Interpolate joint targets from ``start`` to ``end`` over ``duration_s`` with :func:`smoothstep`.

    Attributes:
        start: (29,) pose at ``t = 0``, rad.
        end: (29,) pose at ``t ≥ duration_s``, rad.
        duration_s: Ramp time, s (> 0).
    """

    start: np.ndarray
    end: np.ndarray
    duration_s: float

    def at(self, t_s: float) -> np.ndarray:
        """Pose at ``t_s`` seconds after the start, (29,)."""
        alpha = smoothstep(t_s / self.duration_s)
        return (1.0 - alpha) * self.start + alpha * self.end

    def done(self, t_s: float) -> bool:
        """True once ``t_s ≥ duration_s``."""
        return t_s >= self.duration_s


def soft_limits(lower: np.ndarray, upper: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Shrink each range ``[lower, upper]`` about its centre to ``factor`` of its width."""
    mid, half = 0.5 * (lower + upper), 0.5 * (upper - lower) * factor
    return mid - half, mid + half


def clamp_to_limits(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip targets to ``[lower, upper]``; returns the clipped targets and a mask of clipped joints."""
    clipped = np.clip(q, lower, upper)
    return clipped, clipped != q


def clamp_step(
    target: np.ndarray, previous: np.ndarray, max_delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Limit ``|target − previous|`` to ``max_delta`` per joint; returns the result and a clamp mask."""
    clamped = previous + np.clip(target - previous, -max_delta, max_delta)
    return clamped, np.abs(target - previous) > max_delta


def tilt_angle(imu_quat: np.ndarray) -> float:
    """Angle between the pelvis z axis and world up, rad, from a w x y z quaternion."""
    w, x, y, z = (float(v) for v in imu_quat)
    norm = w * w + x * x + y * y + z * z
    if norm <= 0.0:
        return math.pi
    cos_tilt = 1.0 - 2.0 * (x * x + y * y) / norm  # R[2, 2]
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def is_fallen(imu_quat: np.ndarray, limit_rad: float) -> bool:
    """True when the pelvis is tilted more than ``limit_rad`` from upright."""
    return tilt_angle(imu_quat) > limit_rad


def damping_command(q_hold: np.ndarray, kd: float) -> CommandMsg:
    """The damping command: kp = 0, kd = ``kd`` on every joint, zero torque, hands open.

    ``q_hold`` only fills the position field (ignored with kp = 0), so logs show where it was.
    """
    return CommandMsg(
        flags=CMD_FLAG_DAMPING,
        q=np.array(q_hold, dtype=np.float64),
        dq=np.zeros(NUM_JOINTS),
        tau=np.zeros(NUM_JOINTS),
        kp=np.zeros(NUM_JOINTS),
        kd=np.full(NUM_JOINTS, kd),
        hand_cmd=np.zeros(2),
    )


def blend_commands(a: CommandMsg, b: CommandMsg, alpha: float) -> CommandMsg:
    """Linear blend of every field, ``(1 − alpha)·a + alpha·b`` (used to ramp out into damping)."""
    alpha = min(1.0, max(0.0, alpha))

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (1.0 - alpha) * x + alpha * y

    return CommandMsg(
        flags=b.flags if alpha >= 1.0 else a.flags,
        q=mix(a.q, b.q),
        dq=mix(a.dq, b.dq),
        tau=mix(a.tau, b.tau),
        kp=mix(a.kp, b.kp),
        kd=mix(a.kd, b.kd),
        hand_cmd=mix(a.hand_cmd, b.hand_cmd),
    )


@dataclass(frozen=True)
class WatchdogTrip:
    """Why the watchdog fired.

    Attributes:
        kind: ``no_state``, ``stale_state`` or ``seq_gap``.
        detail: Human-readable detail.
    """

    kind: str
    detail: str


class Watchdog:
    """Freshness of the state stream, judged by the gateway's own receive clock.

    The subscriber calls :meth:`on_state` for every valid state; the loop calls :meth:`check`.
    A gap trips once and stays tripped until :meth:`rearm` (a new start request).

    A ``seq`` that does not continue the stream (a jump past ``max_seq_gap``, a repeat, a step
    back) is held as a candidate and dropped, counted in :attr:`outliers`: it trips the gap only
    when the next state continues from it (the stream really jumped). A lone outlier (a forged
    or replayed state; the stream goes on from where it was) is therefore dropped without
    stopping the robot, and costs a real gap one extra state before damping. A dropped state
    never refreshes the receive clock, so a flood of outliers cannot hide a dead stream.
    """

    def __init__(self, max_age_ns: int, max_seq_gap: int = 0) -> None:
        """Create a watchdog.

        Args:
            max_age_ns: Oldest acceptable state, ns.
            max_seq_gap: Missing states tolerated between two received ones.
        """
        self.max_age_ns = max_age_ns
        self.max_seq_gap = max_seq_gap
        self.last_rx_ns: int | None = None
        """Receive time of the newest accepted state."""
        self.last_seq = 0
        """``seq`` of the newest accepted state."""
        self.missed = 0
        """States lost in transit so far (sum of accepted gaps)."""
        self.outliers = 0
        """States dropped because their ``seq`` did not continue the stream."""
        self._gap: str | None = None
        self._candidate: int | None = None

    def on_state(self, seq: int, rx_ns: int) -> bool:
        """Register a received state; False when it was dropped as an outlier (do not use it)."""
        if self.last_rx_ns is not None:
            gap = seq - self.last_seq - 1
            if gap < 0 or gap > self.max_seq_gap:
                if self._candidate is None or seq != self._candidate + 1:
                    self._candidate = seq
                    self.outliers += 1
                    return False
                # confirmed: the stream goes on from the candidate, so it really jumped
                jump = self._candidate - self.last_seq - 1
                self.missed += max(jump, 0)
                self._gap = self._gap or f"seq {self.last_seq} -> {self._candidate} ({jump} missing)"
                self.outliers -= 1  # the candidate was the stream, not an outlier
            else:
                self.missed += gap
        self._candidate = None
        self.last_seq, self.last_rx_ns = seq, rx_ns
        return True

    def age_ns(self, now_ns: int) -> int | None:
        """Age of the newest state, or None before the first."""
        return None if self.last_rx_ns is None else now_ns - self.last_rx_ns

    def expiry_ns(self) -> int | None:
        """When the newest state becomes stale (None before the first)."""
        return None if self.last_rx_ns is None else self.last_rx_ns + self.max_age_ns

    def check(self, now_ns: int) -> WatchdogTrip | None:
        """The reason the state stream is unusable now, or None when it is fresh."""
        if self._gap is not None:
            return WatchdogTrip("seq_gap", self._gap)
        age = self.age_ns(now_ns)
        if age is None:
            return WatchdogTrip("no_state", "no state received yet")
        if age > self.max_age_ns:
            return WatchdogTrip(
                "stale_state", f"state is {age / 1e6:.1f} ms old (> {self.max_age_ns / 1e6:g})"
            )
        return None

    def rearm(self) -> None:
        """Clear a latched sequence gap (on a new start request)."""
        self._gap, self._candidate = None, None


class SafetyLog:
    """The most recent safety events (bounded), also written to the log."""

    def __init__(self, maxlen: int = 50) -> None:
        """Keep the last ``maxlen`` events."""
        self.events: collections.deque[SafetyEventInfo] = collections.deque(maxlen=maxlen)
        """Events, oldest first."""
        self.counts: dict[str, int] = {}
        """Events so far, by kind."""
        self._last_quiet: dict[str, float] = {}

    def add(self, kind: str, detail: str, mode_after: GatewayMode, quiet: bool = False) -> None:
        """Record an event.

        ``quiet`` (per-tick clamps) only counts it, adds it to :attr:`events` at most once a second
        per kind (so they never push out an e-stop), and skips the warning log.
        """
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if quiet:
            now = time.monotonic()
            if now - self._last_quiet.get(kind, -math.inf) < 1.0:
                return
            self._last_quiet[kind] = now
        self.events.append(
            SafetyEventInfo(time_ns=time.time_ns(), kind=kind, detail=detail, mode_after=mode_after)
        )
        if not quiet:
            logger.warning("safety: %s (%s) -> %s", kind, detail, mode_after)
