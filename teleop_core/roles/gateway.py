"""The gateway process: a thin shell that feeds ``GatewayCore`` from the bus and wakes at due times.

Subscriber callbacks decode and queue. A message that is already due (no delay, or a line that is
behind) goes out from the callback at once; otherwise one release thread sleeps on a condition
until the earliest due message (or the next status tick) and publishes it then: nothing is polled.
Releases publish while holding the lock, so the two paths can never reorder messages; the price is
that a follower link congested enough to block a command (BLOCK delivery) also holds up the
intake of samples until it drains, which is the back-pressure a lossless control stream implies.
The follower's task check (``FollowerTaskCheck``) queries the bus on a worker of its own, never on
the release thread.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from teleop_core import keys
from teleop_core.bus import Bus, BusConfig
from teleop_core.clock import Clock, Deadlines, monotonic
from teleop_core.delay_line import DelayLine, DelayModel, FixedDelay
from teleop_core.gateway_core import GatewayCore
from teleop_core.messages import FollowerState, LeaderSample, TaskEvent
from teleop_core.rotations import quat_to_matrix
from teleop_core.scaling import FixedScale, ScalePolicy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GatewayConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    gateway_id: str = "gateway"
    leader_id: str = "leader"
    follower_id: str = "follower"
    forward: DelayModel = field(default_factory=lambda: FixedDelay(0.0))
    back: DelayModel = field(default_factory=lambda: FixedDelay(0.0))
    loss: float = 0.0
    policy: ScalePolicy = field(default_factory=lambda: FixedScale(1.0))
    status_hz: float = 10.0
    seed: int | None = None
    # leader frame -> follower frame, a unit quaternion (w, x, y, z); applied to motion and orientation
    frame_rotation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    # the follower backend the scale policy was made for (a model's task): another one is refused
    follower_task: str | None = None

    def __post_init__(self) -> None:
        for value, what in (
            (self.gateway_id, "gateway id"),
            (self.leader_id, "leader id"),
            (self.follower_id, "follower id"),
        ):
            keys.check_segment(value, what)
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed must be ≥ 0, got {self.seed}")
        if not 0.1 <= self.status_hz <= 1000:
            raise ValueError(f"status_hz must be in [0.1, 1000], got {self.status_hz}")
        if abs(math.fsum(c * c for c in self.frame_rotation) - 1.0) > 1e-6:
            raise ValueError(
                f"frame_rotation must be a unit quaternion (w, x, y, z), got {self.frame_rotation}"
            )


class FollowerTaskError(RuntimeError):
    """The follower runs another task than the one the scale policy was made for."""


class FollowerTaskCheck:
    """Checks the follower's backend, from its served configuration, each time it appears on the bus.

    The liveliness callback only notes the appearance; a worker thread (started at the first one)
    queries the configuration, so the gateway's loop never waits on the bus. Until the follower that
    appeared last passed, ``verified`` is clear and the gateway relays nothing; a mismatch is kept,
    ``on_failure`` is called, and the loop's ``raise_if_failed`` raises it. A check that cannot be
    done (no answer, a Zenoh error) fails the same way: a model's scale must not drive a follower
    whose task is unknown, and the worker must not die unseen with the gateway relaying nothing.
    ``close`` ends the worker.
    """

    QUERIES = 3  # a follower serves its configuration before its token appears; retries cover a slow reply

    def __init__(self, bus: Bus, follower_id: str, task: str, *, on_failure: Callable[[], None]) -> None:
        self._bus = bus
        self._key = f"follower/{follower_id}"
        self.task = task
        self.verified = threading.Event()
        self._on_failure = on_failure
        self._error: FollowerTaskError | None = None
        self._changed = threading.Condition()
        self._appearances = 0  # counts appearances, so a check overtaken by a newer one is discarded
        self._closed = False
        self._worker: threading.Thread | None = None
        bus.on_alive(self._alive)

    def _alive(self, key: str, appeared: bool) -> None:
        if key != self._key or not appeared:
            return
        with self._changed:
            self.verified.clear()
            self._appearances += 1
            if self._worker is None and not self._closed:
                self._worker = threading.Thread(target=self._run, name="follower-task-check", daemon=True)
                self._worker.start()
            self._changed.notify()

    def raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Stop the worker; a query under way ends within its 1 s timeout."""
        with self._changed:
            self._closed = True
            self._changed.notify()
            worker = self._worker
        if worker is not None:
            worker.join()

    def _run(self) -> None:
        checked = 0
        while True:
            with self._changed:
                while not self._closed and self._appearances == checked:
                    self._changed.wait()
                if self._closed:
                    return
                checked = self._appearances
            error: FollowerTaskError | None = None
            try:
                backend = self._query_backend()
            except FollowerTaskError as exc:
                error = exc
            except Exception as exc:  # else this thread would end unseen, and the gateway relay nothing
                error = FollowerTaskError(
                    f"could not check that {self._key} runs the scale model's task {self.task!r} "
                    f"({type(exc).__name__}: {exc}); not relaying to a follower of unknown task"
                )
            with self._changed:
                if self._closed or self._appearances != checked:
                    continue  # the follower appeared again meanwhile: that appearance is checked instead
                if error is None:
                    log.info("%s runs %r, the scale model's task", self._key, backend)
                    self.verified.set()
                    continue
                self._error = error
            self._on_failure()
            return

    def _query_backend(self) -> str | None:
        """The follower's backend if it is the model's task (else ``FollowerTaskError``); None if
        the check was closed meanwhile."""
        for _ in range(self.QUERIES):
            if self._closed:
                return None
            description = self._bus.query_configs(timeout_s=1.0).get(self._key)
            if description is not None:
                break
        else:
            raise FollowerTaskError(
                f"{self._key} did not answer with its configuration, so its task cannot be checked "
                f"against the scale model's ({self.task!r}); is it a telescale follower?"
            )
        backend = description.get("plugin", {}).get("name")
        if backend != self.task:
            raise FollowerTaskError(
                f"{self._key} runs backend {backend!r} but the scale model was fitted on task {self.task!r}: "
                f"refusing to follow it; fit a model on {backend!r} trials or run the follower with "
                f"--backend {self.task}"
            )
        return backend


