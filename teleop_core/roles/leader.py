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
from teleop_core.messages import FollowerState, LeaderSample
from teleop_core.rejects import RejectCounter
from teleop_core.rtt import RttFilter, echo_hold_s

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

    Raises ``DeviceError`` when the device rejects the feedback (a ``ValueError`` from ``observe``).
    """
    session = config.bus.session
    rejects = RejectCounter(f"leader {config.leader_id}")
    rtt = RttFilter()
    latest: list[FollowerState] = []
    lock = threading.Lock()

    def keep_latest(state: FollowerState, payload: bytes) -> None:
        latest[:] = [state]

    samples = bus.publisher(keys.leader_sample(session, config.leader_id), "control")
    bus.subscribe(
        keys.leader_feedback(session, config.leader_id),
        rejects.guard(FollowerState, "leader_feedback", keep_latest, lock=lock),
    )
    bus.declare_alive("leader", config.leader_id)
    log.info("leader %s: device %s at %.0f Hz", config.leader_id, device, device.rate_hz)

    start_s = clock()
    device.reset(start_s)
    deadlines = Deadlines(device.rate_hz, start_s)
    seq = 0
    while not stop.is_set():
        now_s = clock()
        with lock:
            state = latest.pop() if latest else None
        if state is not None:
            if state.leader_t_s is not None and start_s <= state.leader_t_s <= now_s:
                rtt.add(sent_s=state.leader_t_s, now_s=now_s, held_s=echo_hold_s(state))
            try:
                device.observe(state, rtt_s=rtt.filtered_s, now_s=now_s)
            except ValueError as exc:
                # the traceback stays available (--log-level DEBUG) in case it is a bug, not bad input
                log.debug(
                    "leader %s: device %s rejected the feedback", config.leader_id, device, exc_info=True
                )
                raise DeviceError(f"leader {config.leader_id}: {exc}") from exc
        out = device.sample(now_s)
        if out is None:
            log.info("leader %s: device finished after %d samples", config.leader_id, seq)
            break
        seq += 1
        samples.put(
            LeaderSample(
                sender=config.leader_id,
                seq=seq,
                t_s=now_s,
                position=out.position,
                orientation=out.orientation,
                grip=out.grip,
                clutch=out.clutch,
                clicks=out.clicks,
            )
        )
        deadlines.sleep_until_next(clock, stop)
    return seq
