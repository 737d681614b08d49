"""The follower process: runs a backend at a fixed rate and applies commands the moment they arrive.

A command is handed to the backend in the subscriber callback, the moment it arrives: a backend's
``apply`` only validates and stores the setpoint (its ``step`` does the work), and handing the
command to the loop thread instead would cost a thread wake-up, about 0.1 ms here, on every
command. The loop sleeps to absolute deadlines; each cycle checks the watchdog and steps the
backend, and the state goes out at its own, lower rate (``state_rate_hz``), as the dVRK publishes
at 100 Hz while its control loop runs at 1 kHz.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

from robots.base import FollowerBackend
from teleop_core import keys
from teleop_core.bus import Bus, BusConfig
from teleop_core.clock import Clock, Deadlines, monotonic
from teleop_core.follower_core import FollowerCore
from teleop_core.messages import FollowerCommand

log = logging.getLogger(__name__)

MAX_STEP_PERIODS = 10


@dataclass(frozen=True)
class FollowerConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    follower_id: str = "follower"
    backend: str = "cursor2d"
    options: dict[str, Any] = field(default_factory=dict)
    rate_hz: float | None = None  # None: the backend's own control rate
    state_rate_hz: float = 100.0
    watchdog_s: float = 0.1
    max_speed: float | None = None  # backend units per second (px/s, m/s); None: no limit
    exit_when_done: bool = False

    def __post_init__(self) -> None:
        keys.check_segment(self.follower_id, "follower id")
        if self.rate_hz is not None and not 1 <= self.rate_hz <= 5000:
            raise ValueError(f"rate_hz must be in [1, 5000], got {self.rate_hz}")
        if not 1 <= self.state_rate_hz <= 5000:
            raise ValueError(f"state_rate_hz must be in [1, 5000], got {self.state_rate_hz}")
        if self.max_speed is not None and not self.max_speed > 0:
            raise ValueError(f"max_speed must be > 0 (backend units/s), got {self.max_speed}")
        if not 0.001 <= self.watchdog_s <= 60:
            raise ValueError(f"watchdog must be in [1 ms, 60 s], got {self.watchdog_s} s")


def run_follower(
    config: FollowerConfig,
    bus: Bus,
    backend: FollowerBackend,
    stop: threading.Event,
    clock: Clock = monotonic,
) -> None:
    session = config.bus.session
    core = FollowerCore(
        backend,
        sender=config.follower_id,
        watchdog_s=config.watchdog_s,
        max_speed=config.max_speed,
        now_s=clock(),
    )
    lock = threading.Lock()  # the backend is used from the callback and from the loop

    states = bus.publisher(keys.follower_state(session, config.follower_id), "telemetry")
    event_publisher = bus.publisher(keys.task_events(session), "event")
    bus.subscribe(
        keys.follower_command(session, config.follower_id),
        core.rejects.guard(
            FollowerCommand, "follower_command", lambda c, _: core.on_command(c, clock()), lock=lock
        ),
    )
    bus.declare_alive("follower", config.follower_id)
    rate_hz = config.rate_hz or backend.control_rate_hz
    state_rate_hz = min(config.state_rate_hz, rate_hz)  # a state per cycle at most
    log.info(
        "follower %s: backend %s at %.0f Hz, state at %.0f Hz, watchdog %.0f ms",
        config.follower_id,
        backend,
        rate_hz,
        state_rate_hz,
        config.watchdog_s * 1e3,
    )

    start_s = clock()
    deadlines = Deadlines(rate_hz, start_s)
    state_deadlines = Deadlines(state_rate_hz, start_s)
    last_tick_s = start_s
    while not stop.is_set():
        deadlines.sleep_until_next(clock, stop)
        with lock:
            now_s = clock()  # inside the lock: a command applied meanwhile must not look newer
            # step the time that passed (after an overrun, more than a period), but never so much
            # that a stall turns into one huge physics step
            core.tick(min(now_s - last_tick_s, MAX_STEP_PERIODS * deadlines.period_s), now_s)
            last_tick_s = now_s
            state = core.state(now_s) if now_s >= state_deadlines.next_s else None
            events = core.take_events(now_s)
        if state is not None:
            states.put(state)
            state_deadlines.advance(now_s)
        for event in events:
            event_publisher.put(event)
            log.log(
                logging.DEBUG if event.kind == "click" else logging.INFO,
                "trial %d: %s%s",
                event.trial,
                event.kind,
                f" {event.metrics}" if event.metrics else "",
            )
        if config.exit_when_done and backend.finished:
            log.info("follower %s: task finished", config.follower_id)
            break
    if deadlines.overruns:
        log.info("follower %s: %d cycles overran", config.follower_id, deadlines.overruns)
