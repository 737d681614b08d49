"""Replay a recording onto the bus with its original timing: the payload bytes, verbatim.

``only_leader`` replays only the leaders' samples, so a recorded operator drives a fresh gateway
and follower (another delay, scale policy or backend); ``bus.session`` re-keys every topic of the
recording into that session. Each message is published when it falls due, at
``start + (log time − first log time) / speed``, sleeping to that absolute deadline; a replay
that falls behind publishes what is overdue at once, back to back, until it has caught up with
those deadlines (the deadlines never move, so the spacing of the burst is not the original one).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from bridges.recording import RecordedMessage, RecordingError, read_messages, recorded_session
from teleop_core import keys
from teleop_core.messages import FollowerCommand, LeaderSample, Message, message_type_for_key

if TYPE_CHECKING:  # the replay is handed a bus
    from teleop_core.bus import Bus, BusConfig, Publisher, Stream

log = logging.getLogger(__name__)

MAX_SPEED = 1000.0
# A replay reproduces the recording, so nothing in it may be dropped on the way (live, states and
# status are latest-wins and may be): everything goes out with BLOCK delivery, the samples and
# commands express at control priority as they travel live, the rest as events.
_CONTROL: frozenset[type[Message]] = frozenset({LeaderSample, FollowerCommand})


@dataclass(frozen=True)
class ReplayConfig:
    path: Path
    bus: BusConfig  # its session is the one replayed into
    speed: float = 1.0
    only_leader: bool = False
    wait_for: frozenset[str] = field(default_factory=frozenset)  # "<role>/<id>" to wait for first
    wait_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not 0.0 < self.speed <= MAX_SPEED:
            raise ValueError(f"speed must be in (0, {MAX_SPEED:g}], got {self.speed}")
        for who in self.wait_for:
            role, _, process_id = who.partition("/")
            keys.check_segment(role, f"role in wait-for {who!r}")
            keys.check_segment(process_id, f"id in wait-for {who!r} (ROLE/ID)")
        if not self.wait_timeout_s > 0:
            raise ValueError(f"wait_timeout_s must be > 0, got {self.wait_timeout_s}")


def replayed_session(path: Path) -> str:
    """The session a recording was made in, where a replay goes unless told otherwise."""
    session = recorded_session(path)
    if session is None:
        raise RecordingError(f"{path}: the recording names no session and holds no Telescale message")
    return session


def is_leader_sample(topic: str) -> bool:
    return message_type_for_key(topic) is LeaderSample


def selected(messages: Iterator[RecordedMessage], *, only_leader: bool) -> Iterator[RecordedMessage]:
    return (m for m in messages if is_leader_sample(m.topic)) if only_leader else messages


def run_replay(config: ReplayConfig, bus: Bus, stop: threading.Event) -> Counter[str]:
    """Publish the recording (re-keyed into ``config.bus.session``); returns the messages sent per topic.

    Raises ``bridges.recording.RecordingError`` if the file is damaged (possibly part-way through).
    """
    session = config.bus.session
    bus.serve_config(
        "replay",
        "replay",
        {"path": str(config.path), "speed": config.speed, "only_leader": config.only_leader},
    )
    if config.wait_for:
        log.info("replay: waiting for %s", ", ".join(sorted(config.wait_for)))
        missing = bus.wait_alive(set(config.wait_for), timeout_s=config.wait_timeout_s, stop=stop)
        if missing and not stop.is_set():
            raise TimeoutError(
                f"not on the bus after {config.wait_timeout_s:g} s: {', '.join(sorted(missing))}"
            )
    bus.declare_alive("replay", "replay")
    publishers: dict[str, Publisher] = {}
    sent: Counter[str] = Counter()
    first_ns: int | None = None
    start_s = time.monotonic()
    for message in selected(read_messages(config.path), only_leader=config.only_leader):
        if first_ns is None:
            first_ns, start_s = message.log_time_ns, time.monotonic()
        due_s = start_s + (message.log_time_ns - first_ns) / 1e9 / config.speed
        wait_s = due_s - time.monotonic()
        if (wait_s > 0 and stop.wait(wait_s)) or stop.is_set():
            break
        topic = keys.in_session(message.topic, session)
        publisher = publishers.get(topic)
        if publisher is None:
            stream: Stream = "control" if message_type_for_key(topic) in _CONTROL else "event"
            publisher = publishers[topic] = bus.publisher(topic, stream)
        publisher.put_bytes(message.payload)
        sent[topic] += 1
    log.info("replayed %d messages on %d topics into session %s", sum(sent.values()), len(sent), session)
    return sent
