"""The follower process: runs a backend at a fixed rate and applies commands the moment they arrive.

The loop waits on an event until the next cycle's deadline; a command arriving in between wakes it
and is applied at once (latest wins), so the follower adds no cycle quantisation to the command
path. Each cycle steps the backend and publishes its state and task events.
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
from teleop_core.messages import FollowerCommand, MessageError, decode

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FollowerConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    follower_id: str = "follower"
    backend: str = "cursor2d"
    options: dict[str, Any] = field(default_factory=dict)
    rate_hz: float = 1000.0
    watchdog_s: float = 0.1
    max_speed: float | None = None
    exit_when_done: bool = False

    def __post_init__(self) -> None:
        keys.check_segment(self.follower_id, "follower id")
        if not 1 <= self.rate_hz <= 5000:
            raise ValueError(f"rate_hz must be in [1, 5000], got {self.rate_hz}")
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
    lock = threading.Lock()
    arrived = threading.Event()
    inbox: list[FollowerCommand] = []

    def on_command(key: str, payload: bytes) -> None:
        try:
            command = decode(payload, FollowerCommand)
        except MessageError as exc:
            with lock:
                core.rejects.reject("follower_command", exc.kind, str(exc))
            return
        with lock:
            inbox[:] = [command]  # latest wins
        arrived.set()

    states = bus.publisher(keys.follower_state(session, config.follower_id))
    events = bus.publisher(keys.task_events(session), reliable=True)
    bus.subscribe(keys.follower_command(session, config.follower_id), on_command)
    bus.declare_alive("follower", config.follower_id)
    log.info(
        "follower %s: backend %s at %.0f Hz, watchdog %.0f ms",
        config.follower_id,
        backend,
        config.rate_hz,
        config.watchdog_s * 1e3,
    )

    deadlines = Deadlines(config.rate_hz, clock())
    while not stop.is_set():
        arrived.wait(max(deadlines.next_s - clock(), 0.0))
        now_s = clock()
        with lock:
            command = inbox.pop() if inbox else None
            arrived.clear()
        if command is not None:
            core.on_command(command, now_s)
        if now_s < deadlines.next_s:
            continue
        state = core.tick(deadlines.period_s, now_s)
        states.put(state)
        for event in core.take_events(now_s):
            events.put(event)
            log.log(
                logging.DEBUG if event.kind == "click" else logging.INFO,
                "trial %d: %s%s",
                event.trial,
                event.kind,
                f" {event.metrics}" if event.metrics else "",
            )
        deadlines.advance(clock())
        if config.exit_when_done and backend.finished:
            log.info("follower %s: task finished", config.follower_id)
            break
    if deadlines.overruns:
        log.info("follower %s: %d cycles overran", config.follower_id, deadlines.overruns)
