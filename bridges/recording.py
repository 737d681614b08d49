"""MCAP recordings, the file side: writing, reading back, salvaging a truncated file, and trials.

A recording holds every message of one session as it travelled (the payload bytes, unchanged), with
its receive time (epoch ns, as MCAP expects: the stamp the recorder's Zenoh session gives it on
arrival, see ``recorder_bus``) as log and publish time, and the message's own ``seq`` as the MCAP
sequence; the message's ``t_s`` (its sender's monotonic clock) stays in the payload, never mixed in. A key Telescale defines gets a ``json`` channel
with the JSON Schema of its type, so the file describes itself (Foxglove, ``mcap`` readers). A
payload that is not a valid message of its key's type, and anything on a key Telescale does not
define, is still recorded, on a channel of the same topic without a schema (``json`` if it parses
as JSON, ``application/octet-stream`` otherwise): every channel with a schema holds only messages
that validate against it, and nothing is dropped.

Metadata records carry the session (``session``: the recorder's flags, e.g. the participant) and
each process's configuration as it answered on the bus (``config/<role>/<id>``), flattened to
dotted keys; a later record of the same name supersedes an earlier one.

Chunks are zstd-compressed and closed by the caller's ``flush()`` (the recorder does it every
0.5 s), so a recorder killed with SIGKILL leaves every closed chunk readable in order: ``salvage``
reads them sequentially and ``recover`` writes them into a complete file.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

import msgspec
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from teleop_core import keys
from teleop_core.clock import Deadlines
from teleop_core.messages import (
    ALL_MESSAGES,
    FollowerState,
    GatewayStatus,
    M,
    MessageError,
    TaskEvent,
    decode,
    json_schema,
    message_type_for_key,
)
from teleop_core.messages import Message as BusMessage
from teleop_core.session import TrialCollector, TrialRebuilder

if TYPE_CHECKING:  # the recorder is handed a bus; reading a file needs no zenoh
    from teleop_core.bus import Bus, BusConfig

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "telescale"
JSON = "json"
RAW = "application/octet-stream"
SCHEMA_PREFIX = "telescale."
CHUNK_SIZE_BYTES = 1 << 20  # a chunk also closes on size; the recorder closes it on time too
# what a damaged or truncated file raises from inside the mcap reader: a short read (EndOfFile), a
# record cut in the middle (struct), a chunk whose data is cut or wrong (zstd, CRC: ValueError), a
# file shorter than a footer (OSError from the seek to it), a corrupt length field, which the reader
# allocates before it reads (MemoryError; OverflowError past 2^63): a damaged file must never be a traceback
_DAMAGE = (
    McapError,
    struct.error,
    ValueError,
    zstandard.ZstdError,
    EOFError,
    OSError,
    MemoryError,
    OverflowError,
)
_CUT = (EndOfFile, struct.error)  # what a file cut in the middle of a record raises
# the recorder's queue inside Zenoh, taken every wake-up (0.1 s): room for a flood of about 650 k
# messages/s; when full, Zenoh holds up the senders, it never drops
QUEUE_CAPACITY = 1 << 16
Arrival = tuple[str, bytes, int | None]  # key, payload, receive time in epoch ns (see Bus.subscribe_queue)
_TYPES_BY_SCHEMA = {SCHEMA_PREFIX + t.__name__: t for t in ALL_MESSAGES}


class RecordingError(ValueError):
    """A file that cannot be read as a recording; the message says what is wrong and what can be rescued."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    log_time_ns: int
    payload: bytes
    schema_name: str | None  # None: the payload is not a valid message of a known type

    @property
    def message_type(self) -> type[BusMessage] | None:
        return _TYPES_BY_SCHEMA.get(self.schema_name) if self.schema_name else None


