"""Absolute-deadline periods, with injected times (nothing sleeps)."""

from __future__ import annotations

import signal
import threading

import pytest

from teleop_core.clock import Deadlines, stop_on_signals


def test_deadlines_are_absolute_multiples_of_the_period() -> None:
    deadlines = Deadlines(4.0, now_s=10.0)  # period 0.25 s
    assert deadlines.period_s == 0.25
    assert deadlines.next_s == 10.25
    for k in range(2, 6):
        deadlines.advance(deadlines.next_s + 0.01)  # a little late each time: no drift, no overrun
        assert deadlines.next_s == 10.0 + 0.25 * k
    assert deadlines.overruns == 0


def test_advancing_early_still_moves_one_period() -> None:
    deadlines = Deadlines(10.0, now_s=0.0)
    deadlines.advance(0.0)
    assert deadlines.next_s == pytest.approx(0.2)
    assert deadlines.overruns == 0


def test_a_loop_that_falls_behind_skips_ahead_and_counts_the_missed_deadlines() -> None:
    deadlines = Deadlines(1.0, now_s=0.0)  # deadlines at 1, 2, 3, ...
    deadlines.advance(3.5)  # the cycle due at 1 ended at 3.5: deadlines 2 and 3 were missed
    assert deadlines.overruns == 2
    assert deadlines.next_s == 4.0
    deadlines.advance(4.2)
    assert deadlines.overruns == 2 and deadlines.next_s == 5.0
    deadlines.advance(10.0)  # 6..10 missed: 10 is now, so the next one is 11
    assert deadlines.overruns == 2 + 5
    assert deadlines.next_s == 11.0


def test_just_past_the_next_deadline_counts_one_overrun() -> None:
    deadlines = Deadlines(100.0, now_s=0.0)
    deadlines.advance(0.0201)
    assert deadlines.overruns == 1
    assert deadlines.next_s == pytest.approx(0.03)


@pytest.mark.parametrize("bad", [0.0, -1.0, 10_001.0])
def test_rate_must_be_in_range(bad: float) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        Deadlines(bad, now_s=0.0)


def test_sleep_until_next_does_not_wait_when_late() -> None:
    times = iter([5.0, 5.0])  # already past the deadline at 1.0
    deadlines = Deadlines(1.0, now_s=0.0)
    deadlines.sleep_until_next(clock=lambda: next(times))
    assert deadlines.next_s == 6.0 and deadlines.overruns == 4  # 2, 3, 4 and 5 skipped


def test_sleep_until_next_returns_at_once_when_stopped() -> None:
    stop = threading.Event()
    stop.set()
    times = iter([0.0, 0.0])
    deadlines = Deadlines(0.001, now_s=0.0)  # a deadline 1000 s away; the set event does not wait
    deadlines.sleep_until_next(clock=lambda: next(times), stop=stop)
    assert deadlines.next_s == 2000.0


def test_stop_on_signals_sets_the_event() -> None:
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        stop = stop_on_signals()
        assert not stop.is_set()
        signal.raise_signal(signal.SIGTERM)
        assert stop.is_set()
        again = stop_on_signals()
        signal.raise_signal(signal.SIGINT)
        assert again.is_set()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
