"""Trials-table rows from a session's trial_end events and gateway status."""

from __future__ import annotations

import math

from modeling.trials import TRIAL_COLUMNS
from teleop_core.messages import GatewayStatus, TaskEvent, decode, encode
from teleop_core.session import TrialCollector


def _status(rtt_s: float | None) -> GatewayStatus:
    return GatewayStatus(
        sender="gw", seq=1, t_s=1.0, rtt_s=rtt_s, rtt_last_s=rtt_s, nominal_rtt_s=0.25,
        forward_delay_s=0.125, return_delay_s=0.125, scale=0.4, policy="fixed", engaged=True,
        following=True, forwarded=1, returned=1, dropped_forward=0, dropped_return=0, rejected={},
    )  # fmt: skip


def _end(metrics: dict[str, float | None]) -> TaskEvent:
    # through the wire, as the demo receives it: an undefined metric (inf) arrives as null
    return decode(
        encode(TaskEvent(sender="fol", seq=3, t_s=9.0, kind="trial_end", trial=0, metrics=metrics)), TaskEvent
    )


def test_a_trial_end_becomes_a_row_with_the_nominal_latency_and_the_mean_measured_rtt() -> None:
    collector = TrialCollector("sim3")
    collector.on_event(TaskEvent(sender="fol", seq=1, t_s=0.0, kind="trial_start", trial=0))
    collector.on_status(_status(0.25))
    collector.on_status(_status(0.27))
    metrics = dict.fromkeys(TRIAL_COLUMNS[4:], 2.0) | {"scale": 0.4, "clutches": 1.0, "effective_width": 30.0}
    row = collector.on_event(_end(metrics))
    assert row is not None and list(row)[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS)
    assert (row["user"], row["latency_s"], row["scale"], row["clutches"]) == ("sim3", 0.25, 0.4, 1)
    assert row["rtt_measured_s"] == 0.26 and row["effective_width"] == 30.0


def test_undefined_or_missing_metrics_become_nan_not_an_error() -> None:
    collector = TrialCollector("u")
    row = collector.on_event(_end({"throughput": math.inf, "scale": 1.0}))
    assert row is not None and math.isnan(row["throughput"]) and math.isnan(row["osd"])
    assert math.isnan(row["latency_s"])  # no gateway status heard
    assert collector.on_event(TaskEvent(sender="fol", seq=4, t_s=9.0, kind="task_done", trial=0)) is None
    assert collector.done