# ---------------------------------------------------------------------------------------------- writing


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested JSON-like data as MCAP metadata: dotted keys, strings as they are, other leaves as JSON."""
    flat: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value if isinstance(value, str) else json.dumps(value, default=str)
    return flat


def _mcap_writer(stream: IO[bytes]) -> Writer:
    writer = Writer(stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
    writer.start(profile="", library=LIBRARY)
    return writer


class RecordingWriter:
    """Writes a recording; not thread-safe (the recorder calls it from its one writer thread)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stream = path.open("wb")
        self._writer = _mcap_writer(self._stream)
        self._schemas: dict[type[BusMessage], int] = {}
        self._channels: dict[tuple[str, str], int] = {}  # (topic, schema name or encoding) -> id
        self._types: dict[str, type[BusMessage] | None] = {}  # by topic: parsing the key costs per message
        self.counts: Counter[str] = Counter()  # messages written per topic
        self._closed = False

    def add(self, topic: str, log_time_ns: int, payload: bytes) -> None:
        if topic not in self._types:
            self._types[topic] = message_type_for_key(topic)
        message_type = self._types[topic]
        sequence = 0
        if message_type is not None:
            try:
                sequence = decode(payload, message_type).seq
            except MessageError:
                channel_id = self._schemaless_channel(topic, payload, invalid_for=message_type)
            else:
                channel_id = self._typed_channel(topic, message_type)
        else:
            channel_id = self._schemaless_channel(topic, payload, invalid_for=None)
        self._writer.add_message(
            channel_id,
            log_time=log_time_ns,
            data=payload,
            publish_time=log_time_ns,
            sequence=sequence if sequence < 1 << 32 else 0,  # MCAP's sequence is a uint32
        )
        self.counts[topic] += 1

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, dict(values))

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS: it survives a SIGKILL from here on."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and index: the file is complete."""
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._stream.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _typed_channel(self, topic: str, message_type: type[BusMessage]) -> int:
        name = SCHEMA_PREFIX + message_type.__name__
        channel_id = self._channels.get((topic, name))
        if channel_id is None:
            schema_id = self._schemas.get(message_type)
            if schema_id is None:
                schema = json.dumps(json_schema(message_type)).encode()
                schema_id = self._schemas[message_type] = self._writer.register_schema(
                    name, "jsonschema", schema
                )
            channel_id = self._channels[(topic, name)] = self._writer.register_channel(topic, JSON, schema_id)
        return channel_id

    def _schemaless_channel(self, topic: str, payload: bytes, *, invalid_for: type[BusMessage] | None) -> int:
        encoding = JSON if _is_json(payload) else RAW
        channel_id = self._channels.get((topic, encoding))
        if channel_id is None:
            # said on the channel, so a reader knows why these messages have no schema
            metadata = {"invalid_for": SCHEMA_PREFIX + invalid_for.__name__} if invalid_for else {}
            channel_id = self._channels[(topic, encoding)] = self._writer.register_channel(
                topic, encoding, 0, metadata
            )
        return channel_id


def _is_json(payload: bytes) -> bool:
    try:
        msgspec.json.decode(payload)
    except msgspec.DecodeError:
        return False
    return True


# ---------------------------------------------------------------------------------------------- salvage


