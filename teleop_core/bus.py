"""The bus: Zenoh session setup, publishers, subscribers and liveliness. The only module that imports zenoh.

Every process opens one session with ``with open_bus(config) as bus:`` and declares everything inside
it. Handlers given to ``subscribe`` run on the Zenoh thread that received the sample, holding the
GIL, so they must be short and never wait: decode, validate, and hand the message on (the follower
stores a setpoint, the gateway queues or releases a due message); anything slow belongs in a loop.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from teleop_core import keys
from teleop_core.messages import Message, encode

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
# control: samples and commands, every one matters (clicks, recordings, metrics): never dropped, a
#   congested link delays them instead (BLOCK), sent at once (express) at the top priority.
# telemetry: states, feedback, status: latest wins, so under congestion old ones are dropped.
# event: task events: rare, never dropped, batching is fine.
Stream = Literal["control", "telemetry", "event"]
_DELIVERY: dict[str, tuple[bool, zenoh.Priority, zenoh.CongestionControl]] = {
    "control": (True, zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
    "telemetry": (True, zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.DROP),
    "event": (False, zenoh.Priority.DATA, zenoh.CongestionControl.BLOCK),
}
# Peers retry quickly so that a role started before its peers connects within a second of them
# appearing (Zenoh's default back-off grows to 4 s).
_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}


@dataclass(frozen=True)
class BusConfig:
    session: str = "default"
    mode: Mode = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = True
    zenoh_config: Path | None = None
    overrides: tuple[str, ...] = ()  # "KEY:JSON5VALUE", applied last

    def __post_init__(self) -> None:
        keys.check_segment(self.session, "session")
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {self.mode!r}")
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs --connect ENDPOINT (the router to use)")
        for override in self.overrides:
            if ":" not in override:
                raise ValueError(f"--cfg takes KEY:VALUE, got {override!r}")


def zenoh_config(config: BusConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(config.zenoh_config)) if config.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(config.mode))
    if config.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
        conf.insert_json5("connect/retry", json.dumps(_RETRY))
    if config.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    if not config.multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for override in config.overrides:
        key, value = override.split(":", 1)
        conf.insert_json5(key, value)
    return conf


class Publisher:
    """Publishes messages of one type on one key."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher

    def put(self, message: Message) -> None:
        self._publisher.put(encode(message))

    def put_bytes(self, payload: bytes) -> None:
        self._publisher.put(payload)


