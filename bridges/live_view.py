"""The live viewer: a process of its own beside the loop, subscribed to ``telescale/<session>/**``.

It never slows the loop. No Python runs per sample: Zenoh drops the fast streams to display rates
on arrival (``viewer_bus``), stamps each sample with its receive time and queues it, and one display
thread wakes at ``display_hz`` (absolute deadlines, no polling), takes what arrived, decodes it,
feeds the ``SessionView`` (which decimates paths and images further) and sends the rows. The queue
holds ``QUEUE_CAPACITY`` samples: only a viewer frozen for far longer than that (about 45 s of a
session's traffic after downsampling) would hold up the senders. ``telescale view`` runs it under
SCHED_IDLE, so the loop's processes on the same cores always come first. What it costs the loop
anyway (one more subscriber of the 1 kHz streams, their fan-out in the leader and the gateway) is
measured by ``benchmarks/viewer_cost.py``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

import rerun as rr

from bridges.recording import flatten
from bridges.rerun_view import SessionView, scene_from_configs
from teleop_core import keys
from teleop_core.bus import Bus, BusConfig
from teleop_core.clock import Deadlines
from teleop_core.messages import MessageError, decode, message_type_for_key

log = logging.getLogger(__name__)

VIEWER_ID = "viewer"  # its liveliness token, alive/viewer/viewer, says that it is subscribed
# Zenoh drops the fast streams to these rates on arrival, before any Python runs (the 1 kHz streams
# cost the viewer most). Paths are drawn at the display rate: commands come at twice that, so the
# decimation still finds one per display period. The undelayed path needs the clutch of every leader
# sample: at 250 Hz a clutch shorter than 4 ms is missed and a re-anchor is at most 4 ms late. The
# feedback is not drawn. A rule's rate is shared by all the keys it matches (one leader and one
# follower per session).
SAMPLE_HZ = 250.0
FEEDBACK_HZ = 1.0
QUEUE_CAPACITY = 20_000


@dataclass(frozen=True)
class LiveViewConfig:
    bus: BusConfig
    display_hz: float = 30.0

    def __post_init__(self) -> None:
        if not 1.0 <= self.display_hz <= 120.0:
            raise ValueError(f"--display-hz must be in [1, 120] Hz, got {self.display_hz}")


def viewer_bus(config: LiveViewConfig) -> BusConfig:
    """The viewer's bus: Zenoh ingress downsampling of the session's fast streams and timestamping
    (each sample stamped on arrival: the ``log_time``, as the recorder's); the user's ``--cfg`` last."""
    session = config.bus.session
    rates_hz = {
        keys.every_device(session, "leader", "sample"): SAMPLE_HZ,
        keys.every_device(session, "follower", "command"): 2 * config.display_hz,
        keys.every_device(session, "leader", "feedback"): FEEDBACK_HZ,
    }
    rules = [{"key_expr": key_expr, "freq": hz} for key_expr, hz in rates_hz.items()]
    downsampling = [{"flows": ["ingress"], "messages": ["put"], "rules": rules}]
    ours = (f"downsampling:{json.dumps(downsampling)}", "timestamping/enabled:true")
    return dataclasses.replace(config.bus, overrides=(*ours, *config.bus.overrides))


class _Rejects:
    """Payloads that are not valid messages of their key's type: counted, logged once per key and kind."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()

    def add(self, key: str, error: MessageError) -> None:
        if not self.counts[(key, error.kind)]:
            log.warning("viewer: ignoring %s messages on %s (%s)", error.kind, key, error)
        self.counts[(key, error.kind)] += 1


def run_live_view(
    config: LiveViewConfig, bus: Bus, recording: rr.RecordingStream, stop: threading.Event
) -> SessionView:
    """View the session until ``stop``; returns the view (its counters) after the last rows went out."""
    take = bus.subscribe_queue(keys.session_all(config.bus.session), QUEUE_CAPACITY)
    bus.declare_alive("viewer", VIEWER_ID)
    configs = {f"config/{who}": flatten(found) for who, found in bus.query_configs(timeout_s=1.0).items()}
    view = SessionView(recording, hint=scene_from_configs(configs), path_hz=config.display_hz)
    rejects = _Rejects()
    log.info("viewing %s at %g Hz", keys.session_all(config.bus.session), config.display_hz)
    deadlines = Deadlines(config.display_hz, time.monotonic())
    while not stop.is_set():
        deadlines.sleep_until_next(stop=stop)
        _show(view, take(), rejects)
    _show(view, take(), rejects)
    view.finish()
    log.info(
        "viewer stopped: %d rows sent, %d display ticks late, %d rejected",
        view.rows_sent,
        deadlines.overruns,
        rejects.counts.total(),
    )
    return view


def _show(view: SessionView, arrived: list[tuple[str, bytes, int | None]], rejects: _Rejects) -> None:
    taken_ns = time.time_ns()  # only for a bus without timestamping (not one from viewer_bus)
    for key, payload, received_ns in arrived:
        message_type = message_type_for_key(key)
        if message_type is None:
            continue  # a key Telescale does not define: nothing to draw
        try:
            message = decode(payload, message_type)
        except MessageError as exc:
            rejects.add(key, exc)
            continue
        view.feed(key, taken_ns if received_ns is None else received_ns, message)
    view.flush()