@dataclass
class Salvage:
    """What a sequential read of a file gets out of it, up to the first damage."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: int = 0
    counts: Counter[str] = field(default_factory=Counter)  # messages per topic
    metadata: list[Metadata] = field(default_factory=list)
    first_ns: int | None = None
    last_ns: int | None = None
    complete: bool = False  # the footer was reached
    damage: str | None = None  # why the read stopped early, if it did

    @property
    def span_s(self) -> float:
        return (self.last_ns - self.first_ns) / 1e9 if self.first_ns is not None and self.last_ns else 0.0


def salvage(
    stream: IO[bytes], *, on_message: Callable[[Schema | None, Channel, Message], None] | None = None
) -> Salvage:
    """Read ``stream`` record by record (closed chunks in file order) until its end or first damage.

    ``on_message(schema | None, channel, message)`` is called for every message read, in file order.
    """
    found = Salvage()
    reader = StreamReader(stream, validate_crcs=True)
    try:
        for record in reader.records:
            if isinstance(record, Schema):
                found.schemas[record.id] = record
            elif isinstance(record, Channel):
                found.channels[record.id] = record
            elif isinstance(record, Metadata):
                found.metadata.append(record)
            elif isinstance(record, Message):
                channel = found.channels.get(record.channel_id)
                if channel is None:
                    raise McapError(f"message on channel {record.channel_id}, which was never declared")
                found.messages += 1
                found.counts[channel.topic] += 1
                found.first_ns = record.log_time if found.first_ns is None else found.first_ns
                found.last_ns = record.log_time
                if on_message is not None:
                    on_message(found.schemas.get(channel.schema_id), channel, record)
            elif isinstance(record, Footer):
                found.complete = True
    except _CUT:
        found.damage = f"the file ends in the middle of a record (byte {stream.tell()})"
    except _DAMAGE as exc:
        found.damage = f"{_describe(exc)} (near byte {stream.tell()})"
    return found


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


@dataclass(frozen=True)
class RecoverReport:
    messages: int
    counts: dict[str, int]
    metadata: int
    span_s: float
    complete: bool
    damage: str | None


def recover(broken: Path, fixed: Path) -> RecoverReport:
    """Copy everything readable in ``broken`` (channels, schemas, messages, metadata) into a complete ``fixed``."""
    if broken.resolve() == fixed.resolve():
        raise RecordingError(f"{fixed}: write the recovered recording to another file than {broken}")
    with _open(broken) as source:
        _check_magic(broken, source)
        with fixed.open("wb") as out:
            writer = _mcap_writer(out)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}

            def copy(schema: Schema | None, channel: Channel, message: Message) -> None:
                if channel.id not in channel_ids:
                    if schema is not None and schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(
                            schema.name, schema.encoding, schema.data
                        )
                    channel_ids[channel.id] = writer.register_channel(
                        channel.topic,
                        channel.message_encoding,
                        schema_ids[schema.id] if schema is not None else 0,
                        channel.metadata,
                    )
                writer.add_message(
                    channel_ids[channel.id],
                    log_time=message.log_time,
                    data=message.data,
                    publish_time=message.publish_time,
                    sequence=message.sequence,
                )

            found = salvage(source, on_message=copy)
            for record in found.metadata:
                writer.add_metadata(record.name, record.metadata)
            writer.finish()
    return RecoverReport(
        messages=found.messages,
        counts=dict(found.counts),
        metadata=len(found.metadata),
        span_s=found.span_s,
        complete=found.complete,
        damage=found.damage,
    )


# ---------------------------------------------------------------------------------------------- reading


def read_messages(path: Path | str) -> Iterator[RecordedMessage]:
    """Every message of a complete recording, in log-time order; ``RecordingError`` if the file is damaged."""
    path = Path(path)
    with _open(path) as stream:
        reader = _complete_reader(path, stream)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                yield RecordedMessage(
                    topic=channel.topic,
                    log_time_ns=message.log_time,
                    payload=message.data,
                    schema_name=schema.name
                    if schema is not None and schema.name in _TYPES_BY_SCHEMA
                    else None,
                )
        except _DAMAGE as exc:
            raise _damaged(path, stream, f"a damaged chunk ({_describe(exc)})") from None


def recorded_session(path: Path, metadata: Mapping[str, Mapping[str, str]] | None = None) -> str | None:
    """The session a recording was made in: its ``session`` metadata, else its first message's key;
    None if it says neither. ``metadata``: the file's, if already read."""
    session = (read_metadata(path) if metadata is None else metadata).get("session", {}).get("session")
    if session is not None:
        return session
    first = next(iter(read_messages(path)), None)
    parts = None if first is None else keys.parse(first.topic)
    return None if parts is None else parts.session


def read_metadata(path: Path | str) -> dict[str, dict[str, str]]:
    """The metadata records by name (a later record of a name supersedes an earlier one)."""
    path = Path(path)
    with _open(path) as stream:
        reader = _complete_reader(path, stream)
        try:
            return {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        except _DAMAGE as exc:
            raise _damaged(path, stream, f"a damaged metadata record ({_describe(exc)})") from None


def _open(path: Path) -> IO[bytes]:
    try:
        return path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror}") from None


