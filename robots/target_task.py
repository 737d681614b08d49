"""What every click-to-advance target task shares: trials of targets, clicks, the log, the metrics.

A trial is a sequence of targets. The operator clicks when it judges the instrument is in the
current target and the click moves on to the next one, so the target error measures how far it
was. Like the authors' game the log starts at the first click, and when the trial's last target is
clicked its metrics come from ``modeling.metrics.trial_metrics``, the code that recomputes the
published tables; they are computed when the trial_end occurrence's ``metrics`` is first read (the
runner reads them off its lock, see ``robots.base.TaskOccurrence``). The 2D Fitts task
(``robots.cursor2d.task``) and the 3D reach task (``robots.psm.task``) differ only in their
targets, units and extra log columns. Pure logic: the time is passed in.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from typing import ClassVar

import numpy as np

from modeling.metrics import trial_metrics
from robots.base import TaskOccurrence
from teleop_core.messages import TaskView

# the log's fixed columns; a task's ``extra_columns`` follow them
TIME, CLICK, ENGAGED, SCALE, POSITION = 0, 1, 2, 3, slice(4, 7)
_FIXED_COLUMNS = 7


def ring_targets(
    center: tuple[float, float], diameter: float, *, n: int, theta0: float, direction: int
) -> np.ndarray:
    """Target centres (n×2) in ISO 9241-9 order: diametric pairs whose axis turns by 2π/n after
    every pair. Lengths in the units of ``center`` and ``diameter``."""
    k = np.arange(n)
    angle = theta0 + direction * (k * math.pi + (k // 2) * 2 * math.pi / n)
    radius = diameter / 2
    return np.column_stack((center[0] + radius * np.cos(angle), center[1] + radius * np.sin(angle)))


class RowLog:
    """Rows of ``width`` floats, appended once per control cycle as packed bytes.

    Appending costs one ``struct`` pack (~0.3 µs), and reading the trial back is one copy of the
    bytes: a list of tuples appends faster but converting it costs ~20 ms per 30 000 rows, a stall
    of the 1 kHz loop at every trial end.
    """

    def __init__(self, width: int) -> None:
        self.width = width
        self.last_time_s: float | None = None  # None until the first row
        self._pack = struct.Struct(f"{width}d").pack
        self._bytes = bytearray()

    def append(self, row: tuple[float, ...]) -> None:
        self._bytes += self._pack(*row)
        self.last_time_s = row[TIME]

    def to_array(self) -> np.ndarray:
        # a copy: a live view would export the buffer and forbid the next append
        return np.frombuffer(self._bytes, dtype=float).reshape(-1, self.width).copy()

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.to_array())


class TargetTask(ABC):
    """Trials of ``n_targets`` targets, ``trials`` of them (0 = unlimited), drawn from ``seed``.

    The trials are numbered from ``first_trial`` on (events, view and metrics alike), so that a
    session split over several follower processes, one task each, numbers its trials continuously.

    A subclass draws the targets (``_new_targets``), may add log columns (``extra_columns``, filled
    by the ``extras`` it passes to ``_record``) and metrics computed from them (``_extra_metrics``),
    and sets ``metric_length_per_unit`` when the trials table wants lengths in other units than the
    task's. It sets what ``_new_targets`` needs before calling ``__init__``, which draws the first
    trial.
    """

    extra_columns: ClassVar[tuple[str, ...]] = ()
    metric_length_per_unit: ClassVar[float] = 1.0

    def __init__(
        self,
        *,
        n_targets: int,
        trials: int,
        seed: int,
        target_radius: float,
        rest_point: tuple[float, float, float],
        first_trial: int = 0,
    ) -> None:
        if first_trial < 0:
            raise ValueError(f"first_trial must be ≥ 0, got {first_trial}")
        self.n_targets = n_targets
        self.trials = trials
        self.first_trial = first_trial
        self.target_radius = target_radius
        self.rest_point = rest_point  # what the view shows once the task is done
        self._rng = np.random.default_rng(seed)
        self.trial = first_trial - 1  # the session's number of the current trial
        self.clicks_total = 0
        self._events: list[TaskOccurrence] = []
        # the follower sends the view every cycle, and only a click or a new trial changes it
        self._view: TaskView | None = None
        self._view_key: tuple[int, int] | None = None
        self._start_trial()

    @abstractmethod
    def _new_targets(self, rng: np.random.Generator) -> np.ndarray:
        """The next trial's target centres, K×2 or K×3, in the task's units."""

    def _extra_metrics(self, time_s: np.ndarray, extras: np.ndarray) -> dict[str, float]:
        """Metrics from the ``extra_columns`` (``extras`` N×len(extra_columns)) of a finished trial."""
        return {}

    @property
    def done(self) -> bool:
        return self.trials > 0 and self.trial >= self.first_trial + self.trials

    def _start_trial(self) -> None:
        self.trial += 1
        self.clicks_in_trial = 0
        self._log = RowLog(_FIXED_COLUMNS + len(self.extra_columns))
        if self.done:
            self._events.append(TaskOccurrence("task_done", self.trial - 1))
            return
        self.targets = self._new_targets(self._rng)
        self._events.append(
            TaskOccurrence("trial_start", self.trial, targets=tuple(_vec3(t) for t in self.targets))
        )

    def _record(
        self,
        now_s: float,
        position: Sequence[float],
        engaged: bool,
        clicks: int,
        scale: float,
        extras: tuple[float, ...],
    ) -> None:
        """One sample of the instrument (3 coordinates) with the clicks that took effect in it."""
        if clicks > 0:
            for _ in range(clicks):
                if self.done:
                    return
                self._click(now_s, position, engaged, scale, extras)
        # Like the authors' game the log starts at the first click (once done, none comes); the
        # metrics need increasing time.
        elif (last_s := self._log.last_time_s) is not None and now_s > last_s:
            self._log.append((now_s, False, engaged, scale, *position, *extras))

    def _click(
        self, now_s: float, position: Sequence[float], engaged: bool, scale: float, extras: tuple[float, ...]
    ) -> None:
        last_s = self._log.last_time_s
        if last_s is not None and now_s <= last_s:  # two clicks in one sample: keep time increasing
            now_s = float(np.nextafter(last_s, np.inf))
        self._log.append((now_s, True, engaged, scale, *position, *extras))
        self.clicks_in_trial += 1
        self.clicks_total += 1
        self._events.append(
            TaskOccurrence(
                "click", self.trial, position=(float(position[0]), float(position[1]), float(position[2]))
            )
        )
        if self.clicks_in_trial == self.n_targets:
            # Only a snapshot here, since this runs in the control cycle under the runner's lock: the
            # finished log (``_start_trial`` gives the next trial a new one, so nothing appends to it
            # again) and the targets (replaced, never written to). The metrics, ~10 ms for a 30 s
            # trial, are computed when the occurrence's ``metrics`` is first read, off the lock.
            log, targets = self._log, self.targets
            self._events.append(
                TaskOccurrence("trial_end", self.trial, finish=lambda: self._metrics(log, targets))
            )
            self._start_trial()

    def _metrics(self, row_log: RowLog, targets: np.ndarray) -> dict[str, float]:
        """A finished trial's metrics, from its log and targets; uses nothing that changes after it."""
        log = row_log.to_array()
        time_s = log[:, TIME] - log[0, TIME]
        to_metric = self.metric_length_per_unit
        dims = targets.shape[1]
        metrics = trial_metrics(
            time_s,
            log[:, POSITION][:, :dims] * to_metric,
            log[:, CLICK] != 0,
            log[:, ENGAGED] != 0,
            targets * to_metric,
            target_width=2 * self.target_radius * to_metric,
        )
        row = {key: float(value) for key, value in metrics.as_row().items()}
        row["scale"] = float(np.median(log[:, SCALE]))
        row.update(self._extra_metrics(time_s, log[:, _FIXED_COLUMNS:]))
        return row

    def view(self) -> TaskView:
        key = (self.trial, self.clicks_total)
        if self._view is None or key != self._view_key:
            self._view, self._view_key = self._new_view(), key
        return self._view

    def _new_view(self) -> TaskView:
        if self.done:
            return TaskView(
                trial=self.trial,
                target_index=0,
                target=self.rest_point,
                next_target=None,
                target_radius=self.target_radius,
                clicks=self.clicks_total,
                n_targets=self.n_targets,
                done=True,
            )
        index = self.clicks_in_trial
        return TaskView(
            trial=self.trial,
            target_index=index,
            target=_vec3(self.targets[index]),
            next_target=_vec3(self.targets[index + 1]) if index + 1 < len(self.targets) else None,
            target_radius=self.target_radius,
            clicks=self.clicks_total,
            n_targets=self.n_targets,
        )

    def take_events(self) -> list[TaskOccurrence]:
        events, self._events = self._events, []
        return events


def _vec3(point: np.ndarray) -> tuple[float, float, float]:
    """A 2D or 3D point as the messages carry it (2D: z = 0)."""
    return (float(point[0]), float(point[1]), float(point[2]) if point.size > 2 else 0.0)
