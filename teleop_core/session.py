"""Trials-table rows from what a session publishes: the follower's trial_end events and gateway status.

The live demo and (later) recordings use this same code, so a row means the same thing in both.
"""

from __future__ import annotations

import math

from modeling.trials import METRIC_COLUMNS
from teleop_core.messages import GatewayStatus, TaskEvent


class TrialCollector:
    def __init__(self, user: str) -> None:
        self.user = user
        self.rows: list[dict[str, float | int | str]] = []
        self.done = False
        self._status: GatewayStatus | None = None
        self._rtts_s: list[float] = []

    def on_status(self, status: GatewayStatus) -> None:
        self._status = status
        if status.rtt_s is not None:
            self._rtts_s.append(status.rtt_s)

    def on_event(self, event: TaskEvent) -> dict[str, float | int | str] | None:
        """Returns the new row when ``event`` ends a trial."""
        if event.kind == "trial_start":
            self._rtts_s.clear()
        elif event.kind == "task_done":
            self.done = True
        elif event.kind == "trial_end":
            # undefined metrics travel as null; a backend may not report every column
            metrics = {key: math.nan if value is None else value for key, value in event.metrics.items()}
            row: dict[str, float | int | str] = {
                "user": self.user,
                "trial": event.trial,
                "latency_s": self._status.nominal_rtt_s if self._status else math.nan,
                "scale": metrics.pop("scale", math.nan),
            }
            row.update({column: metrics.pop(column, math.nan) for column in METRIC_COLUMNS})
            row["clutches"] = int(row["clutches"]) if math.isfinite(row["clutches"]) else math.nan
            row["rtt_measured_s"] = sum(self._rtts_s) / len(self._rtts_s) if self._rtts_s else math.nan
            row.update(metrics)
            self.rows.append(row)
            return row
        return None