def _check_magic(path: Path, stream: IO[bytes]) -> None:
    start = stream.read(len(MAGIC))
    stream.seek(0)
    if not start:
        raise RecordingError(f"{path}: the file is empty, not an MCAP recording; nothing to recover")
    if MAGIC.startswith(start) and start != MAGIC:
        raise RecordingError(
            f"{path}: the file ends inside the MCAP magic ({len(start)} bytes); nothing to recover"
        )
    if start != MAGIC:
        raise RecordingError(
            f"{path}: not an MCAP file (it starts with {start!r}, not the MCAP magic); nothing to recover"
        )


def _complete_reader(path: Path, stream: IO[bytes]) -> SeekingReader:
    _check_magic(path, stream)
    reader = SeekingReader(stream, validate_crcs=True)
    try:
        reader.get_summary()
    except _DAMAGE:
        raise _damaged(
            path, stream, "no MCAP footer: the file is truncated (was the recorder killed?)"
        ) from None
    return reader


def _damaged(path: Path, stream: IO[bytes], what: str) -> RecordingError:
    stream.seek(0)
    found = salvage(stream)
    if found.messages == 0:
        return RecordingError(f"{path}: {what}; it holds no readable message, nothing to recover")
    return RecordingError(
        f"{path}: {what}; 'telescale recover {path} FIXED.mcap' can rescue {found.messages} messages "
        f"({found.span_s:.1f} s)"
    )


# ---------------------------------------------------------------------------------------------- recorder


@dataclass(frozen=True)
class RecorderConfig:
    """What ``telescale record`` does: record ``bus.session`` into ``out``."""

    out: Path
    bus: BusConfig
    recorder_id: str = "recorder"
    meta: Mapping[str, str] = field(default_factory=dict)  # written as the ``session`` metadata record
    wake_s: float = 0.1  # how often the writer takes what arrived
    flush_s: float = 0.5  # how often the open chunk is closed: a SIGKILL loses at most about this much

    def __post_init__(self) -> None:
        keys.check_segment(self.recorder_id, "recorder id")
        if not 0.0 < self.flush_s <= 1.0:
            raise ValueError(
                f"flush_s must be in (0, 1] s (a SIGKILL loses about this much), got {self.flush_s}"
            )
        if not 0.0 < self.wake_s <= self.flush_s:
            raise ValueError(f"wake_s must be in (0, flush_s = {self.flush_s}] s, got {self.wake_s}")


# Zenoh's runtimes (ZENOH_RUNTIME, RON) for the recorder's process: its receive tasks run on the
# application's thread instead of handing every sample across threads, which at three 1 kHz
# streams costs about 0.05 core of the recorder's 0.2 (measured here); set before Zenoh starts.
ZENOH_RUNTIME = "(rx: (handover: app), net: (handover: app), acc: (handover: app), tx: (handover: app))"


def recorder_bus(config: BusConfig) -> BusConfig:
    """``config`` with Zenoh timestamping on: the recorder's session stamps each sample as it arrives.

    Those stamps are the receive times the recorder writes, taken in Zenoh's receive path: the
    samples wait in a queue inside Zenoh and the writer takes them in batches, so no Python runs
    per sample (a callback per sample would cost about as much again as all the writing).
    """
    return dataclasses.replace(config, overrides=(*config.overrides, "timestamping/enabled:true"))


