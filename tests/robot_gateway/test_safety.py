from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from protos.robot import CMD_FLAG_DAMPING, CommandMsg
from services.robot_gateway import safety


def test_ramp_goes_from_start_to_end_smoothly() -> None:
    ramp = safety.Ramp(np.zeros(29), np.ones(29), duration_s=2.0)
    np.testing.assert_allclose(ramp.at(0.0), 0.0)
    np.testing.assert_allclose(ramp.at(1.0), 0.5)
    np.testing.assert_allclose(ramp.at(5.0), 1.0)
    values = [ramp.at(t)[0] for t in np.linspace(0, 2, 41)]
    assert all(b >= a for a, b in itertools.pairwise(values))
    assert not ramp.done(1.99) and ramp.done(2.0)
    assert safety.smoothstep(-1) == 0.0 and safety.smoothstep(2) == 1.0


def test_soft_limits_shrink_about_the_centre() -> None:
    lo, hi = safety.soft_limits(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 0.9)
    np.testing.assert_allclose(lo, [-0.9, 0.1])
    np.testing.assert_allclose(hi, [0.9, 1.9])
    q, mask = safety.clamp_to_limits(np.array([2.0, 1.0]), lo, hi)
    np.testing.assert_allclose(q, [0.9, 1.0])
    assert mask.tolist() == [True, False]


def test_clamp_step_limits_the_change_per_period() -> None:
    q, mask = safety.clamp_step(np.array([1.0, -1.0, 0.05]), np.zeros(3), np.full(3, 0.1))
    np.testing.assert_allclose(q, [0.1, -0.1, 0.05])
    assert mask.tolist() == [True, True, False]


def test_tilt_angle_and_fall() -> None:
    assert safety.tilt_angle(np.array([1.0, 0, 0, 0])) == 0.0
    yaw = np.array([math.cos(0.4), 0, 0, math.sin(0.4)])
    assert abs(safety.tilt_angle(yaw)) < 1e-9  # yaw is not tilt
    pitch = np.array([math.cos(0.5), 0, math.sin(0.5), 0])  # 1 rad pitch
    assert math.isclose(safety.tilt_angle(pitch), 1.0, rel_tol=1e-9)
    assert safety.is_fallen(pitch, math.radians(45)) and not safety.is_fallen(pitch, math.radians(70))


def test_damping_command_and_blend() -> None:
    damp = safety.damping_command(np.full(29, 0.3), kd=8.0)
    assert damp.flags == CMD_FLAG_DAMPING
    np.testing.assert_array_equal(damp.kp, 0.0)
    np.testing.assert_array_equal(damp.kd, 8.0)
    np.testing.assert_array_equal(damp.hand_cmd, 0.0)
    active = CommandMsg(q=np.ones(29), kp=np.full(29, 40.0), kd=np.full(29, 2.0), hand_cmd=np.ones(2))
    half = safety.blend_commands(active, damp, 0.5)
    np.testing.assert_allclose(half.kp, 20.0)
    np.testing.assert_allclose(half.kd, 5.0)
    assert half.flags == 0 and safety.blend_commands(active, damp, 1.0).flags == CMD_FLAG_DAMPING


def test_watchdog_stale_gap_and_rearm() -> None:
    dog = safety.Watchdog(max_age_ns=60_000_000)
    assert dog.check(0).kind == "no_state"
    dog.on_state(1, rx_ns=1_000_000)
    dog.on_state(2, rx_ns=3_000_000)
    assert dog.check(50_000_000) is None
    assert dog.expiry_ns() == 63_000_000
    assert dog.check(64_000_000).kind == "stale_state"
    assert not dog.on_state(5, rx_ns=65_000_000)  # 3 and 4 lost: held until the next state confirms it
    assert dog.check(66_000_000).kind == "stale_state"  # a held state does not refresh the clock
    assert dog.on_state(6, rx_ns=67_000_000)  # continues from 5: the jump was real
    trip = dog.check(68_000_000)
    assert trip is not None and trip.kind == "seq_gap" and "2 missing" in trip.detail
    assert dog.missed == 2 and dog.outliers == 0
    dog.on_state(7, rx_ns=69_000_000)
    assert dog.check(70_000_000).kind == "seq_gap"  # latched until a new start
    dog.rearm()
    assert dog.check(70_000_000) is None


def test_watchdog_tolerance_and_restart() -> None:
    dog = safety.Watchdog(max_age_ns=10**9, max_seq_gap=2)
    dog.on_state(1, 0)
    dog.on_state(4, 1)  # 2 missing: tolerated
    assert dog.check(2) is None
    assert not dog.on_state(1, 3)  # sequence went backwards ...
    assert dog.on_state(2, 4)  # ... and goes on from there: the robot restarted
    assert dog.check(5).kind == "seq_gap"


@pytest.mark.parametrize("outlier", [1002, 2, 1, 0])
def test_a_lone_outlier_is_dropped_and_counted(outlier: int) -> None:
    """A forged seq + 1000 (or a replayed old state) between two good states never trips the gap."""
    dog = safety.Watchdog(max_age_ns=10**9)
    for seq in (1, 2):
        assert dog.on_state(seq, seq)
    assert not dog.on_state(outlier, 3)
    assert dog.last_seq == 2 and dog.last_rx_ns == 2  # nothing of it was taken
    assert dog.on_state(3, 4)  # the stream goes on from 2
    assert dog.check(5) is None and dog.outliers == 1 and dog.missed == 0
    assert not dog.on_state(outlier + 5000, 6) and dog.on_state(4, 7)  # a second one, later
    assert dog.check(8) is None and dog.outliers == 2


def test_two_outliers_in_a_row_that_continue_each_other_trip_the_gap() -> None:
    dog = safety.Watchdog(max_age_ns=10**9)
    dog.on_state(1, 1)
    assert not dog.on_state(1001, 2)
    assert dog.on_state(1002, 3)
    trip = dog.check(4)
    assert trip is not None and trip.kind == "seq_gap" and "999 missing" in trip.detail


def test_safety_log_is_bounded_and_counts() -> None:
    log = safety.SafetyLog(maxlen=3)
    for i in range(5):
        log.add("soft_limit", f"{i}", "running", quiet=True)  # counted, listed once a second
        log.add("stale_state", f"{i}", "damping")
    log.add("estop", "http", "damping")
    assert [e.detail for e in log.events] == ["3", "4", "http"]
    assert log.counts == {"soft_limit": 5, "stale_state": 5, "estop": 1}
    log.add("tilt", "x", "damping")
    assert sum(e.kind == "soft_limit" for e in log.events) == 0
