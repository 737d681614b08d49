"""Round-trip time from echoes, always on one clock.

A stamp taken on this process's clock goes out with a message, comes back echoed in the reply, and
the difference with this clock's ``now`` is one round trip. Two machines' clocks are never
subtracted.
"""

from __future__ import annotations

import math

from teleop_core.messages import FollowerState


def echo_hold_s(state: FollowerState) -> float:
    """How long the follower held a command's echo before its state carried it back.

    The follower publishes its state at its own rate, so an echo waits up to one state period;
    that wait is the follower's, not the link's, and is left out of the round trip.
    """
    if state.applied_t_s is None:
        return 0.0
    return max(state.t_s - state.applied_t_s, 0.0)


class RttFilter:
    """Exponentially weighted mean of round-trip samples; ``time_constant_s`` sets the smoothing."""

    def __init__(self, *, time_constant_s: float = 0.5) -> None:
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s must be > 0, got {time_constant_s}")
        self.time_constant_s = time_constant_s
        self.last_s: float | None = None
        self.skipped = 0
        self.filtered_s: float | None = None
        self._last_update_s: float | None = None

    def add(self, *, sent_s: float, now_s: float, held_s: float = 0.0) -> float | None:
        """One echo: ``sent_s`` stamped here, back at ``now_s``; ``held_s`` is how long the echo
        waited at the far end for a message to ride on (a duration on its clock, so it subtracts).

        An impossible sample (negative or non-finite: a stale echo, a far clock running fast, a
        corrupt message) is skipped and returns None: it comes off the wire, so it must not raise.
        """
        rtt_s = now_s - sent_s - held_s
        if not (math.isfinite(rtt_s) and rtt_s >= 0):
            self.skipped += 1
            return None
        self.last_s = rtt_s
        if self.filtered_s is None or self._last_update_s is None:
            self.filtered_s = rtt_s
        else:
            elapsed_s = max(now_s - self._last_update_s, 0.0)
            alpha = 1.0 - math.exp(-elapsed_s / self.time_constant_s)
            self.filtered_s += alpha * (rtt_s - self.filtered_s)
        self._last_update_s = now_s
        return rtt_s
