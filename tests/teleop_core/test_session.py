"""Trials-table rows from a session's trial_end events and gateway status, or recomputed from its states and clicks."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from typing import Any

import msgspec
import numpy as np
import pytest

from modeling.trials import TRIAL_COLUMNS
from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask
from robots.psm.scene import TaskScene
from robots.psm.task import ReachTask, ReachTaskConfig
from teleop_core.messages import FollowerState, GatewayStatus, Message, TaskEvent, TaskView, decode, encode
from teleop_core.session import TrialCollector, TrialRebuilder


def _status(rtt_s: float | None, nominal_rtt_s: float = 0.25) -> GatewayStatus:
    return GatewayStatus(
        sender="gw", seq=1, t_s=1.0, rtt_s=rtt_s, rtt_last_s=rtt_s, nominal_rtt_s=nominal_rtt_s,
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


def _start(trial: int) -> TaskEvent:
    return TaskEvent(sender="fol", seq=1, t_s=0.0, kind="trial_start", trial=trial)


def test_the_latency_is_the_mean_nominal_rtt_heard_during_the_trial() -> None:
    collector = TrialCollector("u")
    collector.on_status(_status(None, 0.9))  # before the trial: not counted
    collector.on_event(_start(0))
    for _ in range(3):  # even a correctly rounded mean of three 0.1 is 0.10000000000000002
        collector.on_status(_status(None, 0.1))
    assert collector.add_row(0, {})["latency_s"] == 0.1  # the cell's delay, exactly
    # a trace stepping from 0.2 to 0.6 s round trip a quarter into the trial: its time-average
    collector.on_event(_start(1))
    for nominal_s in [0.2] * 10 + [0.6] * 30:
        collector.on_status(_status(None, nominal_s))
    assert collector.add_row(1, {})["latency_s"] == pytest.approx(0.5)
    # no status during a trial: the last one heard
    collector.on_event(_start(2))
    assert collector.add_row(2, {})["latency_s"] == 0.6


def test_undefined_or_missing_metrics_become_nan_not_an_error() -> None:
    collector = TrialCollector("u")
    row = collector.on_event(_end({"throughput": math.inf, "scale": 1.0}))
    assert row is not None and math.isnan(row["throughput"]) and math.isnan(row["osd"])
    assert math.isnan(row["latency_s"])  # no gateway status heard
    assert collector.on_event(TaskEvent(sender="fol", seq=4, t_s=9.0, kind="task_done", trial=0)) is None
    assert collector.done


# ------------------------------------------------------------------ TrialRebuilder: metrics recomputed


def _state(
    t_s: float, position: Sequence[float], *, engaged: bool, view: TaskView, force_n: float | None
) -> FollowerState:
    return FollowerState(
        sender="fol", seq=1, t_s=t_s, position=(float(position[0]), float(position[1]), float(position[2])),
        holding=False, engaged=engaged, scale=0.4, commands_applied=1, rejected=0, task=view,
        contact_force_n=None if force_n is None else (0.0, 0.0, force_n),
    )  # fmt: skip


def _run_task(
    task: FittsTask | ReachTask, *, period_s: float, trials: int
) -> tuple[list[Message], list[dict[str, float | int | str]]]:
    """Drive a real task at its log rate ``period_s`` (a deterministic operator that homes in on each
    target and clicks inside it, with one clutch), and return what its follower would publish at that
    same rate (each cycle: the state, then the cycle's events) and the live table from its trial_end events."""
    start = np.asarray(task.rest_point, dtype=float)
    dims = task.targets.shape[1]
    position = start.copy()
    collector = TrialCollector("u")
    messages: list[Message] = [_status(0.25)]
    collector.on_status(_status(0.25))
    rng = np.random.default_rng(3)
    for cycle in range(100_000):
        if task.done:
            break
        now_s = 1.0 + cycle * period_s
        engaged = not 40 <= cycle < 55  # one clutch, in the first trial
        target = np.zeros(3)
        target[:dims] = task.targets[task.clicks_in_trial]
        if engaged:
            position += 0.12 * (target - position) + rng.normal(0, 0.02 * task.target_radius, 3) * [
                1,
                1,
                dims == 3,
            ]
        clicks = int(np.linalg.norm(position - target) < 0.5 * task.target_radius)
        force_n = 0.5 + 0.5 * math.sin(now_s)  # any magnitude ≥ 0: what matters is that both logs hold it
        if isinstance(task, ReachTask):
            task.record(now_s, position, engaged=engaged, clicks=clicks, scale=0.4, contact_force_n=force_n)
        else:
            task.record(now_s, tuple(position), engaged=engaged, clicks=clicks, scale=0.4)
        view = task.view()
        messages.append(
            _state(now_s, position, engaged=engaged, view=view, force_n=force_n if dims == 3 else None)
        )
        for occurrence in task.take_events():
            event = decode(
                encode(
                    TaskEvent(
                        sender="fol", seq=2, t_s=now_s, kind=occurrence.kind, trial=occurrence.trial,
                        targets=occurrence.targets, position=occurrence.position, metrics=occurrence.metrics,
                    )
                ),
                TaskEvent,
            )  # fmt: skip
            messages.append(event)
            collector.on_event(event)
    assert task.done and len(collector.rows) == trials
    return messages, collector.rows


def _rebuild(messages: Iterable[Message], **units: Any) -> TrialRebuilder:
    rebuilder = TrialRebuilder("u", **units)
    for message in messages:
        rebuilder.feed(message.t_s, message)
    rebuilder.finish()
    return rebuilder


def _same(recomputed: dict[str, float | int | str], live: dict[str, float | int | str]) -> None:
    assert list(recomputed) == list(live)
    for key, value in live.items():
        if isinstance(value, str):
            assert recomputed[key] == value, key
        elif isinstance(value, float) and math.isnan(value):
            assert math.isnan(float(recomputed[key])), key
        else:
            assert recomputed[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


def test_rebuilt_2d_trials_equal_the_live_metrics_when_the_states_come_at_the_tasks_log_rate() -> None:
    # states at the rate the task logs hold the same log, so the recomputed row must be the live one
    messages, live = _run_task(FittsTask(Cursor2DConfig(trials=2, seed=5)), period_s=0.01, trials=2)
    rebuilder = _rebuild(messages, dims=2)
    assert len(rebuilder.rows) == 2 and not rebuilder.incomplete
    for recomputed, live_row in zip(rebuilder.rows, live, strict=True):
        _same(recomputed, live_row)
    assert rebuilder.rows[0]["clutches"] == 1 and rebuilder.rows[0]["latency_s"] == 0.25


def test_rebuilt_3d_trials_have_the_tasks_mm_lengths_and_force_penalty() -> None:
    messages, live = _run_task(
        ReachTask(ReachTaskConfig(trials=1, seed=2), TaskScene()), period_s=0.001, trials=1
    )
    rebuilder = _rebuild(
        messages,
        dims=3,
        length_per_unit=ReachTask.metric_length_per_unit,
        with_force_penalty="contact_force_n" in ReachTask.extra_columns,
    )
    assert len(rebuilder.rows) == 1 and "force_penalty" in rebuilder.rows[0]
    _same(rebuilder.rows[0], live[0])


def test_the_recomputed_table_does_not_need_the_trial_end_event() -> None:
    messages, live = _run_task(FittsTask(Cursor2DConfig(trials=1, seed=1)), period_s=0.01, trials=1)
    salvaged = [
        m for m in messages if not (isinstance(m, TaskEvent) and m.kind in ("trial_end", "task_done"))
    ]
    rebuilder = _rebuild(salvaged, dims=2)
    _same(rebuilder.rows[0], live[0])


def test_a_trial_cut_off_before_its_last_click_is_reported_not_a_row(
    caplog: pytest.LogCaptureFixture,
) -> None:
    messages, _ = _run_task(FittsTask(Cursor2DConfig(trials=2, seed=1)), period_s=0.01, trials=2)
    clicks = [i for i, m in enumerate(messages) if isinstance(m, TaskEvent) and m.kind == "click"]
    cut = messages[: clicks[10 + 3]]  # the whole first trial, and 3 clicks of the second
    with caplog.at_level(logging.WARNING, logger="teleop_core.session"):
        rebuilder = _rebuild(cut, dims=2)
    assert [row["trial"] for row in rebuilder.rows] == [0]
    assert rebuilder.incomplete == ["trial 1 incomplete: 3 of 10 clicks"]
    assert "trial 1 incomplete: 3 of 10 clicks" in caplog.text


def test_only_the_states_of_the_trials_follower_enter_the_log() -> None:
    messages, live = _run_task(FittsTask(Cursor2DConfig(trials=1, seed=4)), period_s=0.01, trials=1)
    view = next(m.task for m in messages if isinstance(m, FollowerState) and m.task is not None)
    assert view is not None
    # a second follower's states interleaved: far away, they would change every path-based metric
    other = [
        msgspec.structs.replace(
            _state(m.t_s + 0.001, (0.0, 0.0, 0.0), engaged=False, view=view, force_n=None), sender="other"
        )
        for m in messages
        if isinstance(m, FollowerState)
    ]
    mixed = sorted([*messages, *other], key=lambda m: m.t_s)
    _same(_rebuild(mixed, dims=2).rows[0], live[0])


def test_a_rebuilder_rejects_units_it_cannot_use() -> None:
    with pytest.raises(ValueError, match="dims must be 2 or 3, got 4"):
        TrialRebuilder("u", dims=4)
    with pytest.raises(ValueError, match="length_per_unit must be finite and > 0, got 0"):
        TrialRebuilder("u", dims=2, length_per_unit=0.0)