class _ConfigWatcher:
    """Asks the bus for the processes' configurations when a process appears, off the Zenoh threads.

    A query waits for its replies, which a Zenoh callback must never do, and which would hold up the
    writer's flush cadence: so one small thread of its own does it and hands back what changed. It
    sleeps until a process appears or it is closed (one event for both, so nothing polls), and is
    joined before the session closes, so no query runs against a closed session.
    """

    QUERY_TIMEOUT_S = 1.0

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._wake = threading.Event()  # a process appeared, or close() was called
        self._wake.set()  # the processes already there
        self._closing = False
        self._failed = False  # a failing query is logged once, not at every process that appears
        self._lock = threading.Lock()
        self._changed: dict[str, dict[str, str]] = {}
        self._written: dict[str, dict[str, str]] = {}
        self._thread = threading.Thread(target=self._run, name="recorder-configs", daemon=True)

    def start(self) -> None:
        self._bus.on_alive(self._on_alive)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and wait for it, up to a query's timeout (it may be in one)."""
        self._closing = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(self.QUERY_TIMEOUT_S + 1.0)
            if self._thread.is_alive():
                log.warning("recorder: the configuration query did not finish; closing without it")

    def _on_alive(self, who: str, appeared: bool) -> None:
        log.info("recorder: %s %s", who, "appeared" if appeared else "left")
        if appeared:
            self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()  # before the check: a close() from here on sets it again
            if self._closing:
                return
            self.query()

    def query(self) -> None:
        """Ask for the configurations once and keep what changed; a failure is logged (once), never raised."""
        try:
            found = self._bus.query_configs(timeout_s=self.QUERY_TIMEOUT_S)
        # a Zenoh error (ZError; bus.py alone imports zenoh) must not end the thread silently:
        # logged once, and the next process to appear tries again
        except Exception as exc:
            if not self._failed:
                self._failed = True
                log.warning("recorder: cannot query the configurations (%s); recording without them", exc)
            return
        for who, description in found.items():
            name, flat = f"config/{who}", flatten(description)
            if self._written.get(name) != flat:
                log.info("recorder: configuration of %s", who)
                self._written[name] = flat
                with self._lock:
                    self._changed[name] = flat

    def take(self) -> dict[str, dict[str, str]]:
        with self._lock:
            changed, self._changed = self._changed, {}
        return changed


def run_recorder(config: RecorderConfig, bus: Bus, stop: threading.Event) -> Counter[str]:
    """Record the session until ``stop``; returns the messages written per topic."""
    session = config.bus.session
    configs = _ConfigWatcher(bus)
    with RecordingWriter(config.out) as writer:
        started = datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")
        writer.add_metadata("session", {"session": session, "recorder_started_utc": started, **config.meta})
        take = bus.subscribe_queue(keys.session_all(session), QUEUE_CAPACITY)
        configs.start()
        try:
            # the token says "recording": declared after the subscription, so whoever waits for it
            # (the demo, a test) knows that what it publishes from then on is recorded
            bus.declare_alive("recorder", config.recorder_id)
            log.info("recording %s to %s", keys.session_all(session), config.out)
            deadlines = Deadlines(1.0 / config.wake_s, time.monotonic())
            flushed_s = time.monotonic()
            while not stop.is_set():
                deadlines.sleep_until_next(stop=stop)
                _write(writer, take, configs)
                # half a wake-up early is on time: flushed_s is taken after that wake-up's work, so
                # the wake-up flush_s later finds a little less than flush_s gone, and a strict test
                # would close chunks a whole wake-up late (every 0.6 s instead of 0.5)
                if time.monotonic() - flushed_s >= config.flush_s - config.wake_s / 2:
                    writer.flush()
                    flushed_s = time.monotonic()
        finally:
            configs.close()  # joined here, before the caller closes the session its query uses
        _write(writer, take, configs)
    total = sum(writer.counts.values())
    log.info("wrote %d messages on %d topics to %s", total, len(writer.counts), config.out)
    for topic, count in sorted(writer.counts.items()):
        log.info("  %8d  %s", count, topic)
    return writer.counts


def _write(writer: RecordingWriter, take: Callable[[], list[Arrival]], configs: _ConfigWatcher) -> None:
    for name, values in configs.take().items():
        writer.add_metadata(name, values)
    taken_ns = time.time_ns()
    for topic, payload, received_ns in take():
        # no stamp only on a bus without timestamping (not one from recorder_bus): the take time,
        # up to a wake-up late, is the best there is
        writer.add(topic, taken_ns if received_ns is None else received_ns, payload)


# ---------------------------------------------------------------------------------------------- trials