class Bus:
    def __init__(self, session: zenoh.Session, config: BusConfig) -> None:
        self.session = session
        self.config = config
        self._handles: list[object] = []  # dropping a Zenoh handle undeclares it: keep them all

    def publisher(self, key: str, stream: Stream) -> Publisher:
        """A publisher with the delivery its stream needs (see ``Stream``)."""
        express, priority, congestion = _DELIVERY[stream]
        publisher = self.session.declare_publisher(
            key, express=express, priority=priority, congestion_control=congestion
        )
        self._handles.append(publisher)
        return Publisher(publisher)

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> None:
        """Call ``handler(key, payload)`` on a Zenoh thread for every sample on ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr), sample.payload.to_bytes())

        # indirect=False: run on the Zenoh thread that received the sample, not handed on to a
        # separate Python thread (one thread wake-up less per message); hence handlers must be tiny.
        callback = zenoh.handlers.Callback(on_sample, indirect=False)
        self._handles.append(self.session.declare_subscriber(key, callback))

    def subscribe_queue(self, key: str, capacity: int) -> Callable[[], list[tuple[str, bytes, int | None]]]:
        """Queue every sample on ``key`` inside Zenoh, with no Python run per sample; returns ``take()``.

        ``take()`` empties the queue: ``(key, payload, timestamp_ns)`` in arrival order, the
        timestamp being the sample's Zenoh timestamp (epoch ns; None unless timestamping is on, in
        which case this session stamps each sample on arrival unless a sender already did). A full
        queue holds up the senders (backpressure); it never drops. For a consumer of every message
        that takes them in batches (the recorder), this costs a fraction of a callback per sample.
        """
        subscriber = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._handles.append(subscriber)

        def take() -> list[tuple[str, bytes, int | None]]:
            taken = []
            while (sample := subscriber.try_recv()) is not None:
                stamp = sample.timestamp
                taken.append(
                    (
                        str(sample.key_expr),
                        sample.payload.to_bytes(),
                        stamp.get_time_as_ntp64().as_nanos() if stamp is not None else None,
                    )
                )
            return taken

        return take

    def serve_config(self, role: str, process_id: str, description: Mapping[str, Any]) -> None:
        """Answer queries on ``keys.config`` with this process's configuration, as JSON."""
        key = keys.config(self.config.session, role, process_id)
        payload = json.dumps(description, default=str, sort_keys=True).encode()
        self._handles.append(self.session.declare_queryable(key, lambda query: query.reply(key, payload)))

    def query_configs(self, timeout_s: float = 1.0) -> dict[str, dict[str, Any]]:
        """The configurations of the processes on the bus now, by ``<role>/<id>``."""
        prefix = keys.config_any(self.config.session).removesuffix("**")
        found = {}
        for reply in self.session.get(keys.config_any(self.config.session), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    found[str(reply.ok.key_expr).removeprefix(prefix)] = json.loads(
                        reply.ok.payload.to_bytes()
                    )
                except ValueError:
                    log.warning("ignoring a configuration that is not JSON on %s", reply.ok.key_expr)
        return found

    def declare_alive(self, role: str, process_id: str) -> None:
        self._handles.append(
            self.session.liveliness().declare_token(keys.alive(self.config.session, role, process_id))
        )

    def on_alive(self, handler: Callable[[str, bool], None]) -> None:
        """Call ``handler("<role>/<id>", appeared)`` on a Zenoh thread as liveliness tokens come and go.

        The tokens alive when this is declared are reported first, as appeared.
        """
        prefix = keys.alive_any(self.config.session).removesuffix("**")

        def on_sample(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr).removeprefix(prefix), sample.kind == zenoh.SampleKind.PUT)

        self._handles.append(
            self.session.liveliness().declare_subscriber(
                keys.alive_any(self.config.session), on_sample, history=True
            )
        )

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens currently on the bus, as ``<role>/<id>``."""
        prefix = keys.alive_any(self.config.session).removesuffix("**")
        replies = self.session.liveliness().get(keys.alive_any(self.config.session), timeout=timeout_s)
        return {str(r.ok.key_expr).removeprefix(prefix) for r in replies if r.ok is not None}

    def wait_alive(
        self, wanted: set[str], *, timeout_s: float, stop: threading.Event | None = None
    ) -> set[str]:
        """Wait until every ``<role>/<id>`` in ``wanted`` is alive; returns those still missing."""
        deadline = time.monotonic() + timeout_s
        missing = set(wanted)
        while missing and time.monotonic() < deadline and not (stop and stop.is_set()):
            missing = wanted - self.alive(timeout_s=0.5)
            if missing:
                time.sleep(0.1)
        return missing


@contextmanager
def open_bus(config: BusConfig, *, stop: threading.Event | None = None) -> Iterator[Bus]:
    """Open a session; a client waits (retrying every 0.2 s) until its router is reachable."""
    try:
        conf = zenoh_config(config)
    except zenoh.ZError as exc:
        raise ConnectionError(f"invalid Zenoh configuration: {exc}") from None
    for attempt in itertools.count():
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError as exc:
            if config.mode != "client" or (stop is not None and stop.is_set()):
                raise ConnectionError(f"cannot open a Zenoh {config.mode} session: {exc}") from None
            if attempt == 0:
                log.info("waiting for a router at %s", ", ".join(config.connect))
            time.sleep(0.2)
    log.info(
        "zenoh %s session %s (session %r, connect %s, listen %s)",
        config.mode,
        session.zid(),
        config.session,
        list(config.connect) or "scouting",
        list(config.listen) or "default",
    )
    try:
        yield Bus(session, config)
    finally:
        session.close()
