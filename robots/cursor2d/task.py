"""The 2D Fitts target task: a ring of targets in ISO 9241-9 order, a click moves on to the next.

Pure logic. The log it keeps is the authors' raw trial file (time, instrument, click, clutch), from
the first click on, and the metrics come from the same ``modeling.metrics`` code that recomputes
the published tables.
"""

from __future__ import annotations

import math

import numpy as np

from modeling.metrics import trial_metrics
from robots.base import TaskOccurrence
from robots.cursor2d.config import Cursor2DConfig
from teleop_core.messages import TaskView


def ring_targets(
    center_px: tuple[float, float], diameter_px: float, *, n: int, theta0: float, direction: int
) -> np.ndarray:
    """Target centres (n×2): diametric pairs whose axis turns by 2π/n after every pair."""
    k = np.arange(n)
    angle = theta0 + direction * (k * math.pi + (k // 2) * 2 * math.pi / n)
    radius = diameter_px / 2
    return np.column_stack((center_px[0] + radius * np.cos(angle), center_px[1] + radius * np.sin(angle)))


class FittsTask:
    def __init__(self, config: Cursor2DConfig) -> None:
        self.config = config
        self.center_px = (config.canvas_width_px // 2, config.canvas_height_px // 2)
        self._rng = np.random.default_rng(config.seed)
        self.trial = -1
        self.clicks_total = 0
        self._events: list[TaskOccurrence] = []
        self._start_trial()

    @property
    def done(self) -> bool:
        return self.config.trials > 0 and self.trial >= self.config.trials

    def _start_trial(self) -> None:
        self.trial += 1
        self.clicks_in_trial = 0
        self._log: list[tuple[float, float, float, bool, bool, float]] = []
        if self.done:
            self._events.append(TaskOccurrence("task_done", self.trial - 1))
            return
        self.targets = ring_targets(
            self.center_px,
            self.config.ring_diameter_px,
            n=self.config.n_targets,
            theta0=float(self._rng.uniform(0, 2 * math.pi)),
            direction=int(self._rng.choice((-1, 1))),
        )
        self._events.append(
            TaskOccurrence(
                "trial_start", self.trial, targets=tuple((float(x), float(y), 0.0) for x, y in self.targets)
            )
        )

    def record(
        self, now_s: float, position: tuple[float, float, float], *, engaged: bool, clicks: int, scale: float
    ) -> None:
        """One instrument sample as the follower applied it, with the clicks that took effect now."""
        for _ in range(clicks):
            if self.done:
                return
            self._click(now_s, position, engaged, scale)
        # like the authors' game the log starts at the first click; the metrics need increasing time
        if not clicks and self._log and not self.done and now_s > self._log[-1][0]:
            self._log.append((now_s, position[0], position[1], False, engaged, scale))

    def _click(self, now_s: float, position: tuple[float, float, float], engaged: bool, scale: float) -> None:
        if self._log and now_s <= self._log[-1][0]:
            now_s = np.nextafter(self._log[-1][0], np.inf)  # two clicks in one sample: keep time increasing
        self._log.append((now_s, position[0], position[1], True, engaged, scale))
        self.clicks_in_trial += 1
        self.clicks_total += 1
        self._events.append(TaskOccurrence("click", self.trial, position=position))
        if self.clicks_in_trial == self.config.n_targets:
            self._events.append(TaskOccurrence("trial_end", self.trial, metrics=self._metrics()))
            self._start_trial()

    def _metrics(self) -> dict[str, float]:
        log = np.array([row[:3] for row in self._log])
        flags = np.array([row[3:5] for row in self._log], dtype=bool)
        t0 = log[0, 0]
        metrics = trial_metrics(
            log[:, 0] - t0,
            log[:, 1:3],
            flags[:, 0],
            flags[:, 1],
            self.targets,
            target_width=self.config.target_width_px,
        )
        row = {key: float(value) for key, value in metrics.as_row().items()}
        row["scale"] = float(np.median([entry[5] for entry in self._log]))
        return row

    def view(self) -> TaskView:
        if self.done:
            last = (self.center_px[0], self.center_px[1], 0.0)
            return TaskView(
                trial=self.trial,
                target_index=0,
                target=last,
                next_target=None,
                target_radius=self.config.target_width_px / 2,
                clicks=self.clicks_total,
                done=True,
            )
        index = self.clicks_in_trial
        nxt = self.targets[index + 1] if index + 1 < len(self.targets) else None
        return TaskView(
            trial=self.trial,
            target_index=index,
            target=(float(self.targets[index, 0]), float(self.targets[index, 1]), 0.0),
            next_target=None if nxt is None else (float(nxt[0]), float(nxt[1]), 0.0),
            target_radius=self.config.target_width_px / 2,
            clicks=self.clicks_total,
        )

    def take_events(self) -> list[TaskOccurrence]:
        events, self._events = self._events, []
        return events
