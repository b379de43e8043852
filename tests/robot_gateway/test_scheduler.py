from __future__ import annotations

import time

from services.robot_gateway.scheduler import DeadlineScheduler, PhaseLock, percentile_ms, sleep_until


def test_deadlines_stay_on_the_absolute_grid() -> None:
    sched = DeadlineScheduler(0.005, spin_s=0.0005)
    sched.start(t0_ns=time.monotonic_ns())
    first = sched.next_deadline_ns
    deadlines = []
    for _ in range(20):
        assert sched.wait()
        deadlines.append(sched.tick_deadline_ns)
        time.sleep(0.002)  # work shorter than the period
        sched.done()
    # no drift, whatever the work took: every deadline is on the grid (a loaded CI machine may
    # overrun and skip some, but never shifts the grid)
    assert all((d - first) % 5_000_000 == 0 for d in deadlines)
    assert deadlines == sorted(set(deadlines)) and deadlines[0] == first
    # each tick advances the grid one period and each skipped deadline one more (the last tick's
    # work may overrun too, skipping a deadline after the last one recorded)
    assert len(deadlines) + sched.stats.skipped == (sched.next_deadline_ns - first) // 5_000_000
    assert sched.stats.ticks == 20
    assert all(j >= 0 for j in sched.stats.jitter_ns)


def test_overrun_skips_missed_deadlines_and_keeps_the_grid() -> None:
    sched = DeadlineScheduler(0.005, spin_s=0.0)
    sched.start()
    first = sched.next_deadline_ns
    assert sched.wait()
    time.sleep(0.0125)  # runs past the next two deadlines
    sched.done()
    assert sched.stats.overruns == 1 and sched.stats.skipped >= 2
    assert (sched.next_deadline_ns - first) % 5_000_000 == 0
    assert sched.next_deadline_ns > time.monotonic_ns()


def test_interrupt_wakes_early_without_a_tick() -> None:
    sched = DeadlineScheduler(0.05)
    sched.start()
    t0 = time.monotonic_ns()
    assert not sched.wait(interrupt_ns=t0 + 2_000_000)
    assert sched.stats.ticks == 0 and time.monotonic_ns() < sched.next_deadline_ns


def test_shift_and_reset() -> None:
    sched = DeadlineScheduler(0.01)
    sched.start(t0_ns=0)
    sched.shift(-250_000)
    assert sched.next_deadline_ns == 10_000_000 - 250_000
    sched.stats.jitter_ns.append(5)
    sched.stats.overruns = 3
    sched.stats.reset()
    assert not sched.stats.jitter_ns and sched.stats.overruns == 0


def test_phase_lock_steers_the_input_age_to_the_margin() -> None:
    lock = PhaseLock(margin_ns=300_000, max_step_ns=250_000, deadband_ns=50_000, history=3)
    age, shifts = 1_500_000, []
    for _ in range(60):
        shift = lock.update(age)
        age += shift  # moving the tick earlier by s makes the state s younger
        shifts.append(shift)
    assert abs(age - 300_000) < 50_000
    assert max(abs(s) for s in shifts) <= 250_000
    assert PhaseLock(300_000).update(320_000) == 0  # inside the deadband (and history not full)


def test_helpers() -> None:
    assert percentile_ms([], 99) == 0.0
    assert percentile_ms([1_000_000, 3_000_000], 50) == 2.0
    deadline = time.monotonic_ns() + 1_000_000
    assert sleep_until(deadline) >= deadline