def recorded_trials(
    path: Path | str, *, user: str | None = None, source: Literal["recording", "events"] = "recording"
) -> list[dict[str, float | int | str]]:
    """The trials table of a recording, with the live task's metric code or its own metrics.

    ``source="recording"`` recomputes every trial from the recorded follower states and clicks
    (``TrialRebuilder``, the task's units from the follower's backend in the metadata), so a
    salvaged file gives its finished trials even without their trial_end events; a trial cut off
    before its last click is logged and left out. ``source="events"`` gives the follower's own
    trial_end metrics, by the live demo's ``TrialCollector``. Either way the messages go in log-time
    order (the order the recorder received them). ``user`` defaults to the ``user`` of the
    recording's session metadata.
    """
    path = Path(path)
    meta = read_metadata(path)
    user = user or meta.get("session", {}).get("user")
    if not user:
        raise RecordingError(
            f"{path}: the recording names no participant (no user in its metadata); pass --user NAME"
        )
    if source == "events":
        collector = TrialCollector(user)
        for message in read_messages(path):
            if message.message_type is TaskEvent:
                collector.on_event(_decode(path, message, TaskEvent))
            elif message.message_type is GatewayStatus:
                collector.on_status(_decode(path, message, GatewayStatus))
        return collector.rows
    dims, length_per_unit, with_force = _task_units(path, _follower_backend(path, meta))
    rebuilder = TrialRebuilder(
        user, dims=dims, length_per_unit=length_per_unit, with_force_penalty=with_force
    )
    for message in read_messages(path):
        message_type = message.message_type
        # the follower's own states only: the leader's feedback repeats them, delayed
        if message_type is FollowerState and not _is_follower_state(message.topic):
            continue
        if message_type in (TaskEvent, GatewayStatus, FollowerState):
            rebuilder.feed(message.log_time_ns / 1e9, _decode(path, message, message_type))
    return rebuilder.finish()


def _is_follower_state(topic: str) -> bool:
    parts = keys.parse(topic)
    return (
        parts is not None and parts.role == "follower" and parts.topic == "state" and bool(parts.process_id)
    )


def _follower_backend(path: Path, meta: Mapping[str, Mapping[str, str]]) -> str:
    """The follower's backend name: from its configuration in the metadata, else from its states."""
    names = {
        record["plugin.name"]
        for name, record in meta.items()
        if name.startswith("config/follower/") and "plugin.name" in record
    }
    if len(names) > 1:
        raise RecordingError(
            f"{path}: the recording has followers of several backends ({', '.join(sorted(names))}), so its "
            "trials cannot be recomputed with one task's units; use --from events"
        )
    if names:
        return names.pop()
    # a file whose follower configuration never reached the recorder: only the 3D task reports a
    # contact force in its states
    for message in read_messages(path):
        if message.message_type is FollowerState and _is_follower_state(message.topic):
            state = _decode(path, message, FollowerState)
            return "psm-mujoco" if state.contact_force_n is not None else "cursor2d"
    raise RecordingError(f"{path}: the recording holds no follower state, so no trial can be recomputed")


def _task_units(path: Path, backend: str) -> tuple[int, float, bool]:
    """(coordinates, metric length per task unit, force penalty?) of the task ``backend`` runs."""
    if backend == "cursor2d":
        from robots.cursor2d.task import FittsTask

        return 2, FittsTask.metric_length_per_unit, "contact_force_n" in FittsTask.extra_columns
    if backend == "psm-mujoco":
        from robots.psm.task import ReachTask

        return 3, ReachTask.metric_length_per_unit, "contact_force_n" in ReachTask.extra_columns
    raise RecordingError(
        f"{path}: cannot recompute the trials of a {backend!r} follower (known: cursor2d, psm-mujoco); "
        "use --from events for the follower's own metrics"
    )


def _decode(path: Path, message: RecordedMessage, message_type: type[M]) -> M:
    try:
        return decode(message.payload, message_type)
    except MessageError as exc:  # the recorder validates; a file from elsewhere may not have
        raise RecordingError(
            f"{path}: a message on {message.topic} at log time {message.log_time_ns} ns does not match "
            f"its schema {message.schema_name}: {exc}"
        ) from None
