"""The follower process: runs a backend at a fixed rate and applies commands the moment they arrive.

A command is handed to the backend in the subscriber callback, the moment it arrives: a backend's
``apply`` only validates and stores the setpoint (its ``step`` does the work), and handing the
command to the loop thread instead would cost a thread wake-up, about 0.1 ms here, on every
command. The loop sleeps to absolute deadlines; each cycle checks the watchdog and steps the
backend, and the state goes out at its own, lower rate (``state_rate_hz``), as the dVRK publishes
at 100 Hz while its control loop runs at 1 kHz. Task events are numbered in the cycle, under the
lock, and built after it is released, since building a trial end computes the trial's metrics
(milliseconds) and commands must not wait for that.

A backend with a camera (``camera_rate_hz`` > 0) is rendered in a thread of its own: it takes a
snapshot of the scene under the lock and renders and encodes it outside, since a frame costs
milliseconds of (software) GL that the control loop and the command callback must not wait for.
At exit the follower logs how late its cycles started after their deadlines and how long their
work took (``CycleStats``), so a benchmark can judge the real-time loop without instrumenting it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from dataclasses import dataclass, field
from typing import Any

from robots.base import FollowerBackend
from teleop_core import keys
from teleop_core.bus import Bus, BusConfig, Publisher
from teleop_core.clock import Clock, Deadlines, monotonic
from teleop_core.follower_core import FollowerCore
from teleop_core.messages import CameraImage, FollowerCommand

log = logging.getLogger(__name__)

MAX_STEP_PERIODS = 10
EXIT_DRAIN_S = 0.5  # --exit-when-done: how long the last messages get to leave before the session closes
# The camera thread's nice value: when rendering and the 1 kHz loop want the same core, the loop wins
# (a 30 Hz software-GL camera on 2 busy cores: the loop's p99 lateness 2.8–3.5 ms at nice 0, ~1 ms at 10).
CAMERA_NICE = 10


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


class CycleStats:
    """Histograms of each cycle's start lateness (after its deadline) and work time, O(1) per cycle."""

    BIN_S = 10e-6
    N_BINS = 10_000  # 10 µs bins up to 100 ms; anything later lands in the last bin

    def __init__(self) -> None:
        self.late = [0] * self.N_BINS
        self.work = [0] * self.N_BINS
        self.cycles = 0

    def add(self, late_s: float, work_s: float) -> None:
        self.late[min(max(int(late_s / self.BIN_S), 0), self.N_BINS - 1)] += 1
        self.work[min(max(int(work_s / self.BIN_S), 0), self.N_BINS - 1)] += 1
        self.cycles += 1

    @classmethod
    def percentile_ms(cls, counts: list[int], q: float) -> float:
        """The upper edge of the bin holding the q-th percentile (so never an underestimate)."""
        rank = q / 100 * sum(counts)
        total = 0
        for index, count in enumerate(counts):
            total += count
            if total >= rank and count:
                return (index + 1) * cls.BIN_S * 1e3
        return 0.0

    def summary(self) -> str:
        return ", ".join(
            f"{name} p50 {self.percentile_ms(counts, 50):.2f} p99 {self.percentile_ms(counts, 99):.2f} "
            f"max {self.percentile_ms(counts, 100):.2f} ms"
            for name, counts in (("late", self.late), ("work", self.work))
        )


def _run_camera(
    backend: FollowerBackend,
    lock: threading.Lock,
    images: Publisher,
    sender: str,
    stop: threading.Event,
    clock: Clock,
) -> None:
    # per thread on Linux, and inherited by the threads the GL driver starts from here
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), CAMERA_NICE)
    deadlines = Deadlines(backend.camera_rate_hz, clock())
    seq = 0
    while not stop.is_set():
        deadlines.sleep_until_next(clock, stop)
        if stop.is_set():
            break
        # Any failure here (the snapshot, the GL stack, a frame the message rejects, the bus) turns
        # the camera off with one line: the follower goes on without images.
        stage = "the snapshot"
        try:
            with lock:  # only the copy; rendering under the lock would stall the 1 kHz loop
                t_s = clock()
                snapshot = backend.camera_snapshot()
            stage = "rendering"
            frame = backend.render(snapshot)
            stage = "publishing"
            seq += 1
            images.put(
                CameraImage(
                    sender=sender,
                    seq=seq,
                    t_s=t_s,
                    camera=frame.camera,
                    format=frame.format,
                    width=frame.width_px,
                    height=frame.height_px,
                    data=frame.data,
                )
            )
        except Exception as exc:
            log.error("follower %s: camera off, %s failed: %s: %s", sender, stage, type(exc).__name__, exc)
            return
    if deadlines.overruns:
        log.info("follower %s: camera missed %d frames", sender, deadlines.overruns)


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

    camera_stop = threading.Event()
    camera: threading.Thread | None = None
    if backend.camera_rate_hz > 0:
        images = bus.publisher(keys.follower_camera(session, config.follower_id), "telemetry")
        camera = threading.Thread(
            target=_run_camera,
            args=(backend, lock, images, config.follower_id, camera_stop, clock),
            name="camera",
            daemon=True,
        )
        camera.start()
        log.info("follower %s: camera at %.0f Hz", config.follower_id, backend.camera_rate_hz)

    start_s = clock()
    deadlines = Deadlines(rate_hz, start_s)
    state_deadlines = Deadlines(state_rate_hz, start_s)
    stats = CycleStats()
    last_tick_s = start_s
    try:
        while not stop.is_set():
            due_s = deadlines.next_s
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
            for pending in events:  # built here, off the lock: a trial end computes its metrics
                event = pending.build()
                event_publisher.put(event)
                log.log(
                    logging.DEBUG if event.kind == "click" else logging.INFO,
                    "trial %d: %s%s",
                    event.trial,
                    event.kind,
                    f" {event.metrics}" if event.metrics else "",
                )
            stats.add(now_s - due_s, clock() - now_s)
            if config.exit_when_done and backend.finished:
                log.info("follower %s: task finished", config.follower_id)
                with lock:
                    states.put(core.state(clock()))  # the state after the last click, for recorders
                # closing the session drops what is still queued to send (measured: the last click,
                # the trial_end and task_done never reached a recorder), so let it drain first
                stop.wait(EXIT_DRAIN_S)
                break
    finally:
        camera_stop.set()
        if camera is not None:
            camera.join()
    elapsed_s = clock() - start_s
    log.info(
        "follower %s: %d cycles in %.1f s (%.1f Hz), %d overran; cycle %s",
        config.follower_id,
        stats.cycles,
        elapsed_s,
        stats.cycles / elapsed_s if elapsed_s > 0 else 0.0,
        deadlines.overruns,
        stats.summary(),
    )