def run_gateway(config: GatewayConfig, bus: Bus, stop: threading.Event, clock: Clock = monotonic) -> None:
    """Relay until ``stop``; raises ``FollowerTaskError`` if the follower runs another task than
    ``config.follower_task`` (the caller exits: the session closes, so the gateway leaves the bus)."""
    session = config.bus.session
    rng = np.random.default_rng(config.seed)
    start_s = clock()
    core = GatewayCore(
        sender=config.gateway_id,
        forward=DelayLine(config.forward, loss=config.loss, origin_s=start_s, rng=rng),
        back=DelayLine(config.back, loss=config.loss, origin_s=start_s, rng=rng),
        policy=config.policy,
        frame_rotation=quat_to_matrix(config.frame_rotation),
        now_s=start_s,
    )
    wake = threading.Condition()
    sleeping_until = [math.inf]  # the release thread's wake-up time: notify only if a message is due sooner
    commands = bus.publisher(keys.follower_command(session, config.follower_id), "control")
    feedback = bus.publisher(keys.leader_feedback(session, config.leader_id), "telemetry")
    status = bus.publisher(keys.gateway_status(session), "telemetry")

    def release(now_s: float) -> None:  # call holding ``wake``
        out_commands, out_feedback = core.release(now_s)
        for command in out_commands:
            commands.put(command)
        for item in out_feedback:
            feedback.put_bytes(item.payload)

    def arrived(due_s: float | None) -> None:  # call holding ``wake``
        if due_s is None:
            return
        now_s = clock()
        if due_s <= now_s:
            release(now_s)  # due already: a hand-over to the release thread would only add a wake-up
        elif due_s < sleeping_until[0]:
            wake.notify()

    def notify() -> None:
        with wake:
            wake.notify()

    check = (
        None
        if config.follower_task is None
        else FollowerTaskCheck(bus, config.follower_id, config.follower_task, on_failure=notify)
    )

    def on_sample(sample: LeaderSample) -> None:  # call holding ``wake``
        if check is None or check.verified.is_set():  # nothing goes to a follower not checked yet
            arrived(core.on_sample(sample, clock()))

    guard = core.rejects.guard
    bus.subscribe(
        keys.leader_sample(session, config.leader_id),
        guard(LeaderSample, "leader_sample", lambda s, _: on_sample(s), lock=wake),
    )
    bus.subscribe(
        keys.follower_state(session, config.follower_id),
        guard(FollowerState, "follower_state", lambda s, p: arrived(core.on_state(s, p, clock())), lock=wake),
    )
    bus.subscribe(
        keys.task_events(session),
        guard(TaskEvent, "task_event", lambda e, _: core.on_task_event(e, clock()), lock=wake),
    )
    bus.declare_alive("gateway", config.gateway_id)
    log.info(
        "gateway %s: %s -> %s, forward %s, return %s, loss %.3f, policy %s",
        config.gateway_id,
        config.leader_id,
        config.follower_id,
        config.forward,
        config.back,
        config.loss,
        config.policy,
    )

    status_ticks = Deadlines(config.status_hz, start_s)
    try:
        while not stop.is_set():
            if check is not None:
                check.raise_if_failed()
            with wake:
                now_s = clock()
                due_s = core.next_due_s()
                wake_s = min(status_ticks.next_s, due_s if due_s is not None else math.inf)
                if wake_s > now_s:
                    sleeping_until[0] = wake_s
                    wake.wait(min(wake_s - now_s, 0.5))  # bounded, so a stop request is seen promptly
                    sleeping_until[0] = -math.inf  # awake: arrivals need not notify
                    continue
                release(now_s)
                out_status = None
                if now_s >= status_ticks.next_s:
                    out_status = core.status(now_s)
                    status_ticks.advance(now_s)
            if out_status is not None:
                status.put(out_status)
    finally:
        if check is not None:
            check.close()  # before the caller closes the bus the check queries
