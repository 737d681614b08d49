"""The leader process: samples a device at its rate and publishes; feeds it the delayed feedback.

The device sees only what comes back over the bus (the follower state after the return delay) and
the round trip measured on this process's clock from the echo of its own sample stamps.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

from robots.base import LeaderDevice
from teleop_core import keys
from teleop_core.bus import Bus, BusConfig
from teleop_core.clock import Clock, Deadlines, monotonic
from teleop_core.leader_core import LeaderCore
from teleop_core.messages import FollowerState, TaskEvent
from teleop_core.rejects import RejectCounter

log = logging.getLogger(__name__)


class DeviceError(ValueError):
    """The device cannot work with what the follower reports (e.g. a 2D operator, a 3D task).

    A device says so by raising a ``ValueError`` from ``observe``; the leader stops and the CLI
    prints the device's message as its one-line error: the fix is in the leader's options, so a
    retry or a traceback would not help.
    """


@dataclass(frozen=True)
class LeaderConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    leader_id: str = "leader"
    device: str = "sim-operator"
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        keys.check_segment(self.leader_id, "leader id")


def run_leader(
    config: LeaderConfig, bus: Bus, device: LeaderDevice, stop: threading.Event, clock: Clock = monotonic
) -> int:
    """Stream the device until ``stop`` or until it runs out; returns the number of samples sent.

    A fixed-rate device is sampled at its ``rate_hz``; an event-driven one each time it has input,
    and at least at ``rate_hz`` (keep-alive) while it has none (see ``LeaderDevice``). A sample with
    ``abort_trial`` set is followed by a ``trial_abort`` task event for that trial.

    Raises ``DeviceError`` when the device rejects the feedback (a ``ValueError`` from ``observe``).
    """
    session = config.bus.session
    rejects = RejectCounter(f"leader {config.leader_id}")
    latest: list[FollowerState] = []
    lock = threading.Lock()

    def keep_latest(state: FollowerState, payload: bytes) -> None:
        latest[:] = [state]

    samples = bus.publisher(keys.leader_sample(session, config.leader_id), "control")
    task_events = bus.publisher(keys.task_events(session), "event")
    bus.subscribe(
        keys.leader_feedback(session, config.leader_id),
        rejects.guard(FollowerState, "leader_feedback", keep_latest, lock=lock),
    )
    bus.declare_alive("leader", config.leader_id)
    pace = "on input, keep-alive" if device.event_driven else "at"
    log.info("leader %s: device %s %s %.0f Hz", config.leader_id, device, pace, device.rate_hz)

    core = LeaderCore(device, sender=config.leader_id, now_s=clock())
    deadlines = Deadlines(device.rate_hz, core.start_s)

    def observe_latest(now_s: float) -> None:
        with lock:
            state = latest.pop() if latest else None
        if state is not None:
            try:
                core.on_feedback(state, now_s)
            except ValueError as exc:
                # the traceback stays available (--log-level DEBUG) in case it is a bug, not bad input
                log.debug(
                    "leader %s: device %s rejected the feedback", config.leader_id, device, exc_info=True
                )
                raise DeviceError(f"leader {config.leader_id}: {exc}") from exc

    aborts = 0
    while not stop.is_set():
        now_s = clock()
        observe_latest(now_s)
        sample = core.sample(now_s)
        if sample is None:
            log.info("leader %s: device finished after %d samples", config.leader_id, core.seq)
            break
        samples.put(sample)
        if (trial := core.last_input.abort_trial) is not None:
            aborts += 1
            abort = TaskEvent(sender=config.leader_id, seq=aborts, t_s=now_s, kind="trial_abort", trial=trial)
            task_events.put(abort)
            log.info("leader %s: the operator aborted trial %d", config.leader_id, trial)
        if device.event_driven:
            keep_alive_s = now_s + 1.0 / device.rate_hz
            while not stop.is_set() and (wait_s := keep_alive_s - clock()) > 0:
                if device.wait_for_input(wait_s):
                    break
                observe_latest(clock())
        else:
            deadlines.sleep_until_next(clock, stop)
    return core.seq
