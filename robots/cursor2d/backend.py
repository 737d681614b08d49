"""The ``cursor2d`` follower: an instrument dot on the operator's canvas, running the Fitts task."""

from __future__ import annotations

from robots.base import BackendState, FollowerBackend, Setpoint, TaskOccurrence
from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask


class Cursor2D(FollowerBackend):
    name = "cursor2d"
    config_class = Cursor2DConfig
    control_rate_hz = 100.0  # no dynamics: the cycle only checks the watchdog and reports
    task_dims = 2

    def __init__(self, config: Cursor2DConfig) -> None:
        super().__init__(config)
        self.reset(0.0)

    def reset(self, now_s: float) -> None:
        self.task = FittsTask(self.config)
        self._position = (*self.task.center_px, 0.0)  # the instrument appears at the ring centre
        self._clicks_seen: int | None = None
        self._flags: tuple[str, ...] = ()

    def apply(self, setpoint: Setpoint, now_s: float) -> Setpoint:
        x = min(max(setpoint.position[0], 0.0), self.config.canvas_width_px)
        y = min(max(setpoint.position[1], 0.0), self.config.canvas_height_px)
        self._flags = ("clamped",) if (x, y) != tuple(setpoint.position[:2]) else ()
        self._position = (x, y, 0.0)
        # clicks are a cumulative counter: the first one seen sets the baseline (a follower may
        # start after the leader), every increase after that is a click taking effect now
        clicks = 0 if self._clicks_seen is None else max(setpoint.clicks - self._clicks_seen, 0)
        self._clicks_seen = setpoint.clicks
        self.task.record(now_s, self._position, engaged=setpoint.engaged, clicks=clicks, scale=setpoint.scale)
        return Setpoint(
            position=self._position, clicks=setpoint.clicks, engaged=setpoint.engaged, scale=setpoint.scale
        )

    def step(self, dt_s: float, now_s: float) -> None:
        return None  # the dot has no dynamics

    def state(self) -> BackendState:
        return BackendState(position=self._position, task=self.task.view(), flags=self._flags)

    def take_events(self) -> list[TaskOccurrence]:
        return self.task.take_events()

    @property
    def finished(self) -> bool:
        return self.task.done
