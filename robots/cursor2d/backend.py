"""The ``cursor2d`` follower: an instrument dot on the operator's canvas, running the Fitts task."""

from __future__ import annotations

from robots.base import BackendState, FollowerBackend, Setpoint, TaskOccurrence
from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask


class Cursor2D(FollowerBackend):
    name = "cursor2d"
    config_class = Cursor2DConfig
    control_rate_hz = 100.0  # no dynamics: the cycle checks the watchdog and logs the task
    task_dims = 2

    def __init__(self, config: Cursor2DConfig) -> None:
        super().__init__(config)
        self.reset(0.0)

    def reset(self, now_s: float) -> None:
        self.task = FittsTask(self.config)
        self._position = (*self.task.center_px, 0.0)  # the instrument appears at the ring centre
        self._clicks_seen: int | None = None
        # clicks since the last cycle, each with where the instrument was: they take effect in the next
        self._pending_clicks: list[tuple[tuple[float, float, float], int]] = []
        self._engaged, self._scale = True, 1.0
        self._flags: tuple[str, ...] = ()

    def apply(self, setpoint: Setpoint, now_s: float) -> Setpoint:
        x = min(max(setpoint.position[0], 0.0), self.config.canvas_width_px)
        y = min(max(setpoint.position[1], 0.0), self.config.canvas_height_px)
        self._flags = ("clamped",) if (x, y) != tuple(setpoint.position[:2]) else ()
        self._position = (x, y, 0.0)
        # clicks are a cumulative counter: the first one seen sets the baseline (a follower may
        # start after the leader), every increase after that is a click, taking effect this cycle
        if self._clicks_seen is not None and setpoint.clicks > self._clicks_seen:
            self._pending_clicks.append((self._position, setpoint.clicks - self._clicks_seen))
        self._clicks_seen = setpoint.clicks
        self._engaged, self._scale = setpoint.engaged, setpoint.scale
        return Setpoint(
            position=self._position, clicks=setpoint.clicks, engaged=setpoint.engaged, scale=setpoint.scale
        )

    def step(self, dt_s: float, now_s: float) -> None:
        # The dot has no dynamics, but the task logs here, once per control cycle, like the authors'
        # game polled every ~10 ms: commands arrive in bursts (a delay line releasing what is due
        # together, a trace's delay dropping), and rows microseconds apart would wreck the Simpson
        # integral of the overshoot (measured live: OSD of −1056 px).
        if self._clicks_seen is None:
            return  # no command yet
        for position, clicks in self._pending_clicks:
            self.task.record(now_s, position, engaged=self._engaged, clicks=clicks, scale=self._scale)
        self._pending_clicks.clear()
        self.task.record(now_s, self._position, engaged=self._engaged, clicks=0, scale=self._scale)

    def state(self) -> BackendState:
        return BackendState(position=self._position, task=self.task.view(), flags=self._flags)

    def take_events(self) -> list[TaskOccurrence]:
        return self.task.take_events()

    @property
    def finished(self) -> bool:
        return self.task.done
