"""Trials-table rows from what a session publishes.

``TrialCollector`` takes the follower's own trial_end metrics (and the gateway status); the live
demo uses it. ``TrialRebuilder`` recomputes the metrics from the recorded follower states and
clicks with the task's own metric code (``modeling.metrics``), so a recording gives its trials
table even when the follower's trial_end events are missing. Both give rows of the same columns.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np

from modeling.metrics import force_penalty, trial_metrics
from modeling.trials import METRIC_COLUMNS
from teleop_core.messages import FollowerState, GatewayStatus, Message, TaskEvent

log = logging.getLogger(__name__)

Row = dict[str, float | int | str]


class TrialCollector:
    def __init__(self, user: str) -> None:
        self.user = user
        self.rows: list[Row] = []
        self.done = False
        self._status: GatewayStatus | None = None
        self._rtts_s: list[float] = []
        self._nominal_rtts_s: list[float] = []

    def on_status(self, status: GatewayStatus) -> None:
        self._status = status
        self._nominal_rtts_s.append(status.nominal_rtt_s)
        if status.rtt_s is not None:
            self._rtts_s.append(status.rtt_s)

    def on_event(self, event: TaskEvent) -> Row | None:
        """Returns the new row when ``event`` ends a trial."""
        if event.kind == "trial_start":
            self._rtts_s.clear()
            self._nominal_rtts_s.clear()
        elif event.kind == "task_done":
            self.done = True
        elif event.kind == "trial_end":
            return self.add_row(event.trial, event.metrics)
        return None

    def add_row(self, trial: int, metrics: Mapping[str, float | None]) -> Row:
        """The row of ``trial`` from its metrics, with the mean nominal and measured RTTs heard since its start.

        The latency is the mean of the statuses' nominal round trips (the last status's if none came
        during the trial): a fixed delay's exactly, a trace's averaged over the trial.
        """
        # undefined metrics travel as null; a backend may not report every column
        values = {key: math.nan if value is None else value for key, value in metrics.items()}
        row: Row = {
            "user": self.user,
            "trial": trial,
            "latency_s": self._latency_s(),
            "scale": values.pop("scale", math.nan),
        }
        row.update({column: values.pop(column, math.nan) for column in METRIC_COLUMNS})
        row["clutches"] = int(row["clutches"]) if math.isfinite(row["clutches"]) else math.nan
        row["rtt_measured_s"] = sum(self._rtts_s) / len(self._rtts_s) if self._rtts_s else math.nan
        row.update(values)
        self.rows.append(row)
        return row

    def _latency_s(self) -> float:
        heard = self._nominal_rtts_s or ([self._status.nominal_rtt_s] if self._status else [])
        if not heard:
            return math.nan
        # the cells of a study are keyed by this value: a constant delay must come out as itself
        return heard[0] if all(v == heard[0] for v in heard) else math.fsum(heard) / len(heard)


# the rebuilt log's columns, as the live task's (robots.target_task): time, click, engaged, scale,
# x, y, z, contact force magnitude
_TIME, _CLICK, _ENGAGED, _SCALE, _POSITION, _FORCE = 0, 1, 2, 3, slice(4, 7), 7


class TrialRebuilder:
    """Trials-table rows recomputed from a session's messages, fed in log-time order to ``feed``.

    Each trial's log is rebuilt the way the live task keeps it: from its first click to its last,
    one row per follower state (position = the measured instrument) and one per click (position =
    where the instrument was when the click took effect, as the click event carries it). The
    metrics come from ``modeling.metrics.trial_metrics`` with lengths times ``length_per_unit``
    (the task's ``metric_length_per_unit``), in ``dims`` coordinates (2 for the 2D task), a target
    width of twice the states' ``task.target_radius``, and with ``with_force_penalty`` the
    ``force_penalty`` of the states' contact force magnitude. Times are the follower's own stamps
    (``t_s``), on which its states and events share one clock: the recorder's log time would add
    the bus's jitter. The live task logs once per control cycle and the recording has the states
    at the state rate (100 Hz): where those are the same cycles (the 2D task), the rebuilt log is
    the live one and so are the metrics; where the task logs faster (the PSM's 1 kHz), they are
    close, not identical. Only states from the follower that sent the trial's trial_start
    count; feed the follower's ``state`` key, not the leader's ``feedback``, which repeats it.
    """

    def __init__(
        self, user: str, *, dims: int, length_per_unit: float = 1.0, with_force_penalty: bool = False
    ) -> None:
        if dims not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {dims}")
        if not (math.isfinite(length_per_unit) and length_per_unit > 0):
            raise ValueError(f"length_per_unit must be finite and > 0, got {length_per_unit}")
        self.dims = dims
        self.length_per_unit = length_per_unit
        self.with_force_penalty = with_force_penalty
        self.incomplete: list[str] = []  # one line per trial cut off before its last click
        self._collector = TrialCollector(user)
        self._trial: TaskEvent | None = None  # the trial_start of the trial under way
        self._clicks = 0
        self._rows: list[list[float]] = []
        self._state: FollowerState | None = None
        self._radius = math.nan  # the target radius the states' task view shows, in task units

    @property
    def rows(self) -> list[Row]:
        return self._collector.rows

    def feed(self, log_time_s: float, message: Message) -> Row | None:
        """One recorded message (``log_time_s`` only orders them); returns the row of a trial it ends."""
        if isinstance(message, GatewayStatus):
            self._collector.on_status(message)
        elif isinstance(message, FollowerState):
            self._on_state(message)
        elif isinstance(message, TaskEvent):
            return self._on_event(message)
        return None

    def finish(self) -> list[Row]:
        """The end of the recording: a trial under way is incomplete (logged, not a row)."""
        self._abandon("the recording ends before its last click")
        return self.rows

    def _abandon(self, why: str) -> None:
        if self._trial is not None:
            line = (
                f"trial {self._trial.trial} incomplete: {self._clicks} of {len(self._trial.targets)} clicks"
            )
            self.incomplete.append(line)
            log.warning("%s (%s; it is not a row)", line, why)
            self._trial = None

    def _on_state(self, state: FollowerState) -> None:
        if self._trial is None or state.sender != self._trial.sender:
            return
        self._state = state
        if state.task is not None:
            self._radius = state.task.target_radius
        # like the live task: the log starts at the first click and its time increases
        if self._rows and state.t_s > self._rows[-1][_TIME]:
            self._rows.append(self._row(state.t_s, False, state.position))

    def _on_event(self, event: TaskEvent) -> Row | None:
        if event.kind == "trial_start":
            self._abandon("the next trial starts before its last click")
            self._collector.on_event(event)
            self._trial, self._clicks, self._rows = event, 0, []
        elif event.kind == "click" and self._trial is not None and event.sender == self._trial.sender:
            return self._on_click(event)
        return None

    def _on_click(self, event: TaskEvent) -> Row | None:
        assert self._trial is not None
        if event.position is None or self._state is None:
            # a click without its position, or before any state: its log row cannot be rebuilt
            line = f"trial {self._trial.trial} incomplete: click {self._clicks + 1} has no position or state"
            self.incomplete.append(line)
            log.warning("%s; it is not a row", line)
            self._trial = None
            return None
        now_s = event.t_s
        # a state stamped at or after the click's cycle arrived first: the live log has the click there
        while self._rows and not self._rows[-1][_CLICK] and self._rows[-1][_TIME] >= now_s:
            self._rows.pop()
        if self._rows and now_s <= self._rows[-1][_TIME]:  # two clicks in one cycle: keep time increasing
            now_s = float(np.nextafter(self._rows[-1][_TIME], np.inf))
        self._rows.append(self._row(now_s, True, event.position))
        self._clicks += 1
        if self._clicks < len(self._trial.targets):
            return None
        trial, self._trial = self._trial, None
        try:
            metrics = self._metrics(trial)
        except ValueError as exc:  # e.g. no state carried the task view, so no target width
            line = f"trial {trial.trial}: its metrics cannot be recomputed: {exc}"
            self.incomplete.append(line)
            log.warning("%s; it is not a row", line)
            return None
        return self._collector.add_row(trial.trial, metrics)

    def _row(self, time_s: float, click: bool, position: tuple[float, float, float]) -> list[float]:
        state = self._state
        assert state is not None
        force = state.contact_force_n
        force_n = math.sqrt(sum(f * f for f in force)) if force is not None else math.nan
        return [time_s, float(click), float(state.engaged), state.scale, *position, force_n]

    def _metrics(self, trial: TaskEvent) -> dict[str, float | None]:
        log_rows = np.array(self._rows)
        time_s = log_rows[:, _TIME] - log_rows[0, _TIME]
        to_metric = self.length_per_unit
        metrics = trial_metrics(
            time_s,
            log_rows[:, _POSITION][:, : self.dims] * to_metric,
            log_rows[:, _CLICK] != 0,
            log_rows[:, _ENGAGED] != 0,
            np.array(trial.targets)[:, : self.dims] * to_metric,
            target_width=2 * self._radius * to_metric,
        )
        row: dict[str, float | None] = {key: float(value) for key, value in metrics.as_row().items()}
        row["scale"] = float(np.median(log_rows[:, _SCALE]))
        if self.with_force_penalty:
            row["force_penalty"] = force_penalty(time_s, log_rows[:, _FORCE])
        # as the live metrics arrive over the wire: an undefined (non-finite) value is null
        return {
            key: value if value is not None and math.isfinite(value) else None for key, value in row.items()
        }
