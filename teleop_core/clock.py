"""Time for the processes: one monotonic clock, absolute-deadline periods, and a stop signal.

Loops sleep to absolute deadlines (``period * k`` after the start), never ``sleep(period)`` after
their work, which drifts; and nothing busy-waits: on two cores three spinning loops collapse.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable

Clock = Callable[[], float]
monotonic: Clock = time.monotonic


class Deadlines:
    """The deadlines of a fixed-rate loop; a loop that falls behind skips ahead and counts it."""

    def __init__(self, rate_hz: float, now_s: float) -> None:
        if not 0 < rate_hz <= 10_000:
            raise ValueError(f"rate_hz must be in (0, 10000], got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._start_s = now_s
        self._k = 1
        self.next_s = now_s + self.period_s  # the k-th deadline, start + k·period: never accumulated
        self.overruns = 0

    def advance(self, now_s: float) -> None:
        self._k += 1
        self.next_s = self._start_s + self._k * self.period_s
        if now_s > self.next_s:
            missed = int((now_s - self._start_s) / self.period_s) + 1 - self._k
            self.overruns += missed
            self._k += missed
            self.next_s = self._start_s + self._k * self.period_s

    def sleep_until_next(self, clock: Clock = monotonic, stop: threading.Event | None = None) -> None:
        delay_s = self.next_s - clock()
        if delay_s > 0:
            if stop is not None:
                stop.wait(delay_s)
            else:
                time.sleep(delay_s)
        self.advance(clock())


def stop_on_signals() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so a process can leave its loop and clean up."""
    stop = threading.Event()

    def handle(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)
    return stop
